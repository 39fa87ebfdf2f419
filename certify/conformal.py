"""Conformal prediction regions for the real road user, clean and under attack (DESIGN.md 6.7).

A certificate bounds the *smoothed prediction*; these regions bound the *ground truth* future.

* :class:`SplitConformal` (Vovk; Lindemann et al. RA-L 2023): on m calibration scenes held out
  from training and from testing, the score ``s(x, y) = max_t ||y_t - m_t(x)||_2 / w_t`` with
  ``m(x)`` a point prediction (the smoothed median, or any predictor's) and step weights
  ``w_t > 0`` fixed before calibration (default ``w_t = t dt``); ``tau`` = the
  ``ceil((m + 1)(1 - alpha))``-th smallest score (inf when that exceeds m). Region
  ``C(x) = {y : ||y_t - m_t(x)|| <= tau w_t for all t}``: ``P(y in C(x)) >= 1 - alpha`` for a test
  scene exchangeable with the calibration scenes.
* :func:`robust_tube` / :class:`RobustConformal` (RSCP, Gendler et al. ICLR 2022, with the Monte
  Carlo error accounted for as RSCP+, Yan et al. ICLR 2024): calibrate on
  ``s^(x_i, y_i) = max_t max_{b in B0_t(x_i)} ||y_t - b|| / w_t`` (the farthest point of the
  radius-0 percentile box at level alpha_c); at the observed input ``x' = x + delta`` the region
  ``R(x') = {y : dist(y_t, B_t(x', rho)) <= tau^ w_t for all t}`` (each percentile box at radius rho
  dilated by a disc) contains the true future with probability ``>= 1 - alpha - 2 alpha_c`` for
  each ``delta`` with ``||delta||_w <= rho`` chosen independently of the tube's noise draws
  (:data:`ROBUST_SCOPE`): the region is computed from draws at ``x'`` itself, so the proof's
  probability over those draws needs ``delta`` not to depend on them. It is not uniform over all
  perturbations at once, and an attacker who knows the seed (hence the draws) is not covered.

Missing future steps (NaN) are left out of a score and of a coverage check (the statements are
about the observed steps); scenes without an observed step are left out of the calibration.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from certify.certificate import Certificate
from certify.percentile import percentile_certificate
from certify.tubes import box_sizes, collision_status
from trajectories.datasets.splits import split_by_group
from trajectories.predictors.base import evaluation_mode
from trajectories.scene import Scenes

#: What the robust tube's guarantee covers, in words every statement of it repeats.
ROBUST_SCOPE = (
    "for each perturbation delta chosen independently of the tube's noise draws (fixed before they are "
    "drawn, or computed without their seed); not uniformly over all perturbations at once: the tube is "
    "computed from draws at the attacked input itself, and an attacker who knows the seed knows those "
    "draws and can pick, among the inputs within rho, one whose draws give a box that misses the clean "
    "median, which the proof does not cover (for a model linear in the target's past the box moves "
    "rigidly with the input and the bound still holds for every delta; in general it need not). Keep "
    "the seed secret, or draw fresh randomness per query"
)

__all__ = [
    "ROBUST_SCOPE",
    "ConformalRegion",
    "RobustConformal",
    "RobustTube",
    "SplitConformal",
    "calibration_split",
    "check_disjoint",
    "conformal_quantile",
    "min_calibration_scenes",
    "point_prediction",
    "size_table",
    "step_weights",
]

Weights = Literal["time", "uniform"] | Sequence[float] | np.ndarray
PointPredictor = Any  # a Predictor (``.sample``) or a callable ``scenes -> [B, T, 2]``


def _np(x: Any, name: str) -> np.ndarray:
    if isinstance(x, Scenes):
        x = x.target_future
    if isinstance(x, Tensor):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a numeric array, got {type(x).__name__}") from None


def _check_alpha(alpha: float, name: str, where: str) -> float:
    a = float(alpha)
    if not 0.0 < a < 1.0:
        raise ValueError(f"{where}: expected {name} in (0, 1), got {alpha!r}")
    return a


def step_weights(weights: Weights, T: int, dt: float) -> np.ndarray:
    """Step weights ``w_t`` [T] (> 0): ``"time"`` = ``t dt`` (t = 1..T, seconds), ``"uniform"`` = 1,
    or an array [T] given before calibration."""
    if isinstance(weights, str):
        if weights == "time":
            return np.arange(1, T + 1, dtype=np.float64) * float(dt)
        if weights == "uniform":
            return np.ones(T)
        raise ValueError(f"step_weights: expected 'time', 'uniform' or [T] weights, got {weights!r}")
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape != (T,) or not (np.isfinite(w).all() and (w > 0).all()):
        raise ValueError(f"step_weights: expected T={T} finite weights > 0, got {w.tolist()}")
    return w


def conformal_quantile(scores: np.ndarray | Sequence[float], alpha: float) -> float:
    """The ``ceil((m + 1)(1 - alpha))``-th smallest of m scores (1-indexed); inf when that exceeds m
    (fewer than :func:`min_calibration_scenes` scores).

    For scores of m calibration scenes exchangeable with a test scene's score s,
    ``P(s <= tau) >= 1 - alpha`` (and ``< 1 - alpha + 1 / (m + 1)`` without ties).
    """
    alpha = _check_alpha(alpha, "alpha", "conformal_quantile")
    s = np.sort(np.asarray(scores, dtype=np.float64).reshape(-1))
    if np.isnan(s).any():
        raise ValueError("conformal_quantile: expected scores without NaN")
    m = s.size
    k = math.ceil((m + 1) * (1 - alpha) - 1e-12)
    return float(s[k - 1]) if 1 <= k <= m else math.inf


def min_calibration_scenes(alpha: float) -> int:
    """The fewest calibration scenes m for which :func:`conformal_quantile` is finite at ``alpha``:
    the smallest m with ``ceil((m + 1)(1 - alpha)) <= m``, i.e. ``m >= 1 / alpha - 1`` (9 at
    alpha = 0.1, 19 at 0.05). With fewer scenes the region is the whole plane: its coverage is
    100% by construction and says nothing."""
    alpha = _check_alpha(alpha, "alpha", "min_calibration_scenes")
    m = max(1, math.ceil(1 / alpha - 1) - 1)
    while math.ceil((m + 1) * (1 - alpha) - 1e-12) > m:
        m += 1
    return m


def calibration_split(
    scenes: Scenes,
    n_groups: int | None = None,
    groups: Sequence[int] | None = None,
    seed: int = 0,
    by: Literal["group", "scene"] = "group",
    fraction: float = 0.5,
) -> tuple[Scenes, Scenes]:
    """Split held-out scenes into ``(calibration, test)``.

    ``by="group"``: no group (``scenes.group_id``: L-GAP subject, ETH/UCY file) on both sides, via
    :func:`trajectories.datasets.split_by_group` (``n_groups`` / ``groups`` name the calibration
    groups; default a quarter of the groups). ``by="scene"``: a seeded random split of the scenes
    (``fraction`` to calibration), which makes calibration and test scenes exchangeable when the
    scenes are; use it on scenes whose groups were all held out from training.
    Both parts must come from data the predictor was not trained on (check with :func:`check_disjoint`).
    """
    if by == "group":
        rest, calibration = split_by_group(scenes, n_test=n_groups, test_groups=groups, seed=seed)
        return calibration, rest
    if by != "scene":
        raise ValueError(f"calibration_split: by must be 'group' or 'scene', got {by!r}")
    if not 0.0 < fraction < 1.0 or scenes.B < 2:
        raise ValueError(
            f"calibration_split: expected 0 < fraction < 1 and B >= 2, got {fraction}, B={scenes.B}"
        )
    perm = np.random.default_rng(seed).permutation(scenes.B)
    m = min(max(1, round(fraction * scenes.B)), scenes.B - 1)
    cal, test = np.sort(perm[:m]), np.sort(perm[m:])
    return scenes[torch.from_numpy(cal)], scenes[torch.from_numpy(test)]


def check_disjoint(calibration: Scenes, other: Scenes, what: str = "training") -> None:
    """ValueError when a group id (or, without groups, a scene id) is in both sets of scenes."""
    for name in ("group_id", "scene_id"):
        a, b = getattr(calibration, name), getattr(other, name)
        if a is not None and b is not None:
            both = np.intersect1d(a.cpu().numpy(), b.cpu().numpy())
            if both.size:
                raise ValueError(
                    f"calibration scenes share {name} {both[:5].tolist()} with the {what} scenes; "
                    f"the calibration split must be held out"
                )
            return


@torch.no_grad()
def point_prediction(predictor: PointPredictor, scenes: Scenes, k: int = 1, seed: int = 0) -> np.ndarray:
    """Point prediction ``m(x)`` [B, T, 2]: the coordinate-wise median of ``k`` samples of a
    :class:`~trajectories.predictors.Predictor` (evaluation mode, a seeded ``torch.Generator``; for a
    ``smoothing.SmoothedPredictor(..., aggregate="median")`` with k = 1 this is the smoothed median),
    or ``predictor(scenes)`` for a plain callable."""
    if hasattr(predictor, "sample"):
        with evaluation_mode(predictor):
            out = predictor.sample(scenes, k, generator=torch.Generator().manual_seed(int(seed)))
        pts = out.detach().double().median(dim=1).values if k > 1 else out[:, 0].detach().double()
        arr = pts.cpu().numpy()
    elif callable(predictor):
        arr = _np(predictor(scenes), "point_prediction")
    else:
        raise ValueError(
            f"point_prediction: expected a Predictor or a callable, got {type(predictor).__name__}"
        )
    if arr.shape != (scenes.B, scenes.T, 2) or not np.isfinite(arr).all():
        raise ValueError(
            f"point_prediction: expected finite predictions [B={scenes.B}, T={scenes.T}, 2], "
            f"got shape {arr.shape}"
        )
    return arr


def _scores(dist: np.ndarray, w: np.ndarray, where: str) -> np.ndarray:
    """``max_t dist_t / w_t`` over the observed (non-NaN) steps, [B]; NaN without observed steps."""
    with np.errstate(invalid="ignore"):
        r = dist / w
    obs = ~np.isnan(r)
    out = np.where(obs, r, -np.inf).max(axis=-1)
    return np.where(obs.any(axis=-1), out, np.nan)


def _future(future: Any, B: int, T: int, where: str) -> np.ndarray:
    y = _np(future, where)
    if y.shape != (B, T, 2):
        raise ValueError(f"{where}: expected the future [B={B}, T={T}, 2] in metres, got shape {y.shape}")
    return y


# ----------------------------------------------------------------------------------- clean
@dataclass
class ConformalRegion:
    """Split-conformal regions ``C(x) = {y : ||y_t - centres_t|| <= radii_t for all t}``.

    ``centres`` [B, T, 2] (the point predictions, metres), ``radii`` [T] = ``tau w_t`` (metres;
    inf when m was too small for alpha). ``statement`` gives the guarantee.
    """

    centres: np.ndarray
    radii: np.ndarray
    alpha: float
    statement: str = ""

    def covers(self, future: np.ndarray | Tensor | Scenes) -> np.ndarray:
        """[B] bool: the future [B, T, 2] (or a Scenes' target future) lies in the region at every
        observed step (True for a scene without observed steps)."""
        B, T, _ = self.centres.shape
        y = _future(future, B, T, "ConformalRegion.covers")
        d = np.linalg.norm(y - self.centres, axis=-1)  # NaN at missing steps
        return np.asarray(np.where(np.isnan(d), True, d <= self.radii).all(axis=-1), dtype=bool)

    def sizes(self) -> dict[str, np.ndarray]:
        """``{"mean_radius": [B], "final_radius": [B], "mean_area": [B]}`` in metres (m^2): the
        radius ``tau w_t`` averaged over t, at t = T, and the mean disc area."""
        B = self.centres.shape[0]
        return {
            "mean_radius": np.full(B, self.radii.mean()),
            "final_radius": np.full(B, self.radii[-1]),
            "mean_area": np.full(B, (np.pi * self.radii**2).mean()),
        }


class SplitConformal:
    """Split conformal regions around a point prediction (DESIGN 6.7).

    Parameters
    ----------
    alpha : float
        Miscoverage: ``P(y in C(x)) >= 1 - alpha``.
    weights : "time" | "uniform" | [T]
        Step weights ``w_t``, fixed before calibration (default ``t dt``).
    k, seed : int
        Samples per scene and seed of the point prediction (:func:`point_prediction`); the test
        regions use ``seed + 1`` (fresh randomness, as for the calibration scenes).

    After :meth:`fit`: ``scores`` [m], ``tau``, ``weights_`` [T], ``m``, ``n_dropped`` (scenes
    without an observed future step, left out).

    Guarantee: for a test scene exchangeable with the m calibration scenes (same distribution,
    neither used to train the predictor nor to choose ``weights``), with probability >= 1 - alpha
    over the calibration and test scenes (and the predictor's sampling), the test future lies in
    ``C(x) = {y : ||y_t - m_t(x)||_2 <= tau w_t for every observed t}``. With a calibration split
    by group the test scenes come from other groups, so exchangeability, and the guarantee, holds
    only as far as the groups themselves are exchangeable; measure the coverage. It says nothing
    about an attacked input (use :func:`robust_tube`).
    """

    def __init__(self, alpha: float = 0.1, weights: Weights = "time", k: int = 1, seed: int = 0) -> None:
        self.alpha = _check_alpha(alpha, "alpha", "SplitConformal")
        if int(k) < 1:
            raise ValueError(f"SplitConformal: expected k >= 1 samples, got {k!r}")
        self.weights, self.k, self.seed = weights, int(k), int(seed)
        self.predictor: PointPredictor | None = None
        self.scores: np.ndarray | None = None
        self.tau: float = math.nan
        self.weights_: np.ndarray | None = None
        self.m = 0
        self.n_dropped = 0
        self.last_region: ConformalRegion | None = None

    def fit(
        self, predictor: PointPredictor, scenes: Scenes, *, held_out_from: Scenes | None = None
    ) -> SplitConformal:
        """Calibrate on the calibration ``scenes`` (point predictions from ``predictor``).

        ``held_out_from``: the training scenes, checked to share no group with ``scenes``.
        """
        if held_out_from is not None:
            check_disjoint(scenes, held_out_from)
        self.predictor = predictor
        points = point_prediction(predictor, scenes, self.k, self.seed)
        return self.fit_predictions(points, scenes.target_future, scenes.dt)

    def fit_predictions(
        self, points: np.ndarray | Tensor, future: np.ndarray | Tensor, dt: float
    ) -> SplitConformal:
        """Calibrate on given point predictions ``points`` [m, T, 2] and futures [m, T, 2] (NaN = missing)."""
        m_x = _np(points, "SplitConformal.fit: points")
        if m_x.ndim != 3 or m_x.shape[-1] != 2:
            raise ValueError(
                f"SplitConformal.fit: expected point predictions [m, T, 2], got shape {m_x.shape}"
            )
        y = _future(future, m_x.shape[0], m_x.shape[1], "SplitConformal.fit")
        self.weights_ = step_weights(self.weights, m_x.shape[1], dt)
        s = _scores(np.linalg.norm(y - m_x, axis=-1), self.weights_, "SplitConformal.fit")
        keep = ~np.isnan(s)
        self.scores, self.m, self.n_dropped = s[keep], int(keep.sum()), int((~keep).sum())
        if self.m == 0:
            raise ValueError("SplitConformal.fit: no calibration scene has an observed future step")
        self.tau = conformal_quantile(self.scores, self.alpha)
        return self

    def _check_fitted(self, where: str) -> np.ndarray:
        if self.weights_ is None:
            raise ValueError(f"SplitConformal.{where}: call fit(...) first")
        return self.weights_

    def region(self, scenes: Scenes | np.ndarray | Tensor, seed: int | None = None) -> ConformalRegion:
        """The regions of test scenes: ``centres`` = point predictions [B, T, 2] (from the fitted
        predictor on ``scenes``, or given as an array), ``radii`` = ``tau w_t`` [T] metres."""
        w = self._check_fitted("region")
        if isinstance(scenes, Scenes):
            if self.predictor is None:
                raise ValueError(
                    "SplitConformal.region: fitted on predictions; pass point predictions [B, T, 2]"
                )
            centres = point_prediction(
                self.predictor, scenes, self.k, self.seed + 1 if seed is None else seed
            )
        else:
            centres = _np(scenes, "SplitConformal.region")
        if centres.ndim != 3 or centres.shape[1:] != (w.size, 2):
            raise ValueError(
                f"SplitConformal.region: expected centres [B, T={w.size}, 2], got {centres.shape}"
            )
        statement = (
            f"With probability >= {1 - self.alpha:g} over the m={self.m} calibration scenes and a test scene "
            f"exchangeable with them, the target's future lies within tau w_t (tau={self.tau:.4g}, w = "
            f"{self.weights if isinstance(self.weights, str) else 'given'} weights) of the point prediction "
            f"at every observed step; no statement for attacked inputs."
        )
        self.last_region = ConformalRegion(centres, self.tau * w, self.alpha, statement)
        return self.last_region

    def covers(
        self, future: np.ndarray | Tensor | Scenes, region: ConformalRegion | None = None
    ) -> np.ndarray:
        """[B] bool: ``future`` lies in ``region`` (default: the last :meth:`region` computed)."""
        reg = region if region is not None else self.last_region
        if reg is None:
            raise ValueError("SplitConformal.covers: compute region(scenes) first or pass region=")
        return reg.covers(future)


# ----------------------------------------------------------------------------------- robust
def _farthest(lower: np.ndarray, upper: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Distance from y [B, T, 2] to the farthest point of boxes [B, T, 2]: [B, T] (NaN at missing y)."""
    with np.errstate(invalid="ignore"):
        worst = np.maximum(np.abs(lower - y), np.abs(upper - y))
    return np.sqrt((worst**2).sum(axis=-1))


def _nearest(lower: np.ndarray, upper: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Distance from y [B, T, 2] to boxes [B, R, T, 2] (0 inside): [B, R, T] (NaN at missing y)."""
    yy = y[:, None]
    with np.errstate(invalid="ignore"):
        gap = np.maximum(np.maximum(lower - yy, yy - upper), 0.0)
    return np.sqrt((gap**2).sum(axis=-1))


@dataclass
class RobustTube:
    """The robust conformal region ``R(x')`` per radius: every box of ``certificate`` (at the observed
    inputs, [B, R, T, 2]) dilated by a disc of radius ``tau w_t`` (metres).

    Guarantee (``statement``): for a test scene exchangeable with the calibration scenes and each
    perturbation delta of the target's past with ``||delta||_w <= rho`` chosen independently of the
    certificate's noise draws (it may depend on the scene and its future, not on the draws or
    their seed: :data:`ROBUST_SCOPE`), with probability ``>= level = 1 - alpha - 2 alpha_c`` the
    target's true future lies in ``R(x + delta)`` at every observed step, for each radius rho of
    the grid.
    """

    certificate: Certificate
    tau: float
    weights: np.ndarray
    alpha: float
    alpha_c: float
    calibration_scores: np.ndarray
    statement: str = ""
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def radii(self) -> np.ndarray:
        return self.certificate.radii

    @property
    def level(self) -> float:
        """The stated coverage ``1 - alpha - 2 alpha_c``."""
        return 1.0 - self.alpha - 2.0 * self.alpha_c

    @property
    def margin(self) -> np.ndarray:
        """The dilation ``tau w_t`` [T] in metres."""
        return self.tau * self.weights

    def covers(self, future: np.ndarray | Tensor | Scenes) -> np.ndarray:
        """[B, R] bool: ``dist(y_t, B_t(x', rho)) <= tau w_t`` at every observed step of ``future`` [B, T, 2]."""
        c = self.certificate
        y = _future(future, c.B, c.T, "RobustTube.covers")
        d = _nearest(c.lower, c.upper, y)
        return np.asarray(np.where(np.isnan(d), True, d <= self.margin).all(axis=-1), dtype=bool)

    def sizes(self) -> dict[str, np.ndarray]:
        """``{"mean_radius", "final_radius", "mean_area"}``, each [B, R]: the radius of the smallest disc
        about the box centre containing the dilated box (half diagonal + ``tau w_t``), averaged over t
        and at t = T, and the mean area ``w h + 2 (w + h) r + pi r^2`` (m^2). inf where abstaining."""
        c = self.certificate
        half = (c.upper - c.lower) / 2.0  # [B, R, T, 2]
        diag = np.sqrt((half**2).sum(axis=-1))
        r = self.margin
        enclosing = diag + r
        area = 4 * half[..., 0] * half[..., 1] + 4 * (half[..., 0] + half[..., 1]) * r + np.pi * r**2
        abd, fbd = box_sizes(c)
        return {
            "mean_radius": enclosing.mean(axis=-1),
            "final_radius": enclosing[..., -1],
            "mean_area": area.mean(axis=-1),
            "abd": abd,
            "fbd": fbd,
        }

    def collision_status(
        self,
        ego_future: np.ndarray | Tensor,
        r_ego: float,
        r_tar: float,
        footprint: Literal["disc", "rectangle"] = "disc",
        **kwargs: Any,
    ) -> np.ndarray:
        """:func:`certify.tubes.collision_status` against the dilated boxes ([B, R] strings).

        ``"free"`` here is a statement about the *real road user*: with probability
        ``>= level`` (as above) its footprint at its true position keeps clear of the ego's at
        every observed step; ``"colliding"`` likewise says it overlaps at some step."""
        return collision_status(
            self.certificate, ego_future, r_ego, r_tar, footprint, margin=self.margin, **kwargs
        )


class RobustConformal:
    """Calibration of the robust tube on the percentile certificate (DESIGN 6.7).

    ``fit(predictor, calibration)`` computes each calibration scene's radius-0 percentile box
    ``B0(x_i)`` at level ``alpha_c`` (:func:`certify.percentile.percentile_certificate` with this
    object's settings) and the scores ``s^_i = max_t max_{b in B0_t(x_i)} ||y_t - b|| / w_t``;
    ``tau`` is their conformal quantile at ``alpha``. ``tube(scenes, radii)`` certifies the observed
    (possibly attacked) scenes at every radius and returns the :class:`RobustTube`.

    Why ``1 - alpha - 2 alpha_c``: the test scene's own (never computed) radius-0 box score
    ``s^(x, y)`` is exchangeable with the calibration scores, so ``s^(x, y) <= tau`` with probability
    ``>= 1 - alpha``; its radius-0 box holds the true median ``h(x)`` with probability ``>= 1 - alpha_c``,
    and then ``||y_t - h_t(x)|| <= s^ w_t <= tau w_t``; the certificate at ``x' = x + delta`` holds
    with probability ``>= 1 - alpha_c``, and then ``h(x) in B_t(x', rho)``. A union bound gives the level.

    ``denoiser`` (denoised smoothing, DESIGN 4.1) is passed to every percentile certificate, so the
    median, the boxes and the statement are those of ``f(D(x + eps))``. ``plan`` (a
    :class:`certify.SequentialPlan`; ``n`` then unused) makes every box the anytime-valid one of
    :func:`certify.sequential_percentile_certificate`: its boxes hold at level ``alpha_c`` at each
    scene's stopping time, so the argument above is unchanged, and calibration and test scenes get
    the same procedure (exchangeable scores).
    """

    def __init__(
        self,
        noise: Any,
        n: int,
        alpha: float = 0.1,
        alpha_c: float = 0.01,
        weights: Weights = "time",
        *,
        p: float = 0.5,
        summary: Literal["mean", "sample"] = "mean",
        band: Literal["binomial", "dkw"] = "binomial",
        k: int | None = None,
        seed: int = 0,
        chunk_size: int | None = None,
        denoiser: object = None,
        plan: Any = None,
    ) -> None:
        self.alpha = _check_alpha(alpha, "alpha", "RobustConformal")
        self.alpha_c = _check_alpha(alpha_c, "alpha_c", "RobustConformal")
        if self.alpha + 2 * self.alpha_c >= 1:
            raise ValueError(f"RobustConformal: expected alpha + 2 alpha_c < 1, got {alpha} + 2 * {alpha_c}")
        self.noise, self.n, self.weights = noise, int(n), weights
        self.cert_kwargs: dict[str, Any] = {
            "p": p,
            "summary": summary,
            "band": band,
            "k": k,
            "chunk_size": chunk_size,
            "denoiser": denoiser,  # denoised smoothing (DESIGN 4.1), as in percentile_certificate
        }
        self.seed = int(seed)
        self.plan = plan  # a certify.SequentialPlan: the anytime-valid percentile boxes (band unused)
        self.predictor: Any = None
        self.scores: np.ndarray | None = None
        self.tau = math.nan
        self.weights_: np.ndarray | None = None
        self.m = 0
        self.n_dropped = 0
        self.calibration_certificate: Certificate | None = None

    def _certificate(self, scenes: Scenes, radii: Sequence[float] | np.ndarray, seed: int) -> Certificate:
        if self.plan is not None:
            from certify.sequential_certificates import sequential_percentile_certificate

            kw = {k: v for k, v in self.cert_kwargs.items() if k != "band"}
            return sequential_percentile_certificate(
                self.predictor, scenes, self.noise, radii, self.alpha_c, self.plan, seed=seed, **kw
            )
        return percentile_certificate(
            self.predictor, scenes, self.noise, radii, self.n, self.alpha_c, seed=seed, **self.cert_kwargs
        )

    def fit(self, predictor: Any, scenes: Scenes, *, held_out_from: Scenes | None = None) -> RobustConformal:
        """Calibrate on held-out ``scenes`` (``held_out_from``: training scenes, checked disjoint by group)."""
        if held_out_from is not None:
            check_disjoint(scenes, held_out_from)
        self.predictor = predictor
        cert0 = self._certificate(scenes, [0.0], self.seed)
        self.calibration_certificate = (
            cert0  # its centres: the smoothed medians (split conformal reuses them)
        )
        y = _future(scenes.target_future, cert0.B, cert0.T, "RobustConformal.fit")
        self.weights_ = step_weights(self.weights, cert0.T, scenes.dt)
        lo, hi = cert0.box(0)
        s = _scores(_farthest(lo, hi, y), self.weights_, "RobustConformal.fit")
        keep = ~np.isnan(s)
        self.scores, self.m, self.n_dropped = s[keep], int(keep.sum()), int((~keep).sum())
        if self.m == 0:
            raise ValueError("RobustConformal.fit: no calibration scene has an observed future step")
        self.tau = conformal_quantile(self.scores, self.alpha)
        return self

    def tube(
        self, scenes: Scenes, radii: Sequence[float] | np.ndarray, seed: int | None = None
    ) -> RobustTube:
        """The robust tube at the observed ``scenes`` (x' = x + delta) for every whitened radius in ``radii``
        (certificate seed: ``seed``, default the calibration seed + 1)."""
        if self.weights_ is None or self.scores is None:
            raise ValueError("RobustConformal.tube: call fit(...) first")
        tube_seed = self.seed + 1 if seed is None else int(seed)
        cert = self._certificate(scenes, radii, tube_seed)
        if self.weights_.size != cert.T:
            raise ValueError(
                f"RobustConformal.tube: expected T={self.weights_.size} future steps like the "
                f"calibration, got {cert.T}"
            )
        level = 1 - self.alpha - 2 * self.alpha_c
        metres = "" if cert.radii_m is None else f" ({', '.join(f'{r:g}' for r in cert.radii_m)} m)"
        statement = (
            f"With probability >= {level:g} (= 1 - alpha - 2 alpha_c, alpha={self.alpha:g}, alpha_c={self.alpha_c:g}) "
            f"over the m={self.m} calibration scenes, a test scene exchangeable with them and the tube's "
            f"n={self.n} noisy draws at the observed input (seed {tube_seed}), for each perturbation delta of the "
            f"target's past with ||delta||_w <= rho (rho in {', '.join(f'{r:g}' for r in cert.radii)}{metres}; "
            f"{cert.noise}(sigma={cert.sigma:g})) chosen independently of those draws, "
            f"the target's true future lies within tau w_t (tau={self.tau:.4g}) of the percentile box "
            f"B_t(x + delta, rho) at every observed step t. Scope: {ROBUST_SCOPE}."
        )
        return RobustTube(
            cert,
            self.tau,
            self.weights_.copy(),
            self.alpha,
            self.alpha_c,
            self.scores.copy(),
            statement,
            {"n": self.n, "m": self.m, "seed": self.seed, **self.cert_kwargs},
        )


def robust_tube(
    predictor: Any,
    calibration: Scenes | RobustConformal,
    scenes: Scenes,
    noise: Any = None,
    radii: Sequence[float] | np.ndarray = (0.0,),
    *,
    n: int = 1000,
    alpha: float = 0.1,
    alpha_c: float = 0.01,
    weights: Weights = "time",
    seed: int = 0,
    **certificate_kwargs: Any,
) -> RobustTube:
    """The robust conformal tube ``R(x')`` of the observed (possibly attacked) ``scenes`` [B] per radius.

    ``calibration``: held-out calibration scenes (then calibrated with a :class:`RobustConformal` of
    ``noise``, ``n``, ``alpha``, ``alpha_c``, ``weights``, ``seed`` and the percentile certificate's
    ``certificate_kwargs`` p, summary, band, k, chunk_size), or an already fitted RobustConformal.

    Guarantee: for a test scene exchangeable with the calibration scenes and each perturbation
    delta of its target's past with ``||delta||_w <= rho`` chosen independently of the tube's noise
    draws (not one chosen knowing their seed: :data:`ROBUST_SCOPE`), with probability
    ``>= 1 - alpha - 2 alpha_c`` the true future satisfies ``dist(y_t, B_t(x + delta, rho)) <= tau w_t``
    at every observed step (see :class:`RobustConformal`).
    """
    if isinstance(calibration, RobustConformal):
        fitted = calibration
        if fitted.weights_ is None:
            raise ValueError("robust_tube: the RobustConformal given is not fitted")
    else:
        if noise is None:
            raise ValueError("robust_tube: calibrating on scenes needs the smoothing noise (noise=...)")
        fitted = RobustConformal(noise, n, alpha, alpha_c, weights, seed=seed, **certificate_kwargs)
        fitted.fit(predictor, calibration)
    return fitted.tube(scenes, radii)


def size_table(region: ConformalRegion, tube: RobustTube) -> list[dict[str, float]]:
    """Region sizes next to each other, one row per radius: the clean split-conformal region's mean
    and final radius (``tau w_t``) and the robust tube's (box half diagonal + ``tau^ w_t``), means
    over scenes, metres (``rho_m``: the radius in metres for position noise, else NaN)."""
    clean = region.sizes()
    robust = tube.sizes()
    rows = []
    for j, rho in enumerate(tube.radii):
        rows.append(
            {
                "rho": float(rho),
                "rho_m": float(tube.certificate.radii_m[j])
                if tube.certificate.radii_m is not None
                else math.nan,
                "clean_mean_radius": float(np.mean(clean["mean_radius"])),
                "clean_final_radius": float(np.mean(clean["final_radius"])),
                "robust_mean_radius": float(np.mean(robust["mean_radius"][:, j])),
                "robust_final_radius": float(np.mean(robust["final_radius"][:, j])),
                "robust_abd": float(np.mean(robust["abd"][:, j])),
            }
        )
    return rows
