"""Re-estimating a certificate's statistic at an attacked input, and what that re-estimate can detect.

:mod:`certify.empirical` checks an attack against a certificate by re-estimating, with fresh noise
draws at the attacked input, the statistic the certificate is about (the p-percentile, the clipped
mean, or one run of alpha-trimming's deployment smoother). This module holds that re-estimate:

* :func:`draw_summaries` / :func:`smoothed_statistic` / :func:`statistic_of` — the draws
  ``z_i = S(f(x + eps_i))`` [B, n, T, 2] (through the certificate's denoiser,
  :func:`certificate_denoiser`; seeded by :func:`reestimate_seed`, never the certificate's own
  seed) and the statistic [B, T, 2] computed from them;
* :func:`statistic_interval` — a confidence interval of the population statistic holding in all
  q = 2T coordinates at once with probability ``>= 1 - ci_alpha``, so that a violation is counted
  only where the interval lies outside the box;
* :func:`detectable_violation` — the check's power: how far past a box edge the attacked
  statistic must lie for the check to flag it with probability ``>= power`` (default 0.9).
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import torch
from scipy import stats
from torch import Tensor

from certify.bounds import (
    binomial_lower_index,
    binomial_upper_index,
    empirical_bernstein_halfwidth,
    hoeffding_halfwidth,
)
from certify.certificate import Certificate, sample_summaries
from smoothing.smoothed import trimmed_mean
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = [
    "DEFAULT_CI_ALPHA",
    "DEFAULT_POWER",
    "MEAN_INTERVALS",
    "certificate_denoiser",
    "detectable_violation",
    "draw_summaries",
    "reestimate_seed",
    "smoothed_statistic",
    "statistic_interval",
    "statistic_of",
]

#: Default failure probability of the check's confidence intervals (jointly over the q coordinates).
DEFAULT_CI_ALPHA = 0.01
MEAN_INTERVALS = ("clt", "hoeffding", "bernstein")
#: The detection probability :func:`detectable_violation` states the check's power at.
DEFAULT_POWER = 0.9

#: Offset between a certificate's seed and the default seed of its re-estimation draws, so that the
#: re-estimate never reuses the certificate's own noise stream.
_REESTIMATE_OFFSET = 0x5EED_0001


def reestimate_seed(certificate: Certificate) -> int:
    """Default seed of :func:`compare_attack`'s fresh draws: the certificate's seed plus an offset."""
    return (int(certificate.seed or 0) + _REESTIMATE_OFFSET) % (2**63 - 1)


def _same_description(a: Any, b: Any) -> bool:
    return json.dumps(a, sort_keys=True, default=str) == json.dumps(b, sort_keys=True, default=str)


def certificate_denoiser(
    certificate: Certificate, noise: object, denoiser: Any = None, where: str = ""
) -> Any:
    """The denoiser the certificate's draws went through, for re-estimating its statistic.

    ``denoiser`` given: it must match the certificate's recorded description (ValueError
    otherwise: a re-estimate through another denoiser is a different statistic). Not given: rebuilt
    from the description (:func:`smoothing.denoiser_from_config`); a learned denoiser without a
    checkpoint path, or one whose rebuilt weights differ, must be passed explicitly.
    """
    from smoothing import bind_denoiser, denoiser_from_config, describe_denoiser

    want = certificate.denoiser
    where = where or "certificate_denoiser"
    if denoiser is not None:
        d = bind_denoiser(denoiser, noise)
        if want is None or not _same_description(describe_denoiser(d), want):
            raise ValueError(
                f"{where}: the certificate's draws went through denoiser {want!r}, got {describe_denoiser(d)!r}"
            )
        return d
    if want is None:
        return None
    try:
        d = denoiser_from_config(dict(want), noise)
    except (ValueError, KeyError, TypeError, OSError) as err:
        raise ValueError(
            f"{where}: cannot rebuild the certificate's denoiser {want!r} ({err}); pass denoiser="
        ) from None
    if not _same_description(describe_denoiser(d), want):
        raise ValueError(
            f"{where}: the certificate's denoiser {want!r} cannot be rebuilt from its description "
            f"(got {describe_denoiser(d)!r}); pass denoiser="
        )
    return d


def draw_summaries(
    certificate: Certificate,
    predictor: Predictor,
    scenes: Scenes,
    noise: object,
    n: int,
    seed: int,
    chunk_size: int | None,
    summaries: Tensor | None,
    where: str,
    denoiser: Any = None,
) -> Tensor:
    """The re-estimation summaries [B, n, T, 2]: ``n`` fresh draws ``z_i = S(f(x + eps_i))`` of the
    certificate's summary and k at ``scenes``, from a ``torch.Generator`` seeded with ``seed``,
    through the certificate's denoiser (:func:`certificate_denoiser`); or ``summaries`` drawn
    beforehand, checked (shape, finiteness; alpha-trimming: ``n_deploy`` draws). ``where`` names
    the caller in errors."""
    params = certificate.params
    summary = params.get("summary", "mean")
    k = int(params.get("k", 20 if summary == "mean" else 1))
    if certificate.method == "alpha-trimming":
        n = int(params["n_deploy"])
    if summaries is not None:
        z = torch.as_tensor(summaries).detach()
        if z.dim() != 4 or z.shape[0] != scenes.B or z.shape[-1] != 2 or z.shape[2] != certificate.T:
            raise ValueError(
                f"{where}: expected summaries [B={scenes.B}, n, T={certificate.T}, 2], got {tuple(z.shape)}"
            )
        if certificate.method == "alpha-trimming" and z.shape[1] != n:
            raise ValueError(
                f"{where}: the deployment smoother uses n_deploy={n} draws, got summaries of {z.shape[1]}"
            )
        bad = ~torch.isfinite(z).flatten(1).all(dim=1)
        if bool(bad.any()):
            raise ValueError(f"{where}: summaries of scene {int(bad.nonzero()[0, 0])} are not finite")
        return z
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"{where}: expected n >= 1 re-estimation draws, got {n!r}")
    generator = torch.Generator().manual_seed(int(seed))
    return sample_summaries(
        predictor,
        scenes,
        noise,
        int(n),
        k=k,
        summary=summary,
        generator=generator,
        chunk_size=chunk_size,
        where=where,
        denoiser=certificate_denoiser(certificate, noise, denoiser, where),
    )  # [B, n, T, 2]


def statistic_of(certificate: Certificate, z: Tensor, rows: np.ndarray | None = None) -> np.ndarray:
    """The certified statistic [B, T, 2] of summaries ``z`` [B, n, T, 2]: the p-quantile (order
    statistic ``ceil(p n)``), the clipped mean, or alpha-trimming's trimmed mean. ``rows``: the
    certificate's scenes ``z`` belongs to (default all of them, in order)."""
    method, params = certificate.method, certificate.params
    n = int(z.shape[1])
    if method == "percentile":
        p = float(params.get("p", 0.5))
        order = max(1, math.ceil(p * n))
        return torch.kthvalue(z, order, dim=1).values.double().cpu().numpy()
    if method == "bounded-mean":
        zd = z.double().cpu()
        a, b = _output_range(certificate, rows)
        lo, hi = torch.as_tensor(a)[:, None], torch.as_tensor(b)[:, None]
        return torch.minimum(torch.maximum(zd, lo), hi).mean(dim=1).numpy()
    if method == "alpha-trimming":
        return trimmed_mean(z.double(), float(params["trim"]), dim=1).cpu().numpy()
    raise ValueError(f"smoothed_statistic: unknown certificate method {method!r}")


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
    denoiser: Any = None,
) -> np.ndarray:
    """Re-estimate, with ``n`` fresh draws, the smoothed output the certificate is about, [B, T, 2].

    The draws go through the certificate's denoiser (:func:`certificate_denoiser`; ``denoiser``
    must match it where given).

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
    if certificate.method not in ("percentile", "bounded-mean", "alpha-trimming"):
        raise ValueError(f"smoothed_statistic: unknown certificate method {certificate.method!r}")
    z = draw_summaries(
        certificate, predictor, scenes, noise, n, seed, chunk_size, summaries, "smoothed_statistic", denoiser
    )
    return statistic_of(certificate, z)


def _output_range(certificate: Certificate, rows: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The bounded mean's output range ``(a, b)`` [B, T, 2] of the certificate's scenes ``rows``."""
    a = np.asarray(certificate.per_scene["box_lower"], dtype=np.float64)
    b = np.asarray(certificate.per_scene["box_upper"], dtype=np.float64)
    return (a, b) if rows is None else (a[rows], b[rows])


