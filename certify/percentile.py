"""Percentile (median) smoothing certificates after Chiang et al., NeurIPS 2020 (DESIGN.md 6.1).

Let ``z = S(f(x + eps))`` in R^q (q = 2T), eps the smoothing noise, and ``h_p(x)`` the p-th
percentile of one coordinate of z, ``inf{t : F_x(t) >= p}``. For every bounded function, the map
``x -> Phi^-1(E_eps[.])`` is 1-Lipschitz in the whitened norm (DESIGN.md 5), so for every
``||delta||_w <= rho``

    h_{p-}(x) <= h_p(x + delta) <= h_{p+}(x),     p+- = Phi(Phi^-1(p) +- rho).

Finite samples: sorting the n draws of a coordinate, ``z_(k_u) >= h_{p+}(x)`` and
``z_(k_l) <= h_{p-}(x)``, each failing with probability at most ``a`` (binomial selection of the
order statistics, or one DKW band per coordinate for all radii at once).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch
from scipy import stats

from certify.bounds import (
    binomial_lower_index,
    binomial_upper_index,
    check_count,
    check_probability,
    dkw_epsilon,
)
from certify.certificate import (
    Certificate,
    CertificateWarning,
    DrawSpec,
    check_radii,
    make_certificate,
)
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = [
    "MAX_DRAWS",
    "check_level",
    "minimum_draws",
    "order_statistic_indices",
    "percentile_certificate",
    "shifted_levels",
    "usable_levels",
]

Band = Literal["binomial", "dkw"]


def shifted_levels(rho: np.ndarray | float, p: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """``(p-, p+) = (Phi(Phi^-1(p) - rho), Phi(Phi^-1(p) + rho))``, vectorised over rho."""
    r = np.asarray(rho, dtype=np.float64)
    c = stats.norm.ppf(p)
    return stats.norm.cdf(c - r), stats.norm.cdf(c + r)


def order_statistic_indices(
    n: int, rho: np.ndarray | float, a: float, p: float = 0.5, band: Band = "binomial"
) -> tuple[np.ndarray, np.ndarray]:
    """1-indexed order statistics ``(k_lower, k_upper)`` that bound the percentiles at radius rho.

    For n i.i.d. draws of one coordinate sorted as ``z_(1) <= ... <= z_(n)``, and
    ``p+- = Phi(Phi^-1(p) +- rho)``:

    * ``band="binomial"`` (``a`` = the failure probability of *each* bound):
      ``k_upper = min{k : BinomCDF(k - 1; n, p+) >= 1 - a}`` gives ``P(z_(k_upper) < h_{p+}) <= a``;
      ``k_lower = max{k : BinomCDF(k - 1; n, p-) <= a}`` gives ``P(z_(k_lower) > h_{p-}) <= a``.
    * ``band="dkw"`` (``a`` = the failure probability of the coordinate's two-sided DKW band,
      ``eps = sqrt(ln(2 / a) / (2 n))``): ``k_upper = ceil(n (p+ + eps))``,
      ``k_lower = ceil(n (p- - eps))``; on the band's event both bounds hold for every rho at once.

    ``k_lower = 0`` (lower bound -inf) and ``k_upper = n + 1`` (upper bound +inf) where no order
    statistic gives the bound. Vectorised over ``rho``; int64 arrays of its shape.
    """
    n = check_count(n, "n", where="order_statistic_indices: ")
    a = check_probability(a, "a", where="order_statistic_indices: ")
    p = check_probability(p, "p", where="order_statistic_indices: ")
    rho_arr = np.asarray(rho, dtype=np.float64)
    if np.any(~np.isfinite(rho_arr)) or np.any(rho_arr < 0):
        raise ValueError(f"order_statistic_indices: expected whitened radii rho >= 0, got {rho!r}")
    p_minus, p_plus = shifted_levels(rho_arr, p)
    if band == "binomial":
        return binomial_lower_index(n, p_minus, a), binomial_upper_index(n, p_plus, a)
    if band == "dkw":
        eps = dkw_epsilon(n, a)
        slack = 1e-9  # rounding guard, always towards the conservative index
        k_u = np.ceil(n * (p_plus + eps) + slack).astype(np.int64)
        k_l = np.ceil(n * (p_minus - eps) - slack).astype(np.int64)
        k_u = np.where(k_u > n, n + 1, k_u)
        k_l = np.where(k_l < 1, 0, k_l)
        return k_l.reshape(rho_arr.shape), k_u.reshape(rho_arr.shape)
    raise ValueError(f"order_statistic_indices: band must be 'binomial' or 'dkw', got {band!r}")


def _per_bound_level(alpha: float, q: int, R: int, band: Band) -> float:
    """The ``a`` passed to :func:`order_statistic_indices` for a joint level alpha."""
    return alpha / (2 * q * R) if band == "binomial" else alpha / q


def _finite(n: int, rho: float, a: float, p: float, band: Band) -> bool:
    """Whether both bounds are finite at n draws (O(1): only the extreme order statistics)."""
    if band == "binomial":  # the same tests binomial_{upper,lower}_index make at k = n and k = 1
        p_minus, p_plus = shifted_levels(rho, p)
        return bool(stats.binom.sf(n - 1, n, p_plus) <= a) and bool(stats.binom.cdf(0, n, p_minus) <= a)
    k_l, k_u = order_statistic_indices(n, rho, a, p, band)
    return bool(k_l >= 1) and bool(k_u <= n)


#: the largest draw count :func:`minimum_draws` reports (2**53: integers that floats count exactly)
MAX_DRAWS = 2**53


def minimum_draws(rho: float, a: float, p: float = 0.5, band: Band = "binomial") -> float:
    """Smallest n for which :func:`order_statistic_indices` gives finite bounds at radius rho.

    (``a`` as in :func:`order_statistic_indices`; it does not depend on n.) Binomial: the extreme
    order statistics work iff ``p+^n <= a`` and ``(1 - p-)^n <= a``; DKW: iff
    ``p+ + eps_n <= 1`` and ``p- > eps_n``. Both conditions only get easier as n grows, so the
    closed-form estimate is refined by doubling and bisection (about 60 O(1) checks at most,
    whatever n). Returns ``inf`` when no n suffices in floating point (``p+`` rounds to 1) or the
    answer exceeds :data:`MAX_DRAWS`.
    """
    p_minus, p_plus = (float(v) for v in shifted_levels(rho, p))
    if p_plus >= 1.0 or p_minus <= 0.0:
        return math.inf
    if band == "binomial":
        guess = max(math.log(a) / math.log(p_plus), math.log(a) / math.log1p(-p_minus))
    else:
        log_term = math.log(2.0 / a) / 2.0
        guess = max(log_term / (1.0 - p_plus) ** 2, log_term / p_minus**2)
    if not math.isfinite(guess) or guess > MAX_DRAWS:
        return math.inf
    lo = 0  # no n <= lo is known to work; hi works
    hi = max(1, math.ceil(guess))
    while not _finite(hi, rho, a, p, band):
        lo, hi = hi, 2 * hi
        if hi > MAX_DRAWS:
            return math.inf
    step = 1
    while hi - step > lo and _finite(hi - step, rho, a, p, band):  # the estimate may be high
        hi, step = hi - step, 2 * step
    lo = max(lo, hi - step)
    while hi - lo > 1:  # lo fails (or is 0), hi works
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if _finite(mid, rho, a, p, band) else (mid, hi)
    return float(hi)


def usable_levels(n: int, a: float, band: Band = "binomial") -> tuple[float, float]:
    """``(lo, hi)``: the percentile levels p whose bounds n draws can make finite at radius 0 (the
    unperturbed input; larger radii need p further from 0 and 1). Binomial: ``p^n <= a`` and
    ``(1 - p)^n <= a``, i.e. ``1 - a^(1/n) <= p <= a^(1/n)``; DKW: ``eps_n < p <= 1 - eps_n``.
    ``lo > hi`` where no p works (n too small for ``a``)."""
    n = check_count(n, "n", where="usable_levels: ")
    a = check_probability(a, "a", where="usable_levels: ")
    if band == "binomial":
        top = a ** (1.0 / n)
        return 1.0 - top, top
    eps = dkw_epsilon(n, a)
    return eps, 1.0 - eps


def check_level(p: float, n: int, alpha: float, T: int, R: int, band: Band = "binomial") -> None:
    """ValueError where the percentile level ``p`` alone makes a percentile certificate with n
    draws abstain at every radius (even radius 0, where p = 0.5 would not), naming the usable
    range of p for these n and alpha; ``T`` future steps, ``R`` radii (the split of alpha)."""
    a = _per_bound_level(alpha, 2 * T, R, band)
    if _finite(n, 0.0, a, p, band) or not _finite(n, 0.0, a, 0.5, band):
        return
    lo, hi = usable_levels(n, a, band)
    need = minimum_draws(0.0, a, p, band)
    needs = "more draws than can be counted" if math.isinf(need) else f"n >= {need:.3g} draws"
    raise ValueError(
        f"percentile level p = {p}: {n} draws cannot bound that percentile even at radius 0 ({band} band, "
        f"alpha = {alpha:g}: it needs {needs}); with n = {n} use p in [{lo:.3g}, {hi:.3g}], or more draws"
    )


def percentile_certificate(
    predictor: Predictor,
    scenes: Scenes,
    noise: object,
    radii: Sequence[float] | np.ndarray,
    n: int,
    alpha: float,
    p: float = 0.5,
    summary: Literal["mean", "sample"] = "mean",
    band: Band = "binomial",
    seed: int = 0,
    chunk_size: int | None = None,
    k: int | None = None,
    denoiser: object = None,
    summaries: torch.Tensor | None = None,
) -> Certificate:
    """Percentile-smoothing boxes for every scene and every whitened radius in ``radii``.

    Draws ``z_i = S(f(D(x + eps_i)))`` (i = 1..n, eps_i i.i.d. from ``noise`` on the target's past,
    the base model's own sampling included; ``D`` the ``denoiser`` of denoised smoothing, DESIGN
    4.1, the identity for None; ``S`` = mean of ``k`` base samples for ``summary="mean"``
    (default k = 20), the single sample for ``summary="sample"`` (k = 1)), and takes per
    coordinate the order statistics of :func:`order_statistic_indices`.

    Guarantee, per scene: with probability >= 1 - alpha over the n draws, for every radius rho in
    ``radii`` and every perturbation delta of the target's past with ``||delta||_w <= rho``
    (the whitened norm of ``noise``; ``rho * sigma`` metres for position noise; with a linear
    denoiser under position noise also every delta with
    ``smoothing.projected_whitened_norm <= rho``), the smoothed p-th percentile of every
    coordinate of ``S(f(D(x + delta + eps)))`` lies in ``[lower, upper]`` (all T steps, both
    coordinates, both sides and all radii jointly). ``band="binomial"`` splits alpha as
    ``alpha / (2 q R)`` per bound (q = 2T, R radii); ``band="dkw"`` uses one DKW band per
    coordinate at ``alpha / q``, valid for all radii at once.

    Where n is too small for a radius (no order statistic gives a finite bound) every scene
    abstains at that radius: the box is infinite, the reason is recorded, ``n_needed`` holds the
    smallest n that would give finite bounds at that alpha, and a :class:`CertificateWarning`
    is issued. ``center`` is the sample p-quantile (order statistic ``ceil(p n)``). An n whose
    draws cannot fit in memory is refused before drawing (:meth:`DrawSpec.check_memory`).

    ``summaries`` [B, n, T, 2]: the n draws' summaries made beforehand, used instead of drawing
    them here. The guarantee above holds as long as they are what this call would draw with some
    seed (the same noise, denoiser, k, summary), and that seed was chosen before and apart from
    anything that picked ``scenes``: e.g. the first stage of
    :func:`certify.empirical.compare_attack` at an attacked input (``on_first_draws``), which draws
    with :func:`certify.certificate.sample_summaries` exactly as this function does, so that the
    certificate equals the one computed here with ``seed`` = that stage's seed.

    Returns a :class:`~certify.certificate.Certificate` with boxes [B, R, T, 2].
    """
    where = "percentile_certificate"
    spec = DrawSpec.for_certificate(noise, n, summary, k, chunk_size, denoiser, where)
    n = spec.n
    alpha = check_probability(alpha, "alpha", where=f"{where}: ")
    p = check_probability(p, "p", where=f"{where}: ")
    if band not in ("binomial", "dkw"):
        raise ValueError(f"{where}: band must be 'binomial' or 'dkw', got {band!r}")
    radii_arr = check_radii(radii, where)
    spec.check_memory(scenes.B, predictor.horizon_for(scenes), "percentile")
    if summaries is None:
        z = spec.draw(predictor, scenes, torch.Generator().manual_seed(int(seed)))  # [B, n, T, 2]
    else:
        z = torch.as_tensor(summaries).detach()
        if z.dim() != 4 or z.shape[0] != scenes.B or z.shape[1] != n or z.shape[-1] != 2:
            raise ValueError(f"{where}: expected summaries [B={scenes.B}, n={n}, T, 2], got {tuple(z.shape)}")
    B, _, T, _ = z.shape
    q, R = 2 * T, radii_arr.shape[0]
    a = _per_bound_level(alpha, q, R, band)
    k_l, k_u = order_statistic_indices(n, radii_arr, a, p, band)  # [R], [R]

    zs = torch.sort(z.reshape(B, n, q).transpose(1, 2).double().contiguous(), dim=-1).values  # [B, q, n]
    inf = torch.full((B, q, 1), float("inf"), dtype=zs.dtype, device=zs.device)
    padded = torch.cat([-inf, zs, inf], dim=-1)  # order statistic 0 = -inf, n + 1 = +inf

    def order_stat(idx: np.ndarray) -> np.ndarray:  # [R] 1-indexed -> [B, R, T, 2]
        picked = padded[:, :, torch.as_tensor(idx, device=zs.device)]  # [B, q, R]
        return picked.transpose(1, 2).reshape(B, -1, T, 2).cpu().numpy()

    lower, upper = order_stat(k_l), order_stat(k_u)
    center = order_stat(np.array([max(1, math.ceil(p * n))]))[:, 0]

    abstain_r = (k_l < 1) | (k_u > n)  # [R]; the same for every scene
    n_needed_r = np.full(R, np.nan)
    reasons_r = [""] * R
    for r in np.flatnonzero(abstain_r):
        need = minimum_draws(float(radii_arr[r]), a, p, band)
        n_needed_r[r] = need
        p_minus, p_plus = (float(v) for v in shifted_levels(radii_arr[r], p))
        reasons_r[r] = (
            f"n={n} draws cannot bound the percentiles p-={p_minus:.4g} / p+={p_plus:.4g} at radius "
            f"rho={radii_arr[r]:g} with per-bound failure probability a={a:.3g} ({band} band, "
            f"alpha={alpha:g}); n >= {need:g} needed"
        )
    if abstain_r.any():
        lines = "; ".join(reasons_r[r] for r in np.flatnonzero(abstain_r))
        warnings.warn(
            f"{where}: abstaining at {int(abstain_r.sum())} of {R} radii: {lines}",
            CertificateWarning,
            stacklevel=2,
        )
    lower[:, abstain_r] = -np.inf
    upper[:, abstain_r] = np.inf

    statement = spec.grid_statement(
        alpha, T, f"the {p:g}-th percentile of every coordinate of {spec.summary_text()}"
    )
    return make_certificate(
        "percentile",
        spec,
        scenes,
        alpha=alpha,
        seed=seed,
        radii=radii_arr,
        lower=lower,
        upper=upper,
        center=center,
        statement=statement,
        abstain=np.broadcast_to(abstain_r, (B, R)).copy(),
        reasons=[list(reasons_r) for _ in range(B)],
        n_needed=np.broadcast_to(n_needed_r, (B, R)).copy(),
        params={"p": p, "band": band, "a": a, "k_lower": k_l.tolist(), "k_upper": k_u.tolist()},
    )
