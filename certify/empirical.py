"""Certified versus empirical (DESIGN.md section 9).

For each scene and each attack (transfer or adaptive, from :mod:`attacks`):

* ``rho_adv = ||delta||_w``, the attack's whitened norm under the certificate's noise model
  (computed in float64 from the stored perturbed past);
* whether the attack is *covered*: percentile and bounded mean certify a box at every grid
  radius, so the attack is covered when some grid radius is ``>= rho_adv`` (the smallest such
  radius is used, :func:`radius_indices`; no tolerance, so rounding can only make the check
  stricter) and the certificate does not abstain there; alpha-trimming certifies one radius per
  scene, so the attack is covered when ``rho_adv <= per_scene["radius"]`` (and that radius is
  ``> 0``), and the box is the accepted box A;
* the smoothed output at ``x + delta`` re-estimated with fresh draws (the statistic the
  certificate is about: the p-percentile for percentile smoothing, the clipped mean for the
  bounded mean, one run of the deployment trimmed mean for alpha-trimming) and whether it lies
  inside that box;
* the empirical ADE of that re-estimated output against the ground truth, next to the certified
  ADE bound of the same box (the largest ADE of any trajectory in it, so ``empirical <=
  certified`` wherever the output is inside).

What rate to expect over covered scenes:

* percentile and bounded mean: the *population* statistic at ``x + delta`` lies in the box for all
  covered scenes at once with probability ``>= 1 - alpha`` per scene. The re-estimate has its own
  Monte Carlo error (order ``1 / sqrt(n_reestimate)``), so use ``n_reestimate`` well above the
  certificate's n when an attack sits near the edge of the box (a worst-case attack at exactly a grid
  radius does); :attr:`EmpiricalCheck.expected_inside_rate` is ``1 - alpha``.
* alpha-trimming: with probability ``>= 1 - beta`` the certificate is valid, and then one run of
  the deployment smoother lands in A with probability ``>= P``; the expected rate is
  ``(1 - beta) * P``.

:meth:`EmpiricalCheck.summary` reports the rates with two-sided Clopper-Pearson intervals.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from certify.bounds import clopper_pearson
from certify.certificate import Certificate, noise_description, sample_summaries
from smoothing.smoothed import trimmed_mean
from trajectories.metrics import ade
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = [
    "EmpiricalCheck",
    "compare_attack",
    "radius_indices",
    "reestimate_seed",
    "smoothed_statistic",
    "summarise",
]

#: Offset between a certificate's seed and the default seed of its re-estimation draws, so that the
#: re-estimate never reuses the certificate's own noise stream.
_REESTIMATE_OFFSET = 0x5EED_0001


def reestimate_seed(certificate: Certificate) -> int:
    """Default seed of :func:`compare_attack`'s fresh draws: the certificate's seed plus an offset."""
    return (int(certificate.seed or 0) + _REESTIMATE_OFFSET) % (2**63 - 1)


def radius_indices(radii: Sequence[float] | np.ndarray, rho: Sequence[float] | np.ndarray) -> np.ndarray:
    """Index into ``radii`` [R] of the smallest grid radius ``>= rho``, for each rho [B] (int64 [B]).

    -1 where ``rho`` exceeds every grid radius, is +inf (a noise-free coordinate moved) or NaN.
    The comparison is exact (``rho == radii[j]`` is covered by j, ``rho`` one ulp above is not);
    ``radii`` need not be sorted (ties: the first). ValueError for an empty or non-finite grid, or a
    negative rho.
    """
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    x = np.asarray(rho, dtype=np.float64)
    if r.size == 0 or not np.isfinite(r).all():
        raise ValueError(f"radius_indices: expected a non-empty grid of finite radii, got {r.tolist()}")
    if np.any(x < 0):
        raise ValueError(f"radius_indices: expected whitened norms rho >= 0 (or inf / NaN), got {x.tolist()}")
    order = np.argsort(r, kind="stable")
    pos = np.searchsorted(r[order], np.where(np.isnan(x), np.inf, x), side="left")
    ok = (pos < r.size) & np.isfinite(x)
    return np.where(ok, order[np.minimum(pos, r.size - 1)], -1).astype(np.int64)


@torch.no_grad()
def smoothed_statistic(
    certificate: Certificate,
    predictor: Predictor,
    scenes: Scenes,
    noise: object,
    n: int,
    *,
    seed: int = 0,
    chunk_size: int | None = None,
    summaries: Tensor | None = None,
) -> np.ndarray:
    """Re-estimate, with ``n`` fresh draws, the smoothed output the certificate is about, [B, T, 2].

    The draws are the certificate's own summaries ``z_i = S(f(x + eps_i))`` (its ``summary`` and
    ``k``), from a ``torch.Generator`` seeded with ``seed`` — or ``summaries`` [B, n, T, 2] drawn
    beforehand (e.g. one set of fresh draws shared by a percentile and a bounded-mean certificate
    with the same summary; the caller is responsible for drawing them like the certificate did):

    * percentile: the sample p-quantile per coordinate, order statistic ``ceil(p n)`` (as the
      certificate's ``center``);
    * bounded-mean: the mean of ``clip(z_i, a, b)`` with the certificate's output range;
    * alpha-trimming: one run of the deployment smoother, the trimmed mean of
      ``params["n_deploy"]`` draws trimming ``params["k_trim"]`` per tail (``n`` is ignored: the
      deployed smoother's own n is what is certified).
    """
    method = certificate.method
    params = certificate.params
    summary = params.get("summary", "mean")
    k = int(params.get("k", 20 if summary == "mean" else 1))
    if method == "alpha-trimming":
        n = int(params["n_deploy"])
    if summaries is not None:
        z = torch.as_tensor(summaries).detach()
        if z.dim() != 4 or z.shape[0] != scenes.B or z.shape[-1] != 2 or z.shape[2] != certificate.T:
            raise ValueError(
                f"smoothed_statistic: expected summaries [B={scenes.B}, n, T={certificate.T}, 2], "
                f"got {tuple(z.shape)}"
            )
        if method == "alpha-trimming" and z.shape[1] != n:
            raise ValueError(
                f"smoothed_statistic: the deployment smoother uses n_deploy={n} draws, "
                f"got summaries of {z.shape[1]}"
            )
        bad = ~torch.isfinite(z).flatten(1).all(dim=1)
        if bool(bad.any()):
            raise ValueError(
                f"smoothed_statistic: summaries of scene {int(bad.nonzero()[0, 0])} are not finite"
            )
        n = int(z.shape[1])
    else:
        if isinstance(n, bool) or int(n) != n or n < 1:
            raise ValueError(f"smoothed_statistic: expected n >= 1 re-estimation draws, got {n!r}")
        n = int(n)
        generator = torch.Generator().manual_seed(int(seed))
        z = sample_summaries(
            predictor,
            scenes,
            noise,
            n,
            k=k,
            summary=summary,
            generator=generator,
            chunk_size=chunk_size,
            where="smoothed_statistic",
        )  # [B, n, T, 2]
    if method == "percentile":
        p = float(params.get("p", 0.5))
        order = max(1, math.ceil(p * n))
        return torch.kthvalue(z, order, dim=1).values.double().cpu().numpy()
    if method == "bounded-mean":
        zd = z.double().cpu()
        lo = torch.as_tensor(certificate.per_scene["box_lower"], dtype=zd.dtype)[:, None]
        hi = torch.as_tensor(certificate.per_scene["box_upper"], dtype=zd.dtype)[:, None]
        return torch.minimum(torch.maximum(zd, lo), hi).mean(dim=1).numpy()
    if method == "alpha-trimming":
        return trimmed_mean(z.double(), float(params["trim"]), dim=1).cpu().numpy()
    raise ValueError(f"smoothed_statistic: unknown certificate method {method!r}")


def _expected_inside_rate(certificate: Certificate) -> float:
    if certificate.method == "alpha-trimming":
        return (1.0 - certificate.alpha) * float(certificate.params["P"])
    return 1.0 - certificate.alpha


@dataclass
class EmpiricalCheck:
    """Certified versus empirical for one attack on B scenes (arrays are [B]).

    Fields: ``label`` (e.g. ``"transfer d_max=0.5"``), ``rho_adv`` (whitened norm of each attack),
    ``radius_index`` (smallest grid radius ``>= rho_adv``, -1 when beyond the grid), ``covered``
    (a finite certified box covers the attack, see the module docstring), ``inside`` (the
    re-estimated smoothed output at ``x + delta`` lies in that box; False where not covered),
    ``empirical_ade`` (ADE of that output against the ground truth), ``certified_ade`` (the bound
    of that box; NaN where not covered), ``alpha`` (the certificate's; beta for alpha-trimming),
    ``expected_inside_rate`` (``1 - alpha``, or ``(1 - beta) P`` for alpha-trimming),
    ``n_reestimate`` (draws of the re-estimate), ``scene_id``.
    """

    label: str
    rho_adv: np.ndarray
    radius_index: np.ndarray
    covered: np.ndarray
    inside: np.ndarray
    empirical_ade: np.ndarray
    certified_ade: np.ndarray
    alpha: float
    scene_id: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    expected_inside_rate: float = math.nan
    n_reestimate: int = 0

    def __post_init__(self) -> None:
        if math.isnan(self.expected_inside_rate):
            self.expected_inside_rate = 1.0 - float(self.alpha)

    @property
    def B(self) -> int:
        return int(self.rho_adv.shape[0])

    def inside_rate(self, confidence: float = 0.95) -> tuple[float, float, float, int]:
        """(rate, lower, upper, n_covered): inside share over covered scenes, two-sided Clopper-Pearson CI."""
        n = int(self.covered.sum())
        if n == 0:
            return math.nan, math.nan, math.nan, 0
        k = int((self.inside & self.covered).sum())
        ci = clopper_pearson(k, n, 1.0 - confidence, side="two-sided")
        return k / n, float(ci.low), float(ci.high), n

    def covered_rate(self, confidence: float = 0.95) -> tuple[float, float, float]:
        """(rate, lower, upper): share of scenes the certificate covers, two-sided Clopper-Pearson CI."""
        if self.B == 0:
            return math.nan, math.nan, math.nan
        k = int(self.covered.sum())
        ci = clopper_pearson(k, self.B, 1.0 - confidence, side="two-sided")
        return k / self.B, float(ci.low), float(ci.high)

    def summary(self, confidence: float = 0.95) -> dict[str, Any]:
        """Rates with Clopper-Pearson error bars at ``confidence`` (a JSON-serialisable dict)."""
        rate, lo, hi, n_cov = self.inside_rate(confidence)
        cov_rate, cov_lo, cov_hi = self.covered_rate(confidence)
        both = self.covered & self.inside
        tight = self.empirical_ade[both] / self.certified_ade[both] if both.any() else np.array([])
        cov = self.covered
        return {
            "label": self.label,
            "n_scenes": self.B,
            "n_covered": n_cov,
            "covered_rate": cov_rate,
            "covered_rate_ci": [cov_lo, cov_hi],
            "inside_rate": rate,
            "inside_rate_ci": [lo, hi],
            "ci_confidence": confidence,
            "expected_inside_rate": self.expected_inside_rate,
            "violations": int((cov & ~self.inside).sum()),
            "n_reestimate": int(self.n_reestimate),
            "rho_adv_median": float(np.median(self.rho_adv)) if self.B else math.nan,
            "rho_adv_max": float(np.max(self.rho_adv)) if self.B else math.nan,
            "empirical_ade_mean": float(np.nanmean(self.empirical_ade)) if self.B else math.nan,
            "empirical_ade_median": float(np.nanmedian(self.empirical_ade)) if self.B else math.nan,
            "certified_ade_median_covered": float(np.median(self.certified_ade[cov]))
            if cov.any()
            else math.nan,
            "tightness_median": float(np.median(tight)) if tight.size else math.nan,
        }

    def records(self) -> list[dict[str, Any]]:
        """One plain dict per scene (for CSV/JSON)."""
        return [
            {
                "label": self.label,
                "scene_id": None if self.scene_id is None else int(self.scene_id[b]),
                "rho_adv": float(self.rho_adv[b]),
                "radius_index": int(self.radius_index[b]),
                "covered": bool(self.covered[b]),
                "inside": bool(self.inside[b]),
                "empirical_ade": float(self.empirical_ade[b]),
                "certified_ade": float(self.certified_ade[b]),
            }
            for b in range(self.B)
        ]


def _check_noise(certificate: Certificate, noise: object) -> None:
    name, sigma, _ = noise_description(noise)
    if name != certificate.noise or not math.isclose(sigma, certificate.sigma, rel_tol=1e-12, abs_tol=0.0):
        raise ValueError(
            f"compare_attack: the certificate was computed under "
            f"{certificate.noise}(sigma={certificate.sigma:g}), got noise {name}(sigma={sigma:g}); "
            f"the attack's whitened norm must be taken under the same noise"
        )


def _selected_boxes(certificate: Certificate, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray, Certificate]:
    """(radius_index [B], covered [B], one-radius certificate holding each scene's covering box)."""
    B = certificate.B
    rows = np.arange(B)
    idx = radius_indices(certificate.radii, rho)
    if certificate.method == "alpha-trimming":
        radius = np.asarray(certificate.per_scene["radius"], dtype=np.float64)
        covered = np.isfinite(rho) & (radius > 0) & (rho <= radius)
        eps = np.broadcast_to(
            np.asarray(certificate.params["eps_y"], dtype=np.float64).reshape((certificate.T, -1)),
            (certificate.T, 2),
        )
        lo, hi = certificate.center - eps, certificate.center + eps  # the accepted box A [B, T, 2]
    else:
        safe = np.maximum(idx, 0)
        covered = (idx >= 0) & ~certificate.abstain[rows, safe]
        lo, hi = certificate.lower[rows, safe], certificate.upper[rows, safe]
    lo = np.where(covered[:, None, None], lo, -np.inf)
    hi = np.where(covered[:, None, None], hi, np.inf)
    one = dataclasses.replace(
        certificate,
        radii=np.zeros(1),
        radii_m=None,
        lower=lo[:, None],
        upper=hi[:, None],
        abstain=~covered[:, None],
        reasons=[[""] for _ in range(B)],
        n_needed=np.full((B, 1), np.nan),
        per_scene={},
    )
    return idx, covered, one


def compare_attack(
    certificate: Certificate,
    predictor: Predictor,
    noise: object,
    clean: Scenes,
    attacked_past: Tensor,
    *,
    label: str = "attack",
    n_reestimate: int | None = None,
    seed: int | None = None,
    chunk_size: int | None = None,
    summaries: Tensor | None = None,
) -> EmpiricalCheck:
    """Check one attack against a certificate computed on ``clean`` with the same noise model.

    ``certificate``: B scenes, computed on ``clean`` (B scenes, same order; scene ids are compared
    when both have them) under ``noise`` (same class and sigma, else ValueError).
    ``attacked_past`` [B, H, 2]: the target's perturbed past (``AttackResult.scenes.target_past``).
    ``n_reestimate`` fresh draws (default: the certificate's n; ignored for alpha-trimming, whose
    deployment smoother has its own n) re-estimate the smoothed output at the attacked input with
    a generator seeded by ``seed`` (default :func:`reestimate_seed`, never the certificate's seed),
    or come from ``summaries`` [B, n, T, 2] drawn beforehand at the attacked input (see
    :func:`smoothed_statistic`).
    """
    if certificate.B != clean.B:
        raise ValueError(
            f"compare_attack: certificate has B={certificate.B} scenes, clean scenes B={clean.B}"
        )
    if tuple(attacked_past.shape) != (clean.B, clean.H, 2):
        raise ValueError(
            f"compare_attack: expected attacked_past [B={clean.B}, H={clean.H}, 2], "
            f"got {tuple(attacked_past.shape)}"
        )
    if certificate.scene_id is not None and clean.scene_id is not None:
        ids = clean.scene_id.cpu().numpy()
        bad = np.flatnonzero(ids != certificate.scene_id)
        if bad.size:
            b = int(bad[0])
            raise ValueError(
                f"compare_attack: scene {b} has scene_id {int(ids[b])}, the certificate's scene {b} has "
                f"scene_id {int(certificate.scene_id[b])}; pass the scenes the certificate was computed on"
            )
    _check_noise(certificate, noise)
    attacked_past = attacked_past.detach()
    bad = ~torch.isfinite(attacked_past).flatten(1).all(dim=1)
    if bool(bad.any()):
        raise ValueError(f"compare_attack: attacked_past of scene {int(bad.nonzero()[0, 0])} is not finite")
    clean = clean.detach()
    clean64 = dataclasses.replace(clean, past=clean.past.double(), future=clean.future.double())
    rho = noise.whitened_norm(clean64, attacked_past.double()).detach().cpu().double().numpy()  # [B]
    idx, covered, boxes = _selected_boxes(certificate, rho)

    n_re = certificate.n if n_reestimate is None else int(n_reestimate)
    if certificate.method == "alpha-trimming":
        n_re = int(certificate.params["n_deploy"])
    elif summaries is not None:
        n_re = int(summaries.shape[1])
    attacked = clean.with_target_past(attacked_past.to(clean.past.dtype))
    stat = smoothed_statistic(
        certificate,
        predictor,
        attacked,
        noise,
        n_re,
        seed=reestimate_seed(certificate) if seed is None else int(seed),
        chunk_size=chunk_size,
        summaries=summaries,
    )  # [B, T, 2]
    inside = boxes.contains(stat, 0) & covered
    truth = clean.target_future.detach().cpu().double()
    empirical = ade(torch.as_tensor(stat)[:, None], truth).numpy()  # [B], NaN-aware
    certified = np.where(covered, boxes.certified_ade(truth.numpy())[:, 0], np.nan)
    return EmpiricalCheck(
        label=label,
        rho_adv=rho,
        radius_index=idx,
        covered=covered,
        inside=inside,
        empirical_ade=empirical,
        certified_ade=certified,
        alpha=certificate.alpha,
        scene_id=certificate.scene_id,
        extra={"method": certificate.method, "noise": certificate.noise, "sigma": certificate.sigma},
        expected_inside_rate=_expected_inside_rate(certificate),
        n_reestimate=n_re,
    )


def summarise(checks: Sequence[EmpiricalCheck], confidence: float = 0.95) -> list[dict[str, Any]]:
    """Summaries of several checks (one dict each)."""
    return [c.summary(confidence) for c in checks]
