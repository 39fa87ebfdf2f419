"""Statistics helpers for the certificates (DESIGN.md section 6.5).

Everything here is a thin, validated layer over scipy: exact Clopper-Pearson bounds from beta
quantiles, Hoeffding and empirical-Bernstein half-widths, the DKW band width, and the binomial
order-statistic indices that turn a sorted sample into confidence bounds on a percentile.

Conventions: ``alpha`` / ``delta`` / ``a`` is always a *failure* probability in (0, 1); order
statistics are 1-indexed (``z_(1) <= ... <= z_(n)``), with index 0 standing for -inf and n + 1
for +inf ("no order statistic gives this bound").
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import numpy as np
from scipy import stats

__all__ = [
    "ConfidenceInterval",
    "binomial_lower_index",
    "binomial_upper_index",
    "check_count",
    "check_probability",
    "clopper_pearson",
    "dkw_epsilon",
    "empirical_bernstein_halfwidth",
    "hoeffding_halfwidth",
]

Side = Literal["lower", "upper", "two-sided"]


class ConfidenceInterval(NamedTuple):
    """``low`` and ``high`` (scalars or arrays of the broadcast shape of the inputs)."""

    low: np.ndarray | float
    high: np.ndarray | float


def check_probability(value: float, name: str, *, where: str = "") -> float:
    """``value`` as a float, or a ValueError unless 0 < value < 1."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where}{name}: expected a probability in (0, 1), got {value!r}") from None
    if not 0.0 < v < 1.0:
        raise ValueError(f"{where}{name}: expected a probability in (0, 1), got {value!r}")
    return v


