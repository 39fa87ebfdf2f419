"""Bounded-mean (Salman-style) certificates: closed forms and coverage.

Two models with known truth: ConstantVelocity under position noise (each output coordinate is
Gaussian, ``N(m_j, (sigma ||W_j||)^2)``, so ``E clip(z_j, a, b)`` has a closed form and is monotone
in the mean, which the worst perturbation moves by ``+- rho sigma ||W_j||``), and a threshold model
whose outputs are ``a`` or ``b`` depending on a half-space of the noisy past, for which the
Lipschitz bound of the certificate is tight.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import failure_limit, straight_line_scenes
from scipy import stats

from certify import bounded_mean_certificate, default_output_box
from certify.bounded_mean import DEFAULT_V_MAX, lipschitz_interval
from smoothing import PositionNoise
from trajectories.predictors import ConstantVelocity, Predictor
from trajectories.scene import Scenes

SIGMA = 0.25


def _row_norms(T: int) -> np.ndarray:
    t = np.arange(1, T + 1)
    return np.sqrt((1 + t) ** 2 + t**2)


def clipped_gaussian_mean(m: np.ndarray, s: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """E clip(N(m, s^2), a, b), by hand."""
    lo, hi = (a - m) / s, (b - m) / s
    return (
        a * stats.norm.cdf(lo)
        + b * stats.norm.sf(hi)
        + m * (stats.norm.cdf(hi) - stats.norm.cdf(lo))
        + s * (stats.norm.pdf(lo) - stats.norm.pdf(hi))
    )


class Threshold(Predictor):
    """Output coordinate d is 1 if the noisy last observed position's coordinate d exceeds c_d, else 0."""

    name = "test_threshold"

    def __init__(self, c: tuple[float, float]) -> None:
        super().__init__()
        self.c = torch.tensor(c)

    def sample(self, scenes: Scenes, k: int, generator: torch.Generator | None = None) -> torch.Tensor:
        last = scenes.target_past[:, -1]  # [B, 2]
        out = (last > self.c.to(last)).to(last.dtype)  # [B, 2]
        return out[:, None, None, :].expand(-1, k, scenes.T, -1)


class NaNFor(Predictor):
    name = "test_nan_for_bm"

    def sample(self, scenes: Scenes, k: int, generator: torch.Generator | None = None) -> torch.Tensor:
        out = ConstantVelocity().sample(scenes, k, generator)
        far = scenes.target_past[:, -1, 0] > 100
        return torch.where(far[:, None, None, None], torch.full_like(out, float("nan")), out)


def test_default_box() -> None:
    sc = straight_line_scenes(2, T=3)
    a, b = default_output_box(sc, 3, v_max=10.0, margin=0.5)
    last = sc.target_past[:, -1].double().numpy()
    half = 10.0 * np.arange(1, 4) * 0.1 + 0.5
    np.testing.assert_allclose(a, last[:, None] - half[None, :, None])
    np.testing.assert_allclose(b, last[:, None] + half[None, :, None])
    assert DEFAULT_V_MAX == 20.0
    with pytest.raises(ValueError, match="v_max"):
        default_output_box(sc, 3, v_max=0.0)


