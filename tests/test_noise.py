"""Smoothing noise models: statistics of the draws, whitened norms, ordering, errors."""

from __future__ import annotations

import math

import pytest
import torch

from smoothing import ControlNoise, PositionNoise, noise_from_config, unicycle_last_position_std
from trajectories.dynamics import Integrator
from trajectories.scene import Scenes

N_DRAWS = 20000  # statistical tests: standard error of a std estimate = std / sqrt(2 (N - 1))


def make_scenes(
    B: int = 3, H: int = 12, T: int = 12, dt: float = 0.1, dtype=torch.float64, seed: int = 0
) -> Scenes:
    """B scenes with agents [ego, tar]; the target moves smoothly with some curvature."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(H + T, dtype=dtype) * dt
    speed = 1.0 + 2.0 * torch.rand(B, 1, generator=g, dtype=dtype)
    heading = 2 * math.pi * torch.rand(B, 1, generator=g, dtype=dtype)
    turn = 0.3 * torch.rand(B, 1, generator=g, dtype=dtype)
    ang = heading + turn * t
    xy = torch.stack([torch.cos(ang), torch.sin(ang)], -1) * (speed * t)[..., None] + 5.0
    traj = torch.zeros(B, 2, H + T, 2, dtype=dtype)
    traj[:, 1] = xy
    traj[:, 0] = torch.randn(B, 1, 2, generator=g, dtype=dtype) * 10
    return Scenes(traj[:, :, :H], traj[:, :, H:], dt, target=1, ego=0)


def straight(speeds, H: int = 12, dt: float = 0.1, heading: float = 0.0) -> Scenes:
    """One scene per speed: the target drives straight at that speed along ``heading``."""
    speeds = torch.as_tensor(speeds, dtype=torch.float64)
    t = torch.arange(H, dtype=torch.float64) * dt
    direction = torch.tensor([math.cos(heading), math.sin(heading)], dtype=torch.float64)
    past = torch.zeros(len(speeds), 2, H, 2, dtype=torch.float64)
    past[:, 1] = 3.0 + (speeds[:, None] * t[None])[..., None] * direction
    return Scenes(past, torch.zeros(len(speeds), 2, 12, 2, dtype=torch.float64), dt, target=1)


def explicit_phi(order: int, H: int, dt: float) -> torch.Tensor:
    """Phi written out from the definition (DESIGN 3), independent of Integrator.matrix."""
    phi = torch.zeros(H, H, dtype=torch.float64)
    for t in range(H):
        phi[t, 0] = 1.0
        if order == 1:
            for s in range(1, t + 1):
                phi[t, s] = dt
        else:
            phi[t, 1] = t * dt
            for s in range(2, t + 1):
                phi[t, s] = dt * dt * (t - s + 1)
    return phi


def explicit_stds(sigma: float, order: int, H: int, dt: float, initial: bool) -> torch.Tensor:
    """The stds of DESIGN 4, per time row of U (same for x and y)."""
    s = torch.zeros(H, dtype=torch.float64)
    s[0] = sigma / math.sqrt(H) if initial else 0.0
    if order == 1:
        s[1:] = sigma / (math.sqrt(H) * dt)
    else:
        s[1] = sigma / (math.sqrt(H) * (H - 1) * dt) if initial else 0.0
        s[2:] = sigma * math.sqrt(3) / (math.sqrt(H**3) * dt * dt)
    return s


def noisy_minus_clean(noise, scenes: Scenes, n: int, seed: int = 0) -> torch.Tensor:
    """[B, n, H, 2] noisy target pasts minus the clean ones."""
    d = noise.draw(scenes, n, torch.Generator().manual_seed(seed))
    return d.target_past.reshape(scenes.B, n, scenes.H, 2) - scenes.target_past[:, None]


# ---------------------------------------------------------------------- statistics of the draws
def test_position_noise_std_and_mean_per_coordinate():
    sigma = 0.3
    scenes = make_scenes(B=2)
    d = noisy_minus_clean(PositionNoise(sigma), scenes, N_DRAWS)
    se_std = sigma / math.sqrt(2 * (N_DRAWS - 1))
    se_mean = sigma / math.sqrt(N_DRAWS)
    std = d.std(dim=1)
    assert (std - sigma).abs().max() < 4 * se_std
    assert d.mean(dim=1).abs().max() < 4 * se_mean
    # independent coordinates: empirical correlations of scene 0's 24 coordinates are ~0
    c = torch.corrcoef(d[0].reshape(N_DRAWS, -1).T)
    off = c - torch.diag(torch.diag(c))
    assert off.abs().max() < 4.5 / math.sqrt(N_DRAWS)


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("initial", [True, False])
@pytest.mark.parametrize("H,dt", [(12, 0.1), (8, 0.4)])
def test_control_noise_position_std_matches_exact_map(order, initial, H, dt):
    sigma = 0.5
    noise = ControlNoise(sigma, order=order, noise_initial_state=initial)
    scenes = make_scenes(B=2, H=H, dt=dt)
    s = noise.stds(scenes)
    assert torch.allclose(s[0, :, 0], explicit_stds(sigma, order, H, dt, initial), rtol=1e-12, atol=0)
    assert torch.equal(s[:, :, 0], s[:, :, 1])
    phi = explicit_phi(order, H, dt)
    predicted = torch.sqrt(torch.diag(phi @ torch.diag(s[0, :, 0] ** 2) @ phi.T))  # [H]
    d = noisy_minus_clean(noise, scenes, N_DRAWS)
    std = d.std(dim=1)  # [B, H, 2]
    se = predicted / math.sqrt(2 * (N_DRAWS - 1))
    moving = predicted > 0
    assert ((std - predicted[None, :, None]).abs()[:, moving] < 4 * se[moving][None, :, None]).all()
    if not initial:
        assert std[:, 0].abs().max() == 0  # the first point carries no noise
    last = float(predicted[-1])
    closed = {  # closed forms of the docstring
        (1, True): 1.0,
        (1, False): math.sqrt((H - 1) / H),
        (2, True): math.sqrt(3 * (H - 2) * (H - 1) * (2 * H - 3) / 6 / H**3 + 2 / H),
        (2, False): math.sqrt(3 * (H - 2) * (H - 1) * (2 * H - 3) / 6 / H**3),
    }[(order, initial)]
    assert last == pytest.approx(closed * sigma, rel=1e-12)
    if initial or order == 1:  # the paper's matching: within 15 % of sigma
        assert abs(last - sigma) <= 0.15 * sigma


def test_control_noise_order2_without_initial_state_is_below_matching():
    """The seed's matching (no initial-state noise) leaves the last point at 0.82 sigma, H = 12."""
    noise = ControlNoise(1.0, order=2, noise_initial_state=False)
    d = noisy_minus_clean(noise, make_scenes(B=1), N_DRAWS)
    assert d[:, :, -1].std(dim=1).mean().item() == pytest.approx(0.818, abs=0.012)


