"""The smoothing-variance uncertainty proxy (DESIGN 7)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats

from certify import auroc_attacked_vs_clean, gaussian_interval_coverage, spearman_with_error, variance_proxy
from certify.certificate import sample_summaries
from smoothing import PositionNoise, SmoothedPredictor
from trajectories.predictors import ConstantVelocity
from trajectories.scene import Scenes


def test_variance_proxy_matches_the_definition_and_the_analytic_value() -> None:
    rng = np.random.default_rng(0)
    draws = rng.normal(size=(3, 50, 4, 5, 2))
    z = draws.mean(axis=2)
    manual = np.array([np.mean([np.trace(np.cov(z[b, :, t].T)) for t in range(5)]) for b in range(3)])
    np.testing.assert_allclose(variance_proxy(draws), manual)
    np.testing.assert_allclose(variance_proxy(torch.as_tensor(z)), manual)
    pooled = draws.reshape(3, 200, 5, 2)
    np.testing.assert_allclose(variance_proxy(draws, summary="pool"), variance_proxy(pooled))
    # ConstantVelocity under position noise: Cov[z_t] = sigma^2 ||W_t||^2 I, so u = 2 sigma^2 mean_t ||W_t||^2
    H, T, sigma, n = 8, 6, 0.3, 20_000
    past = torch.zeros(1, 1, H, 2)
    sc = Scenes(past=past, future=torch.zeros(1, 1, T, 2), dt=0.1)
    d = SmoothedPredictor(ConstantVelocity(), PositionNoise(sigma), n=n).draws(sc, k=1,
                                                                               generator=torch.Generator().manual_seed(1))
    t = np.arange(1, T + 1)
    expected = 2 * sigma**2 * np.mean((1 + t) ** 2 + t**2)
    assert variance_proxy(d)[0] == pytest.approx(expected, rel=4 * math.sqrt(2 / (n - 1)))  # 4 sd of s^2
    with pytest.raises(ValueError, match="n=2"):
        variance_proxy(np.zeros((2, 1, 3, 2)))
    with pytest.raises(ValueError, match="shape|expected"):
        variance_proxy(np.zeros((2, 5, 3)))
    bad = np.zeros((3, 4, 2, 2))
    bad[2, 1, 0, 0] = np.nan
    with pytest.raises(ValueError, match="scene 2"):
        variance_proxy(bad)


def test_spearman_with_error() -> None:
    u = np.array([1.0, 2.0, 3.0, 4.0, np.nan, 6.0])
    err = np.array([2.0, 4.0, 5.0, 9.0, 1.0, np.nan])
    res = spearman_with_error(u, err)
    assert res.statistic == pytest.approx(1.0)
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=50), rng.normal(size=50)
    ref = stats.spearmanr(a, b)
    assert spearman_with_error(a, b).statistic == pytest.approx(ref.statistic)
    assert spearman_with_error(a, b).pvalue == pytest.approx(ref.pvalue)
    with pytest.raises(ValueError, match="shape"):
        spearman_with_error(a, b[:10])


def test_auroc_attacked_vs_clean() -> None:
    rng = np.random.default_rng(2)
    clean = rng.normal(size=40).round(1)  # ties count one half
    attacked = (rng.normal(size=30) + 1).round(1)
    pairs = (attacked[:, None] > clean[None]).mean() + 0.5 * (attacked[:, None] == clean[None]).mean()
    res = auroc_attacked_vs_clean(clean, attacked)
    assert res.auroc == pytest.approx(pairs)
    assert (res.n_clean, res.n_attacked) == (40, 30)
    assert auroc_attacked_vs_clean([1.0, 2.0], [3.0, 4.0, np.nan]).auroc == 1.0
    assert auroc_attacked_vs_clean([1.0, 2.0], [1.0, 2.0]).auroc == 0.5
    with pytest.raises(ValueError, match="finite"):
        auroc_attacked_vs_clean([np.nan], [1.0])


def test_gaussian_interval_coverage_is_calibrated_for_gaussian_draws() -> None:
    rng = np.random.default_rng(3)
    B, n, T = 400, 200, 5
    mu, sd = rng.normal(size=(B, 1, T, 2)), rng.uniform(0.5, 2, size=(B, 1, T, 2))
    z = mu + sd * rng.normal(size=(B, n, T, 2))
    truth = (mu + sd * rng.normal(size=(B, 1, T, 2)))[:, 0]
    truth[0, 2] = np.nan
    res = gaussian_interval_coverage(z, truth)
    assert res.count == B * T * 2 - 2 and res.per_scene.shape == (B, 3)
    for level, cov in zip(res.levels, res.coverage):
        assert abs(cov - level) <= 3 * math.sqrt(level * (1 - level) / res.count) + 0.01  # + finite-n width
    # overconfident draws (too narrow) under-cover
    narrow = gaussian_interval_coverage(mu + 0.3 * sd * rng.normal(size=(B, n, T, 2)), truth)
    assert np.all(narrow.coverage < res.levels - 0.2)
    with pytest.raises(ValueError, match="levels"):
        gaussian_interval_coverage(z, truth, levels=(0.5, 1.0))
    with pytest.raises(ValueError, match="truth"):
        gaussian_interval_coverage(z, truth[:, :2])


def test_proxy_from_certificate_draws() -> None:
    """The proxy works on the summaries the certificates use (sample_summaries)."""
    sc = Scenes(past=torch.zeros(2, 1, 8, 2), future=torch.zeros(2, 1, 4, 2), dt=0.1)
    z = sample_summaries(ConstantVelocity(spread=1.0), sc, PositionNoise(0.2), 500, k=3,
                         generator=torch.Generator().manual_seed(0))
    u = variance_proxy(z)
    assert u.shape == (2,) and np.all(u > 0)