def test_closed_form_constant_velocity() -> None:
    """The boxes are the hand formula on the clipped sample mean, which matches E clip(z) in closed form."""
    T, n, alpha, radii = 12, 100_000, 0.05, np.array([0.0, 0.5, 1.0])
    sc, cv = straight_line_scenes(1, T=T), ConstantVelocity()
    cert = bounded_mean_certificate(
        cv, sc, PositionNoise(SIGMA), radii, n=n, alpha=alpha, summary="sample", seed=4
    )
    a, b = default_output_box(sc, T)  # v_max = 20 m/s, no margin
    m = cv.sample(sc, 1)[:, 0].double().numpy()
    s = (SIGMA * _row_norms(T))[None, :, None] * np.ones_like(m)
    g = clipped_gaussian_mean(m, s, a, b)
    assert np.all(np.abs(cert.center - g) <= 4 * s / math.sqrt(n))  # Monte Carlo error of the mean
    assert cert.per_scene["clip_fraction"][0] > 0  # the far steps are clipped: the clip matters
    # the certificate, by hand: Hoeffding at alpha / q, then the Phi-transform at +-rho
    h = (b - a) * math.sqrt(math.log(2 * 2 * T / alpha) / (2 * n))
    G_lo = (np.maximum(cert.center - h, a) - a) / (b - a)
    G_hi = (np.minimum(cert.center + h, b) - a) / (b - a)
    for r, rho in enumerate(radii):
        lo = a + (b - a) * stats.norm.cdf(stats.norm.ppf(G_lo) - rho)
        hi = a + (b - a) * stats.norm.cdf(stats.norm.ppf(G_hi) + rho)
        np.testing.assert_allclose(cert.lower[:, r], lo, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(cert.upper[:, r], hi, rtol=1e-10, atol=1e-10)
    assert not cert.abstain.any() and np.isfinite(cert.upper).all()
    assert np.all(cert.lower >= a[:, None] - 1e-12) and np.all(cert.upper <= b[:, None] + 1e-12)


@pytest.mark.parametrize("confidence", ["hoeffding", "bernstein"])
def test_coverage_threshold_model_where_the_bound_is_tight(confidence: str) -> None:
    reps, n, alpha, radii = 800, 300, 0.2, np.array([0.3, 1.0])
    sc = straight_line_scenes(reps)
    last = sc.target_past[0, -1].double().numpy()
    G = np.array([0.3, 0.6])  # P(noisy last coordinate > c_d)
    model = Threshold(tuple(last + SIGMA * stats.norm.ppf(1 - G)))
    cert = bounded_mean_certificate(
        model,
        sc,
        PositionNoise(SIGMA),
        radii,
        n=n,
        alpha=alpha,
        box=(0.0, 1.0),
        confidence=confidence,
        summary="sample",
        seed=9,
    )
    # the worst perturbation moves the last observed point by rho sigma: Phi^-1(G) +- rho exactly
    lo_true = stats.norm.cdf(stats.norm.ppf(G)[None, :] - radii[:, None])[None, :, None]  # [1, R, 1, 2]
    hi_true = stats.norm.cdf(stats.norm.ppf(G)[None, :] + radii[:, None])[None, :, None]
    fails = ((cert.lower > lo_true) | (cert.upper < hi_true)).reshape(reps, -1).any(axis=1)
    assert fails.mean() <= failure_limit(alpha, reps)
    # sensitivity: the same Phi-transform without the confidence interval fails far more often
    a, b = np.zeros_like(cert.center), np.ones_like(cert.center)
    naive_lo, naive_hi = lipschitz_interval(cert.center, cert.center, a, b, radii)
    naive = ((naive_lo > lo_true) | (naive_hi < hi_true)).reshape(reps, -1).any(axis=1)
    assert naive.mean() > 0.5


def test_coverage_constant_velocity_worst_perturbation_and_pgd() -> None:
    from attacks import OutputCoordinate, WhitenedL2PGD

    reps, n, alpha, rho, T = 400, 200, 0.2, 0.75, 2
    sc, cv, noise = straight_line_scenes(reps, T=T), ConstantVelocity(), PositionNoise(SIGMA)
    a, b = default_output_box(sc, T, v_max=5.0)  # tight enough to clip now and then
    cert = bounded_mean_certificate(
        cv, sc, noise, [rho], n=n, alpha=alpha, box=(a, b), summary="sample", seed=2
    )
    m = cv.sample(sc, 1)[:, 0].double().numpy()
    s = (SIGMA * _row_norms(T))[None, :, None] * np.ones_like(m)
    lo_true = clipped_gaussian_mean(m - rho * s, s, a, b)  # the analytic worst perturbations
    hi_true = clipped_gaussian_mean(m + rho * s, s, a, b)
    fails = ((cert.lower[:, 0] > lo_true) | (cert.upper[:, 0] < hi_true)).reshape(reps, -1).any(axis=1)
    assert fails.mean() <= failure_limit(alpha, reps)
    outside = np.zeros(reps, dtype=bool)
    for dim in (0, 1):
        for sign in (1.0, -1.0):
            res = WhitenedL2PGD(cv, noise, rho, steps=20, loss=OutputCoordinate(T - 1, dim, sign), k=1).run(
                sc
            )
            assert bool((res.whitened_norm(noise) <= rho * (1 + 1e-5)).all())
            m_att = cv.sample(res.scenes, 1)[:, 0].double().numpy()
            g_att = clipped_gaussian_mean(m_att, s, a, b)  # the smoothed clipped mean at x + delta
            outside |= ~cert.contains(g_att, 0)
    assert outside.mean() <= failure_limit(alpha, reps)


def test_bernstein_is_tighter_for_concentrated_outputs() -> None:
    sc, cv = straight_line_scenes(1, T=2), ConstantVelocity()
    kw = dict(n=20_000, alpha=0.05, summary="sample", seed=1, box=default_output_box(sc, 2, v_max=200.0))
    hoef = bounded_mean_certificate(cv, sc, PositionNoise(SIGMA), [0.0], confidence="hoeffding", **kw)
    bern = bounded_mean_certificate(cv, sc, PositionNoise(SIGMA), [0.0], confidence="bernstein", **kw)
    assert np.all(bern.upper - bern.lower < hoef.upper - hoef.lower)


def test_bad_input() -> None:
    sc, cv, noise = straight_line_scenes(3), ConstantVelocity(), PositionNoise(SIGMA)
    for alpha in (0.0, 1.0, 1.2):
        with pytest.raises(ValueError, match="alpha"):
            bounded_mean_certificate(cv, sc, noise, [0.5], n=50, alpha=alpha)
    a, b = default_output_box(sc, 1)
    b[2] = a[2]
    with pytest.raises(ValueError, match="scene 2"):
        bounded_mean_certificate(cv, sc, noise, [0.5], n=50, alpha=0.1, box=(a, b))
    with pytest.raises(ValueError, match="broadcastable"):
        bounded_mean_certificate(cv, sc, noise, [0.5], n=50, alpha=0.1, box=(np.zeros(5), np.ones(5)))
    with pytest.raises(ValueError, match="confidence"):
        bounded_mean_certificate(cv, sc, noise, [0.5], n=50, alpha=0.1, confidence="bennett")
    with pytest.raises(ValueError, match="n"):
        bounded_mean_certificate(cv, sc, noise, [0.5], n=1, alpha=0.1, confidence="bernstein")
    past = sc.past.clone()
    past[1, 0, :, 0] += 1000.0
    with pytest.raises(ValueError, match="scene 1"):
        bounded_mean_certificate(NaNFor(), sc.with_target_past(past[:, 0]), noise, [0.5], n=20, alpha=0.1)
