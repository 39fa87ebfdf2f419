"""alpha-trimming certificates: q*, the trimming argument, closed forms and coverage.

The coverage tests use a "jump" model whose x output is 0 while the noisy last observed x stays
below a threshold and L = 100 m above it (y output 0). Its box probability is a half-space
probability, ``p_A(x) = Phi((thr - x_last) / sigma)``, so the Lipschitz bound is tight
(the worst perturbation moves x_last by rho sigma: ``p_A = Phi(Phi^-1(p_A) - rho)``), and since
every draw that leaves the box jumps far to the same side, the trimmed mean leaves the box exactly
when more than k draws do: ``P[g in A] = BinomCDF(k; n_deploy, 1 - p_A)``, with no slack.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from helpers import failure_limit, straight_line_scenes
from scipy import optimize, stats

from certify import (
    CertificateWarning,
    alpha_trimming_certificate,
    deployment_output,
    required_base_probability,
)
from certify.alpha_trimming import draws_needed
from smoothing import PositionNoise, SmoothedPredictor, trim_count, trimmed_mean
from trajectories.predictors import ConstantVelocity, Predictor
from trajectories.scene import Scenes

SIGMA = 0.25
L = 100.0


class Jump(Predictor):
    """x output: 0 if the noisy last observed x <= thr, else L; y output: 0."""

    name = "test_jump"

    def __init__(self, thr: float) -> None:
        super().__init__()
        self.thr = float(thr)

    def sample(self, scenes: Scenes, k: int, generator: torch.Generator | None = None) -> torch.Tensor:
        x = scenes.target_past[:, -1, 0]
        out = torch.zeros(scenes.B, k, scenes.T, 2, dtype=x.dtype)
        out[..., 0] = torch.where(x > self.thr, L, 0.0)[:, None, None]
        return out


class NaNFor(Predictor):
    name = "test_nan_for_at"

    def sample(self, scenes: Scenes, k: int, generator: torch.Generator | None = None) -> torch.Tensor:
        out = ConstantVelocity().sample(scenes, k, generator)
        far = scenes.target_past[:, -1, 0] > 100
        return torch.where(far[:, None, None, None], torch.full_like(out, float("nan")), out)


# ------------------------------------------------------------------ q* and the trimming argument


def test_required_base_probability_solves_the_binomial_equation() -> None:
    for n, trim, P in (
        (10, 0.15, 0.9),
        (20, 0.1, 0.99),
        (100, 0.1, 0.5),
        (7, 0.0, 0.95),
        (1000, 0.29, 0.999),
    ):
        k = math.floor(trim * n + 1e-9)
        q = required_base_probability(n, trim, P)
        assert stats.binom.cdf(k, n, 1 - q) == pytest.approx(P, abs=1e-9)
        root = optimize.brentq(
            lambda x, k=k, n=n, P=P: stats.binom.cdf(k, n, 1 - x) - P, 1e-12, 1 - 1e-12, xtol=1e-14
        )
        assert q == pytest.approx(root, abs=1e-9)
    assert required_base_probability(7, 0.0, 0.95) == pytest.approx(0.95 ** (1 / 7))
    # k = floor(trim n): 0.15 * 10 trims 1 value per tail, so q* is the k = 1 value, not k = 2 (ceil)
    assert trim_count(0.15, 10) == 1 and trim_count(0.29, 100) == 29
    assert required_base_probability(10, 0.15, 0.9) == pytest.approx(stats.beta.ppf(0.9, 9, 2))
    assert required_base_probability(10, 0.15, 0.9) > stats.beta.ppf(0.9, 8, 3)


def test_trimming_removes_up_to_k_outliers_of_a_box() -> None:
    rng = np.random.default_rng(0)
    trials, n, q, trim = 2000, 20, 6, 0.1
    k = trim_count(trim, n)
    z = rng.uniform(-1, 1, size=(trials, n, q))  # inside the box [-1, 1]^q
    out = rng.integers(0, k + 1, size=trials)  # up to k draws leave the box, anywhere, far
    for i in range(trials):
        idx = rng.choice(n, size=out[i], replace=False)
        z[i, idx] += rng.normal(0, 50, size=(out[i], q)) + np.sign(rng.normal(size=(out[i], q))) * 2
    g = trimmed_mean(torch.as_tensor(z), trim, dim=1).numpy()
    assert np.all(np.abs(g) <= 1)
    z[:, : k + 1, 0] = 1000.0  # k + 1 draws far on one side: the trimmed mean leaves the box
    g = trimmed_mean(torch.as_tensor(z), trim, dim=1).numpy()
    assert np.all(g[:, 0] > 1)


# ------------------------------------------------------------------ closed form


def test_closed_form_constant_velocity() -> None:
    """k_A / n_tr matches the Gaussian box probability; p_A, rho, rho_f match the formulas by hand."""
    n0, n_tr, beta, eps, trim, n_dep, P = 51, 40_000, 0.05, 2.0, 0.1, 20, 0.9
    sc, cv = straight_line_scenes(2), ConstantVelocity()
    cert = alpha_trimming_certificate(
        cv, sc, PositionNoise(SIGMA), n0, n_tr, beta, eps, trim, n_dep, P, radii=[0.0, 0.1, 5.0], seed=3
    )
    m = cv.sample(sc, 1)[:, 0].double().numpy()  # [B, 1, 2]
    s = SIGMA * math.sqrt(5.0)  # row norm of CV at t = 1
    c = cert.center
    p_true = np.prod(stats.norm.cdf((c + eps - m) / s) - stats.norm.cdf((c - eps - m) / s), axis=(1, 2))
    k_A = cert.per_scene["k_A"]
    assert np.all(np.abs(k_A / n_tr - p_true) <= 4 * np.sqrt(p_true * (1 - p_true) / n_tr))
    p_A = stats.beta.ppf(beta, k_A, n_tr - k_A + 1)
    q_star = stats.beta.ppf(P, n_dep - 2, 3)  # k = floor(0.1 * 20) = 2
    np.testing.assert_allclose(cert.per_scene["p_A"], p_A, rtol=1e-12)
    assert cert.params["q_star"] == pytest.approx(q_star) and cert.params["k_trim"] == 2
    np.testing.assert_allclose(
        cert.per_scene["radius"], stats.norm.ppf(p_A) - stats.norm.ppf(q_star), rtol=1e-10
    )
    np.testing.assert_allclose(
        cert.per_scene["radius_base"], stats.norm.ppf(p_A) - stats.norm.ppf(P), rtol=1e-10
    )
    rho = cert.per_scene["radius"]
    assert np.all(rho > 0.1) and np.all(rho < 5.0)
    # the query grid: the box A up to the certified radius, an abstention beyond
    assert not cert.abstain[:, :2].any() and cert.abstain[:, 2].all()
    np.testing.assert_allclose(cert.lower[:, 0], c - eps)
    np.testing.assert_allclose(cert.upper[:, 1], c + eps)
    assert np.isinf(cert.upper[:, 2]).all() and "exceeds the certified radius" in cert.reasons[0][2]
    assert cert.alpha == beta and cert.n == n_tr


# ------------------------------------------------------------------ coverage


def _jump_setup(reps: int, p_inside: float) -> tuple[Scenes, Jump]:
    sc = straight_line_scenes(reps)
    x_last = float(sc.target_past[0, -1, 0])
    return sc, Jump(x_last + SIGMA * stats.norm.ppf(p_inside))


def test_coverage_and_the_mixed_rounding_variant() -> None:
    reps, n0, n_tr, beta, eps, n_dep, trim, P, p = 600, 11, 1000, 0.2, 1.0, 10, 0.15, 0.9, 0.99
    sc, model = _jump_setup(reps, p)
    noise = PositionNoise(SIGMA)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CertificateWarning)
        cert = alpha_trimming_certificate(model, sc, noise, n0, n_tr, beta, eps, trim, n_dep, P, seed=7)
    assert np.all(cert.center == 0.0)  # the selection draws put the box around the "no jump" output
    k = trim_count(trim, n_dep)
    p_A_lo = cert.per_scene["p_A"]

    def prob_in_box(radius: np.ndarray, k_trim: int) -> np.ndarray:
        """Exact P[g(x + delta) in A] at the worst delta of whitened norm ``radius``."""
        p_worst = stats.norm.cdf(stats.norm.ppf(p) - radius)
        return stats.binom.cdf(k_trim, n_dep, 1 - p_worst)

    rho = cert.per_scene["radius"]
    assert np.mean(rho > 0) > 0.9  # the certificate is informative here
    fails = (rho > 0) & (prob_in_box(np.maximum(rho, 0), k) < P - 1e-12)
    assert fails.mean() <= failure_limit(beta, reps)
    # the base-model radius: P[z(x + delta) in A] >= P
    rho_f = cert.per_scene["radius_base"]
    fails_f = (rho_f > 0) & (stats.norm.cdf(stats.norm.ppf(p) - np.maximum(rho_f, 0)) < P - 1e-12)
    assert fails_f.mean() <= failure_limit(beta, reps)
    # sensitivity: q* from k = ceil(trim n) = 2 while the smoother trims floor(trim n) = 1
    q_wrong = stats.beta.ppf(P, n_dep - 2, 3)
    rho_wrong = stats.norm.ppf(p_A_lo) - stats.norm.ppf(q_wrong)
    wrong = (rho_wrong > 0) & (prob_in_box(np.maximum(rho_wrong, 0), k) < P)
    assert wrong.mean() > 0.5


def test_deployment_smoother_at_the_worst_perturbation() -> None:
    """Monte Carlo of the deployed trimmed mean at the worst delta agrees with the exact probability >= P."""
    n0, n_tr, beta, eps, n_dep, trim, P, p = 11, 1000, 0.2, 1.0, 10, 0.15, 0.9, 0.99
    sc, model = _jump_setup(1, p)
    noise = PositionNoise(SIGMA)
    cert = alpha_trimming_certificate(model, sc, noise, n0, n_tr, beta, eps, trim, n_dep, P, seed=1)
    rho = float(cert.per_scene["radius"][0])
    assert rho > 0
    delta = torch.zeros(1, sc.H, 2)
    delta[0, -1, 0] = rho * SIGMA  # the worst perturbation: move the last observed x towards the jump
    attacked = sc.with_target_past(sc.target_past + delta)
    assert float(noise.whitened_norm(sc, attacked.target_past)) == pytest.approx(rho, rel=1e-5)
    deployments = 4000
    many = attacked.repeat(deployments)
    g = deployment_output(model, many, noise, n_dep, trim, generator=torch.Generator().manual_seed(5))
    inside = ((g.double().numpy() - cert.center[0]) ** 2 <= eps**2).all(axis=(1, 2))
    exact = stats.binom.cdf(trim_count(trim, n_dep), n_dep, 1 - stats.norm.cdf(stats.norm.ppf(p) - rho))
    se = math.sqrt(exact * (1 - exact) / deployments)
    assert abs(inside.mean() - exact) <= 4 * se
    assert inside.mean() >= P - 3 * math.sqrt(P * (1 - P) / deployments)
    # the deployment smoother is the project's SmoothedPredictor(aggregate="trimmed") with k = 1
    sp = SmoothedPredictor(model, noise, n=n_dep, aggregate="trimmed", trim=trim)
    ref = sp.sample(many[:50], 1, generator=torch.Generator().manual_seed(9))[:, 0]
    mine = deployment_output(model, many[:50], noise, n_dep, trim, generator=torch.Generator().manual_seed(9))
    torch.testing.assert_close(mine, ref)


# ------------------------------------------------------------------ abstention and bad input


def test_too_few_estimation_draws_abstain_with_the_needed_n_and_a_warning() -> None:
    sc, cv, noise = straight_line_scenes(2), ConstantVelocity(), PositionNoise(SIGMA)
    kw = dict(n0=5, beta=0.2, eps_y=50.0, trim=0.1, n_deploy=20, P=0.9)  # the box holds every draw
    with pytest.warns(CertificateWarning, match="more estimation draws"):
        cert = alpha_trimming_certificate(cv, sc, noise, n_tr=5, **kw)
    assert cert.abstain.all() and np.isinf(cert.lower).all()
    q_star = required_base_probability(20, 0.1, 0.9)
    need = math.ceil(math.log(0.2) / math.log(q_star))  # k_A = n_tr: p_A = beta^(1/n_tr) > q*
    assert np.all(cert.per_scene["k_A"] == 5) and np.all(cert.n_needed == need)
    assert "n_tr >= " in cert.reasons[0][0] and "no certified radius" in cert.reasons[0][0]
    with warnings.catch_warnings():
        warnings.simplefilter("error", CertificateWarning)
        again = alpha_trimming_certificate(cv, sc, noise, n_tr=need, **kw)
    assert not again.abstain.any() and np.all(again.per_scene["radius"] > 0)
    # a box too small for P: no number of draws helps
    with pytest.warns(CertificateWarning):
        small = alpha_trimming_certificate(cv, sc, noise, n_tr=200, **{**kw, "eps_y": 0.01})
    assert small.abstain.all() and np.isinf(small.n_needed).all() and "enlarge eps_y" in small.reasons[1][0]


def test_draws_needed() -> None:
    target = np.array([0.9, 0.99])
    np.testing.assert_array_equal(
        draws_needed(np.ones(2), target, 0.05), np.ceil(np.log(0.05) / np.log(target))
    )
    assert np.isinf(draws_needed(np.array([0.8]), np.array([0.9]), 0.05)).all()
    n = draws_needed(np.array([0.95]), np.array([0.9]), 0.05)[0]
    assert stats.beta.ppf(0.05, math.floor(0.95 * n), n - math.floor(0.95 * n) + 1) >= 0.9


def test_bad_input() -> None:
    sc, cv, noise = straight_line_scenes(3), ConstantVelocity(), PositionNoise(SIGMA)
    kw = dict(n0=5, n_tr=50, beta=0.1, eps_y=1.0, trim=0.1, n_deploy=20, P=0.9)
    for trim in (0.5, 0.7, -0.1):
        with pytest.raises(ValueError, match="trim"):
            alpha_trimming_certificate(cv, sc, noise, **{**kw, "trim": trim})
        with pytest.raises(ValueError, match="trim"):
            required_base_probability(20, trim, 0.9)
    for name in ("beta", "P"):
        for bad in (0.0, 1.0, 1.5):
            with pytest.raises(ValueError, match=name):
                alpha_trimming_certificate(cv, sc, noise, **{**kw, name: bad})
    with pytest.raises(ValueError, match="eps_y"):
        alpha_trimming_certificate(cv, sc, noise, **{**kw, "eps_y": -1.0})
    with pytest.raises(ValueError, match="eps_y"):
        alpha_trimming_certificate(cv, sc, noise, **{**kw, "eps_y": np.ones(4)})
    with pytest.raises(ValueError, match="n_tr"):
        alpha_trimming_certificate(cv, sc, noise, **{**kw, "n_tr": 0})
    past = sc.past.clone()
    past[2, 0, :, 0] += 1000.0
    with pytest.raises(ValueError, match="scene 2"):
        alpha_trimming_certificate(NaNFor(), sc.with_target_past(past[:, 0]), noise, **kw)
