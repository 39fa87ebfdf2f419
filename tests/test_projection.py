"""The realistic projection (attacks/projection.py): closed form against cvxpy, feasibility, optimality."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from attacks import in_realistic_set, project_realistic, project_realistic_cvxpy

H = 12


def _random(B: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Targets of mixed sizes (metres), ball radii and per-step bounds; every regime occurs."""
    g = torch.Generator().manual_seed(seed)
    scale = torch.rand(B, 1, 1, generator=g, dtype=torch.float64) * 1.5
    y = torch.randn(B, H, 2, generator=g, dtype=torch.float64) * scale
    radius = torch.rand(B, generator=g, dtype=torch.float64) * 1.5
    d_max = torch.rand(B, generator=g, dtype=torch.float64) * 0.6
    return y, radius, d_max


def test_closed_form_matches_cvxpy_on_random_inputs() -> None:
    y, radius, d_max = _random(120, seed=0)
    fast = project_realistic(y, radius, d_max).numpy()
    ref = project_realistic_cvxpy(y, radius.numpy(), d_max.numpy())
    assert np.abs(fast - ref).max() <= 1e-5  # metres
    # the regimes the test must exercise: ball inactive, ball active with and without clipped steps
    f1 = project_realistic(y, math.inf, d_max).flatten(1).norm(dim=1)
    ball_active = f1 > radius
    clipped = (project_realistic(y, radius, d_max).norm(dim=-1) >= d_max[:, None] - 1e-9).any(dim=1)
    assert (
        (~ball_active).sum() >= 5
        and (ball_active & clipped).sum() >= 5
        and (ball_active & ~clipped).sum() >= 5
    )


def test_projection_is_feasible_and_no_worse_than_the_solver() -> None:
    y, radius, d_max = _random(200, seed=1)
    x = project_realistic(y, radius, d_max)
    assert bool(in_realistic_set(x, radius, d_max, atol=1e-12).all())
    ref = torch.as_tensor(project_realistic_cvxpy(y[:40], radius[:40].numpy(), d_max[:40].numpy()))
    obj = ((x[:40] - y[:40]) ** 2).flatten(1).sum(1)
    obj_ref = ((ref - y[:40]) ** 2).flatten(1).sum(1)
    assert bool((obj <= obj_ref + 1e-9).all())  # optimal: the reference optimum up to its tolerance


def test_kkt_conditions_hold() -> None:
    """x = clip(y / (1 + mu)) with mu >= 0, and mu > 0 only where the ball is tight."""
    y, radius, d_max = _random(300, seed=2)
    x = project_realistic(y, radius, d_max)
    free = y[:, 2:]
    xf = x[:, 2:]
    n_x = xf.norm(dim=-1)
    unclipped = (n_x < d_max[:, None] - 1e-9) & (free.norm(dim=-1) > 1e-9)
    # on unclipped steps x_t = s y_t with one s per scene
    s = torch.where(unclipped, (xf * free).sum(-1) / (free * free).sum(-1).clamp(min=1e-300), torch.nan)
    s_min = torch.where(unclipped, s, torch.inf).min(dim=1).values
    s_max = torch.where(unclipped, s, -torch.inf).max(dim=1).values
    has = unclipped.any(dim=1)
    assert torch.allclose(s_min[has], s_max[has], atol=1e-9)
    assert bool((s_max[has] <= 1 + 1e-9).all())
    tight = (x.flatten(1).norm(dim=1) - radius).abs() < 1e-9
    assert bool(tight[has & (s_max < 1 - 1e-9)].all())  # mu > 0 only on the sphere
    # clipped steps point along y_t
    cos = (xf * free).sum(-1) / (n_x * free.norm(dim=-1)).clamp(min=1e-300)
    assert bool((cos[n_x > 1e-9] > 1 - 1e-9).all())


def test_edge_cases() -> None:
    y, radius, d_max = _random(30, seed=3)
    # points already inside are returned unchanged
    inside = project_realistic(y, radius, d_max)
    assert torch.allclose(project_realistic(inside, radius, d_max), inside, atol=1e-12)
    # no per-step bound: the ball projection; no ball: per-step clipping
    ball = project_realistic(y, radius, math.inf)
    yf = y.clone()
    yf[:, :2] = 0
    n = yf.flatten(1).norm(dim=1)
    expected = torch.where((n > radius)[:, None, None], yf * (radius / n)[:, None, None], yf)
    assert torch.allclose(ball, expected, atol=1e-12)
    clip = project_realistic(y, math.inf, d_max)
    steps = yf.norm(dim=-1, keepdim=True)
    assert torch.allclose(clip, yf * torch.clamp(d_max[:, None, None] / steps.clamp(min=1e-300), max=1.0))
    assert torch.equal(project_realistic(y, 0.0, d_max), torch.zeros_like(y))
    assert torch.equal(project_realistic(y, radius, 0.0), torch.zeros_like(y))
    assert bool((project_realistic(y, radius, d_max, fixed=0)[:, :2] != 0).any())
    with pytest.raises(ValueError, match=r"\[B, H, 2\]"):
        project_realistic(y[0], 1.0, 0.5)
    with pytest.raises(ValueError, match="d_max >= 0"):
        project_realistic(y, 1.0, -0.5)
    with pytest.raises(ValueError, match="radius >= 0"):
        project_realistic(y, float("nan"), 0.5)
    with pytest.raises(ValueError, match="fixed"):
        project_realistic(y, 1.0, 0.5, fixed=2.5)  # type: ignore[arg-type]


def test_projection_is_differentiable() -> None:
    y, radius, d_max = _random(8, seed=4)
    y = y.requires_grad_(True)
    project_realistic(y, radius, d_max).sum().backward()
    assert y.grad is not None and bool(torch.isfinite(y.grad).all())