def check_count(value: int, name: str, *, minimum: int = 1, where: str = "") -> int:
    """``value`` as an int, or a ValueError unless it is an integer >= ``minimum``."""
    try:
        ok = not isinstance(value, bool) and float(value).is_integer() and int(value) >= minimum
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise ValueError(f"{where}{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)


def _as_counts(k: np.ndarray | int, n: np.ndarray | int) -> tuple[np.ndarray, np.ndarray]:
    k_arr = np.asarray(k)
    n_arr = np.asarray(n)
    for name, arr in (("k", k_arr), ("n", n_arr)):
        if not np.issubdtype(arr.dtype, np.number) or np.any(arr != np.round(arr)):
            raise ValueError(f"clopper_pearson: {name} must be integer counts, got {arr!r}")
    if np.any(n_arr < 1):
        raise ValueError(f"clopper_pearson: expected n >= 1 trials, got {n_arr!r}")
    if np.any((k_arr < 0) | (k_arr > n_arr)):
        raise ValueError(f"clopper_pearson: expected 0 <= k <= n successes, got k={k_arr!r}, n={n_arr!r}")
    return k_arr.astype(np.float64), n_arr.astype(np.float64)


def clopper_pearson(
    k: np.ndarray | int, n: np.ndarray | int, alpha: float, side: Side = "two-sided"
) -> ConfidenceInterval:
    """Exact (Clopper-Pearson) confidence bounds on a binomial proportion p from k of n successes.

    Vectorised over ``k`` and ``n`` (broadcast). With K ~ Binomial(n, p), for every p:

    * ``side="lower"``: ``P(low(K) > p) <= alpha``; ``low = BetaPPF(alpha; k, n - k + 1)``,
      exactly 0 at k = 0 (and ``alpha ** (1 / n)`` at k = n); ``high`` is 1.
    * ``side="upper"``: ``P(high(K) < p) <= alpha``; ``high = BetaPPF(1 - alpha; k + 1, n - k)``,
      exactly 1 at k = n (and ``1 - alpha ** (1 / n)`` at k = 0); ``low`` is 0.
    * ``side="two-sided"``: both at alpha / 2, so ``P(p not in [low, high]) <= alpha``
      (the same interval as statsmodels' ``proportion_confint(k, n, alpha, method="beta")``).

    Returns a :class:`ConfidenceInterval` ``(low, high)`` of floats (0-d inputs) or arrays.
    """
    alpha = check_probability(alpha, "alpha", where="clopper_pearson: ")
    if side not in ("lower", "upper", "two-sided"):
        raise ValueError(f"clopper_pearson: side must be 'lower', 'upper' or 'two-sided', got {side!r}")
    kf, nf = _as_counts(k, n)
    kf, nf = np.broadcast_arrays(kf, nf)
    a_low = alpha / 2 if side == "two-sided" else alpha
    with np.errstate(invalid="ignore"):
        low = np.where(kf > 0, stats.beta.ppf(a_low, np.maximum(kf, 1.0), nf - kf + 1.0), 0.0)
        high = np.where(kf < nf, stats.beta.ppf(1.0 - a_low, kf + 1.0, np.maximum(nf - kf, 1.0)), 1.0)
    if side == "lower":
        high = np.ones_like(high)
    elif side == "upper":
        low = np.zeros_like(low)
    if low.ndim == 0:
        return ConfidenceInterval(float(low), float(high))
    return ConfidenceInterval(low, high)


def hoeffding_halfwidth(
    n: int, range_: np.ndarray | float, delta: float, *, two_sided: bool = True
) -> np.ndarray | float:
    """Hoeffding half-width h for the mean of n i.i.d. values in an interval of length ``range_``.

    ``P(|mean - E| > h) <= delta`` with ``h = range_ * sqrt(ln(2 / delta) / (2 n))``
    (``two_sided=False``: ``P(mean - E > h) <= delta`` with ``ln(1 / delta)``). Vectorised over
    ``range_``.
    """
    n = check_count(n, "n", where="hoeffding_halfwidth: ")
    delta = check_probability(delta, "delta", where="hoeffding_halfwidth: ")
    log_term = math.log((2.0 if two_sided else 1.0) / delta)
    return np.asarray(range_, dtype=np.float64) * math.sqrt(log_term / (2.0 * n))


def empirical_bernstein_halfwidth(
    n: int, var: np.ndarray | float, range_: np.ndarray | float, delta: float, *, two_sided: bool = True
) -> np.ndarray | float:
    """Empirical-Bernstein half-width (Maurer & Pontil 2009, Theorem 4), rescaled to ``range_``.

    For n >= 2 i.i.d. values in an interval of length ``range_`` with *unbiased* sample variance
    ``var`` (``ddof=1``): ``P(|mean - E| > h) <= delta`` with
    ``h = sqrt(2 var ln(4 / delta) / n) + 7 range_ ln(4 / delta) / (3 (n - 1))``
    (``two_sided=False``: one side, ``ln(2 / delta)``). Vectorised over ``var`` and ``range_``.
    """
    n = check_count(n, "n", minimum=2, where="empirical_bernstein_halfwidth: ")
    delta = check_probability(delta, "delta", where="empirical_bernstein_halfwidth: ")
    var = np.asarray(var, dtype=np.float64)
    if np.any(var < 0):
        raise ValueError("empirical_bernstein_halfwidth: expected a non-negative sample variance")
    log_term = math.log((4.0 if two_sided else 2.0) / delta)
    rng = np.asarray(range_, dtype=np.float64)
    return np.sqrt(2.0 * var * log_term / n) + 7.0 * rng * log_term / (3.0 * (n - 1))


def dkw_epsilon(n: int, delta: float) -> float:
    """Width of the DKW band (Massart's constant) for one empirical CDF of n i.i.d. draws.

    ``P(sup_t |F_n(t) - F(t)| > eps) <= delta`` with ``eps = sqrt(ln(2 / delta) / (2 n))``, for any
    distribution F (continuous or not). For q coordinates jointly use ``delta = alpha / q``.
    """
    n = check_count(n, "n", where="dkw_epsilon: ")
    delta = check_probability(delta, "delta", where="dkw_epsilon: ")
    return math.sqrt(math.log(2.0 / delta) / (2.0 * n))


def _check_p(p: np.ndarray | float, name: str) -> np.ndarray:
    arr = np.asarray(p, dtype=np.float64)
    if np.any(~np.isfinite(arr)) or np.any((arr < 0) | (arr > 1)):
        raise ValueError(f"{name}: expected probabilities in [0, 1], got {p!r}")
    return arr


def binomial_upper_index(n: int, p: np.ndarray | float, a: float) -> np.ndarray:
    """Smallest 1-indexed k with ``BinomCDF(k - 1; n, p) >= 1 - a`` (n + 1 if no k <= n works).

    Guarantee: if ``z_(1..n)`` are the sorted values of n i.i.d. draws whose p-th percentile is
    ``h_p = inf{t : F(t) >= p}``, then ``P(z_(k) < h_p) <= a`` (fewer than k draws can fall below
    ``h_p`` except with probability ``1 - BinomCDF(k - 1; n, p') <= a`` for ``p' = F(h_p-) <= p``).
    The test is made on the survival function, ``P(Bin(n, p) >= k) <= a``, for accuracy.
    Vectorised over ``p``; returns int64 with the shape of ``p``.
    """
    n = check_count(n, "n", where="binomial_upper_index: ")
    a = check_probability(a, "a", where="binomial_upper_index: ")
    p_arr = _check_p(p, "binomial_upper_index: p")
    m = np.arange(n)  # m = k - 1 for k = 1..n
    sf = stats.binom.sf(m[None, :], n, p_arr.reshape(-1, 1))  # P(Bin >= m + 1) = P(Bin >= k)
    ok = sf <= a
    k = np.where(ok.any(axis=1), ok.argmax(axis=1) + 1, n + 1)
    return k.reshape(p_arr.shape).astype(np.int64)


def binomial_lower_index(n: int, p: np.ndarray | float, a: float) -> np.ndarray:
    """Largest 1-indexed k with ``BinomCDF(k - 1; n, p) <= a`` (0 if no k >= 1 works).

    Guarantee: for the sorted values ``z_(1..n)`` of n i.i.d. draws with p-th percentile
    ``h_p``, ``P(z_(k) > h_p) <= a`` (``z_(k) > h_p`` needs at most k - 1 draws at or below
    ``h_p``, each there with probability ``F(h_p) >= p``). Vectorised over ``p``; int64.
    """
    n = check_count(n, "n", where="binomial_lower_index: ")
    a = check_probability(a, "a", where="binomial_lower_index: ")
    p_arr = _check_p(p, "binomial_lower_index: p")
    m = np.arange(n)  # m = k - 1 for k = 1..n
    cdf = stats.binom.cdf(m[None, :], n, p_arr.reshape(-1, 1))
    ok = cdf <= a  # monotone: True for a prefix of m
    k = ok.sum(axis=1)  # number of k in 1..n that work = the largest one (prefix)
    return k.reshape(p_arr.shape).astype(np.int64)
