"""The smoothing variance as an uncertainty proxy (DESIGN.md section 7).

``u(x)`` = mean over future steps t of ``trace Cov[z_t]``, the covariance of the summaries
``z_i = S(f(x + eps_i))`` over the n smoothing draws (the smoothed predictor's variance, m^2).
It is evaluated as a proxy by its Spearman correlation with the prediction error, the AUROC of
telling attacked from clean inputs (with a confidence interval, and a verdict "better / worse /
no better than chance" from an exact or Monte Carlo permutation test of "no effect", or "too few
scenes" where no outcome could be significant: :func:`chance_test`), paired tests of clean against attacked versions of the same scenes
(Wilcoxon signed-rank), and the coverage of intervals built from the *pooled base samples*
(:func:`interval_coverage`; K-averaged summaries spread less by construction).
:func:`evaluate_proxy` runs all of these on the draws of clean and attacked scenes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy import stats
from torch import Tensor

__all__ = [
    "MIN_PROXY_DRAWS",
    "AurocResult",
    "IntervalCoverage",
    "PairedTest",
    "ProxyEvaluation",
    "auroc_attacked_vs_clean",
    "chance_test",
    "delong_interval",
    "evaluate_proxy",
    "gaussian_interval_coverage",
    "interval_coverage",
    "paired_wilcoxon",
    "spearman_with_error",
    "variance_proxy",
]

#: Fewest smoothing draws per scene for an evaluation of u (:func:`evaluate_proxy`).
MIN_PROXY_DRAWS = 100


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
    """AUROC of ``u`` for telling attacked (positive) from clean inputs, with a confidence interval.

    ``auroc = U / (n_clean n_attacked) = P(u_attacked > u_clean) + P(tie) / 2``, with U the
    Mann-Whitney statistic of the attacked sample (``statistic``). ``pvalue``: the two-sided
    Mann-Whitney test for independent samples, or for ``paired`` samples (the clean and attacked
    versions of the same scenes) the two-sided Wilcoxon signed-rank test of ``u_attacked - u_clean``
    (``test`` names which). ``[ci_low, ci_high]``: a ``level`` confidence interval for the AUROC,
    by ``ci_method`` ("delong": DeLong et al. 1988, normal approximation, clipped to [0, 1], for
    independent samples; "clustered delong": on group totals, for windows correlated within groups,
    :func:`certify.clustered.clustered_auroc`; "bootstrap": scipy's percentile bootstrap over scenes, pairs kept together
    when paired, seeded).
    """

    auroc: float
    statistic: float
    pvalue: float
    n_clean: int
    n_attacked: int
    ci_low: float = math.nan
    ci_high: float = math.nan
    level: float = 0.95
    ci_method: str = "delong"
    paired: bool = False
    test: str = "mannwhitneyu"
    chance_pvalue: float = math.nan
    chance_min_pvalue: float = math.nan

    @property
    def contains_chance(self) -> bool:
        """True where the interval contains 0.5 (or is undefined)."""
        return not (self.ci_low > 0.5 or self.ci_high < 0.5)

    @property
    def too_few(self) -> bool:
        """True where even the most extreme outcome's permutation p-value exceeds ``1 - level``:
        with this many scenes the test cannot tell u from chance, whatever the data."""
        return bool(self.chance_min_pvalue > 1 - self.level)

    @property
    def word(self) -> str:
        """ "better than chance", "worse than chance", "no better than chance" or "too few scenes":
        from the permutation test of no effect (:func:`chance_test`) at ``1 - level`` where it was
        run, else from the interval (contains 0.5 or not)."""
        if math.isnan(self.chance_pvalue):
            if self.contains_chance:
                return "no better than chance"
            return "better than chance" if self.ci_low > 0.5 else "worse than chance"
        if self.too_few:
            return "too few scenes"
        if self.chance_pvalue > 1 - self.level or self.auroc == 0.5:
            return "no better than chance"
        return "better than chance" if self.auroc > 0.5 else "worse than chance"

    @property
    def verdict(self) -> str:
        """One sentence on what the AUROC shows, stating the interval and the test."""
        test = (
            ""
            if math.isnan(self.chance_pvalue)
            else f"; permutation p = {self.chance_pvalue:.3g}, smallest possible {self.chance_min_pvalue:.3g}"
        )
        head = (
            f"AUROC {self.auroc:.2f} ({self.level:.0%} CI {self.ci_low:.2f} to {self.ci_high:.2f}, "
            f"{self.n_attacked} attacked vs {self.n_clean} clean{test})"
        )
        word = self.word
        if word == "too few scenes":
            return (
                f"{head}: too few scenes to tell the variance proxy from chance: even the most extreme "
                f"outcome would not be significant at {1 - self.level:.0%}."
            )
        if word == "no better than chance":
            return (
                f"{head}: the variance proxy is no better than chance at telling attacked from clean inputs."
            )
        if word == "better than chance":
            return f"{head}: the variance proxy is better than chance at telling attacked from clean inputs."
        return (
            f"{head}: worse than chance; u is lower on attacked inputs than on clean ones, so flagging "
            f"high u does not detect these attacks."
        )


def chance_test(
    u_clean: np.ndarray,
    u_attacked: np.ndarray,
    *,
    paired: bool,
    n_resamples: int = 9999,
    seed: int = 0,
) -> tuple[float, float]:
    """``(pvalue, min_pvalue)``: two-sided permutation test of "u does not tell attacked from clean".

    Statistic: the AUROC. Null: ``paired`` — within each scene the clean and attacked values are
    exchangeable (their labels are swapped independently per scene); otherwise the two samples are
    exchangeable (labels permuted). ``scipy.stats.permutation_test`` enumerates every relabelling
    where there are at most ``n_resamples`` of them (exact; ``2^B`` paired), else draws
    ``n_resamples`` seeded ones (a valid Monte Carlo p-value). Under no effect ``P(pvalue <= a) <= a``
    for every a, at any number of scenes. ``min_pvalue``: the smallest p-value the test can give at
    these sample sizes, ``2 / (number of relabellings)`` (untied data), so ``min_pvalue > a`` means
    that no outcome can be significant at a: 3 paired scenes give ``2 / 2^3 = 0.25``, 5 give 0.0625,
    6 are the fewest with a verdict at 5% (0.031); 3 vs 3 independent ones ``2 / 20 = 0.1``.
    """
    c, a = np.asarray(u_clean, dtype=np.float64), np.asarray(u_attacked, dtype=np.float64)
    # relabelling keeps the pooled values, so their midranks are fixed: the AUROC of a relabelling is
    # its attacked rank sum, (sum - n_a (n_a + 1) / 2) / (n_a n_c) (Mann-Whitney, ties counting 1/2)
    ranks = stats.rankdata(np.concatenate([c, a]))
    rc, ra = ranks[: c.size], ranks[c.size :]
    na, nc = a.size, c.size

    def statistic(_: np.ndarray, attacked: np.ndarray, axis: int = -1) -> np.ndarray:
        return (attacked.sum(axis=axis) - na * (na + 1) / 2) / (na * nc) - 0.5

    res = stats.permutation_test(
        (rc, ra),
        statistic,
        permutation_type="samples" if paired else "independent",
        vectorized=True,
        n_resamples=int(n_resamples),
        alternative="two-sided",
        rng=np.random.default_rng(seed),
    )
    total = 2**c.size if paired else math.comb(c.size + a.size, a.size)
    return float(res.pvalue), min(1.0, 2.0 / total)


def delong_interval(
    u_clean: np.ndarray, u_attacked: np.ndarray, level: float = 0.95
) -> tuple[float, float, float]:
    """``(auroc, ci_low, ci_high)`` by DeLong's variance (independent samples; midranks for ties).

    ``Var = s10 / n_attacked + s01 / n_clean`` with the structural components
    ``V10_i = P(u_attacked_i > u_clean) + tie / 2`` and ``V01_j`` likewise (DeLong, DeLong and
    Clarke-Pearson 1988); the interval ``auroc +- z_{(1 + level)/2} sqrt(Var)`` clipped to [0, 1].
    """
    c, a = np.asarray(u_clean, dtype=np.float64), np.asarray(u_attacked, dtype=np.float64)
    m, n = a.size, c.size
    r_all = stats.rankdata(np.concatenate([a, c]))
    v10 = (r_all[:m] - stats.rankdata(a)) / n  # per attacked value: share of clean values below
    v01 = 1.0 - (r_all[m:] - stats.rankdata(c)) / m  # per clean value: share of attacked values above
    auc = float(v10.mean())
    var = (v10.var(ddof=1) / m if m > 1 else 0.0) + (v01.var(ddof=1) / n if n > 1 else 0.0)
    z = stats.norm.ppf((1 + level) / 2)
    half = z * math.sqrt(max(var, 0.0))
    return auc, max(0.0, auc - half), min(1.0, auc + half)


def _auc_statistic(c: np.ndarray, a: np.ndarray, axis: int = -1) -> np.ndarray:
    return stats.mannwhitneyu(a, c, axis=axis).statistic / (a.shape[axis] * c.shape[axis])


def _auroc_samples(
    u_clean: np.ndarray | Tensor,
    u_attacked: np.ndarray | Tensor,
    paired: bool,
    groups: np.ndarray | Tensor | Sequence[int] | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The finite samples (pairs with a NaN dropped when ``paired``) and the pairs' groups (None
    where every pair is its own)."""
    c, a = _numpy(u_clean).reshape(-1), _numpy(u_attacked).reshape(-1)
    if not paired:
        if groups is not None:
            raise ValueError("auroc_attacked_vs_clean: groups apply to paired samples")
        return c[np.isfinite(c)], a[np.isfinite(a)], None
    if c.shape != a.shape:
        raise ValueError(
            f"auroc_attacked_vs_clean: paired samples need the same shape [B], got {c.shape} and {a.shape}"
        )
    keep = np.isfinite(c) & np.isfinite(a)
    g = None
    if groups is not None:
        g = (groups.detach().cpu().numpy() if isinstance(groups, Tensor) else np.asarray(groups)).reshape(-1)
        if g.shape != keep.shape:
            raise ValueError(f"auroc_attacked_vs_clean: expected {keep.size} group ids, got {g.size}")
        g = g[keep]
        if len(np.unique(g)) == g.size:
            g = None  # every pair its own group: the independent case
    return c[keep], a[keep], g


