"""Statistics helpers: Clopper-Pearson, Hoeffding, empirical Bernstein, DKW, order-statistic indices.

Exact coverage is computed from binomial probabilities where possible; Monte Carlo coverage
checks count failures over vectorised repetitions and compare with the level + 3 standard errors.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import failure_limit
from scipy import stats
from statsmodels.stats.proportion import proportion_confint

from certify.bounds import (
    binomial_lower_index,
    binomial_upper_index,
    clopper_pearson,
    dkw_epsilon,
    empirical_bernstein_halfwidth,
    hoeffding_halfwidth,
)

# ------------------------------------------------------------------ Clopper-Pearson


def test_clopper_pearson_matches_statsmodels_two_and_one_sided() -> None:
    n = np.array([1, 5, 17, 100, 1000])
    for nn in n:
        k = np.arange(nn + 1)
        lo, hi = clopper_pearson(k, nn, 0.05, "two-sided")
        sm_lo, sm_hi = proportion_confint(k, nn, alpha=0.05, method="beta")
        np.testing.assert_allclose(lo, sm_lo, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(hi, sm_hi, rtol=1e-10, atol=1e-14)
        # one-sided at level a is the two-sided interval at 2a
        lo1, one = clopper_pearson(k, nn, 0.05, "lower")
        sm_lo2, sm_hi2 = proportion_confint(k, nn, alpha=0.10, method="beta")
        np.testing.assert_allclose(lo1, sm_lo2, rtol=1e-10, atol=1e-14)
        assert np.all(one == 1.0)
        zero, hi1 = clopper_pearson(k, nn, 0.05, "upper")
        np.testing.assert_allclose(hi1, sm_hi2, rtol=1e-10, atol=1e-14)
        assert np.all(zero == 0.0)


def test_clopper_pearson_edges_are_exact() -> None:
    for n in (1, 3, 50, 10_000):
        for alpha in (0.001, 0.05, 0.3, 0.7):
            assert clopper_pearson(0, n, alpha, "lower").low == 0.0
            assert clopper_pearson(n, n, alpha, "upper").high == 1.0
            assert clopper_pearson(n, n, alpha, "lower").low == pytest.approx(alpha ** (1 / n), rel=1e-12)
            assert clopper_pearson(0, n, alpha, "upper").high == pytest.approx(
                1 - alpha ** (1 / n), rel=1e-12
            )
    # vectorised over k and n (broadcast), scalars give floats
    ci = clopper_pearson(np.array([[0, 1], [2, 3]]), np.array([3, 4]), 0.1, "lower")
    assert ci.low.shape == (2, 2) and isinstance(clopper_pearson(1, 4, 0.1).low, float)


@pytest.mark.parametrize("side", ["lower", "upper"])
def test_clopper_pearson_exact_coverage(side: str) -> None:
    """P(bound on the wrong side of p) computed exactly over a grid of p: <= alpha, and close to it."""
    alpha = 0.1
    p = np.linspace(0.001, 0.999, 999)
    worst = 0.0
    for n in (1, 2, 7, 30, 120):
        k = np.arange(n + 1)
        ci = clopper_pearson(k, n, alpha, side)
        wrong = (ci.low[:, None] > p[None]) if side == "lower" else (ci.high[:, None] < p[None])  # [k, p]
        fail = (stats.binom.pmf(k[:, None], n, p[None]) * wrong).sum(axis=0)
        assert fail.max() <= alpha + 1e-12
        worst = max(worst, float(fail.max()))
    assert worst > 0.8 * alpha  # exact, not needlessly conservative


@pytest.mark.parametrize("alpha", [0.0, 1.0, -0.1, 1.5, float("nan"), "x"])
def test_clopper_pearson_rejects_bad_alpha(alpha) -> None:
    with pytest.raises(ValueError, match="alpha"):
        clopper_pearson(1, 10, alpha, "lower")


def test_clopper_pearson_rejects_bad_counts() -> None:
    with pytest.raises(ValueError, match="n >= 1"):
        clopper_pearson(0, 0, 0.1)
    with pytest.raises(ValueError, match="0 <= k <= n"):
        clopper_pearson(11, 10, 0.1)
    with pytest.raises(ValueError, match="0 <= k <= n"):
        clopper_pearson(-1, 10, 0.1)
    with pytest.raises(ValueError, match="integer"):
        clopper_pearson(1.5, 10, 0.1)
    with pytest.raises(ValueError, match="side"):
        clopper_pearson(1, 10, 0.1, side="left")


# ------------------------------------------------------------------ Hoeffding / empirical Bernstein / DKW


def test_halfwidth_formulas() -> None:
    assert hoeffding_halfwidth(100, 2.0, 0.05) == pytest.approx(2.0 * math.sqrt(math.log(2 / 0.05) / 200))
    assert hoeffding_halfwidth(100, 2.0, 0.05, two_sided=False) == pytest.approx(
        2.0 * math.sqrt(math.log(1 / 0.05) / 200)
    )
    L = math.log(4 / 0.05)
    assert empirical_bernstein_halfwidth(100, 0.3, 2.0, 0.05) == pytest.approx(
        math.sqrt(2 * 0.3 * L / 100) + 7 * 2.0 * L / (3 * 99)
    )
    assert dkw_epsilon(100, 0.05) == pytest.approx(math.sqrt(math.log(2 / 0.05) / 200))
    np.testing.assert_allclose(
        hoeffding_halfwidth(10, np.array([1.0, 2.0]), 0.1),
        [hoeffding_halfwidth(10, 1.0, 0.1), hoeffding_halfwidth(10, 2.0, 0.1)],
    )
    with pytest.raises(ValueError, match="n"):
        empirical_bernstein_halfwidth(1, 0.1, 1.0, 0.05)
    with pytest.raises(ValueError, match="delta"):
        hoeffding_halfwidth(10, 1.0, 1.0)
    with pytest.raises(ValueError, match="n"):
        hoeffding_halfwidth(0, 1.0, 0.1)
    with pytest.raises(ValueError, match="variance"):
        empirical_bernstein_halfwidth(10, -1.0, 1.0, 0.1)


@pytest.mark.parametrize("dist", ["bernoulli", "beta"])
def test_hoeffding_and_bernstein_coverage(dist: str) -> None:
    """Two-sided failure rates over 4000 repetitions stay below delta + 3 standard errors."""
    rng = np.random.default_rng(0)
    reps, delta = 4000, 0.2
    n = 60 if dist == "bernoulli" else 400  # Bernstein's 7 ln / (3 (n - 1)) term needs larger n to pay off
    if dist == "bernoulli":  # the variance is maximal: Hoeffding is closest to tight here
        x, mu = (rng.random((reps, n)) < 0.5).astype(float), 0.5
    else:  # low variance: the Bernstein bound is the tighter one
        x, mu = rng.beta(20, 20, size=(reps, n)), 0.5
    mean = x.mean(axis=1)
    h = hoeffding_halfwidth(n, 1.0, delta)
    eb = empirical_bernstein_halfwidth(n, x.var(axis=1, ddof=1), 1.0, delta)
    assert np.mean(np.abs(mean - mu) > h) <= failure_limit(delta, reps)
    assert np.mean(np.abs(mean - mu) > eb) <= failure_limit(delta, reps)
    if dist == "beta":
        assert np.median(eb) < h


def test_dkw_band_coverage() -> None:
    rng = np.random.default_rng(1)
    reps, n, delta = 3000, 50, 0.2
    u = np.sort(rng.random((reps, n)), axis=1)
    i = np.arange(1, n + 1)
    sup = np.maximum(i / n - u, u - (i - 1) / n).max(axis=1)  # sup |F_n - F| for uniform F
    assert np.mean(sup > dkw_epsilon(n, delta)) <= failure_limit(delta, reps)


# ------------------------------------------------------------------ order-statistic indices


def test_binomial_indices_match_their_definitions() -> None:
    for n in (1, 2, 9, 40):
        for p in (0.05, 0.3, 0.5, 0.77, 0.99):
            for a in (0.001, 0.05, 0.3):
                cdf = stats.binom.cdf(np.arange(n + 1) - 1, n, p)  # cdf[k] = BinomCDF(k - 1; n, p)
                k_u = [k for k in range(1, n + 1) if cdf[k] >= 1 - a]
                k_l = [k for k in range(1, n + 1) if cdf[k] <= a]
                assert binomial_upper_index(n, p, a) == (min(k_u) if k_u else n + 1)
                assert binomial_lower_index(n, p, a) == (max(k_l) if k_l else 0)
    ks = binomial_upper_index(30, np.array([[0.2, 0.5], [0.7, 0.9]]), 0.05)
    assert ks.shape == (2, 2) and ks.dtype == np.int64
    with pytest.raises(ValueError, match="probabilities"):
        binomial_upper_index(30, 1.2, 0.05)
    with pytest.raises(ValueError, match="a"):
        binomial_lower_index(30, 0.5, 0.0)


@pytest.mark.parametrize("kind", ["continuous", "discrete"])
def test_order_statistic_bounds_cover_the_percentile(kind: str) -> None:
    """z_(k_u) >= h_p and z_(k_l) <= h_p each fail with probability <= a, also with ties."""
    rng = np.random.default_rng(2)
    reps, n, a, p = 4000, 40, 0.1, 0.6
    if kind == "continuous":
        z, h_p = rng.random((reps, n)), p
    else:  # atoms: Binomial(3, 0.5) has F = 1/8, 1/2, 7/8, 1, so h_0.6 = 2 with F(h) = 7/8 > p
        z, h_p = rng.binomial(3, 0.5, size=(reps, n)).astype(float), 2.0
    zs = np.sort(z, axis=1)
    padded = np.concatenate([np.full((reps, 1), -np.inf), zs, np.full((reps, 1), np.inf)], axis=1)
    k_u, k_l = int(binomial_upper_index(n, p, a)), int(binomial_lower_index(n, p, a))
    assert 1 <= k_l <= k_u <= n
    assert np.mean(padded[:, k_u] < h_p) <= failure_limit(a, reps)
    assert np.mean(padded[:, k_l] > h_p) <= failure_limit(a, reps)
    if kind == "continuous":  # and the bounds are not vacuous: one step inwards fails too often
        assert np.mean(padded[:, k_u - 1] < h_p) > a
        assert np.mean(padded[:, k_l + 1] > h_p) > a
