"""Dynamics: integrator round trips and matrices, unicycle round trips on real and synthetic data,
hand-computed unicycle cases, and gradient flow."""

from __future__ import annotations

import math

import pytest
import torch

from trajectories.datasets import gap_acceptance, load_lgap
from trajectories.dynamics import Integrator, Unicycle, wrap_angle

TOL = 1e-4  # metres (issue 2: round trip within 1e-4 m on every L-GAP target past)


def rand(*shape: int, seed: int = 0) -> torch.Tensor:
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


# ---------------------------------------------------------------- integrators
@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("H,dt", [(3, 0.1), (12, 0.1), (8, 0.4)])
def test_integrator_round_trips(order: int, H: int, dt: float) -> None:
    integ = Integrator(order)
    X = rand(7, 3, H, 2)  # arbitrary leading dims
    init, ctrl = integ.inverse(X, dt)
    assert init.shape == (7, 3, order, 2) and ctrl.shape == (7, 3, H - order, 2)
    assert torch.allclose(integ.forward(init, ctrl, dt), X, atol=1e-10)
    init2, ctrl2 = rand(5, order, 2, seed=1), rand(5, H - order, 2, seed=2)
    back_init, back_ctrl = integ.inverse(integ.forward(init2, ctrl2, dt), dt)
    assert torch.allclose(back_init, init2, atol=1e-9) and torch.allclose(back_ctrl, ctrl2, atol=1e-8)


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("H,dt", [(3, 0.1), (12, 0.1), (8, 0.4)])
def test_integrator_matrix_equals_forward(order: int, H: int, dt: float) -> None:
    integ = Integrator(order)
    init, ctrl = rand(6, order, 2, seed=3), rand(6, H - order, 2, seed=4)
    U = torch.cat([init, ctrl], dim=-2)  # [6, H, 2]
    phi = integ.matrix(H, dt)
    assert phi.shape == (H, H)
    assert torch.allclose(phi @ U, integ.forward(init, ctrl, dt), atol=1e-10)
    # invertible, and its inverse is the inverse map
    X = rand(6, H, 2, seed=5)
    i2, c2 = integ.inverse(X, dt)
    assert torch.allclose(torch.linalg.solve(phi, X), torch.cat([i2, c2], dim=-2), atol=1e-8)


def test_integrator_matrices_by_hand() -> None:
    dt = 0.5
    expected2 = torch.tensor(
        [  # U = (p0, v1, a2, a3)
            [1.0, 0.0, 0.0, 0.0],
            [1.0, dt, 0.0, 0.0],  # p1 = p0 + dt v1
            [1.0, 2 * dt, dt**2, 0.0],  # p2 = p1 + dt (v1 + dt a2)
            [1.0, 3 * dt, 2 * dt**2, dt**2],  # p3 = p2 + dt (v1 + dt a2 + dt a3)
        ],
        dtype=torch.float64,
    )
    assert torch.allclose(Integrator(2).matrix(4, dt), expected2)
    expected1 = torch.tensor([[1.0, 0.0, 0.0], [1.0, dt, 0.0], [1.0, dt, dt]], dtype=torch.float64)
    assert torch.allclose(Integrator(1).matrix(3, dt), expected1)
    # and the inverse on a hand case: p = 0, 1, 4, 9 at dt = 1 -> v1 = 1, a = 2, 2
    init, ctrl = Integrator(2).inverse(torch.tensor([[0.0, 0.0], [1.0, 0.0], [4.0, 0.0], [9.0, 0.0]]), 1.0)
    assert init.tolist() == [[0.0, 0.0], [1.0, 0.0]] and ctrl.tolist() == [[2.0, 0.0], [2.0, 0.0]]


def test_integrator_bad_input() -> None:
    with pytest.raises(ValueError, match="order"):
        Integrator(3)
    with pytest.raises(ValueError, match="dt"):
        Integrator(1).inverse(rand(4, 2), 0.0)
    with pytest.raises(ValueError, match=r"\[..., H, 2\]"):
        Integrator(1).inverse(rand(4, 3), 0.1)