def auroc_attacked_vs_clean(
    u_clean: np.ndarray | Tensor,
    u_attacked: np.ndarray | Tensor,
    *,
    paired: bool = False,
    level: float = 0.95,
    ci_method: Literal["delong", "bootstrap"] | None = None,
    n_boot: int = 2000,
    seed: int = 0,
    n_permutations: int = 9999,
    groups: np.ndarray | Tensor | Sequence[int] | None = None,
) -> AurocResult:
    """AUROC of the proxy for attacked versus clean inputs (``scipy.stats.mannwhitneyu``), with a CI
    and the permutation test of no effect that the verdict rests on (:func:`chance_test`, exact up
    to ``n_permutations`` relabellings, seeded by ``seed``; :attr:`AurocResult.word`;
    ``n_permutations=0``: no test, the word then comes from the interval, which is anti-conservative
    at small counts: 19-20% false verdicts at 3 scenes under no effect).

    ``paired=True``: ``u_clean[i]`` and ``u_attacked[i]`` are the same scene (pairs with a NaN are
    dropped; the p-value is then the Wilcoxon signed-rank test's and the interval a bootstrap over
    scenes that keeps pairs together). Otherwise NaNs are dropped from each sample and the interval
    is DeLong's (``ci_method`` overrides: "bootstrap" resamples each sample independently).
    The bootstrap (``scipy.stats.bootstrap``, percentile, ``n_boot`` resamples) is seeded by ``seed``.
    ``groups`` [B] (paired only): the pairs' independent units (e.g. tracks: windows of one are
    correlated); where some share one, the interval is DeLong's on group totals
    (:func:`certify.clustered.clustered_auroc`, method ``"clustered delong"``) and the test swaps the
    labels of a whole group at once (:func:`certify.clustered.cluster_chance_test`).
    """
    if not 0 < level < 1:
        raise ValueError(f"auroc_attacked_vs_clean: expected level in (0, 1), got {level!r}")
    c, a, g = _auroc_samples(u_clean, u_attacked, paired, groups)
    if c.size == 0 or a.size == 0:
        raise ValueError(
            f"auroc_attacked_vs_clean: expected finite values in both samples, got {c.size} and {a.size}"
        )
    method: str = ci_method or ("bootstrap" if paired else "delong")
    if g is not None:
        method = "clustered delong"
    if method not in ("delong", "bootstrap", "clustered delong"):
        raise ValueError(
            f"auroc_attacked_vs_clean: ci_method must be 'delong' or 'bootstrap', got {ci_method!r}"
        )
    res = stats.mannwhitneyu(a, c, alternative="two-sided")
    auc = float(res.statistic) / (a.size * c.size)
    pvalue, test = float(res.pvalue), "mannwhitneyu"
    if paired:
        pvalue, test = _wilcoxon_p(a - c), "wilcoxon"
    if g is not None:
        from certify.clustered import cluster_chance_test, clustered_auroc

        _, lo, hi, _ = clustered_auroc(c, a, g, g, level)
    elif method == "delong":
        _, lo, hi = delong_interval(c, a, level)
    elif min(a.size, c.size) < 2 or np.all(np.concatenate([a, c]) == a[0]):
        lo = hi = auc  # nothing to resample
    else:
        boot = stats.bootstrap(
            (c, a),
            _auc_statistic,
            n_resamples=int(n_boot),
            paired=paired,
            vectorized=True,
            confidence_level=level,
            method="percentile",
            rng=np.random.default_rng(seed),
        )
        lo, hi = float(boot.confidence_interval.low), float(boot.confidence_interval.high)
    if n_permutations <= 0:
        chance_p, chance_min = math.nan, math.nan
    elif g is not None:
        chance_p, chance_min = cluster_chance_test(c, a, g, n_resamples=n_permutations, seed=seed)
    else:
        chance_p, chance_min = chance_test(c, a, paired=paired, n_resamples=n_permutations, seed=seed)
    return AurocResult(
        auc,
        float(res.statistic),
        pvalue,
        int(c.size),
        int(a.size),
        float(lo),
        float(hi),
        float(level),
        method,
        bool(paired),
        test,
        chance_p,
        chance_min,
    )


