"""Certified versus empirical (DESIGN.md section 9).

For each scene and each attack (transfer or adaptive, from :mod:`attacks`):

* ``rho_adv = ||delta||_w``, the attack's whitened norm under the certificate's noise model;
* the certificate's box at the smallest grid radius ``>= rho_adv`` (the attack is *covered* when
  such a radius exists and the certificate does not abstain there);
* the smoothed output at ``x + delta`` re-estimated with fresh draws (the statistic the
  certificate is about: the p-percentile for percentile smoothing, the clipped mean for the
  bounded mean, the deployment trimmed mean for alpha-trimming) and whether it lies inside that box;
* the empirical ADE of that re-estimated output against the ground truth, next to the certified
  ADE bound at the same radius (their ratio measures the tightness of the bound).

The inside-the-certificate rate over covered scenes should be ``>= 1 - alpha`` up to Monte Carlo
error (the certificate holds with probability ``>= 1 - alpha`` for each scene; the re-estimate
itself has sampling error of order ``1 / sqrt(n_reestimate)``): :class:`EmpiricalCheck.summary`
reports it with a two-sided Clopper-Pearson interval.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

from certify.bounds import clopper_pearson
from certify.certificate import Certificate, sample_summaries
from smoothing.smoothed import trimmed_mean
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = ["EmpiricalCheck", "smoothed_statistic", "compare_attack", "radius_indices"]


def radius_indices(radii: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Index [B] of the smallest grid radius >= rho (-1 where rho exceeds the grid or is NaN)."""
    radii = np.asarray(radii, dtype=np.float64)
    rho = np.asarray(rho, dtype=np.float64)
    order = np.argsort(radii)
    pos = np.searchsorted(radii[order], rho - 1e-9, side="left")
    out = np.where((pos < radii.size) & np.isfinite(rho), order[np.minimum(pos, radii.size - 1)], -1)
    return out.astype(np.int64)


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
) -> np.ndarray:
    """Re-estimate, with ``n`` fresh draws, the smoothed output the certificate is about, [B, T, 2].

    percentile: the sample ``p``-quantile of ``z_i = S(f(x + eps_i))`` per coordinate;
    bounded-mean: the mean of ``clip(z_i, a, b)`` with the certificate's output box;
    alpha-trimming: the deployment smoother, the trimmed mean of ``params["n_deploy"]`` draws
    (``n`` is ignored there: the deployed smoother's own n is what is certified).
    """
    method = certificate.method
    params = certificate.params
    summary = params.get("summary", "mean")
    k = int(params.get("k", 20 if summary == "mean" else 1))
    generator = torch.Generator().manual_seed(int(seed))
    if method == "alpha-trimming":
        n = int(params["n_deploy"])
    z = sample_summaries(predictor, scenes, noise, n, k=k, summary=summary, generator=generator,
                         chunk_size=chunk_size, where="smoothed_statistic").double()  # [B, n, T, 2]
    if method == "percentile":
        p = float(params.get("p", 0.5))
        idx = max(1, math.ceil(p * n)) - 1
        return torch.sort(z, dim=1).values[:, idx].numpy()
    if method == "bounded-mean":
        lo = torch.as_tensor(certificate.per_scene["box_lower"], dtype=z.dtype)[:, None]
        hi = torch.as_tensor(certificate.per_scene["box_upper"], dtype=z.dtype)[:, None]
        return torch.minimum(torch.maximum(z, lo), hi).mean(dim=1).numpy()
    if method == "alpha-trimming":
        return trimmed_mean(z, float(params["trim"]), dim=1).numpy()
    raise ValueError(f"smoothed_statistic: unknown certificate method {method!r}")


