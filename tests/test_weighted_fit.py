"""The weighted polynomial fit that keeps the latest motion (smoothing.Projection(degree, halflife)).

What is checked: the matrix is the weighted least-squares fit (against numpy's weighted polyfit),
exact on polynomials of its degree (a constant deceleration keeps its last velocity), idempotent of
rank d + 1 but not symmetric; the spec / description round trip and bad input; the threat radius
(certify.threat_radius, SDP in the projected norm) against a brute force over the rims on small H
and never below the norm of feasible perturbations; and the percentile certificate's statement
through it, statistically (repeated, failures counted against alpha + 3 standard errors), at
perturbations of projected norm rho that move the smoothed median the most.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import failure_limit, straight_line_scenes

from certify import percentile_certificate
from certify.threat import RealisticThreat
from certify.threat_radius import quadratic_form, threat_radius
from smoothing import (
    PositionNoise,
    Projection,
    denoiser_from_config,
    denoiser_from_spec,
    describe_denoiser,
    projected_whitened_norm,
    row_space_projector,
)
from trajectories.predictors import ConstantVelocity

DT = 0.1


@pytest.mark.parametrize("degree, halflife, H", [(1, 3.0, 12), (2, 6.0, 12), (2, 1.5, 7), (3, 4.0, 9)])
def test_weighted_fit_is_the_weighted_least_squares_polynomial(degree: int, halflife: float, H: int) -> None:
    M = Projection(degree, halflife).matrix(H, DT).numpy()
    t = np.linspace(-1.0, 1.0, H)
    w = 0.5 ** ((H - 1 - np.arange(H)) / halflife)
    x = np.random.default_rng(0).normal(size=H)
    coef = np.polyfit(t, x, degree, w=np.sqrt(w))  # numpy weights the residuals, not their squares
    np.testing.assert_allclose(M @ x, np.polyval(coef, t), atol=1e-10)
    for k in range(degree + 1):  # exact on its polynomials
        np.testing.assert_allclose(M @ t**k, t**k, atol=1e-10)
    np.testing.assert_allclose(M @ M, M, atol=1e-10)  # a projection ...
    assert np.abs(M - M.T).max() > 1e-3  # ... but an oblique one
    assert np.linalg.matrix_rank(M) == degree + 1
    # its row space is span(W V): the projector on it leaves M unchanged
    np.testing.assert_allclose(M @ row_space_projector(M), M, atol=1e-10)


def test_weighted_quadratic_keeps_a_braking_leads_last_velocity() -> None:
    """A constant deceleration over the whole past: the degree-2 fits (weighted or not) give the
    constant-velocity model the velocity of the last half step, the line fit lags it."""
    H, a, v_end = 12, 5.0, 15.0
    ts = (np.arange(H) - (H - 1)) * DT
    x = v_end * ts - 0.5 * a * ts**2
    true = (x[-1] - x[-2]) / DT
    for den, lag in ((Projection(2, 6.0), 0.0), (Projection(2), 0.0), (Projection(1), 2.0)):
        M = den.matrix(H, DT).numpy()
        v = (M[-1] @ x - M[-2] @ x) / DT
        assert (v - true >= lag) if lag else abs(v - true) < 1e-9


def test_halflife_spec_description_and_bad_input() -> None:
    d = denoiser_from_spec("projection:2:6")
    assert isinstance(d, Projection) and d.degree == 2 and d.halflife == 6.0
    assert describe_denoiser(d) == {"name": "projection", "degree": 2, "halflife": 6.0}
    again = denoiser_from_config(describe_denoiser(d))
    assert torch.equal(again.matrix(12, DT), d.matrix(12, DT))
    assert describe_denoiser(Projection(1)) == {"name": "projection", "degree": 1}  # unchanged
    # a very long half-life is the unweighted fit
    np.testing.assert_allclose(Projection(2, 1e9).matrix(12, DT), Projection(2).matrix(12, DT), atol=1e-8)
    for bad in (
        "projection:2:0",
        "projection:2:-1",
        "projection:2:nan",
        "projection:2:inf",
        "projection:2:x",
    ):
        with pytest.raises(ValueError, match="halflife|bad denoiser"):
            denoiser_from_spec(bad)
    with pytest.raises(ValueError, match="halflife"):
        Projection(1, True)


def _rim_brute_force(A: np.ndarray, grid: int) -> float:
    """max of z^H A z over a grid of rim points |z_t| = 1 (z_0 = 1: a common rotation changes nothing)."""
    n = A.shape[0]
    theta = np.linspace(0.0, 2 * math.pi, grid, endpoint=False)
    mesh = np.meshgrid(*([theta] * (n - 1)), indexing="ij")
    ang = np.stack([np.zeros_like(mesh[0]), *mesh], axis=-1).reshape(-1, n)
    z = np.exp(1j * ang)
    return float(np.einsum("ks,st,kt->k", z.conj(), A, z).real.max())


@pytest.mark.parametrize("degree, halflife, H, grid", [(1, 1.5, 5, 360), (2, 2.0, 6, 60), (2, 6.0, 5, 360)])
def test_threat_radius_against_brute_force_on_small_H(
    degree: int, halflife: float, H: int, grid: int
) -> None:
    d, fixed, noise = 0.4, 2, PositionNoise(0.3)
    den = Projection(degree, halflife)
    sc = straight_line_scenes(2, H=H)
    r = threat_radius(RealisticThreat(d, fixed), noise, sc, den)
    assert r.method == "sdp" and r.norm == "projected"
    Q, _, _ = quadratic_form(noise, H, sc.dt, den)
    np.testing.assert_allclose(Q, row_space_projector(den.matrix(H, sc.dt)) / 0.09, atol=1e-9)
    brute = d * math.sqrt(_rim_brute_force(Q[fixed:, fixed:], grid))
    assert (r.upper >= brute * (1 - 1e-9)).all()  # sound: never below a rim point's norm
    assert (r.lower >= brute * (1 - 1e-3)).all()  # the witness is as strong as the grid's best
    wit = torch.as_tensor(r.witness)
    x = sc.target_past.double()
    assert RealisticThreat(d, fixed).membership(sc, x + wit).inside.all()
    got = projected_whitened_norm(noise, sc, x + wit, den).double().numpy()
    np.testing.assert_allclose(got, r.lower, rtol=1e-6)
    # random feasible perturbations (every free step on its rim) never exceed the upper bound
    g = np.random.default_rng(1)
    ang = g.uniform(0, 2 * math.pi, size=(200, H - fixed))
    delta = np.zeros((200, H, 2))
    delta[:, fixed:] = d * np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    sc200 = straight_line_scenes(200, H=H)
    norms = projected_whitened_norm(noise, sc200, sc200.target_past.double() + torch.as_tensor(delta), den)
    assert float(norms.max()) <= float(r.upper.max()) * (1 + 1e-9)


@pytest.mark.parametrize("degree, halflife", [(2, 6.0), (1, 2.0)])
def test_percentile_statement_through_the_weighted_fit(degree: int, halflife: float) -> None:
    """For constant velocity through a linear M under N(0, sigma^2 I) each output coordinate of
    f(M(x + eps)) is Gaussian with std sigma ||w_t M||, and over every delta with
    ||P delta|| / sigma <= rho the median moves by up to rho sigma ||w_t M|| (reached at
    delta = rho sigma M^T w_t^T / ||w_t M||): the certificate at rho must hold its box around
    that whole interval, with probability >= 1 - alpha per scene."""
    H, T, reps, rho, alpha, sigma = 8, 2, 400, 1.0, 0.2, 0.5
    den, cv = Projection(degree, halflife), ConstantVelocity()
    sc = straight_line_scenes(reps, H=H, T=T, dt=DT, future="cv+0.3")
    cert = percentile_certificate(
        cv,
        sc,
        PositionNoise(sigma),
        [rho],
        n=200,
        alpha=alpha,
        summary="sample",
        seed=11,
        chunk_size=8192,
        denoiser=den,
    )
    W = np.zeros((T, H))
    for t in range(1, T + 1):
        W[t - 1, -1], W[t - 1, -2] = 1 + t, -t
    WM = W @ den.matrix(H, DT).numpy()
    shift = rho * sigma * np.linalg.norm(WM, axis=1)[None, None, :, None]
    clean = den(sc.target_past.double(), DT)
    m = cv.sample(sc.with_target_past(clean), 1)[:, 0].double().numpy()[:, None]
    bad = (cert.lower > m - shift) | (cert.upper < m + shift)
    assert bad.reshape(reps, -1).any(axis=1).mean() <= failure_limit(alpha, reps)
    # the extreme perturbation is in the certified set: its projected norm is rho
    b = WM[-1] / np.linalg.norm(WM[-1])
    delta = torch.zeros(reps, H, 2, dtype=torch.float64)
    delta[:, :, 0] = torch.as_tensor(rho * sigma * b)
    got = projected_whitened_norm(PositionNoise(sigma), sc, sc.target_past.double() + delta, den)
    np.testing.assert_allclose(got.numpy(), rho, rtol=1e-6)
