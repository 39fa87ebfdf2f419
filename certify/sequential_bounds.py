"""Time-uniform (anytime-valid) confidence bounds for the sequential certificates (DESIGN.md 6.9).

A fixed-n bound recomputed after every batch of draws and stopped when it "looks good" is not
valid any more (optional stopping). The bounds here hold *simultaneously at every look*, so they
hold at any stopping time, whatever rule (or adversary) chose it:

* :class:`LookSchedule`: the pre-declared look times ``t_1 < ... < t_K`` (draws per scene) and
  the cumulative share of the failure probability spent by each look (fixed before sampling).
* :func:`sequential_upper_counts`: for a binomial walk ``C_t`` (the number of the first t draws
  below a level-p quantile), boundaries ``u_j`` with ``P(exists j: C_{t_j} >= u_j) <= a``:
  ``method="exact"`` computes the crossing probability of the walk exactly (a dynamic programme
  over the counts, the group-sequential "alpha-spending" construction) and spends the budget look
  by look; ``method="union"`` spends ``a_j`` per look by a union bound over exact binomial tails.
  :func:`sequential_order_statistic_indices` turns these into order statistics that bound shifted
  percentiles (DESIGN 6.1) at every look.
* :func:`betting_bounds`: the betting confidence sequence for the mean of values in [0, 1]
  (Waudby-Smith and Ramdas, JRSS-B 2023: a nonnegative capital process and Ville's inequality),
  and :func:`union_mean_halfwidths` (Hoeffding / empirical Bernstein at ``a_j`` per look).
* :func:`union_clopper_pearson_lower`: a one-sided Clopper-Pearson lower bound at ``a_j`` per look.

Conventions as in :mod:`certify.bounds`: failure probabilities in (0, 1); order statistics are
1-indexed, index 0 stands for -inf and ``t + 1`` for +inf.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import stats

from certify.bounds import (
    binomial_upper_index,
    check_count,
    check_probability,
    clopper_pearson,
    empirical_bernstein_halfwidth,
    hoeffding_halfwidth,
)

__all__ = [
    "BETTING_TRUNCATION",
    "LookSchedule",
    "Spending",
    "betting_bounds",
    "sequential_order_statistic_indices",
    "sequential_upper_counts",
    "union_clopper_pearson_lower",
    "union_mean_halfwidths",
]

Spending = Literal["uniform", "sqrt", "log"]
Method = Literal["exact", "union"]

#: Probability mass below which the exact crossing computation drops a path; every dropped
#: path is counted as a crossing, so the computed crossing probability stays an upper bound.
_TINY = 1e-22
#: Relative safety margin on the budget (floating-point sums of at most ~10^6 positive terms).
_MARGIN = 1e-9


@dataclass(frozen=True)
class LookSchedule:
    """Pre-declared looks: after ``looks[j]`` draws per scene the bounds are recomputed, and by look
    j a share ``spent[j]`` of the failure probability is spent (cumulative, increasing, last 1).

    Both are fixed before any draw; a scene may stop at any look (the bounds hold at all looks at
    once). Build one with :meth:`geometric`.
    """

    looks: tuple[int, ...]
    spent: tuple[float, ...]
    spending: str = "custom"

    def __post_init__(self) -> None:
        looks = tuple(check_count(t, "look", where="LookSchedule: ") for t in self.looks)
        spent = tuple(float(s) for s in self.spent)
        if not looks or len(spent) != len(looks):
            raise ValueError(
                f"LookSchedule: expected as many cumulative spending shares as looks, got {len(looks)} looks "
                f"and {len(spent)} shares"
            )
        if any(b <= a for a, b in zip(looks, looks[1:])):
            raise ValueError(f"LookSchedule: looks must increase strictly, got {list(looks)}")
        if any(b <= a for a, b in zip((0.0, *spent), spent)) or abs(spent[-1] - 1.0) > 1e-12:
            raise ValueError(f"LookSchedule: spent must increase strictly from > 0 to 1, got {list(spent)}")
        object.__setattr__(self, "looks", looks)
        object.__setattr__(self, "spent", spent[:-1] + (1.0,))

    @classmethod
    def geometric(
        cls, n_max: int, n_first: int = 100, growth: float = 2.0, spending: Spending = "uniform"
    ) -> LookSchedule:
        """Looks ``n_first, n_first * growth, ...`` (rounded up) and finally ``n_max``.

        ``spending`` (cumulative share spent by look j of K): ``"uniform"`` ``j / K``;
        ``"sqrt"`` ``sqrt(t_j / n_max)``-proportional (more of the budget for late looks);
        ``"log"`` ``log(t_j / n_first + 1) / log(n_max / n_first + 1)``-proportional.
        """
        n_max = check_count(n_max, "n_max", where="LookSchedule.geometric: ")
        n_first = check_count(n_first, "n_first", where="LookSchedule.geometric: ")
        if not growth > 1 or not math.isfinite(growth):
            raise ValueError(f"LookSchedule.geometric: expected growth > 1, got {growth!r}")
        looks: list[int] = []
        t = float(min(n_first, n_max))
        while math.ceil(t) < n_max:
            if not looks or math.ceil(t) > looks[-1]:
                looks.append(math.ceil(t))
            t *= growth
        looks.append(n_max)
        arr = np.asarray(looks, dtype=np.float64)
        K = len(looks)
        if spending == "uniform":
            w = np.arange(1, K + 1) / K
        elif spending == "sqrt":
            w = np.sqrt(arr / n_max)
        elif spending == "log":
            w = np.log(arr / looks[0] + 1.0) / math.log(n_max / looks[0] + 1.0)
        else:
            raise ValueError(
                f"LookSchedule.geometric: spending must be 'uniform', 'sqrt' or 'log', got {spending!r}"
            )
        return cls(tuple(looks), tuple((w / w[-1]).tolist()), spending)

    @property
    def K(self) -> int:
        return len(self.looks)

    @property
    def n_max(self) -> int:
        return self.looks[-1]

    def increments(self, a: float) -> np.ndarray:
        """The failure probability spent at each look, ``a * (spent_j - spent_{j-1})`` [K]."""
        return a * np.diff(np.concatenate([[0.0], self.spent]))

    def describe(self) -> dict[str, object]:
        return {
            "looks": list(self.looks),
            "spent": [round(s, 6) for s in self.spent],
            "spending": self.spending,
        }


# ---------------------------------------------------------------------------------------------
# binomial walks: order statistics that bound a quantile at every look


def _binom_window(d: int, p: float) -> tuple[int, np.ndarray, float]:
    """``(lo, pmf[lo..hi], mass outside)`` of Binomial(d, p), the window dropping < _TINY per tail."""
    if d == 0:
        return 0, np.ones(1), 0.0
    lo = int(max(0, stats.binom.ppf(_TINY, d, p) - 1))
    hi = int(min(d, stats.binom.isf(_TINY, d, p) + 1))
    ks = np.arange(lo, hi + 1)
    pmf = stats.binom.pmf(ks, d, p)
    outside = float(stats.binom.cdf(lo - 1, d, p) + stats.binom.sf(hi, d, p)) if lo > 0 or hi < d else 0.0
    return lo, pmf, outside


def _exact_upper_counts(looks: Sequence[int], budgets: np.ndarray, p: float) -> np.ndarray:
    """The exact group-sequential boundaries (see :func:`sequential_upper_counts`).

    Tracks ``f[c] = P(C_{t_j} = c and no crossing at looks <= j)`` for counts in a window; the
    boundary at look j is the smallest ``u`` with ``crossed + P(C_{t_j} >= u, no earlier crossing)
    <= budget_j``, where ``crossed`` (the probability already spent) includes every path dropped
    from the window, so it never underestimates the true crossing probability.
    """
    f, off, t_prev, crossed = np.ones(1), 0, 0, 0.0
    out = np.empty(len(looks), dtype=np.int64)
    for j, (t, budget) in enumerate(zip(looks, budgets)):
        lo, pmf, outside = _binom_window(t - t_prev, p)
        mass = float(f.sum())
        g = np.convolve(f, pmf)
        g_off = off + lo
        crossed += mass * outside  # paths whose increment left the window: counted as crossings
        # drop the low end of the window (mass < _TINY), counted as crossings too
        low = np.cumsum(g)
        cut = int(np.searchsorted(low, _TINY, side="right"))
        if cut > 0:
            crossed += float(low[cut - 1])
            g, g_off = g[cut:], g_off + cut
        allowed = budget * (1.0 - _MARGIN) - crossed
        if allowed < 0:
            raise ValueError(
                f"sequential_upper_counts: the spending at look {j} (t={t}) is too small to represent "
                f"({budget:.3g} cumulative); use fewer looks or a larger failure probability"
            )
        tail = np.concatenate([np.cumsum(g[::-1])[::-1], [0.0]])  # tail[i] = P(count >= g_off + i)
        i = int(np.argmax(tail <= allowed))  # the first index whose tail fits (tail[-1] = 0 always does)
        crossed += float(tail[i])
        u = g_off + i
        out[j] = u if u <= t else t + 1
        f, off, t_prev = g[:i], g_off, t
    return out


def sequential_upper_counts(
    schedule: LookSchedule, p: float | np.ndarray, a: float, method: Method = "exact"
) -> np.ndarray:
    """Count boundaries ``u_j`` [..., K] (shape of ``p`` plus the looks) for binomial walks.

    Let ``C_t`` count how many of t i.i.d. draws fall in a set of probability at most ``p``
    (e.g. strictly below the level-p quantile). Then, for every such distribution,

        P(exists j <= K : C_{t_j} >= u_j) <= a,

    ``u_j = t_j + 1`` meaning "no bound at look j" (the count never reaches it). ``method="exact"``:
    ``u_j`` is the smallest count such that the crossing probability of the walk up to look j
    (computed exactly, paths of negligible mass counted as crossings) is at most
    ``a * schedule.spent[j]``; ``method="union"``: ``u_j`` is the fixed-n boundary at level
    ``a * (spent_j - spent_{j-1})`` (:func:`certify.bounds.binomial_upper_index`), valid by the
    union bound. The crossing event is increasing in the draws, so the worst case is probability
    exactly p (a coupling argument); ``exact`` is never looser than ``union`` at the first look
    and in practice tighter at every later one. Vectorised over ``p`` (a loop over its values).
    """
    a = check_probability(a, "a", where="sequential_upper_counts: ")
    p_arr = np.asarray(p, dtype=np.float64)
    if np.any(~np.isfinite(p_arr)) or np.any((p_arr < 0) | (p_arr > 1)):
        raise ValueError(f"sequential_upper_counts: expected probabilities p in [0, 1], got {p!r}")
    if method not in ("exact", "union"):
        raise ValueError(f"sequential_upper_counts: method must be 'exact' or 'union', got {method!r}")
    looks = schedule.looks
    flat = p_arr.reshape(-1)
    out = np.empty((flat.size, schedule.K), dtype=np.int64)
    cache: dict[float, np.ndarray] = {}
    for i, pv in enumerate(flat.tolist()):
        if pv not in cache:
            if pv >= 1.0:  # every draw counts: no bound at any look
                cache[pv] = np.asarray(looks, dtype=np.int64) + 1
            elif pv <= 0.0:  # no draw counts: the count stays 0 < 1
                cache[pv] = np.ones(schedule.K, dtype=np.int64)
            elif method == "exact":
                cache[pv] = _exact_upper_counts(looks, a * np.asarray(schedule.spent), pv)
            else:
                inc = schedule.increments(a)
                cache[pv] = np.array(
                    [int(binomial_upper_index(t, pv, float(aj))) for t, aj in zip(looks, inc)]
                )
        out[i] = cache[pv]
    return out.reshape(p_arr.shape + (schedule.K,))


def sequential_order_statistic_indices(
    schedule: LookSchedule,
    rho: np.ndarray | float | Sequence[float],
    a: float,
    p: float = 0.5,
    method: Method = "exact",
) -> tuple[np.ndarray, np.ndarray]:
    """Order statistics ``(k_lower, k_upper)``, each [K, R], bounding shifted percentiles at every look.

    With ``p+- = Phi(Phi^-1(p) +- rho)`` and ``z^(t)_(k)`` the k-th smallest of the first t draws
    of one coordinate (``h_q`` its level-q quantile, DESIGN 6.1):

        P(exists j: z^(t_j)_(k_upper[j, r]) < h_{p+}) <= a   and   P(exists j: z^(t_j)_(k_lower[j, r]) > h_{p-}) <= a

    for every radius r (each bound separately). ``k_upper[j] = u_j(p+)`` of
    :func:`sequential_upper_counts` (``z_(k) < h`` needs k draws strictly below h, each there with
    probability <= p+); ``k_lower[j] = t_j + 1 - u_j(1 - p-)`` (``z_(k) > h`` needs at least
    ``t - k + 1`` draws above h, each there with probability <= 1 - p-). ``k_lower = 0`` (-inf)
    and ``k_upper = t_j + 1`` (+inf) where no order statistic gives the bound at that look.
    """
    from certify.percentile import shifted_levels

    p = check_probability(p, "p", where="sequential_order_statistic_indices: ")
    rho_arr = np.atleast_1d(np.asarray(rho, dtype=np.float64))
    if np.any(~np.isfinite(rho_arr)) or np.any(rho_arr < 0):
        raise ValueError(f"sequential_order_statistic_indices: expected whitened radii rho >= 0, got {rho!r}")
    p_minus, p_plus = shifted_levels(rho_arr, p)
    k_u = sequential_upper_counts(schedule, p_plus, a, method).T  # [K, R]
    u_low = sequential_upper_counts(schedule, 1.0 - p_minus, a, method).T
    looks = np.asarray(schedule.looks, dtype=np.int64)[:, None]
    k_l = looks + 1 - u_low
    k_l = np.where(u_low > looks, 0, k_l)
    return k_l, k_u


# ---------------------------------------------------------------------------------------------
# bounded means

#: Largest bet of the betting confidence sequence (values in [0, 1]): a factor 1 + lam (x - m)
#: stays >= 1 - BETTING_TRUNCATION > 0, so the capital never hits 0 (Waudby-Smith and Ramdas use
#: 1/2 or 3/4).
BETTING_TRUNCATION = 0.5


def _bets(x: np.ndarray, a: float, t_opt: float | None) -> np.ndarray:
    """Predictable bets lam_i [N, t] from ``x_1..x_{i-1}`` (the predictable plug-in of Waudby-Smith
    and Ramdas): ``lam_i = min(c, sqrt(2 ln(1/a) / (v_{i-1} s_i)))`` with ``v`` the regularised
    running variance ``(1/4 + sum (x_k - mu_k)^2) / (i + 1)`` and ``s_i = i ln(1 + i)`` (anytime),
    or ``s_i = t_opt`` (tuned for a sample size planned in advance)."""
    N, t = x.shape
    i = np.arange(1, t + 1, dtype=np.float64)
    mu = (0.5 + np.cumsum(x, axis=1)) / (i + 1.0)  # mu_i after i values
    mu_prev = np.concatenate([np.full((N, 1), 0.5), mu[:, :-1]], axis=1)  # mu_{i-1}
    var = (0.25 + np.cumsum((x - mu_prev) ** 2, axis=1)) / (i + 1.0)  # v_i after i values
    var_prev = np.concatenate([np.full((N, 1), 0.25), var[:, :-1]], axis=1)
    scale = i * np.log1p(i) if t_opt is None else np.full(t, float(t_opt))
    lam = np.sqrt(2.0 * math.log(1.0 / a) / (var_prev * scale[None, :]))
    return np.minimum(lam, BETTING_TRUNCATION)


def _capital_root(x: np.ndarray, lam: np.ndarray, threshold: float, sign: float) -> np.ndarray:
    """Per row, the m in [0, 1] where ``log K(m) = sum log(1 + sign * lam (x - m))`` crosses
    ``threshold`` (K is monotone in m): the largest rejected m for sign=+1 (lower bound), the
    smallest rejected m for sign=-1 (upper bound); 0 (resp. 1) where nothing is rejected."""
    N = x.shape[0]

    def log_k(m: np.ndarray) -> np.ndarray:
        return np.log1p(sign * lam * (x - m[:, None])).sum(axis=1)

    if sign > 0:  # log K^+ decreases in m; rejected set [0, root]
        lo, hi = np.zeros(N), np.ones(N)
        none = log_k(lo) < threshold
    else:  # log K^- increases in m; rejected set [root, 1]
        lo, hi = np.zeros(N), np.ones(N)
        none = log_k(hi) < threshold
    for _ in range(60):  # bisection to ~1e-18
        mid = 0.5 * (lo + hi)
        rejected = log_k(mid) >= threshold
        if sign > 0:
            lo = np.where(rejected, mid, lo)
            hi = np.where(rejected, hi, mid)
        else:
            hi = np.where(rejected, mid, hi)
            lo = np.where(rejected, lo, mid)
    if sign > 0:  # lo is rejected (or 0): the largest rejected m, conservatively
        return np.where(none, 0.0, lo)
    return np.where(none, 1.0, hi)


def betting_bounds(x: np.ndarray, a: float, t_opt: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Betting confidence bounds ``(low, high)`` [N] on the means of N streams of values in [0, 1].

    ``x`` [N, t]: the first t values of each stream in the order drawn. Capital processes
    ``K+_s(m) = prod_{i<=s} (1 + lam_i (x_i - m))`` and ``K-_s(m) = prod (1 - lam_i (x_i - m))``
    with predictable bets ``0 <= lam_i <= BETTING_TRUNCATION < 1`` (chosen from ``x_1..x_{i-1}``,
    :func:`_bets`) are nonnegative martingales at the true mean mu, so by Ville's inequality
    ``P(exists s: K+_s(mu) >= 2 / a) <= a / 2`` and likewise for K-. ``low`` is the largest m
    with ``K+_t(m) >= 2 / a`` (0 if none), ``high`` the smallest with ``K-_t(m) >= 2 / a`` (1 if
    none): ``P(exists t: mu < low_t or mu > high_t) <= a``, for every t at once. The running
    maximum of ``low`` (minimum of ``high``) over the looks made is valid too (the caller keeps
    it). ``t_opt``: tune the bets for a planned sample size (None: the anytime choice).
    """
    a = check_probability(a, "a", where="betting_bounds: ")
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] < 1:
        raise ValueError(f"betting_bounds: expected values [N, t >= 1], got shape {x.shape}")
    if np.any(~np.isfinite(x)) or np.any((x < 0) | (x > 1)):
        raise ValueError("betting_bounds: expected values in [0, 1] (rescale to the clipping range first)")
    lam = _bets(x, a / 2.0, t_opt)
    threshold = math.log(2.0 / a)
    return _capital_root(x, lam, threshold, 1.0), _capital_root(x, lam, threshold, -1.0)


