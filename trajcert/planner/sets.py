"""The target's set per variant, at every planning step of an episode.

Because the replayed target does not react to the ego, the target's observed past at every
planning step is known beforehand: :func:`episode_sets` computes every variant's set for all of
an episode's planning steps in one batch (one attack run, one certificate call per variant) and
returns a :class:`VariantSets` per variant whose :meth:`VariantSets.prediction` hands the closed
loop a CommonRoad ``SetBasedPrediction`` from step k + 1 on.

Variants (``T = settings.future`` steps; the target's footprint is ``length x width``):

* ``plain-clean`` / ``plain-attacked``: the base model's point prediction on the clean / attacked
  past, the target's rectangle at each predicted position, turned along the predicted path.
* ``certified``: the percentile certificate's boxes (smoothed base model, position noise sigma,
  optional denoiser; n draws, alpha) at the attacked past for the whitened radius of the threat
  set ``T_d`` (:func:`threat_radius`: ``certify.threat_radius``'s sound upper bound), dilated by the target's circumscribed disc (sound for every
  heading). With probability >= 1 - alpha over the draws the smoothed median at the *clean* past
  lies in the box at every step (the clean past is within the threat set of the attacked one).
  ``tube = "linear"`` (linear base model and denoiser only): the exact range of the smoothed median
  over the disc set about the attacked past, per step (:mod:`trajcert.planner.linear_tube`): the
  same statement with certainty, a tighter box.
* ``robust``: the robust conformal tube (:class:`certify.conformal.RobustTube`) at the same radius,
  dilated by ``tau w_t`` and the footprint: with probability >= 1 - alpha - 2 alpha_c the target's
  true future lies in it (for a scene exchangeable with the calibration scenes).
* ``reach``: the target's reachable set from its clean observed state as a point mass with
  ``|a| <= a_max``: the disc of radius ``a_max t^2 / 2`` about ``p + v t`` (exact for that model),
  plus the footprint; ``v`` from the last two observed positions.
* ``reach-cr``: the target's reachable set from ``commonroad-reach`` on a stand-in corridor
  (:mod:`trajcert.planner.reach_cr`), computed per planning step as the loop asks for it.
* ``oracle``: told the truth -- the target's recorded future (continued at its last recorded
  velocity beyond the recording's end), the target's rectangle along it: the reference that tells
  whether an episode can be driven without collision at all (:mod:`trajcert.planner.screen`).
* ``blind``: no set at all (the planner ignores the target): the reference that tells whether an
  episode needs the ego to yield.

An abstaining certificate (an infinite box) gives no set: the loop brakes (counted).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from attacks.control_action import STUDY_LR_A, STUDY_LR_KAPPA, ControlActionAttack
from attacks.losses import AlongTrack
from certify.conformal import RobustConformal
from certify.percentile import percentile_certificate
from certify.threat import RealisticThreat
from certify.threat_radius import threat_radius as certify_threat_radius
from smoothing.denoisers import denoiser_from_spec
from smoothing.noise import PositionNoise
from smoothing.smoothed import SmoothedPredictor
from trajcert.planner.closed_loop import IGNORE
from trajcert.planner.episodes import Episode, headings
from trajcert.planner.linear_tube import linear_tube
from trajcert.planner.occupancy import disc_prediction, point_prediction, set_prediction
from trajcert.planner.reach_cr import reach_cr_sets
from trajectories.predictors.base import evaluation_mode
from trajectories.scene import Scenes

__all__ = [
    "ATTACKS",
    "VARIANTS",
    "SetSettings",
    "VariantSets",
    "attack_scenes",
    "episode_sets",
    "smoothing_denoiser",
    "threat_radius",
    "true_future",
]

VARIANTS = ("plain-clean", "plain-attacked", "certified", "robust", "reach", "reach-cr", "blind", "oracle")
#: ``transfer`` / ``adaptive``: the control-action attack maximising the ADE to the recorded future
#: (white-box on the base model / EOT on the smoothed model); ``*-hide``: the same attacks with the
#: planner-aware objective :class:`attacks.losses.AlongTrack` (+1): the prediction pushed ahead
#: along the target's direction of travel, hiding its braking from a follower
ATTACKS = ("transfer", "adaptive", "transfer-hide", "adaptive-hide")


@dataclass(frozen=True)
class SetSettings:
    """How the sets are made (see the module docstring). ``fixed``: the first observed steps the
    attack never moves (the control-action attack keeps two); ``attack_step_scale`` multiplies the
    control-action attack's study step sizes (x10, as the audit's adaptive attack: with the study's
    steps the attack used 0.08-0.12 m of a 0.25-0.5 m budget on L-GAP windows, with x10 and 60-100
    iterations 0.2-0.47 m and 1.6-2.1x the base ADE)."""

    past: int = 12
    future: int = 30
    sigma: float = 1.0
    denoiser: str = "projection:1"
    n: int = 2000
    alpha: float = 0.05
    band: Literal["binomial", "dkw"] = "binomial"
    conformal_alpha: float = 0.1
    alpha_c: float = 0.01
    fixed: int = 2
    a_max: float = 8.0
    attack_iterations: int = 60
    attack_step_scale: float = 10.0
    eot_draws: int = 8
    tube: Literal["percentile", "linear"] = "percentile"

    def config(self) -> dict[str, Any]:
        out = {k: getattr(self, k) for k in self.__dataclass_fields__}
        if self.tube == "percentile":  # absent = the percentile certificate (runs from before the option)
            del out["tube"]
        return out


@functools.lru_cache(maxsize=64)
def _radius(d_max: float, past: int, fixed: int, sigma: float, denoiser: str, dt: float) -> tuple[float, str]:
    # the disc set's radius under position noise depends on H, fixed, dt, sigma, the denoiser and d
    # only (not on the scene), so one straight-line window stands in for every window
    t = torch.arange(past, dtype=torch.float64)
    past_xy = torch.stack([t, 0 * t], dim=-1)[None, None].expand(1, 2, past, 2).clone()
    scene = Scenes(past=past_xy, future=torch.zeros(1, 2, 1, 2, dtype=torch.float64), dt=dt, target=1, ego=0)
    noise = PositionNoise(sigma)
    den = denoiser_from_spec(None if denoiser == "none" else denoiser, noise)
    r = certify_threat_radius(RealisticThreat(float(d_max), fixed=int(fixed)), noise, scene, denoiser=den)
    return float(
        np.max(r.upper)
    ), f"certify.threat_radius ({r.method}, {r.norm} norm; lower bound {float(np.max(r.lower)):.4f})"


def threat_radius(d_max: float, settings: SetSettings, dt: float = 0.1) -> tuple[float, str]:
    """Whitened radius covering the realistic disc set T_d (DESIGN 6.8) and how it was obtained:
    :func:`certify.threat_radius`'s sound upper bound (with the denoiser, in the projected norm in
    which every certificate of the denoised smoother also holds). Without a denoiser it is the
    closed form ``sqrt(H - fixed) d / sigma``."""
    return _radius(float(d_max), settings.past, settings.fixed, settings.sigma, settings.denoiser, float(dt))


def smoothing_denoiser(settings: SetSettings) -> Any:
    """The denoiser of the smoothed model (None for ``"none"``)."""
    return denoiser_from_spec(
        None if settings.denoiser == "none" else settings.denoiser, PositionNoise(settings.sigma)
    )


def attack_scenes(
    model: Any, scenes: Scenes, d_max: float, attack: str, settings: SetSettings, seed: int
) -> tuple[Scenes, dict[str, float]]:
    """The scenes with the target's past perturbed by the control-action attack (budget ``d_max``
    metres per step): ``"transfer"`` computed on the base model, ``"adaptive"`` on the smoothed
    model (EOT over ``eot_draws`` noise draws per step), maximising the ADE to the recorded future,
    or with ``-hide`` the along-track objective (:data:`ATTACKS`); and what the attack did (mean over the
    scenes of its largest per-step displacement, and of the attacked model's ADE before / after)."""
    if attack not in ATTACKS:
        raise ValueError(f"attack_scenes: attack must be one of {ATTACKS}, got {attack!r}")
    target = model
    if attack.startswith("adaptive"):
        target = SmoothedPredictor(
            model, PositionNoise(settings.sigma), n=1, denoiser=smoothing_denoiser(settings)
        )
    atk = ControlActionAttack(
        target,
        d_max,
        iterations=settings.attack_iterations,
        k=1,
        lr_a=STUDY_LR_A * settings.attack_step_scale,
        lr_kappa=STUDY_LR_KAPPA * settings.attack_step_scale,
        eot_draws=settings.eot_draws,
        seed=seed,
        loss=AlongTrack(1.0) if attack.endswith("-hide") else None,
    )
    res = atk.run(scenes)
    info = {
        "attack_displacement": float(res.max_displacement.mean()),
        "attack_ade_before": float(res.clean_ade.mean()),
        "attack_ade_after": float(res.ade.mean()),
    }
    return res.scenes, info


def _point(model: Any, scenes: Scenes, seed: int) -> np.ndarray:
    with torch.no_grad(), evaluation_mode(model):
        out = model.sample(scenes, 1, generator=torch.Generator().manual_seed(seed))
    return out[:, 0].double().numpy()  # [B, T, 2]


@dataclass
class VariantSets:
    """One variant's sets at the planning steps ``steps`` (world coordinates): ``lower``/``upper``
    [K, T, 2] boxes (equal for a point prediction), ``radius`` [K, T] dilation, ``headings`` [K, T]
    (point predictions only); ``kind`` "point" | "box" | "disc"; ``abstained`` [K]."""

    name: str
    kind: str
    steps: list[int]
    lower: np.ndarray
    upper: np.ndarray
    radius: np.ndarray
    size: tuple[float, float]
    headings: np.ndarray | None = None
    abstained: np.ndarray | None = None
    attack_info: dict[str, float] | None = None

    def prediction(self, k: int) -> Any:
        """The set from step k + 1 on (None where the certificate abstains; IGNORE for ``blind``)."""
        if self.kind == "none":
            return IGNORE
        j = self.steps.index(int(k))
        if self.abstained is not None and self.abstained[j]:
            return None
        if self.kind == "point":
            assert self.headings is not None
            return point_prediction(self.lower[j], self.headings[j], self.size, k + 1)
        if self.kind == "disc":
            return disc_prediction(self.lower[j], self.radius[j], k + 1)
        return set_prediction(self.lower[j], self.upper[j], self.radius[j], k + 1)

    def mean_radius(self) -> float:
        """Mean over steps and planning steps of the half diagonal plus the dilation (m), finite sets."""
        half = np.sqrt((((self.upper - self.lower) / 2) ** 2).sum(-1)) + self.radius
        ok = np.isfinite(half).all(axis=1)
        return float(half[ok].mean()) if ok.any() else math.inf


def true_future(episode: Episode, steps: Sequence[int], future: int) -> np.ndarray:
    """The target's recorded positions [K, T] x 2 after each planning step (world coordinates),
    continued beyond the recording at its last recorded velocity."""
    tar, N = episode.target, len(episode.target)
    v = tar[-1] - tar[-2] if N >= 2 else np.zeros(2)
    out = np.empty((len(steps), int(future), 2))
    for j, k in enumerate(steps):
        idx = np.arange(int(k) + 1, int(k) + int(future) + 1)
        over = np.maximum(idx - (N - 1), 0)
        out[j] = tar[np.minimum(idx, N - 1)] + over[:, None] * v
    return out


def _with_heading(centres: np.ndarray, last: np.ndarray) -> np.ndarray:
    return np.stack([headings(np.vstack([last[i : i + 1], centres[i]]))[1:] for i in range(len(centres))])


def episode_sets(
    episode: Episode,
    steps: Sequence[int],
    model: Any,
    settings: SetSettings,
    *,
    d_max: float | None = None,
    attack: str | None = None,
    robust: RobustConformal | None = None,
    variants: Sequence[str] = VARIANTS,
    seed: int = 0,
) -> dict[str, VariantSets]:
    """Every requested variant's sets at the planning ``steps`` of ``episode`` (module docstring).
    The attacked variants (``plain-attacked``, ``certified``, ``robust``) need ``d_max`` and
    ``attack``; ``robust`` needs a fitted :class:`RobustConformal` on the same model."""
    clean = episode.scenes(steps, settings.past, settings.future)
    origin: Any = clean.info["origin"].numpy()[:, None, :] if clean.info is not None else 0.0
    length, width = episode.target_size
    r_foot = 0.5 * math.hypot(length, width)
    K, T = clean.B, settings.future
    out: dict[str, VariantSets] = {}
    attacked: Scenes | None = None
    info: dict[str, float] | None = None
    if any(v in variants for v in ("plain-attacked", "certified", "robust")):
        if d_max is None or attack is None:
            raise ValueError("episode_sets: the attacked variants need d_max and attack")
        attacked, info = attack_scenes(model, clean, d_max, attack, settings, seed)
    last = clean.target_past[:, -1].double().numpy() + origin[:, 0]
    for name, sc in (("plain-clean", clean), ("plain-attacked", attacked)):
        if name in variants and sc is not None:
            c = _point(model, sc, seed) + origin
            out[name] = VariantSets(
                name, "point", list(steps), c, c, np.zeros((K, T)), (length, width), _with_heading(c, last)
            )
    for v in out.values():
        v.attack_info = info if v.name == "plain-attacked" else None
    rho = threat_radius(d_max, settings, clean.dt)[0] if d_max is not None else math.nan
    if "certified" in variants and attacked is not None:
        assert d_max is not None
        den = smoothing_denoiser(settings)
        if settings.tube == "linear":
            past = attacked.target_past.double().numpy()
            lo, hi = linear_tube(model, den, past, T, clean.dt, d_max, settings.fixed)
        else:
            cert = percentile_certificate(
                model,
                attacked,
                PositionNoise(settings.sigma),
                [rho],
                settings.n,
                settings.alpha,
                summary="sample",
                k=1,
                band=settings.band,
                seed=seed,
                denoiser=den,  # type: ignore[arg-type]
            )
            lo, hi = cert.box(0)
        ab = ~(np.isfinite(lo).all(axis=(1, 2)) & np.isfinite(hi).all(axis=(1, 2)))
        out["certified"] = VariantSets(
            "certified",
            "box",
            list(steps),
            lo + origin,
            hi + origin,
            np.full((K, T), r_foot),
            (length, width),
            abstained=ab,
            attack_info=info,
        )
    if "robust" in variants and attacked is not None:
        if robust is None:
            raise ValueError("episode_sets: the robust variant needs a fitted RobustConformal")
        tube = robust.tube(attacked, [rho], seed=seed + 1)
        lo, hi = tube.certificate.box(0)
        ab = ~(np.isfinite(lo).all(axis=(1, 2)) & np.isfinite(hi).all(axis=(1, 2)))
        rad = np.broadcast_to(tube.margin + r_foot, (K, T)).copy()
        out["robust"] = VariantSets(
            "robust",
            "box",
            list(steps),
            lo + origin,
            hi + origin,
            rad,
            (length, width),
            abstained=ab,
            attack_info=info,
        )
    if "reach-cr" in variants:
        out["reach-cr"] = reach_cr_sets(episode, steps, settings.past, T)  # type: ignore[assignment]
    if "oracle" in variants:
        c = true_future(episode, steps, T)
        out["oracle"] = VariantSets(
            "oracle", "point", list(steps), c, c, np.zeros((K, T)), (length, width), _with_heading(c, last)
        )
    if "blind" in variants:
        zero = np.zeros((K, T, 2))
        out["blind"] = VariantSets(
            "blind", "none", list(steps), zero, zero, np.zeros((K, T)), (length, width)
        )
    if "reach" in variants:
        p = clean.target_past.double().numpy()
        v = (p[:, -1] - p[:, -2]) / clean.dt  # [K, 2]
        t = np.arange(1, T + 1) * clean.dt
        c = p[:, -1, None, :] + v[:, None, :] * t[None, :, None] + origin
        rad = np.broadcast_to(0.5 * settings.a_max * t**2 + r_foot, (K, T)).copy()
        out["reach"] = VariantSets("reach", "disc", list(steps), c, c, rad, (length, width))
    return out
