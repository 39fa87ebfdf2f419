"""Percentile (median) smoothing certificates: order statistics, analytic boxes, coverage.

ConstantVelocity is linear in the past, ``z_j = m_j + W_j x`` per output coordinate with row norm
``||W_j|| = sqrt((1 + t)^2 + t^2)``, so under position noise z_j is exactly Gaussian and its
smoothed p-percentile at ``x + delta`` is ``m_j + W_j delta + sigma ||W_j|| Phi^-1(p)``: the worst
perturbation with ``||delta||_w <= rho`` moves it by ``+- rho sigma ||W_j||`` (delta along W_j).
Each coverage test certifies many independent copies of one scene in one batch (each copy gets its
own noise) and counts the copies whose certified statement fails.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from helpers import failure_limit, straight_line_scenes
from scipy import stats

from certify import CertificateWarning, percentile_certificate, read_jsonl
from certify.percentile import minimum_draws, order_statistic_indices, shifted_levels
from smoothing import ControlNoise, PositionNoise
from trajectories.predictors import ConstantVelocity, Predictor
from trajectories.scene import Scenes

SIGMA = 0.25


def _row_norms(T: int) -> np.ndarray:
    t = np.arange(1, T + 1)
    return np.sqrt((1 + t) ** 2 + t**2)  # [T]


def _fails(lower: np.ndarray, upper: np.ndarray, truth_lo: np.ndarray, truth_hi: np.ndarray) -> np.ndarray:
    """[B] True where some coordinate / side / radius of the box misses the worst-case percentile."""
    bad = (lower > truth_lo) | (upper < truth_hi)
    return bad.reshape(bad.shape[0], -1).any(axis=1)


class NaNFor(Predictor):
    """ConstantVelocity, but NaN for scenes whose last observed x exceeds 100 m."""

    name = "test_nan_for"

    def sample(self, scenes: Scenes, k: int, generator: torch.Generator | None = None) -> torch.Tensor:
        out = ConstantVelocity().sample(scenes, k, generator)
        far = scenes.target_past[:, -1, 0] > 100
        return torch.where(far[:, None, None, None], torch.full_like(out, float("nan")), out)


# ------------------------------------------------------------------ order statistics


def test_order_statistic_indices_definitions_and_monotonicity() -> None:
    n, a, p = 500, 0.01, 0.5
    rho = np.array([0.0, 0.1, 0.5, 1.0, 2.0])
    k_l, k_u = order_statistic_indices(n, rho, a, p)
    p_minus, p_plus = shifted_levels(rho, p)
    for i in range(rho.size):  # the defining inequalities and minimality / maximality
        assert stats.binom.cdf(k_u[i] - 1, n, p_plus[i]) >= 1 - a
        assert stats.binom.cdf(k_u[i] - 2, n, p_plus[i]) < 1 - a
        assert stats.binom.cdf(k_l[i] - 1, n, p_minus[i]) <= a
        assert stats.binom.cdf(k_l[i], n, p_minus[i]) > a
    assert np.all(np.diff(k_u) >= 0) and np.all(np.diff(k_l) <= 0) and np.all(k_l < k_u)
    # DKW: k_u = ceil(n (p+ + eps)), k_l = ceil(n (p- - eps)) with eps = sqrt(ln(2/a) / (2n))
    eps = math.sqrt(math.log(2 / a) / (2 * n))
    d_l, d_u = order_statistic_indices(n, rho[:3], a, p, band="dkw")
    np.testing.assert_array_equal(d_u, np.ceil(n * (p_plus[:3] + eps)))
    np.testing.assert_array_equal(d_l, np.ceil(n * (p_minus[:3] - eps)))
    # no order statistic: k_lower = 0 and k_upper = n + 1
    k_l, k_u = order_statistic_indices(10, 2.0, 0.01)
    assert (int(k_l), int(k_u)) == (0, 11)
    k_l, k_u = order_statistic_indices(10, 2.0, 0.01, band="dkw")
    assert (int(k_l), int(k_u)) == (0, 11)


@pytest.mark.parametrize("band", ["binomial", "dkw"])
def test_minimum_draws_is_the_smallest_n_with_finite_bounds(band: str) -> None:
    for rho, a in ((0.5, 0.01), (1.5, 0.001), (0.0, 0.2)):
        need = int(minimum_draws(rho, a, band=band))
        k_l, k_u = order_statistic_indices(need, rho, a, band=band)
        assert k_l >= 1 and k_u <= need
        if need > 1:
            k_l, k_u = order_statistic_indices(need - 1, rho, a, band=band)
            assert k_l == 0 or k_u == need
    assert minimum_draws(40.0, 0.01) == math.inf  # p+ rounds to 1


def test_bad_input_is_rejected() -> None:
    sc, cv, noise = straight_line_scenes(2), ConstantVelocity(), PositionNoise(SIGMA)
    for alpha in (0.0, 1.0, -0.5, 2.0):
        with pytest.raises(ValueError, match="alpha"):
            percentile_certificate(cv, sc, noise, [0.5], n=100, alpha=alpha)
    with pytest.raises(ValueError, match="radii"):
        percentile_certificate(cv, sc, noise, [-0.5], n=100, alpha=0.1)
    with pytest.raises(ValueError, match="band"):
        percentile_certificate(cv, sc, noise, [0.5], n=100, alpha=0.1, band="kde")
    with pytest.raises(ValueError, match="n"):
        percentile_certificate(cv, sc, noise, [0.5], n=0, alpha=0.1)
    with pytest.raises(ValueError, match="k=1"):
        percentile_certificate(cv, sc, noise, [0.5], n=100, alpha=0.1, summary="sample", k=3)
    with pytest.raises(ValueError, match="a probability"):
        order_statistic_indices(100, 0.5, 1.5)


def test_nan_model_names_the_scene() -> None:
    sc = straight_line_scenes(3)
    past = sc.past.clone()
    past[1, 0, :, 0] += 1000.0
    sc = sc.with_target_past(past[:, 0])
    with pytest.raises(ValueError, match="scene 1"):
        percentile_certificate(NaNFor(), sc, PositionNoise(SIGMA), [0.5], n=50, alpha=0.1)


def test_too_few_draws_abstain_with_the_needed_n_and_a_warning(tmp_path) -> None:
    sc, cv = straight_line_scenes(2, T=3), ConstantVelocity()
    with pytest.warns(CertificateWarning, match="n >= "):
        cert = percentile_certificate(cv, sc, PositionNoise(SIGMA), [0.25, 2.0], n=60, alpha=0.1, k=1)
    assert not cert.abstain[:, 0].any() and cert.abstain[:, 1].all()
    assert np.isinf(cert.lower[:, 1]).all() and np.isinf(cert.upper[:, 1]).all()
    assert np.isfinite(cert.lower[:, 0]).all() and np.isnan(cert.n_needed[:, 0]).all()
    need = cert.n_needed[0, 1]
    assert need == minimum_draws(2.0, cert.params["a"]) and need > 60
    assert "n >= " in cert.reasons[0][1] and cert.reasons[0][0] == ""
    # with the needed n, the same radius is certified (finite bounds, no warning)
    with warnings.catch_warnings():
        warnings.simplefilter("error", CertificateWarning)
        again = percentile_certificate(cv, sc, PositionNoise(SIGMA), [0.25, 2.0], n=int(need), alpha=0.1, k=1)
    assert not again.abstain.any() and np.isfinite(again.upper).all()
    # the abstention survives the JSON round trip
    cert.to_jsonl(tmp_path / "c.jsonl")
    back = read_jsonl(tmp_path / "c.jsonl")
    np.testing.assert_array_equal(back.upper, cert.upper)
    assert back.reasons == cert.reasons and np.array_equal(back.n_needed, cert.n_needed, equal_nan=True)
    np.testing.assert_allclose(back.radii_m, [0.25 * SIGMA, 2.0 * SIGMA])


# ------------------------------------------------------------------ analytic check


def test_half_width_equals_row_norm_times_sigma_rho_for_large_n() -> None:
    """||W_j|| sigma rho within Monte Carlo error (plus the known finite-n order-statistic offset)."""
    T, n, alpha, radii = 12, 200_000, 0.1, np.array([0.5, 1.0])
    sc = straight_line_scenes(1, T=T)
    cert = percentile_certificate(
        ConstantVelocity(), sc, PositionNoise(SIGMA), radii, n=n, alpha=alpha, summary="sample", seed=3
    )
    scale = (SIGMA * _row_norms(T))[:, None]  # [T, 1]: std of z_j
    mean = ConstantVelocity().sample(sc, 1)[0, 0].double().numpy()  # [T, 2]
    k_l, k_u = np.asarray(cert.params["k_lower"]), np.asarray(cert.params["k_upper"])
    for r, rho in enumerate(radii):
        q_u, q_l = k_u[r] / (n + 1), k_l[r] / (n + 1)
        expected = (stats.norm.ppf(q_u) - stats.norm.ppf(q_l)) / 2  # E half-width / std of z_j
        sd = math.sqrt(q_u * (1 - q_u) / n) / stats.norm.pdf(stats.norm.ppf(q_u))  # order statistic sd
        assert abs(expected - rho) < 0.03 * rho  # the finite-n offset is small at this n
        half = (cert.upper[0, r] - cert.lower[0, r]) / 2 / scale  # [T, 2]
        assert np.all(np.abs(half - rho) <= abs(expected - rho) + 4 * sd)
        assert np.all(np.abs(half - expected) <= 4 * sd)
    np.testing.assert_allclose(cert.center[0], mean, atol=float(4 * scale.max() * 1.26 / math.sqrt(n)))
    np.testing.assert_allclose(cert.radii_m, radii * SIGMA)


# ------------------------------------------------------------------ coverage


@pytest.mark.parametrize("band", ["binomial", "dkw"])
def test_coverage_position_noise(band: str) -> None:
    reps, n, alpha, radii = 600, 200, 0.2, np.array([0.25, 0.75])
    sc, cv = straight_line_scenes(reps), ConstantVelocity()
    cert = percentile_certificate(
        cv, sc, PositionNoise(SIGMA), radii, n=n, alpha=alpha, band=band, summary="sample", seed=11
    )
    m = cv.sample(sc, 1)[:, 0].double().numpy()[:, None]  # [B, 1, T, 2]
    shift = (radii[:, None, None] * SIGMA * _row_norms(1)[None, :, None])[None]  # [1, R, T, 1]
    fails = _fails(cert.lower, cert.upper, m - shift, m + shift)
    assert fails.mean() <= failure_limit(alpha, reps)
    if band == "binomial":
        # sensitivity: the same draws without the union bound (a = alpha per bound) fail far more often
        z_l, z_u = order_statistic_indices(n, radii, alpha)
        assert np.all(z_u < np.asarray(cert.params["k_upper"]))
        zs = np.sort(_redraw(sc, n, seed=11), axis=1)  # the very draws of the certificate
        np.testing.assert_array_equal(zs[:, int(cert.params["k_upper"][0]) - 1], cert.upper[:, 0])
        naive_lo = np.stack([zs[:, k - 1] for k in z_l], axis=1)
        naive_hi = np.stack([zs[:, k - 1] for k in z_u], axis=1)
        assert _fails(naive_lo, naive_hi, m - shift, m + shift).mean() > failure_limit(alpha, reps)


def _redraw(sc: Scenes, n: int, seed: int) -> np.ndarray:
    from certify.certificate import sample_summaries

    g = torch.Generator().manual_seed(seed)
    return (
        sample_summaries(ConstantVelocity(), sc, PositionNoise(SIGMA), n, k=1, summary="sample", generator=g)
        .double()
        .numpy()
    )


def test_coverage_with_base_sampling_and_p_other_than_median() -> None:
    """summary="mean" of K base samples (the model's own randomness is part of the draws), p = 0.7."""
    reps, n, alpha, radii, p, K, spread = 600, 150, 0.2, np.array([0.5]), 0.7, 4, 2.0
    sc, dt = straight_line_scenes(reps), 0.1
    cv = ConstantVelocity(spread=spread)
    cert = percentile_certificate(cv, sc, PositionNoise(SIGMA), radii, n=n, alpha=alpha, p=p, k=K, seed=5)
    m = ConstantVelocity().sample(sc, 1)[:, 0].double().numpy()[:, None]
    w = SIGMA * _row_norms(1)  # noise part of the std of z
    total = np.sqrt(w**2 + (spread * dt) ** 2 / K)  # plus the mean of K base samples
    h = m + (total * stats.norm.ppf(p))[None, None, :, None]
    shift = (radii * w)[None, :, None, None]
    assert _fails(cert.lower, cert.upper, h - shift, h + shift).mean() <= failure_limit(alpha, reps)


def test_coverage_control_noise() -> None:
    """Under control noise the worst shift of a linear model is rho * (std of z_j under the noise)."""
    reps, n, alpha, radii = 600, 200, 0.2, np.array([0.5])
    sc, cv = straight_line_scenes(reps), ConstantVelocity()
    noise = ControlNoise(SIGMA, order=1, noise_initial_state=True)
    cert = percentile_certificate(cv, sc, noise, radii, n=n, alpha=alpha, summary="sample", seed=8)
    assert cert.radii_m is None and cert.noise == "ControlNoise"
    one = sc[0]
    x = one.target_past.double()
    c = noise.to_coords(one, x)
    s = noise.stds(one).double()

    def out(u: torch.Tensor) -> torch.Tensor:  # z as a function of the whitened coordinates
        past = x + noise.from_coords(one, c + s * u) - noise.from_coords(one, c)
        return cv.sample(one.with_target_past(past), 1)[0, 0].reshape(-1)

    jac = torch.autograd.functional.jacobian(out, torch.zeros_like(x)).reshape(2, -1)
    std = torch.linalg.vector_norm(jac, dim=1).numpy().reshape(1, 2)  # [T, 2]
    m = cv.sample(sc, 1)[:, 0].double().numpy()[:, None]
    shift = radii[None, :, None, None] * std[None, None]
    assert _fails(cert.lower, cert.upper, m - shift, m + shift).mean() <= failure_limit(alpha, reps)


# ------------------------------------------------------------------ adversarial checks


def _worst_perturbations(sc: Scenes, rho: float) -> list[torch.Tensor]:
    """Analytic worst perturbations of CV: +-rho sigma W_j / ||W_j|| for each output coordinate j."""
    H, T = sc.H, sc.T
    out = []
    for t in range(1, T + 1):
        w = np.zeros(H)
        w[-1], w[-2] = 1 + t, -t
        w /= np.linalg.norm(w)
        for dim in (0, 1):
            for sign in (1.0, -1.0):
                d = torch.zeros(sc.B, H, 2, dtype=torch.float64)
                d[:, :, dim] = torch.as_tensor(sign * rho * SIGMA * w)
                out.append(d)
    return out


def test_analytic_worst_perturbation_stays_in_the_box() -> None:
    reps, n, alpha, rho = 600, 200, 0.2, 0.75
    sc, cv, noise = straight_line_scenes(reps, T=2), ConstantVelocity(), PositionNoise(SIGMA)
    cert = percentile_certificate(cv, sc, noise, [rho], n=n, alpha=alpha, summary="sample", seed=21)
    outside = np.zeros(reps, dtype=bool)
    for delta in _worst_perturbations(sc, rho):
        attacked = sc.with_target_past((sc.target_past.double() + delta).float())
        wn = noise.whitened_norm(sc, attacked.target_past).numpy()
        np.testing.assert_allclose(wn, rho, rtol=1e-4)
        h = cv.sample(attacked, 1)[:, 0].double().numpy()  # the smoothed median at x + delta (exact)
        outside |= ~cert.contains(h, 0)
    assert outside.mean() <= failure_limit(alpha, reps)


def test_whitened_l2_pgd_never_leaves_the_box_more_often_than_alpha() -> None:
    """The whitened-L2 PGD (attacks issue) pushing each output coordinate up and down."""
    from attacks import OutputCoordinate, WhitenedL2PGD

    reps, n, alpha, rho = 400, 200, 0.2, 0.75
    sc, cv, noise = straight_line_scenes(reps), ConstantVelocity(), PositionNoise(SIGMA)
    cert = percentile_certificate(cv, sc, noise, [rho], n=n, alpha=alpha, summary="sample", seed=31)
    m = cv.sample(sc, 1)[:, 0].double().numpy()
    outside = np.zeros(reps, dtype=bool)
    for dim in (0, 1):
        for sign in (1.0, -1.0):
            attack = WhitenedL2PGD(cv, noise, rho, steps=20, loss=OutputCoordinate(0, dim, sign), k=1)
            res = attack.run(sc)
            assert bool((res.whitened_norm(noise) <= rho * (1 + 1e-5)).all())
            h = cv.sample(res.scenes, 1)[:, 0].double().numpy()  # the smoothed median at x + delta
            reached = sign * (h[:, 0, dim] - m[:, 0, dim])
            # PGD gets close to the analytic worst case (its random start leaves a few per cent)
            assert np.all(reached >= 0.95 * rho * SIGMA * _row_norms(1)[0])
            outside |= ~cert.contains(h, 0)
    assert outside.mean() <= failure_limit(alpha, reps)
