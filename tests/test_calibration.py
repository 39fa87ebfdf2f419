"""certify.calibration: the bounded mean's speed limit and the alpha-trimming box, from other data."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats

from certify.calibration import (
    box_from_summaries,
    calibrate_box,
    calibrate_speed_limit,
    calibrated_box,
    needed_speeds,
    speed_limit_from_data,
    target_speeds,
)
from smoothing import PositionNoise
from trajectories.predictors import ConstantVelocity
from trajectories.scene import Scenes


def _straight(speeds: list[float], H: int = 6, T: int = 8, dt: float = 0.1) -> Scenes:
    """One target per scene moving along x at a constant speed (m/s), plus a standing neighbour."""
    t = torch.arange(H + T, dtype=torch.float64) * dt
    x = torch.as_tensor(speeds, dtype=torch.float64)[:, None] * t  # [B, H + T]
    target = torch.stack([x, torch.zeros_like(x)], dim=-1)  # [B, H + T, 2]
    other = torch.full_like(target, 5.0)
    paths = torch.stack([target, other], dim=1).float()  # [B, 2, H + T, 2]
    return Scenes(past=paths[:, :, :H], future=paths[:, :, H:], dt=dt, target=0)


def test_speed_limit_is_the_fastest_target_rounded_up() -> None:
    scenes = _straight([1.0, 3.3, 2.0])
    assert speed_limit_from_data(scenes) == 4.0
    assert speed_limit_from_data(scenes, step=0.0) == pytest.approx(3.3, rel=1e-5)
    assert speed_limit_from_data(scenes, margin=1.0, step=0.5) == 4.5
    # a quantile below 1 ignores the fastest scene: 2 of 3 scenes move at <= 2 m/s
    assert speed_limit_from_data(scenes, quantile=0.5, step=0.0) == pytest.approx(2.0, rel=1e-5)
    assert target_speeds(scenes).shape == (3 * 13,)


def test_speed_limit_ignores_missing_steps_and_refuses_bad_input() -> None:
    scenes = _straight([1.0, 2.0])
    future = scenes.future.clone()
    future[1, 0, 3:] = math.nan  # a missing tail: no speed from or to those steps
    future[1, 0, 1] = 50.0  # a 500 m/s jump would dominate if it were kept...
    scenes = Scenes(past=scenes.past, future=future, dt=scenes.dt, target=0)
    assert speed_limit_from_data(scenes) > 400  # ...and it is kept: it is an observed step
    clean = _straight([1.0, 2.0])
    future = clean.future.clone()
    future[1, 0, 2:] = math.nan
    assert speed_limit_from_data(Scenes(past=clean.past, future=future, dt=clean.dt, target=0)) == 2.0
    with pytest.raises(ValueError, match="do not move"):
        speed_limit_from_data(_straight([0.0, 0.0]))
    assert speed_limit_from_data(_straight([0.0, 0.0]), margin=0.5, step=0.0) == 0.5
    for kwargs, what in (
        ({"quantile": 0.0}, "quantile"),
        ({"quantile": 1.5}, "quantile"),
        ({"margin": -1.0}, "margin"),
        ({"step": math.inf}, "step"),
        ({"margin": math.nan}, "margin"),
    ):
        with pytest.raises(ValueError, match=what):
            speed_limit_from_data(clean, **kwargs)


def test_box_from_gaussian_draws_matches_the_exact_quantile() -> None:
    # draws N(0, s_t^2) per axis: P(max(|X|, |Y|) <= e) = (2 Phi(e / s) - 1)^2 = q
    g = torch.Generator().manual_seed(0)
    B, n, T, q = 20, 500, 4, 0.9
    s = torch.tensor([0.5, 1.0, 2.0, 4.0], dtype=torch.float64)
    z = torch.randn(B, n, T, 2, generator=g, dtype=torch.float64) * s[None, None, :, None]
    eps, share = box_from_summaries(z, q)
    exact = s.numpy() * stats.norm.ppf((1 + math.sqrt(q)) / 2)
    assert eps.shape == (T,)
    np.testing.assert_allclose(eps, exact, rtol=0.03)
    # the share inside at every step at once, computed directly
    med = z.median(dim=1, keepdim=True).values
    direct = ((z - med).abs() <= torch.as_tensor(eps)[None, None, :, None]).flatten(2).all(-1).double().mean()
    assert share == pytest.approx(float(direct)) and share < q
    # coverage of fresh draws per step: q within 3 standard errors (median error included)
    fresh = torch.randn(B, 4000, T, 2, generator=g, dtype=torch.float64) * s[None, None, :, None]
    cover = ((fresh - med).abs().amax(-1) <= torch.as_tensor(eps)).double().mean(dim=(0, 1))
    se = math.sqrt(q * (1 - q) / (B * 4000))
    assert torch.all((cover - q).abs() < 3 * se + 0.01), cover
    with pytest.raises(ValueError, match="quantile"):
        box_from_summaries(z, 0.0)
    with pytest.raises(ValueError, match=r"\[B, n >= 2, T, 2\]"):
        box_from_summaries(z[..., 0], q)
    bad = z.clone()
    bad[0, 0, 0, 0] = math.nan
    with pytest.raises(ValueError, match="non-finite"):
        box_from_summaries(bad, q)


def test_calibrate_box_on_a_constant_velocity_model() -> None:
    scenes = _straight([1.0, 2.0, 0.5, 3.0])
    model = ConstantVelocity()
    noise = PositionNoise(0.25)
    eps = calibrate_box(model, scenes, noise, 0.95, n=300, generator=torch.Generator().manual_seed(1))
    again = calibrate_box(model, scenes, noise, 0.95, n=300, generator=torch.Generator().manual_seed(1))
    assert eps.shape == (scenes.T,) and np.array_equal(eps, again)
    # constant velocity extrapolates the noise of the last two points: the box grows along the horizon
    assert np.all(eps > 0) and np.all(np.diff(eps) > 0)
    wider = calibrate_box(model, scenes, noise, 0.995, n=300, generator=torch.Generator().manual_seed(1))
    assert np.all(wider > eps)
    # coverage: fresh draws fall within eps of the calibration medians at about the quantile's rate
    from certify.certificate import sample_summaries

    g = torch.Generator().manual_seed(2)
    z = sample_summaries(model, scenes, noise, 2000, k=1, summary="sample", generator=g).double()
    med = z.median(dim=1, keepdim=True).values
    cover = ((z - med).abs().amax(-1) <= torch.as_tensor(eps)).double().mean(dim=(0, 1))
    assert torch.all((cover - 0.95).abs() < 3 * math.sqrt(0.95 * 0.05 / 8000) + 0.02), cover
    with pytest.raises(ValueError, match="n must be"):
        calibrate_box(model, scenes, noise, 0.95, n=1)


def test_needed_speeds_is_the_box_speed_each_draw_needs() -> None:
    scenes = _straight([1.0, 2.0])
    p0 = scenes.target_past[:, -1].double()
    t = torch.arange(1, 9, dtype=torch.float64)[:, None] * scenes.dt
    z = torch.stack([p0[0] + t * torch.tensor([3.0, -4.0]), p0[1] + t * torch.tensor([0.5, 0.25])])[:, None]
    np.testing.assert_allclose(needed_speeds(z, scenes), [[4.0], [0.5]], rtol=1e-6)
    far = z.clone()
    far[0, 0, 2, 0] += 1.0  # one step 1 m further out: needs (1.2 + 1) / 0.3 m/s
    assert needed_speeds(far, scenes)[0, 0] == pytest.approx((0.9 + 1.0) / 0.3, rel=1e-6)
    with pytest.raises(ValueError, match="z"):
        needed_speeds(z[0], scenes)


def test_calibrate_speed_limit_covers_the_noisy_predictions() -> None:
    scenes = _straight([1.0, 3.3, 2.0])
    model, noise = ConstantVelocity(), PositionNoise(0.01)
    g = torch.Generator().manual_seed(2)
    v = calibrate_speed_limit(model, scenes, noise, 0.999, n=300, generator=g)
    # the CV velocity of noisy pasts: 3.3 m/s + N(0, (sqrt(2) 0.01 / 0.1)^2) per axis, then rounded up
    assert v == 4.0
    loud = calibrate_speed_limit(model, scenes, PositionNoise(0.1), 0.999, n=300, generator=g)
    assert loud >= 5.0  # 3.3 + 3 * 1.41 m/s
    box = calibrated_box(model, scenes, PositionNoise(0.01), 0.99, n=200, generator=g)
    assert box.eps_y.shape == (8,) and box.inside >= 0.95 and box.n_scenes == 3