def test_unicycle_last_position_std_matches_documented_values():
    sigma, H, vref = 0.05, 12, 2.0
    noise = ControlNoise(sigma, order="unicycle", reference_speed=vref)
    heading = 0.7
    scenes = straight([vref, 2 * vref, 0.0], H=H, heading=heading)
    d = noisy_minus_clean(noise, scenes, N_DRAWS)[:, :, -1]  # [3, n, 2]
    # heading of the standing vehicle: 0 (it never moves); the others: `heading`
    rot = torch.tensor([heading, heading, 0.0], dtype=torch.float64)
    along = d[..., 0] * torch.cos(rot)[:, None] + d[..., 1] * torch.sin(rot)[:, None]
    side = -d[..., 0] * torch.sin(rot)[:, None] + d[..., 1] * torch.cos(rot)[:, None]
    for i, speed in enumerate([vref, 2 * vref, 0.0]):
        lon, lat = unicycle_last_position_std(sigma, H, speed, vref)
        assert along[i].std().item() == pytest.approx(lon, rel=0.05)
        assert side[i].std().item() == pytest.approx(lat, rel=0.05)
    # at the reference speed both equal the order-2 matching (0.914 sigma for H = 12)
    lon, lat = unicycle_last_position_std(sigma, H, vref, vref)
    assert lon == pytest.approx(lat) == pytest.approx(0.914 * sigma, rel=1e-3)
    # standing vehicle: curvature and heading noise have no effect, only (x0, y0) moves it sideways
    assert unicycle_last_position_std(sigma, H, 0.0, vref)[1] == pytest.approx(sigma / math.sqrt(H))