@dataclass
class EmpiricalCheck:
    """Certified versus empirical for one attack on B scenes (arrays are [B]).

    Fields: ``label`` (e.g. ``"transfer d_max=0.5"``), ``rho_adv`` (whitened norm of each attack),
    ``radius_index`` (grid radius used, -1 when beyond the grid), ``covered`` (a finite box exists at
    that radius), ``inside`` (the re-estimated smoothed output at ``x + delta`` lies in the box;
    only meaningful where covered), ``empirical_ade`` (ADE of that output against the ground truth),
    ``certified_ade`` (the bound at that radius; NaN where not covered), ``alpha`` (the certificate's).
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

    @property
    def B(self) -> int:
        return int(self.rho_adv.shape[0])

    def inside_rate(self, confidence: float = 0.95) -> tuple[float, float, float, int]:
        """(rate, lower, upper, n_covered): inside share over covered scenes, Clopper-Pearson CI."""
        n = int(self.covered.sum())
        if n == 0:
            return math.nan, math.nan, math.nan, 0
        k = int((self.inside & self.covered).sum())
        ci = clopper_pearson(k, n, 1.0 - confidence, side="two-sided")
        return k / n, float(ci.low), float(ci.high), n

    def summary(self) -> dict[str, Any]:
        """Rates with Monte Carlo error bars (JSON-serialisable)."""
        rate, lo, hi, n_cov = self.inside_rate()
        cov = self.covered
        tight = self.empirical_ade[cov] / self.certified_ade[cov] if cov.any() else np.array([])
        finite_rho = self.rho_adv[np.isfinite(self.rho_adv)]
        return {
            "label": self.label,
            "n_scenes": self.B,
            "n_covered": n_cov,
            "covered_rate": float(cov.mean()) if self.B else math.nan,
            "inside_rate": rate,
            "inside_rate_ci95": [lo, hi],
            "expected_inside_rate": 1.0 - self.alpha,
            "rho_adv_median": float(np.median(finite_rho)) if finite_rho.size else math.inf,
            "rho_adv_max": float(self.rho_adv.max()) if self.B else math.nan,
            "empirical_ade_mean": float(np.nanmean(self.empirical_ade)) if self.B else math.nan,
            "certified_ade_median_covered": float(np.median(self.certified_ade[cov])) if cov.any() else math.nan,
            "tightness_median": float(np.median(tight)) if tight.size else math.nan,
            "violations": int((cov & ~self.inside).sum()),
        }

    def records(self) -> list[dict[str, Any]]:
        """One plain dict per scene (for CSV/JSON)."""
        out = []
        for b in range(self.B):
            out.append({
                "label": self.label,
                "scene_id": None if self.scene_id is None else int(self.scene_id[b]),
                "rho_adv": float(self.rho_adv[b]),
                "radius_index": int(self.radius_index[b]),
                "covered": bool(self.covered[b]),
                "inside": bool(self.inside[b]),
                "empirical_ade": float(self.empirical_ade[b]),
                "certified_ade": float(self.certified_ade[b]),
            })
        return out


def compare_attack(
    certificate: Certificate,
    predictor: Predictor,
    noise: object,
    clean: Scenes,
    attacked_past: Tensor,
    *,
    label: str = "attack",
    n_reestimate: int | None = None,
    seed: int = 1,
    chunk_size: int | None = None,
) -> EmpiricalCheck:
    """Check one attack against a certificate computed on ``clean`` with the same noise model.

    ``attacked_past`` [B, H, 2] is the target's perturbed past (``AttackResult.scenes.target_past``).
    ``n_reestimate`` fresh draws (default: the certificate's n) re-estimate the smoothed output at
    the attacked input, with a seed different from the certificate's so the draws are independent.
    """
    if certificate.B != clean.B:
        raise ValueError(f"compare_attack: certificate has B={certificate.B} scenes, clean scenes B={clean.B}")
    if tuple(attacked_past.shape) != (clean.B, clean.H, 2):
        raise ValueError(
            f"compare_attack: expected attacked_past [B={clean.B}, H={clean.H}, 2], got {tuple(attacked_past.shape)}"
        )
    attacked_past = attacked_past.detach().to(clean.past.dtype)
    rho = noise.whitened_norm(clean, attacked_past).detach().cpu().double().numpy()  # [B]
    idx = radius_indices(certificate.radii, rho)
    rows = np.arange(clean.B)
    safe = np.maximum(idx, 0)
    covered = (idx >= 0) & ~certificate.abstain[rows, safe]
    attacked = clean.with_target_past(attacked_past).detach()
    stat = smoothed_statistic(certificate, predictor, attacked, noise, n_reestimate or certificate.n,
                              seed=seed, chunk_size=chunk_size)  # [B, T, 2]
    lo = certificate.lower[rows, safe]
    hi = certificate.upper[rows, safe]
    inside = ((lo <= stat) & (stat <= hi)).all(axis=(1, 2)) & covered
    truth = clean.target_future.detach().cpu().double().numpy()
    mask = np.isfinite(truth).all(-1)
    err = np.linalg.norm(stat - np.where(mask[..., None], truth, 0.0), axis=-1)
    emp = np.where(mask.any(-1), (err * mask).sum(-1) / np.maximum(mask.sum(-1), 1), np.nan)
    cert_ade = certificate.certified_ade(truth)[rows, safe]
    cert_ade = np.where(covered, cert_ade, np.nan)
    return EmpiricalCheck(
        label=label,
        rho_adv=rho,
        radius_index=idx,
        covered=covered,
        inside=inside,
        empirical_ade=emp,
        certified_ade=cert_ade,
        alpha=certificate.alpha,
        scene_id=certificate.scene_id,
        extra={"method": certificate.method, "noise": certificate.noise, "sigma": certificate.sigma},
    )


def summarise(checks: Sequence[EmpiricalCheck]) -> list[dict[str, Any]]:
    """Summaries of several checks (one dict each)."""
    return [c.summary() for c in checks]