def _wilcoxon_p(diff: np.ndarray) -> float:
    if not np.any(diff != 0):
        return 1.0
    return float(stats.wilcoxon(diff).pvalue)


@dataclass(frozen=True)
class PairedTest:
    """Wilcoxon signed-rank test of ``attacked - clean`` over scenes (the two versions of a scene are paired).

    ``n``: pairs used (both finite); ``n_zero``: pairs with no difference (dropped by the test,
    ``zero_method="wilcox"``); ``median_difference``, ``mean_difference`` and its standard error
    ``se_difference = std / sqrt(n)``; ``statistic`` and ``pvalue`` from ``scipy.stats.wilcoxon``
    (``alternative`` as given; pvalue 1 when every difference is zero).
    """

    statistic: float
    pvalue: float
    n: int
    n_zero: int
    median_difference: float
    mean_difference: float
    se_difference: float
    alternative: str

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def paired_wilcoxon(
    clean: np.ndarray | Tensor,
    attacked: np.ndarray | Tensor,
    alternative: Literal["two-sided", "greater", "less"] = "two-sided",
    groups: np.ndarray | Tensor | Sequence[int] | None = None,
) -> PairedTest:
    """Paired test of a per-scene quantity (u, an error) on clean versus attacked versions of the scenes.

    ``clean`` and ``attacked`` [B] (NaN pairs dropped); ``alternative="greater"`` tests whether the
    attacked values tend to be larger. ``groups`` [B]: the pairs' independent units (tracks); the
    test then runs on one mean difference per group (``n`` groups), not on correlated windows.
    Raises ValueError on shape mismatch or fewer than 2 pairs (groups).
    """
    c, a = _numpy(clean).reshape(-1), _numpy(attacked).reshape(-1)
    if c.shape != a.shape:
        raise ValueError(
            f"paired_wilcoxon: expected clean and attacked of the same shape [B], got {c.shape} and {a.shape}"
        )
    keep = np.isfinite(c) & np.isfinite(a)
    if keep.sum() < 2:
        raise ValueError(f"paired_wilcoxon: expected at least 2 finite pairs, got {int(keep.sum())}")
    d = a[keep] - c[keep]
    if groups is not None:
        from certify.clustered import group_means

        g = (groups.detach().cpu().numpy() if isinstance(groups, Tensor) else np.asarray(groups)).reshape(-1)
        if g.shape != keep.shape:
            raise ValueError(f"paired_wilcoxon: expected {keep.size} group ids, got {g.size}")
        d = group_means(d, g[keep])
        if d.size < 2:
            raise ValueError(f"paired_wilcoxon: expected at least 2 groups, got {d.size}")
    if np.any(d != 0):
        res = stats.wilcoxon(d, alternative=alternative)
        stat, p = float(res.statistic), float(res.pvalue)
    else:
        stat, p = 0.0, 1.0
    return PairedTest(
        stat,
        p,
        int(d.size),
        int((d == 0).sum()),
        float(np.median(d)),
        float(d.mean()),
        float(d.std(ddof=1) / math.sqrt(d.size)),
        alternative,
    )