# ---------------------------------------------------------------------- whitened norm
def test_position_whitened_norm_is_delta_over_sigma():
    scenes = make_scenes(B=4)
    delta = torch.randn(4, 12, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    noise = PositionNoise(0.25)
    w = noise.whitened_norm(scenes, scenes.target_past + delta)
    expected = torch.linalg.vector_norm(delta.flatten(1), dim=1) / 0.25
    assert torch.allclose(w, expected, rtol=1e-12)
    assert torch.equal(noise.whitened_norm(scenes, scenes.target_past), torch.zeros(4, dtype=torch.float64))


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("initial", [True, False])
def test_integrator_whitened_norm_equals_explicit_matrices(order, initial):
    H, dt, sigma = 12, 0.1, 0.4
    scenes = make_scenes(B=5, H=H, dt=dt)
    noise = ControlNoise(sigma, order=order, noise_initial_state=initial)
    delta = torch.randn(5, H, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) * 0.1
    delta[:, :order] = 0.0  # leave the initial state alone, so that the norm is finite either way
    phi_inv = torch.linalg.inv(explicit_phi(order, H, dt))
    s = explicit_stds(sigma, order, H, dt, initial)
    du = phi_inv @ delta  # [5, H, 2]
    keep = s > 0
    expected = torch.linalg.vector_norm((du[:, keep] / s[keep, None]).flatten(1), dim=1)
    got = noise.whitened_norm(scenes, scenes.target_past + delta)
    assert torch.allclose(got, expected, rtol=1e-9)
    # the noise's own draws have whitened norm ||z|| (z the standard normal draw)
    eps = noise.eps(scenes, 1, torch.Generator().manual_seed(3))
    x = noise.apply(scenes, scenes.target_past, eps)
    z = torch.where(noise.stds(scenes) > 0, eps / noise.stds(scenes).clamp(min=1e-300), 0.0)
    expected = torch.linalg.vector_norm(z.flatten(1), dim=1)
    assert torch.allclose(noise.whitened_norm(scenes, x), expected, rtol=1e-9)


@pytest.mark.parametrize("order", [1, 2, "unicycle"])
def test_first_state_shift_is_infinite_without_initial_state_noise(order):
    scenes = make_scenes(B=3)
    free = ControlNoise(0.5, order=order, noise_initial_state=False)
    full = ControlNoise(0.5, order=order, noise_initial_state=True)
    moved = scenes.target_past.clone()
    moved[:, 0] += torch.tensor([1e-3, 0.0], dtype=torch.float64)  # the seed's attack moves p_0
    assert torch.isinf(free.whitened_norm(scenes, moved)).all()
    assert torch.isfinite(full.whitened_norm(scenes, moved)).all()
    # a perturbation of the later points only is finite (for order 2 / unicycle p_1 fixes v_1)
    later = scenes.target_past.clone()
    later[:, 3:] += 0.01
    assert torch.isfinite(free.whitened_norm(scenes, later)).all()
    if order != 1:
        second = scenes.target_past.clone()
        second[:, 1] += 1e-3
        assert torch.isinf(free.whitened_norm(scenes, second)).all()
    # the unperturbed past, also after a float32 round trip through the noise's coordinates
    assert torch.equal(free.whitened_norm(scenes, scenes.target_past), torch.zeros(3, dtype=torch.float64))
    s32 = scenes.detach()
    s32 = Scenes(s32.past.float(), s32.future.float(), s32.dt, target=s32.target)
    roundtrip = free.from_coords(s32, free.to_coords(s32, s32.target_past))
    assert torch.isfinite(free.whitened_norm(s32, roundtrip)).all()


def test_unicycle_whitened_norm_of_its_own_draws_is_norm_of_z():
    scenes = make_scenes(B=6)
    noise = ControlNoise(0.3, order="unicycle")
    eps = noise.eps(scenes, 1, torch.Generator().manual_seed(4))
    x = noise.apply(scenes, scenes.target_past, eps)
    expected = torch.linalg.vector_norm((eps / noise.stds(scenes)).flatten(1), dim=1)
    assert torch.allclose(noise.whitened_norm(scenes, x), expected, rtol=1e-6)


def test_zero_noise_only_when_allowed():
    with pytest.raises(ValueError, match="allow_zero"):
        PositionNoise(0.0)
    zero = PositionNoise(0.0, allow_zero=True)
    scenes = make_scenes(B=2)
    g = torch.Generator().manual_seed(0)
    state = g.get_state()
    d = zero.draw(scenes, 3, g)
    assert torch.equal(g.get_state(), state)  # consumed nothing
    assert torch.equal(d.target_past, scenes.repeat(3).target_past)
    moved = scenes.target_past + 1e-6
    assert torch.isinf(zero.whitened_norm(scenes, moved)).all()
    assert (zero.whitened_norm(scenes, scenes.target_past) == 0).all()


# ---------------------------------------------------------------------- draws: layout, gradients, seeds
@pytest.mark.parametrize(
    "noise",
    [PositionNoise(0.2), ControlNoise(0.2, 1), ControlNoise(0.2, 2), ControlNoise(0.2, "unicycle")],
    ids=repr,
)
def test_draw_layout_is_scene_major_and_only_target_past_noised(noise):
    scenes = make_scenes(B=3)
    scenes.scene_id = torch.tensor([10, 11, 12])
    d = noise.draw(scenes, 4, torch.Generator().manual_seed(0))
    assert d.B == 12
    assert d.scene_id.tolist() == [10] * 4 + [11] * 4 + [12] * 4
    rep = scenes.repeat(4)
    assert torch.equal(d.past[:, 0], rep.past[:, 0])  # the ego is untouched
    assert torch.equal(d.future, rep.future)
    diff = (d.target_past - rep.target_past).abs()
    assert (diff.amax(dim=(1, 2)) > 1e-4).all()  # every copy is noised ...
    assert (diff.amax(dim=(1, 2)) < 5.0).all()  # ... around its own scene (scenes are > 5 m apart)
    one = noise(scenes, torch.Generator().manual_seed(0))
    assert one.B == 3


@pytest.mark.parametrize(
    "noise",
    [PositionNoise(0.2), ControlNoise(0.2, 1), ControlNoise(0.2, 2), ControlNoise(0.2, "unicycle")],
    ids=repr,
)
def test_draw_is_differentiable_and_seeded(noise):
    scenes = make_scenes(B=2)
    past = scenes.past.clone().requires_grad_(True)
    s = Scenes(past, scenes.future, scenes.dt, target=1)
    d = noise.draw(s, 5, torch.Generator().manual_seed(7))
    d.target_past.pow(2).sum().backward()
    assert torch.isfinite(past.grad).all()
    assert past.grad[:, 1].abs().sum() > 0
    if not isinstance(noise, ControlNoise) or noise.order != "unicycle":
        # linear noise: d(noisy)/d(clean) is the identity, so the gradient is 2 * sum of noisy copies
        expected = 2 * d.target_past.detach().reshape(2, 5, 12, 2).sum(dim=1)
        assert torch.allclose(past.grad[:, 1], expected)
    a = noise.draw(scenes, 5, torch.Generator().manual_seed(7)).target_past
    b = noise.draw(scenes, 5, torch.Generator().manual_seed(7)).target_past
    c = noise.draw(scenes, 5, torch.Generator().manual_seed(8)).target_past
    assert torch.equal(a, b) and not torch.equal(a, c)


@pytest.mark.parametrize("order", [1, 2, "unicycle"])
def test_coordinates_round_trip(order):
    noise = ControlNoise(0.1, order=order)
    scenes = make_scenes(B=4)
    u = noise.to_coords(scenes, scenes.target_past)
    assert u.shape == (4, 12, 2)
    assert torch.allclose(noise.from_coords(scenes, u), scenes.target_past, atol=1e-9)


def test_float32_draws_keep_dtype():
    s = make_scenes(B=2)
    s = Scenes(s.past.float(), s.future.float(), s.dt, target=1)
    for noise in (PositionNoise(0.1), ControlNoise(0.1, 2), ControlNoise(0.1, "unicycle")):
        assert noise.draw(s, 3).past.dtype == torch.float32
        assert noise.whitened_norm(s, s.target_past + 0.01).dtype == torch.float32


# ---------------------------------------------------------------------- errors and configs
@pytest.mark.parametrize("sigma", [0.0, -0.1, float("nan"), float("inf"), "abc", None])
def test_bad_sigma_raises(sigma):
    with pytest.raises(ValueError, match="sigma"):
        PositionNoise(sigma)
    with pytest.raises(ValueError, match="sigma"):
        ControlNoise(sigma, order=2)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="order"):
        ControlNoise(0.1, order=3)
    with pytest.raises(ValueError, match="reference_speed"):
        ControlNoise(0.1, order="unicycle", reference_speed=0.0)
    scenes = make_scenes(B=2)
    with pytest.raises(ValueError, match="n >= 1"):
        PositionNoise(0.1).draw(scenes, 0)
    with pytest.raises(ValueError, match=r"perturbed_past: expected shape \[B=2, H=12, 2\]"):
        PositionNoise(0.1).whitened_norm(scenes, torch.zeros(2, 11, 2))
    bad = scenes.target_past.clone()
    bad[1, 3, 0] = float("nan")
    with pytest.raises(ValueError, match="scene 1"):
        ControlNoise(0.1, 1).whitened_norm(scenes, bad)
    short = Scenes(torch.zeros(1, 1, 2, 2), torch.zeros(1, 1, 3, 2), 0.1)
    with pytest.raises(ValueError, match="H=3"):
        ControlNoise(0.1, 2).draw(short, 2)


