"""Statistics over windows that are not independent (issue 20 item 2).

Windows cut from one track 0.1 s apart share almost all their positions: 24 windows of 4 tracks
are about 4 observations, not 24. Every standard error, paired test and interval here treats a
*group* (a track, or the table's group: a recording, a subject) as the independent unit, and says
how many groups a number rests on. With one window per group every function reduces to its
independent-sample form.

* :func:`cluster_mean` — a mean over windows with its cluster-robust standard error
  (Liang and Zeger 1986; the CR1 small-sample factor ``G / (G - 1)``):
  ``se^2 = G / (G - 1) * sum_g (sum_{i in g} (x_i - mean))^2 / n^2``; for singletons it is
  ``std(ddof=1) / sqrt(n)``. Paired differences (clean against attacked versions of the same
  windows) go through it as they are: :func:`paired_difference`.
* :func:`stated_level_se` — the standard error of a coverage share at a stated level ``L`` when
  windows of one group may be correlated: ``sqrt(L (1 - L) sum_g n_g^2) / n``, the binomial one
  with ``n`` replaced by the effective number ``n^2 / sum_g n_g^2`` (exact when every group's
  windows are all covered or all missed, an upper bound for any non-negative correlation within
  groups; ``sqrt(L (1 - L) / n)`` for singletons).
* :func:`cluster_bootstrap_se` — the spread of a statistic over groups resampled with replacement
  (the reference the tests compare with).
* :func:`clustered_auroc` — the AUROC of telling attacked from clean values with DeLong's
  variance computed on group totals of the structural components (Obuchowski 1997) and a t
  quantile on G - 1 degrees of freedom, so that correlated windows do not shrink the interval.
* :func:`cluster_chance_test` — the permutation test of "no effect" on paired windows that swaps
  the labels of a whole group at once; :func:`group_means` for tests on one value per group.
* :func:`spread_over_groups` — indices of ``k`` windows taken round-robin over the groups (in a
  seeded order), so that an audit of ``k`` windows spans as many groups as it can.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats
from torch import Tensor

__all__ = [
    "ClusterMean",
    "cluster_bootstrap_se",
    "cluster_chance_test",
    "cluster_mean",
    "clustered_auroc",
    "group_count",
    "group_means",
    "paired_difference",
    "spread_over_groups",
    "stated_level_se",
]


def _array(x: np.ndarray | Tensor | Sequence[float]) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64).reshape(-1)


def _codes(groups: np.ndarray | Tensor | Sequence[int] | None, n: int, where: str) -> np.ndarray:
    """Group codes 0..G-1 [n]; None: every window its own group."""
    if groups is None:
        return np.arange(n)
    g = groups.detach().cpu().numpy() if isinstance(groups, Tensor) else np.asarray(groups)
    g = g.reshape(-1)
    if len(g) != n:
        raise ValueError(f"{where}: expected {n} group ids (one per value), got {len(g)}")
    return np.unique(g, return_inverse=True)[1].reshape(-1)


def _ids(groups: np.ndarray | Tensor | Sequence[int], n: int, where: str) -> np.ndarray:
    g = groups.detach().cpu().numpy() if isinstance(groups, Tensor) else np.asarray(groups)
    g = g.reshape(-1)
    if len(g) != n:
        raise ValueError(f"{where}: expected {n} group ids (one per value), got {len(g)}")
    return g


def group_count(groups: np.ndarray | Tensor | Sequence[int] | None, n: int | None = None) -> int:
    """Number of distinct groups (``n`` when ``groups`` is None)."""
    if groups is None:
        if n is None:
            raise ValueError("group_count: give groups or n")
        return int(n)
    g = groups.detach().cpu().numpy() if isinstance(groups, Tensor) else np.asarray(groups)
    return int(len(np.unique(g)))


@dataclass(frozen=True)
class ClusterMean:
    """A mean over ``n`` windows from ``groups`` independent groups and its cluster-robust standard
    error (NaN with fewer than 2 groups)."""

    mean: float
    se: float
    n: int
    groups: int

    def interval(self, level: float = 0.95) -> tuple[float, float]:
        """``mean +- t_{G-1, (1 + level) / 2} se`` (Student's t on G - 1 degrees of freedom)."""
        if not math.isfinite(self.se) or self.groups < 2:
            return (math.nan, math.nan)
        q = float(stats.t.ppf((1 + level) / 2, self.groups - 1))
        return (self.mean - q * self.se, self.mean + q * self.se)


def cluster_mean(
    values: np.ndarray | Tensor | Sequence[float], groups: np.ndarray | Tensor | Sequence[int] | None = None
) -> ClusterMean:
    """Mean of the finite ``values`` [n] and its CR1 cluster-robust standard error over ``groups`` [n]
    (None: independent windows, ``std(ddof=1) / sqrt(n)``)."""
    x = _array(values)
    g = _codes(groups, len(x), "cluster_mean")
    keep = np.isfinite(x)
    x, g = x[keep], g[keep]
    n = len(x)
    if n == 0:
        return ClusterMean(math.nan, math.nan, 0, 0)
    g = np.unique(g, return_inverse=True)[1].reshape(-1)
    G = int(g.max()) + 1
    mean = float(x.mean())
    if G < 2:
        return ClusterMean(mean, math.nan, n, G)
    totals = np.bincount(g, weights=x - mean, minlength=G)
    se = math.sqrt(G / (G - 1) * float((totals**2).sum())) / n
    return ClusterMean(mean, se, n, G)


def paired_difference(
    a: np.ndarray | Tensor | Sequence[float],
    b: np.ndarray | Tensor | Sequence[float],
    groups: np.ndarray | Tensor | Sequence[int] | None = None,
) -> ClusterMean:
    """The mean paired difference ``a - b`` (one pair per window) with its cluster-robust standard
    error over ``groups``."""
    x, y = _array(a), _array(b)
    if x.shape != y.shape:
        raise ValueError(f"paired_difference: expected pairs of equal length, got {len(x)} and {len(y)}")
    return cluster_mean(x - y, groups)


def stated_level_se(
    level: float, groups: np.ndarray | Tensor | Sequence[int] | None, n: int | None = None
) -> float:
    """Standard error of a coverage share of windows at the stated ``level`` (see the module doc):
    ``sqrt(level (1 - level) sum_g n_g^2) / n``; NaN without windows."""
    if not 0.0 <= level <= 1.0:
        raise ValueError(f"stated_level_se: expected a level in [0, 1], got {level!r}")
    if groups is None:
        if n is None:
            raise ValueError("stated_level_se: give groups or n")
        sizes = np.ones(int(n))
    else:
        g = groups.detach().cpu().numpy() if isinstance(groups, Tensor) else np.asarray(groups)
        sizes = np.unique(g.reshape(-1), return_counts=True)[1].astype(np.float64)
    total = float(sizes.sum())
    if total == 0:
        return math.nan
    return math.sqrt(level * (1.0 - level) * float((sizes**2).sum())) / total


def cluster_bootstrap_se(
    values: np.ndarray | Tensor | Sequence[float],
    groups: np.ndarray | Tensor | Sequence[int] | None = None,
    statistic: Callable[[np.ndarray], float] = np.mean,
    draws: int = 2000,
    seed: int = 0,
) -> float:
    """Standard deviation of ``statistic`` over ``draws`` resamples of whole groups (with
    replacement, as many groups as there are), seeded; NaN with fewer than 2 groups."""
    x = _array(values)
    g = _codes(groups, len(x), "cluster_bootstrap_se")
    keep = np.isfinite(x)
    x, g = x[keep], np.unique(g[keep], return_inverse=True)[1].reshape(-1)
    G = int(g.max()) + 1 if len(g) else 0
    if G < 2:
        return math.nan
    order = np.argsort(g, kind="stable")
    bounds = np.searchsorted(g[order], np.arange(G + 1))
    members = [order[bounds[j] : bounds[j + 1]] for j in range(G)]
    rng = np.random.default_rng(seed)
    out = np.empty(draws)
    for d in range(draws):
        pick = rng.integers(0, G, G)
        out[d] = statistic(x[np.concatenate([members[j] for j in pick])])
    return float(out.std(ddof=1))


def clustered_auroc(
    clean: np.ndarray | Tensor | Sequence[float],
    attacked: np.ndarray | Tensor | Sequence[float],
    groups_clean: np.ndarray | Tensor | Sequence[int] | None = None,
    groups_attacked: np.ndarray | Tensor | Sequence[int] | None = None,
    level: float = 0.95,
) -> tuple[float, float, float, int]:
    """``(auroc, ci_low, ci_high, groups)``: P(attacked value > clean value) (ties count half) with
    DeLong's interval computed on group totals (Obuchowski 1997): the structural components
    ``V10`` (per attacked value: share of clean values below) and ``V01`` (per clean value: share of
    attacked values above) are summed within each group of the union of groups, and
    ``Var = G / ((G - 1) m^2) sum_g (S10_g - n10_g A)^2 + G / ((G - 1) n^2) sum_g (S01_g - n01_g A)^2
    + 2 G / ((G - 1) m n) sum_g (S10_g - n10_g A)(S01_g - n01_g A)`` (G groups, m attacked and n
    clean values); the interval ``auroc +- t_{G-1} sqrt(Var)`` (Student's t on G - 1 degrees of
    freedom: with 10 groups per side a normal quantile covered 92 % at 95 %) is clipped to [0, 1]. With every value its
    own group this is DeLong's up to the small-sample factor (G / (G - 1) for m / (m - 1), n / (n - 1))."""
    c, a = _array(clean), _array(attacked)
    m, n = a.size, c.size
    if m == 0 or n == 0:
        return (math.nan, math.nan, math.nan, 0)
    if (groups_clean is None) != (groups_attacked is None):
        raise ValueError(
            "clustered_auroc: give the groups of both the clean and the attacked values, or neither"
        )
    if groups_clean is None or groups_attacked is None:
        ga, gc = np.arange(m), np.arange(n) + m
    else:  # one set of codes: a window's clean and attacked versions are one group
        raw = np.concatenate(
            [_ids(groups_attacked, m, "clustered_auroc"), _ids(groups_clean, n, "clustered_auroc")]
        )
        codes = np.unique(raw, return_inverse=True)[1].reshape(-1)
        ga, gc = codes[:m], codes[m:]
    r_all = stats.rankdata(np.concatenate([a, c]))
    v10 = (r_all[:m] - stats.rankdata(a)) / n
    v01 = 1.0 - (r_all[m:] - stats.rankdata(c)) / m
    auc = float(v10.mean())
    G = int(max(ga.max(), gc.max())) + 1
    s10 = np.bincount(ga, weights=v10 - auc, minlength=G)
    s01 = np.bincount(gc, weights=v01 - auc, minlength=G)
    used = (np.bincount(ga, minlength=G) + np.bincount(gc, minlength=G)) > 0
    groups = int(used.sum())
    if groups < 2:
        return (auc, math.nan, math.nan, groups)
    f = groups / (groups - 1)
    var = f * (
        float((s10**2).sum()) / m**2 + float((s01**2).sum()) / n**2 + 2 * float((s10 * s01).sum()) / (m * n)
    )
    half = float(stats.t.ppf((1 + level) / 2, groups - 1)) * math.sqrt(max(var, 0.0))
    return (auc, max(0.0, auc - half), min(1.0, auc + half), groups)


def _as_codes(x: np.ndarray | Tensor | Sequence[int]) -> np.ndarray:
    g = x.detach().cpu().numpy() if isinstance(x, Tensor) else np.asarray(x)
    return np.unique(g.reshape(-1), return_inverse=True)[1].reshape(-1)


def _round_robin(codes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Each window's round [n] when the units ``codes`` (in a random order) give one window per round
    (each unit's windows in a random order)."""
    n = len(codes)
    within = rng.permutation(n)
    order = np.lexsort((within, codes))
    start = np.searchsorted(codes[order], np.arange(int(codes.max()) + 1 if n else 0))
    position = np.empty(n, np.int64)
    position[order] = np.arange(n) - start[codes[order]]
    return position


def spread_over_groups(
    groups: np.ndarray | Tensor | Sequence[int] | None,
    k: int,
    seed: int = 0,
    n: int | None = None,
    within: np.ndarray | Tensor | Sequence[int] | None = None,
) -> np.ndarray:
    """Indices (sorted) of ``k`` windows spread over the groups: the groups in a seeded random order,
    one window of each group per round until ``k`` are taken or none is left; inside a group the
    windows are taken round-robin over the ``within`` units (e.g. the tracks of a recording), so
    that they spread over those too. None: the first ``k`` of ``n`` windows."""
    if groups is None:
        if n is None:
            raise ValueError("spread_over_groups: give groups or n")
        return np.arange(min(int(k), int(n)))
    codes = _as_codes(groups)
    if len(codes) == 0:
        return np.zeros(0, np.int64)
    rng = np.random.default_rng(seed)
    rank_of_group = rng.permutation(int(codes.max()) + 1)
    if within is None:
        position = _round_robin(codes, rng)
    else:  # inside each group: round-robin over its units, each unit's windows in a random order
        unit = _as_codes(within)
        if len(unit) != len(codes):
            raise ValueError(f"spread_over_groups: expected {len(codes)} unit ids, got {len(unit)}")
        unit_round = _round_robin(unit, rng)  # the window's place inside its unit
        unit_rank = rng.permutation(int(unit.max()) + 1)[unit]
        order = np.lexsort((unit_rank, unit_round, codes))  # per group: round over its units
        start = np.searchsorted(codes[order], np.arange(int(codes.max()) + 1))
        position = np.empty(len(codes), np.int64)
        position[order] = np.arange(len(codes)) - start[codes[order]]
    take = np.lexsort((rank_of_group[codes], position))[: int(k)]  # round by round, groups in order
    return np.sort(take)


def group_means(
    values: np.ndarray | Tensor | Sequence[float], groups: np.ndarray | Tensor | Sequence[int]
) -> np.ndarray:
    """[G] the mean of the finite ``values`` of each group (groups without one left out)."""
    x = _array(values)
    g = _codes(groups, len(x), "group_means")
    keep = np.isfinite(x)
    x, g = x[keep], g[keep]
    sums = np.bincount(g, weights=x, minlength=int(g.max()) + 1 if len(g) else 0)
    counts = np.bincount(g, minlength=len(sums))
    return sums[counts > 0] / counts[counts > 0]


def cluster_chance_test(
    clean: np.ndarray | Tensor | Sequence[float],
    attacked: np.ndarray | Tensor | Sequence[float],
    groups: np.ndarray | Tensor | Sequence[int],
    n_resamples: int = 9999,
    seed: int = 0,
) -> tuple[float, float]:
    """``(pvalue, min_pvalue)``: two-sided permutation test of "u does not tell attacked from clean"
    on paired windows (``clean[i]``, ``attacked[i]`` the same window) that are correlated within
    ``groups``: under the null the labels of a group's pairs are swapped together (all of them or
    none), the statistic is the AUROC (pooled midranks fixed). Every one of the ``2^G`` relabellings
    is enumerated where there are at most ``n_resamples``, else ``n_resamples`` seeded ones are drawn
    (Monte Carlo, counting the observed one). ``min_pvalue = 2 / 2^G``: with G <= 5 groups no
    outcome is significant at 5 %."""
    c, a = _array(clean), _array(attacked)
    g = _codes(groups, len(c), "cluster_chance_test")
    if len(a) != len(c):
        raise ValueError(
            f"cluster_chance_test: expected pairs, got {len(c)} clean and {len(a)} attacked values"
        )
    keep = np.isfinite(c) & np.isfinite(a)
    c, a, g = c[keep], a[keep], np.unique(g[keep], return_inverse=True)[1].reshape(-1)
    n = len(c)
    if n == 0:
        return (math.nan, math.nan)
    G = int(g.max()) + 1
    ranks = stats.rankdata(np.concatenate([c, a]))
    rc = np.bincount(g, weights=ranks[:n], minlength=G)  # per group: rank sums of its clean values
    ra = np.bincount(g, weights=ranks[n:], minlength=G)

    def centred(flip: np.ndarray) -> np.ndarray:  # flip [m, G] bool -> |AUROC - 1/2| [m]
        attacked_sum = np.where(flip, rc, ra).sum(axis=1)
        return np.abs((attacked_sum - n * (n + 1) / 2) / (n * n) - 0.5)

    observed = centred(np.zeros((1, G), bool))[0]
    total = 2**G
    if total <= n_resamples:
        flips = ((np.arange(total)[:, None] >> np.arange(G)) & 1).astype(bool)
        p = float((centred(flips) >= observed - 1e-12).mean())
    else:
        rng = np.random.default_rng(seed)
        flips = rng.integers(0, 2, (int(n_resamples), G)).astype(bool)
        p = float(((centred(flips) >= observed - 1e-12).sum() + 1) / (n_resamples + 1))
    return min(1.0, p), min(1.0, 2.0 / total)