@dataclass(frozen=True)
class IntervalCoverage:
    """Coverage of per-coordinate intervals built from the draws.

    ``coverage[l]``: share of observed (scene, step, coordinate) values of the truth inside the
    interval at ``levels[l]``; ``per_scene [B, L]`` likewise per scene (NaN without observed steps);
    ``count``: the number of observed values. ``se [L]``: standard error of the scene mean of
    ``per_scene`` (values within a scene are correlated, scenes are not); ``method``: "gaussian"
    (``mean +- Phi^-1((1 + level) / 2) std``) or "quantile" (the central empirical interval);
    ``samples``: draws per scene the intervals were built from; ``source``: "pool" (n * K base
    samples), "mean" (K-averaged summaries) or "summaries" (given [B, n, T, 2]).
    """

    levels: np.ndarray
    coverage: np.ndarray
    per_scene: np.ndarray
    count: int
    se: np.ndarray = field(default_factory=lambda: np.zeros(0))
    method: str = "gaussian"
    samples: int = 0
    source: str = ""


def _coverage(
    inside: np.ndarray, observed: np.ndarray, lv: np.ndarray, method: str, samples: int, source: str
) -> IntervalCoverage:
    """inside [L, B, T, 2], observed [B, T, 2] -> IntervalCoverage."""
    inside = inside & observed[None]
    count_b = observed.sum(axis=(1, 2))  # [B]
    with np.errstate(invalid="ignore", divide="ignore"):
        per_scene = (inside.sum(axis=(2, 3)) / count_b[None]).T  # [B, L]
    per_scene = np.where(count_b[:, None] > 0, per_scene, np.nan)
    total = int(observed.sum())
    coverage = inside.sum(axis=(1, 2, 3)) / max(total, 1) if total else np.full(lv.shape, np.nan)
    ok = per_scene[np.isfinite(per_scene[:, 0])]
    se = ok.std(axis=0, ddof=1) / math.sqrt(ok.shape[0]) if ok.shape[0] > 1 else np.full(lv.shape, np.nan)
    return IntervalCoverage(
        lv, np.asarray(coverage, dtype=np.float64), per_scene, total, se, method, samples, source
    )