def union_mean_halfwidths(
    t: int,
    look: int,
    schedule: LookSchedule,
    range_: np.ndarray,
    a: float,
    var: np.ndarray | None = None,
) -> np.ndarray:
    """Half-widths at look ``look`` (index into the schedule, ``t = looks[look]`` draws) of the
    Hoeffding (``var=None``) or empirical-Bernstein (sample variance ``var``, ddof 1) bound at
    the look's share ``a_j`` of ``a``: by the union bound over looks,
    ``P(exists j: |mean_j - mu| > h_j) <= a``."""
    aj = float(schedule.increments(a)[look])
    if var is None:
        return np.asarray(hoeffding_halfwidth(t, range_, aj))
    return np.asarray(empirical_bernstein_halfwidth(t, var, range_, aj))


def union_clopper_pearson_lower(
    k: np.ndarray, t: int, look: int, schedule: LookSchedule, a: float
) -> np.ndarray:
    """One-sided Clopper-Pearson lower bounds on a proportion at the look's share ``a_j`` of ``a``:
    ``P(exists j: p < low_j) <= a`` by the union bound over the schedule's looks."""
    aj = float(schedule.increments(a)[look])
    return np.asarray(clopper_pearson(np.asarray(k), t, aj, "lower").low, dtype=np.float64)