@pytest.mark.parametrize(
    "noise",
    [
        PositionNoise(0.2),
        ControlNoise(0.3, 2, noise_initial_state=False),
        ControlNoise(0.1, "unicycle", reference_speed=3.0),
        ControlNoise(0.1, "unicycle", min_reference_speed=2.5),
    ],
    ids=repr,
)
def test_config_round_trip(noise):
    again = noise_from_config(noise.config())
    assert type(again) is type(noise) and again.config() == noise.config()
    scenes = make_scenes(B=2)
    assert torch.equal(noise.stds(scenes), again.stds(scenes))


def test_integrator_matrices_match_foundation():
    noise = ControlNoise(0.1, 2)
    phi, inv = noise.matrices(12, 0.1)
    assert torch.allclose(phi, explicit_phi(2, 12, 0.1), atol=1e-15)
    assert torch.allclose(phi, Integrator(2).matrix(12, 0.1))
    assert torch.allclose(inv @ phi, torch.eye(12, dtype=torch.float64), atol=1e-9)


def test_unicycle_observed_reference_speed_matches_each_scene():
    """Default rule: per scene, the mean observed speed (floored); at that speed the last position's
    lateral std is the order-2 matching, 0.914 sigma for H = 12, for slow and fast targets alike."""
    sigma, H = 0.05, 12
    noise = ControlNoise(sigma, order="unicycle")
    assert noise.reference_speed == "observed"
    speeds = [1.5, 8.0, 25.0]
    scenes = straight(speeds, H=H, heading=0.3)
    assert torch.allclose(noise.reference_speeds(scenes), torch.tensor(speeds, dtype=torch.float64))
    d = noisy_minus_clean(noise, scenes, N_DRAWS)[:, :, -1]  # [3, n, 2]
    side = -d[..., 0] * math.sin(0.3) + d[..., 1] * math.cos(0.3)
    for i in range(3):
        assert side[i].std().item() == pytest.approx(0.914 * sigma, rel=0.05)
    # the floor, and the stds of a fixed rule are the same for every scene
    assert float(noise.reference_speeds(straight([0.0], H=H))[0]) == pytest.approx(0.5)
    fixed = ControlNoise(sigma, order="unicycle", reference_speed=2.0).stds(scenes)
    assert torch.equal(fixed[0], fixed[2])
    with pytest.raises(ValueError, match="per scene"):
        noise.component_stds(H, 0.1)