# ---------------------------------------------------------------- unicycle round trips
def _round_trip_error(X: torch.Tensor, dt: float) -> float:
    uni = Unicycle()
    init, ctrl = uni.inverse(X, dt)
    assert init.shape == X.shape[:-2] + (4,) and ctrl.shape == X.shape[:-2] + (X.shape[-2] - 2, 2)
    assert torch.isfinite(init).all() and torch.isfinite(ctrl).all()
    return float((uni.forward(init, ctrl, dt) - X).norm(dim=-1).max())


def test_unicycle_round_trip_on_every_lgap_scene(lgap_path) -> None:
    s = load_lgap(lgap_path)
    past = s.past.double()
    full = torch.cat([s.past, s.future], dim=2).double()  # T = 12 <= future_len: all finite
    assert torch.isfinite(full).all()
    assert _round_trip_error(past[:, 1], s.dt) < TOL  # the target (standing vehicles included)
    assert _round_trip_error(past[:, 0], s.dt) < TOL  # the ego
    assert _round_trip_error(full[:, 1], s.dt) < TOL  # target past + future
    assert _round_trip_error(full[:, 0], s.dt) < TOL
    # in float32 too (the dtype models use)
    assert _round_trip_error(s.past[:, 1], s.dt) < TOL


def test_unicycle_round_trip_on_synthetic() -> None:
    s = gap_acceptance(512, seed=3)
    full = torch.cat([s.past, s.future], dim=2).double()
    assert _round_trip_error(full[:, 1], s.dt) < TOL
    assert _round_trip_error(full[:, 0], s.dt) < TOL
    assert _round_trip_error(s.past[:, 1], s.dt) < TOL


def _straight(p0, theta, v1, a, H, dt) -> torch.Tensor:
    pts = [torch.tensor(p0, dtype=torch.float64)]
    v = v1
    for _ in range(1, H):
        pts.append(pts[-1] + v * dt * torch.tensor([math.cos(theta), math.sin(theta)], dtype=torch.float64))
        v += a * dt
    return torch.stack(pts)


def test_unicycle_straight_line_recovers_acceleration() -> None:
    dt, H = 0.1, 12
    X = _straight((1.0, -2.0), 0.3, 5.0, 1.5, H, dt)
    init, ctrl = Unicycle().inverse(X, dt)
    assert torch.allclose(init, torch.tensor([1.0, -2.0, 0.3, 5.0], dtype=torch.float64), atol=1e-9)
    assert torch.allclose(ctrl[:, 0], torch.full((H - 2,), 1.5, dtype=torch.float64), atol=1e-7)
    assert torch.allclose(ctrl[:, 1], torch.zeros(H - 2, dtype=torch.float64), atol=1e-9)


@pytest.mark.parametrize("kappa", [0.2, -0.05])
def test_unicycle_circle_recovers_curvature(kappa: float) -> None:
    dt, H, v, theta = 0.1, 12, 4.0, -2.0
    pts = [torch.tensor([3.0, 1.0], dtype=torch.float64)]
    for t in range(1, H):  # theta_t = theta_1 + (t - 1) v kappa dt; p_t = p_{t-1} + v dt (cos, sin)
        th = theta + (t - 1) * v * kappa * dt
        pts.append(pts[-1] + v * dt * torch.tensor([math.cos(th), math.sin(th)], dtype=torch.float64))
    X = torch.stack(pts)
    init, ctrl = Unicycle().inverse(X, dt)
    assert torch.allclose(init, torch.tensor([3.0, 1.0, theta, v], dtype=torch.float64), atol=1e-9)
    assert torch.allclose(ctrl[:, 0], torch.zeros(H - 2, dtype=torch.float64), atol=1e-7)
    assert torch.allclose(ctrl[:, 1], torch.full((H - 2,), kappa, dtype=torch.float64), atol=1e-7)
    # forward of the known controls gives the same circle (points on it: constant radius)
    back = Unicycle().forward(init, ctrl, dt)
    assert torch.allclose(back, X, atol=1e-9)