def _levels(levels: Sequence[float], where: str) -> np.ndarray:
    lv = np.asarray(levels, dtype=np.float64).reshape(-1)
    if lv.size == 0 or np.any((lv <= 0) | (lv >= 1)):
        raise ValueError(f"{where}: expected levels in (0, 1), got {list(levels)}")
    return lv


def interval_coverage(
    draws: np.ndarray | Tensor,
    truth: np.ndarray | Tensor,
    levels: Sequence[float] = (0.5, 0.9, 0.95),
    method: Literal["quantile", "gaussian"] = "quantile",
) -> IntervalCoverage:
    """Coverage of intervals from the *pooled base samples*: ``draws`` [B, n, K, T, 2] are the raw
    base-model outputs on n noisy inputs (``SmoothedPredictor.draws``); all n * K samples of a scene
    are pooled, and per step and coordinate the interval is the central empirical ``level``
    interval (``method="quantile"``, ``numpy.quantile`` at ``(1 -+ level) / 2``) or the Gaussian one.
    ``truth`` [B, T, 2] (NaN = missing, left out). A calibrated predictive distribution covers about
    ``level``. K-averaged summaries [B, n, T, 2] are refused: their spread is smaller by construction
    (pass one-sample draws as [B, n, 1, T, 2]).
    """
    z = _numpy(draws)
    if z.ndim != 5:
        raise ValueError(
            f"interval_coverage: expected raw base draws [B, n, K, T, 2], got shape {z.shape}; K-averaged "
            f"summaries spread less than the predictive distribution (one-sample draws: [B, n, 1, T, 2])"
        )
    zz = _summaries(z, "pool", "interval_coverage")  # [B, n*K, T, 2]
    y = _numpy(truth)
    if y.shape != (zz.shape[0],) + zz.shape[2:]:
        raise ValueError(
            f"interval_coverage: expected truth [B={zz.shape[0]}, T={zz.shape[2]}, 2], got {y.shape}"
        )
    lv = _levels(levels, "interval_coverage")
    if method == "quantile":
        lo = np.quantile(zz, (1 - lv) / 2, axis=1)  # [L, B, T, 2]
        hi = np.quantile(zz, (1 + lv) / 2, axis=1)
        with np.errstate(invalid="ignore"):
            inside = (y[None] >= lo) & (y[None] <= hi)
    elif method == "gaussian":
        mean, std = zz.mean(axis=1), zz.std(axis=1, ddof=1)
        half = stats.norm.ppf((1 + lv) / 2)[:, None, None, None] * std[None]
        with np.errstate(invalid="ignore"):
            inside = np.abs(y - mean)[None] <= half
    else:
        raise ValueError(f"interval_coverage: method must be 'quantile' or 'gaussian', got {method!r}")
    return _coverage(inside, np.isfinite(y), lv, method, zz.shape[1], "pool")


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
    With ``summary="mean"`` the spread is that of K-averaged summaries, smaller than the
    predictive distribution's by construction; :func:`interval_coverage` pools the base samples.
    """
    zz = _summaries(z, summary, "gaussian_interval_coverage")
    y = _numpy(truth)
    if y.shape != (zz.shape[0],) + zz.shape[2:]:
        raise ValueError(
            f"gaussian_interval_coverage: expected truth [B={zz.shape[0]}, T={zz.shape[2]}, 2], got {y.shape}"
        )
    lv = _levels(levels, "gaussian_interval_coverage")
    mean, std = zz.mean(axis=1), zz.std(axis=1, ddof=1)  # [B, T, 2]
    half = stats.norm.ppf((1 + lv) / 2)[:, None, None, None] * std[None]  # [L, B, T, 2]
    with np.errstate(invalid="ignore"):
        inside = np.abs(y - mean)[None] <= half  # [L, B, T, 2]
    source = summary if _numpy(z).ndim == 5 else "summaries"
    return _coverage(inside, np.isfinite(y), lv, "gaussian", zz.shape[1], source)


# ------------------------------------------------------------------------------- the evaluation
@dataclass
class ProxyEvaluation:
    """The variance proxy evaluated on clean and attacked versions of the same B scenes.

    ``u_clean``, ``u_attacked`` [B] (m^2); ``spearman_clean`` / ``spearman_attacked``: scipy results
    of u against the error; ``auroc``: paired AUROC with a bootstrap CI (:class:`AurocResult`);
    ``u_test``, ``error_test``: paired Wilcoxon tests of attacked against clean (u, error);
    ``coverage_clean`` / ``coverage_attacked``: pooled-sample interval coverage (:func:`interval_coverage`).
    """

    u_clean: np.ndarray
    u_attacked: np.ndarray
    spearman_clean: Any
    spearman_attacked: Any
    auroc: AurocResult
    u_test: PairedTest
    error_test: PairedTest
    coverage_clean: IntervalCoverage
    coverage_attacked: IntervalCoverage
    n_draws: int

    def findings(self) -> list[str]:
        """Plain sentences on what the numbers show, each stating the numbers it rests on."""
        out = [self.auroc.verdict]
        t = self.u_test
        direction = (
            "higher" if t.median_difference > 0 else "lower" if t.median_difference < 0 else "unchanged"
        )
        out.append(
            f"Paired over {t.n} scenes, u is {direction} on attacked inputs (median difference "
            f"{t.median_difference:.3g} m^2, Wilcoxon p = {t.pvalue:.3g})."
        )
        for name, res in (("clean", self.spearman_clean), ("attacked", self.spearman_attacked)):
            out.append(
                f"Spearman correlation of u with the error on {name} inputs: {res.statistic:.2f} "
                f"(p = {res.pvalue:.3g})."
            )
        for name, cov in (("clean", self.coverage_clean), ("attacked", self.coverage_attacked)):
            parts = ", ".join(
                f"{lv:.0%} intervals cover {c:.1%} (s.e. {s:.1%})"
                for lv, c, s in zip(cov.levels, cov.coverage, cov.se)
            )
            out.append(
                f"Intervals from the {cov.samples} pooled base samples per scene, {name} inputs: {parts}."
            )
        return out

    def to_dict(self) -> dict[str, Any]:
        a = self.auroc
        return {
            "n_scenes": int(self.u_clean.size),
            "n_draws": self.n_draws,
            "auroc": {
                "auroc": a.auroc,
                "ci": [a.ci_low, a.ci_high],
                "level": a.level,
                "ci_method": a.ci_method,
                "pvalue": a.pvalue,
                "test": a.test,
                "chance_pvalue": a.chance_pvalue,
                "chance_min_pvalue": a.chance_min_pvalue,
                "word": a.word,
                "verdict": a.verdict,
            },
            "u_test": self.u_test.to_dict(),
            "error_test": self.error_test.to_dict(),
            "spearman_clean": [float(self.spearman_clean.statistic), float(self.spearman_clean.pvalue)],
            "spearman_attacked": [
                float(self.spearman_attacked.statistic),
                float(self.spearman_attacked.pvalue),
            ],
            "coverage_clean": dict(
                zip([f"{lv:g}" for lv in self.coverage_clean.levels], self.coverage_clean.coverage.tolist())
            ),
            "coverage_attacked": dict(
                zip(
                    [f"{lv:g}" for lv in self.coverage_attacked.levels],
                    self.coverage_attacked.coverage.tolist(),
                )
            ),
            "findings": self.findings(),
        }


def evaluate_proxy(
    draws_clean: np.ndarray | Tensor,
    draws_attacked: np.ndarray | Tensor,
    truth: np.ndarray | Tensor,
    error_clean: np.ndarray | Tensor,
    error_attacked: np.ndarray | Tensor,
    *,
    truth_attacked: np.ndarray | Tensor | None = None,
    levels: Sequence[float] = (0.5, 0.9, 0.95),
    level: float = 0.95,
    seed: int = 0,
    n_boot: int = 2000,
    min_draws: int = MIN_PROXY_DRAWS,
    groups: np.ndarray | Tensor | Sequence[int] | None = None,
) -> ProxyEvaluation:
    """Evaluate u honestly on the raw draws [B, n, K, T, 2] of the clean and attacked versions of B scenes.

    u from the K-averaged summaries (DESIGN 7); ``groups`` [B]: the scenes' independent units (tracks):
    the AUROC interval and test and the paired tests then count groups, not correlated windows;
    the AUROC paired (bootstrap CI over scenes, seeded);
    Wilcoxon signed-rank tests of u and of the error (``error_clean`` / ``error_attacked`` [B], e.g.
    ADE) attacked against clean; interval coverage from the pooled base samples against ``truth``
    [B, T, 2] (``truth_attacked``: the attacked scenes' future when the attack moved it).
    Raises ValueError when fewer than ``min_draws`` draws per scene are given.
    """
    dc, da = _numpy(draws_clean), _numpy(draws_attacked)
    for name, d in (("draws_clean", dc), ("draws_attacked", da)):
        if d.ndim != 5:
            raise ValueError(
                f"evaluate_proxy: expected {name} as raw draws [B, n, K, T, 2], got shape {d.shape}"
            )
        if d.shape[1] < min_draws:
            raise ValueError(
                f"evaluate_proxy: {name} has n={d.shape[1]} draws per scene; at least "
                f"{min_draws} are needed for u"
            )
    if dc.shape[0] != da.shape[0]:
        raise ValueError(
            f"evaluate_proxy: expected the same B scenes clean and attacked, got {dc.shape[0]} "
            f"and {da.shape[0]}"
        )
    u_c, u_a = variance_proxy(dc), variance_proxy(da)
    return ProxyEvaluation(
        u_clean=u_c,
        u_attacked=u_a,
        spearman_clean=spearman_with_error(u_c, error_clean),
        spearman_attacked=spearman_with_error(u_a, error_attacked),
        auroc=auroc_attacked_vs_clean(
            u_c, u_a, paired=True, level=level, n_boot=n_boot, seed=seed, groups=groups
        ),
        u_test=paired_wilcoxon(u_c, u_a, groups=groups),
        error_test=paired_wilcoxon(error_clean, error_attacked, groups=groups),
        coverage_clean=interval_coverage(dc, truth, levels),
        coverage_attacked=interval_coverage(da, truth if truth_attacked is None else truth_attacked, levels),
        n_draws=int(dc.shape[1]),
    )