def _as_summaries(z: Tensor | np.ndarray, where: str) -> Tensor:
    zt = torch.as_tensor(z).detach().double().cpu()
    if zt.dim() != 4 or zt.shape[-1] != 2:
        raise ValueError(f"{where}: expected summaries [B, n, T, 2], got {tuple(zt.shape)}")
    return zt


def _clipped_mean_halfwidth(
    certificate: Certificate, z: np.ndarray, N: int, g: float, mean_interval: str, rows: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(clipped mean, sd, half-width at N draws and level g per coordinate)``, each [B, T, 2]."""
    a, b = _output_range(certificate, rows)
    zc = np.clip(z, a[:, None], b[:, None])
    n = zc.shape[1]
    sd = zc.std(axis=1, ddof=1) if n > 1 else np.full(zc.shape[:1] + zc.shape[2:], np.inf)
    if mean_interval == "clt" or N < 2:
        half = stats.norm.ppf(1 - g / 2) * sd / math.sqrt(N)
    elif mean_interval == "hoeffding":
        half = np.asarray(hoeffding_halfwidth(N, b - a, g))
    else:
        half = np.asarray(empirical_bernstein_halfwidth(N, sd**2, b - a, g))
    return zc.mean(axis=1), sd, half


def statistic_interval(
    certificate: Certificate,
    z: Tensor | np.ndarray,
    ci_alpha: float = DEFAULT_CI_ALPHA,
    mean_interval: str = "clt",
    rows: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Confidence interval ``(low, high)`` [B, T, 2] of the certified statistic from summaries ``z`` [B, n, T, 2].

    Guarantee, per scene: with probability ``>= 1 - ci_alpha`` over the n draws, the population
    statistic (the p-percentile, or the clipped mean ``E clip(z, a, b)``) lies in ``[low, high]``
    in every one of the q = 2T coordinates at once (level ``ci_alpha / q`` per coordinate,
    Bonferroni). Percentile: ``[z_(l), z_(u)]`` with ``l`` the largest k with
    ``BinomCDF(k - 1; n, p) <= g / 2`` and ``u`` the smallest k with ``BinomCDF(k - 1; n, p) >=
    1 - g / 2`` (g = ci_alpha / q; distribution-free; -inf / +inf where n is too small). Bounded
    mean: the clipped mean +- ``Phi^-1(1 - g / 2) s / sqrt(n)`` (``"clt"``, asymptotic),
    +- the Hoeffding half-width ``(b - a) sqrt(ln(2 / g) / (2 n))`` (``"hoeffding"``), or the
    empirical-Bernstein one (``"bernstein"``), the last two exact for every n. ``rows``: the
    certificate's scenes ``z`` belongs to (default all of them, in order).
    """
    if not 0 < ci_alpha < 1:
        raise ValueError(f"statistic_interval: expected ci_alpha in (0, 1), got {ci_alpha!r}")
    zt = _as_summaries(z, "statistic_interval")
    B, n, T, _ = zt.shape
    g = ci_alpha / (2 * T)
    if certificate.method == "percentile":
        p = float(certificate.params.get("p", 0.5))
        lo_k = int(binomial_lower_index(n, p, g / 2))
        hi_k = int(binomial_upper_index(n, p, g / 2))
        zs = torch.sort(zt, dim=1).values
        low = zs[:, lo_k - 1].numpy() if lo_k >= 1 else np.full((B, T, 2), -np.inf)
        high = zs[:, hi_k - 1].numpy() if hi_k <= n else np.full((B, T, 2), np.inf)
        return low, high
    if certificate.method == "bounded-mean":
        if mean_interval not in MEAN_INTERVALS:
            raise ValueError(
                f"statistic_interval: mean_interval must be one of {MEAN_INTERVALS}, got {mean_interval!r}"
            )
        mean, _, half = _clipped_mean_halfwidth(certificate, zt.numpy(), n, g, mean_interval, rows)
        return mean - half, mean + half
    raise ValueError(
        f"statistic_interval: no confidence interval for method {certificate.method!r} "
        f"(percentile and bounded-mean have one)"
    )


def detectable_violation(
    certificate: Certificate,
    z: Tensor | np.ndarray,
    n_total: int | None = None,
    ci_alpha: float = DEFAULT_CI_ALPHA,
    mean_interval: str = "clt",
    power: float = DEFAULT_POWER,
    screened: bool = False,
    rows: np.ndarray | None = None,
    indices: tuple[int, int] | None = None,
) -> tuple[float, np.ndarray]:
    """The check's power: ``(level, metres [B])``, how far past a box edge the attacked statistic
    must lie for :func:`statistic_interval` on ``n_total`` draws (default ``z.shape[1]``) to flag it.

    Percentile (exact, distribution-free): with the interval's order statistics ``l``, ``u`` at
    ``N = n_total`` draws, an attacked input whose upper box edge lies at or below the
    ``(p - level)``-quantile of the attacked output's coordinate (or whose lower edge lies at or
    above its ``(p + level)``-quantile) is flagged with probability ``>= power``:
    ``P(Bin(N, p - level) <= l - 1) >= power``, solved exactly through the Beta distribution of
    order statistics. ``metres[b]``: that margin in metres, the gap between the p- and the
    (p -+ level)-quantiles of the draws ``z`` [B, n, T, 2] (median over the q = 2T coordinates).
    Bounded mean: ``level`` is NaN and ``metres`` the interval's half-width at N draws plus
    ``Phi^-1(power) s / sqrt(N)`` (the mean's own fluctuation, normal approximation; ``s`` the
    clipped draws' standard deviation), median over coordinates. ``screened``: the check first
    cleared some scenes on a subset of the draws with the same intervals, which loses at most the
    interval's one-sided level (``ci_alpha / (2 q)``) of power; it is added to ``power``.
    ``level = inf`` (and inf metres) where N draws give no finite interval. ``rows`` as in
    :func:`statistic_interval`. ``indices``: the percentile interval's order statistics ``(l, u)``
    at N draws when they are not the fixed-n ones (the sequential check's last look,
    :mod:`certify.sequential_check`).
    """
    if not 0 < power < 1:
        raise ValueError(f"detectable_violation: expected power in (0, 1), got {power!r}")
    zt = _as_summaries(z, "detectable_violation")
    B, n, T, _ = zt.shape
    N = n if n_total is None else int(n_total)
    side = ci_alpha / (2 * T) / 2  # one side of one coordinate's interval (statistic_interval)
    target = power + (side if screened else 0.0)
    if target >= 1:
        raise ValueError(f"detectable_violation: power {power!r} plus the screen's loss {side:g} reaches 1")
    zn = zt.numpy()
    if certificate.method == "percentile":
        p = float(certificate.params.get("p", 0.5))
        if indices is None:
            lo_k, hi_k = int(binomial_lower_index(N, p, side)), int(binomial_upper_index(N, p, side))
        else:
            lo_k, hi_k = (int(i) for i in indices)
        if lo_k < 1 or hi_k > N:
            return math.inf, np.full(B, np.inf)
        below = p - float(stats.beta.ppf(1 - target, lo_k, N - lo_k + 1))  # upper edge this far below p
        above = float(stats.beta.ppf(target, hi_k, N - hi_k + 1)) - p  # lower edge this far above p
        levels = np.clip([p - below, p, p + above], 0.0, 1.0)
        q_lo, q_p, q_hi = np.quantile(zn, levels, axis=1)  # each [B, T, 2]
        gap = np.maximum(q_p - q_lo, q_hi - q_p)
        return max(below, above), np.median(gap.reshape(B, -1), axis=1)
    if certificate.method == "bounded-mean":
        _, sd, half = _clipped_mean_halfwidth(certificate, zn, N, ci_alpha / (2 * T), mean_interval, rows)
        margin = half + stats.norm.ppf(target) * sd / math.sqrt(N)
        return math.nan, np.median(np.asarray(margin).reshape(B, -1), axis=1)
    raise ValueError(
        f"detectable_violation: no interval for method {certificate.method!r} (percentile and bounded-mean have one)"
    )
