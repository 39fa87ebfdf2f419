"""The smoothing variance as an uncertainty proxy (DESIGN.md section 7).

``u(x)`` = mean over future steps t of ``trace Cov[z_t]``, the covariance of the summaries
``z_i = S(f(x + eps_i))`` over the n smoothing draws (the smoothed predictor's variance, m^2).
It is evaluated as a proxy by its Spearman correlation with the prediction error, the AUROC of
telling attacked from clean inputs, and the coverage of Gaussian intervals built from the draws.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import stats
from torch import Tensor

__all__ = [
    "AurocResult",
    "IntervalCoverage",
    "auroc_attacked_vs_clean",
    "gaussian_interval_coverage",
    "spearman_with_error",
    "variance_proxy",
]


def _numpy(x: np.ndarray | Tensor | Sequence[float]) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _summaries(draws: np.ndarray | Tensor, summary: str, where: str) -> np.ndarray:
    z = _numpy(draws)
    if z.ndim == 5 and z.shape[-1] == 2:  # [B, n, K, T, 2]
        if summary == "mean":
            z = z.mean(axis=2)
        elif summary == "pool":
            z = z.reshape(z.shape[0], -1, *z.shape[3:])
        else:
            raise ValueError(f"{where}: summary must be 'mean' or 'pool', got {summary!r}")
    if z.ndim != 4 or z.shape[-1] != 2:
        raise ValueError(f"{where}: expected draws [B, n, K, T, 2] or summaries [B, n, T, 2], got {z.shape}")
    if z.shape[1] < 2:
        raise ValueError(f"{where}: expected at least n=2 draws per scene, got {z.shape[1]}")
    bad = ~np.isfinite(z).all(axis=(1, 2, 3))
    if bad.any():
        raise ValueError(f"{where}: scene {int(np.flatnonzero(bad)[0])} has non-finite draws")
    return z


def variance_proxy(draws: np.ndarray | Tensor, summary: Literal["mean", "pool"] = "mean") -> np.ndarray:
    """u(x) [B] (m^2): mean over t of ``trace Cov[z_t]`` over the smoothing draws (ddof = 1).

    ``draws`` is ``[B, n, K, T, 2]`` (raw base outputs, e.g. ``SmoothedPredictor.draws``; with
    ``summary="mean"`` each draw is summarised by the mean of its K samples, DESIGN 6; with
    ``"pool"`` all n * K samples count as draws, which adds the base model's own spread) or
    summaries ``[B, n, T, 2]``.
    """
    z = _summaries(draws, summary, "variance_proxy")
    return z.var(axis=1, ddof=1).sum(axis=-1).mean(axis=-1)


def spearman_with_error(u: np.ndarray | Tensor, err: np.ndarray | Tensor):  # -> scipy SignificanceResult
    """Spearman rank correlation of the proxy ``u`` [B] with the error ``err`` [B] (e.g. ADE).

    Pairs where either value is NaN are left out. Returns scipy's result (``.statistic``,
    ``.pvalue``, two-sided test of zero correlation).
    """
    a, b = _numpy(u).reshape(-1), _numpy(err).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"spearman_with_error: u {a.shape} and err {b.shape} must have the same shape [B]")
    keep = np.isfinite(a) & np.isfinite(b)
    if keep.sum() < 3:
        raise ValueError(f"spearman_with_error: expected at least 3 finite pairs, got {int(keep.sum())}")
    return stats.spearmanr(a[keep], b[keep])


@dataclass(frozen=True)
class AurocResult:
    """AUROC of ``u`` for telling attacked (positive) from clean inputs.

    ``auroc = U / (n_clean n_attacked) = P(u_attacked > u_clean) + P(tie) / 2``, with U the
    Mann-Whitney statistic of the attacked sample; ``pvalue`` of the two-sided Mann-Whitney test.
    """

    auroc: float
    statistic: float
    pvalue: float
    n_clean: int
    n_attacked: int


def auroc_attacked_vs_clean(u_clean: np.ndarray | Tensor, u_attacked: np.ndarray | Tensor) -> AurocResult:
    """AUROC of the proxy for attacked versus clean inputs via ``scipy.stats.mannwhitneyu`` (NaNs dropped)."""
    c, a = _numpy(u_clean).reshape(-1), _numpy(u_attacked).reshape(-1)
    c, a = c[np.isfinite(c)], a[np.isfinite(a)]
    if c.size == 0 or a.size == 0:
        raise ValueError(f"auroc_attacked_vs_clean: expected finite values in both samples, got {c.size} and {a.size}")
    res = stats.mannwhitneyu(a, c, alternative="two-sided")
    return AurocResult(float(res.statistic) / (a.size * c.size), float(res.statistic), float(res.pvalue),
                       int(c.size), int(a.size))


@dataclass(frozen=True)
class IntervalCoverage:
    """Coverage of per-coordinate Gaussian intervals ``mean +- Phi^-1((1 + level) / 2) std``.

    ``coverage[l]``: share of observed (scene, step, coordinate) values of the truth inside the
    interval at ``levels[l]``; ``per_scene [B, L]`` likewise per scene (NaN without observed steps);
    ``count``: the number of observed values.
    """

    levels: np.ndarray
    coverage: np.ndarray
    per_scene: np.ndarray
    count: int


def gaussian_interval_coverage(
    z: np.ndarray | Tensor,
    truth: np.ndarray | Tensor,
    levels: Sequence[float] = (0.5, 0.9, 0.95),
    summary: Literal["mean", "pool"] = "mean",
) -> IntervalCoverage:
    """Coverage of Gaussian intervals built from the draws ``z`` [B, n, T, 2] (or [B, n, K, T, 2]).

    Per scene, step and coordinate: the sample mean and standard deviation (ddof = 1) of the n
    draws give the interval ``mean +- Phi^-1((1 + level) / 2) std``; ``truth`` [B, T, 2] (NaN =
    missing, left out) is checked against it. A calibrated proxy covers about ``level``.
    """
    zz = _summaries(z, summary, "gaussian_interval_coverage")
    y = _numpy(truth)
    if y.shape != (zz.shape[0],) + zz.shape[2:]:
        raise ValueError(
            f"gaussian_interval_coverage: expected truth [B={zz.shape[0]}, T={zz.shape[2]}, 2], got {y.shape}"
        )
    lv = np.asarray(levels, dtype=np.float64).reshape(-1)
    if lv.size == 0 or np.any((lv <= 0) | (lv >= 1)):
        raise ValueError(f"gaussian_interval_coverage: expected levels in (0, 1), got {list(levels)}")
    mean, std = zz.mean(axis=1), zz.std(axis=1, ddof=1)  # [B, T, 2]
    half = stats.norm.ppf((1 + lv) / 2)[:, None, None, None] * std[None]  # [L, B, T, 2]
    observed = np.isfinite(y)
    inside = (np.abs(y - mean)[None] <= half) & observed[None]  # [L, B, T, 2]
    count_b = observed.sum(axis=(1, 2))  # [B]
    with np.errstate(invalid="ignore", divide="ignore"):
        per_scene = (inside.sum(axis=(2, 3)) / count_b[None]).T  # [B, L]
    per_scene = np.where(count_b[:, None] > 0, per_scene, np.nan)
    total = int(observed.sum())
    coverage = inside.sum(axis=(1, 2, 3)) / max(total, 1) if total else np.full(lv.shape, np.nan)
    return IntervalCoverage(lv, np.asarray(coverage, dtype=np.float64), per_scene, total)