def test_unicycle_standing_and_reversal() -> None:
    dt = 0.1
    standing = torch.full((12, 2), 2.5, dtype=torch.float64)
    init, ctrl = Unicycle().inverse(standing, dt)
    assert float(init[3]) == 0.0 and torch.equal(ctrl, torch.zeros_like(ctrl))
    assert _round_trip_error(standing, dt) < 1e-12
    # waits, then drives off at 60 degrees: heading is back-filled, no turn while standing
    go = torch.cat(
        [
            standing[:6],
            standing[5]
            + torch.arange(1, 7, dtype=torch.float64)[:, None] ** 2
            * 0.05
            * torch.tensor([0.5, math.sqrt(3) / 2], dtype=torch.float64),
        ]
    )
    init, ctrl = Unicycle().inverse(go, dt)
    assert abs(float(init[2]) - math.pi / 3) < 1e-9 and ctrl[:, 1].abs().max() < 1e-6
    assert _round_trip_error(go, dt) < 1e-9
    # forward 3 steps then back: the speed turns negative, the heading stays
    x = torch.tensor([0.0, 1.0, 2.0, 3.0, 2.5, 2.0, 1.5], dtype=torch.float64)
    rev = torch.stack([x, torch.zeros_like(x)], dim=-1)
    theta, v = Unicycle().headings_and_speeds(rev, dt)
    assert torch.allclose(theta, torch.zeros_like(theta))
    assert torch.allclose(v, torch.tensor([10.0, 10, 10, -5, -5, -5], dtype=torch.float64))
    assert _round_trip_error(rev, dt) < 1e-9


def test_wrap_angle() -> None:
    a = torch.tensor([0.0, math.pi, -math.pi, 3 * math.pi / 2, -7.0])
    w = wrap_angle(a)
    assert (w >= -math.pi).all() and (w < math.pi).all()
    assert torch.allclose(torch.cos(w), torch.cos(a), atol=1e-6) and torch.allclose(
        torch.sin(w), torch.sin(a), atol=1e-6
    )


# ---------------------------------------------------------------- gradients
def test_gradients_flow_through_forward() -> None:
    dt = 0.1
    init = torch.tensor([[1.0, 2.0, -1.0, 5.0]], dtype=torch.float64, requires_grad=True)
    ctrl = (0.3 * rand(1, 5, 2, seed=7)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda i, c: Unicycle().forward(i, c, dt), (init, ctrl))
    out = Unicycle().forward(init, ctrl, dt)
    out[:, -1].sum().backward()
    assert torch.isfinite(init.grad).all() and init.grad.abs().sum() > 0
    assert (
        torch.isfinite(ctrl.grad).all()
        and ctrl.grad[..., 0].abs().sum() > 0
        and ctrl.grad[..., 1].abs().sum() > 0
    )
    # the integrators too
    for order in (1, 2):
        i = rand(1, order, 2, seed=8).requires_grad_(True)
        c = rand(1, 5 - order, 2, seed=9).requires_grad_(True)
        assert torch.autograd.gradcheck(Integrator(order).forward, (i, c, dt))


def test_gradients_flow_through_inverse_of_moving_past() -> None:
    X = _straight((0.0, 0.0), 0.7, 6.0, -1.0, 12, 0.1)
    X = (X + 0.01 * rand(12, 2, seed=11)).requires_grad_(True)
    init, ctrl = Unicycle().inverse(X, 0.1)
    (init.sum() + ctrl.sum()).backward()
    assert torch.isfinite(X.grad).all() and X.grad.abs().sum() > 0
