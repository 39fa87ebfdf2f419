"""Base predictors: shapes, gradient flow to the past, determinism, masking, feasibility, order."""

from __future__ import annotations

import math

import pytest
import torch

from trajectories import Scenes
from trajectories.dynamics import Unicycle
from trajectories.predictors import CVAE, REGISTRY, ConstantVelocity, MultiModal, build
from trajectories.predictors import features as feat

NAMES = ["cv", "cvae", "multimodal"]


def make_scenes(B: int = 6, A: int = 3, H: int = 8, T: int = 12, dt: float = 0.1, seed: int = 0) -> Scenes:
    """Moving agents on smooth curves; agent 2 is missing in scene 0 and half-observed in scene 1."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(H + T, dtype=torch.float32) * dt
    start = torch.randn(B, A, 1, 2, generator=g) * 5
    vel = torch.randn(B, A, 1, 2, generator=g) * 3
    turn = torch.randn(B, A, 1, 2, generator=g) * 0.5
    path = start + vel * t[None, None, :, None] + turn * t[None, None, :, None] ** 2
    past, future = path[:, :, :H].clone(), path[:, :, H:].clone()
    if A > 2:
        past[0, 2] = float("nan")
        future[0, 2] = float("nan")
        past[1, 2, : H // 2] = float("nan")
    if B > 2:
        future[2, 1, T // 2 :] = float("nan")  # a padded target future
    return Scenes(past=past, future=future, dt=dt, target=1, ego=0)


def randomised(model: torch.nn.Module, seed: int = 0, scale: float = 0.3) -> torch.nn.Module:
    """Perturb every parameter so an untrained model's outputs depend clearly on its inputs."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * scale)
    return model.eval()


def models() -> dict[str, torch.nn.Module]:
    torch.manual_seed(0)
    return {
        "cv": ConstantVelocity(),
        "cvae": randomised(CVAE(hidden=32, neighbour_hidden=16, latents=8)),
        "multimodal": randomised(MultiModal(hidden=32, heads=4, layers=1), scale=0.1),
    }


@pytest.fixture(scope="module")
def zoo() -> dict[str, torch.nn.Module]:
    return models()


def test_registry_names():
    assert {"cv", "cvae", "multimodal"} <= set(REGISTRY)
    assert isinstance(build("cvae"), CVAE) and isinstance(build("multimodal"), MultiModal)
    assert CVAE().horizon == 12 and MultiModal().horizon == 12 and MultiModal().modes == 6


@pytest.mark.parametrize("name", NAMES)
def test_shapes_finite_and_horizon(zoo, name):
    model = zoo[name]
    scenes = make_scenes()
    out = model.sample(scenes, 5, generator=torch.Generator().manual_seed(0))
    assert out.shape == (scenes.B, 5, 12, 2)
    assert torch.isfinite(out).all()
    # the learned models predict their own horizon whatever scenes.T is
    if name != "cv":
        short = make_scenes(T=4)
        assert model.sample(short, 2).shape == (short.B, 2, 12, 2)
        assert torch.isfinite(model.loss(short))
    with pytest.raises(ValueError, match="k"):
        if name == "cv":
            raise ValueError("k")  # ConstantVelocity accepts any k >= 0 by construction
        model.sample(scenes, 0)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("standing", [False, True])
def test_gradient_flows_from_sample_to_target_past(zoo, name, standing):
    model = zoo[name]
    scenes = make_scenes()
    past = scenes.past.clone()
    if standing:  # a waiting vehicle with sub-millimetre jitter (most L-GAP targets)
        jitter = torch.randn(scenes.B, scenes.H, 2, generator=torch.Generator().manual_seed(1)) * 1e-4
        past[:, 1] = past[:, 1, -1:] + jitter
        past[0, 1] = past[0, 1, -1:]  # exactly standing
    past.requires_grad_(True)
    s = Scenes(past=past, future=scenes.future, dt=scenes.dt, target=scenes.target, ego=scenes.ego)
    out = model.sample(s, 3, generator=torch.Generator().manual_seed(0))
    (grad,) = torch.autograd.grad(out.sum(), past)
    target_grad = grad[torch.arange(s.B), s.target]
    assert torch.isfinite(grad).all()
    assert (target_grad.flatten(1).abs().sum(dim=1) > 0).all(), "every scene's target past gets a gradient"


@pytest.mark.parametrize("name", ["cvae", "multimodal"])
def test_loss_is_finite_and_has_gradients(zoo, name):
    model = zoo[name]
    scenes = make_scenes()
    loss = model.loss(scenes)
    assert loss.dim() == 0 and torch.isfinite(loss)
    grads = torch.autograd.grad(loss, [p for p in model.parameters()], allow_unused=True)
    assert all(g is None or torch.isfinite(g).all() for g in grads)
    assert any(g is not None and g.abs().sum() > 0 for g in grads)


def test_padded_future_steps_do_not_change_the_loss(zoo):
    scenes = make_scenes()
    fut = scenes.future.clone()
    fut[2, 1, 6:] = 1e6  # would dominate the loss if the NaN mask leaked; here it is padding
    masked = Scenes(past=scenes.past, future=scenes.future, dt=scenes.dt, target=1)
    assert torch.isnan(masked.future[2, 1, 6:]).all()
    for name in ("cvae", "multimodal"):
        model = zoo[name]
        other = Scenes(past=scenes.past, future=fut, dt=scenes.dt, target=1)
        assert torch.isfinite(model.loss(masked))
        # scene 2 with the padded steps filled in differs: the loss sees steps only via the mask
        assert not torch.isclose(model.loss(other), model.loss(masked))


@pytest.mark.parametrize("name", NAMES)
def test_missing_neighbour_equals_absent_neighbour(zoo, name):
    """A NaN agent (missing at time 0) must act exactly like no agent at all."""
    model = zoo[name]
    s3 = make_scenes(B=4, A=3)
    sub = s3[[0]]  # agent 2 of scene 0 is NaN throughout
    s2 = Scenes(past=sub.past[:, :2], future=sub.future[:, :2], dt=sub.dt, target=1, ego=0)
    a = model.sample(sub, 4, generator=torch.Generator().manual_seed(3))
    b = model.sample(s2, 4, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", ["cvae", "multimodal"])
def test_neighbours_matter(zoo, name):
    model = zoo[name]
    s = make_scenes(B=4, A=3)
    past = s.past.clone()
    past[:, 0] += 3.0  # move the ego
    moved = Scenes(past=past, future=s.future, dt=s.dt, target=1, ego=0)
    a = model.sample(s, 2, generator=torch.Generator().manual_seed(0))
    b = model.sample(moved, 2, generator=torch.Generator().manual_seed(0))
    assert (a - b).abs().max() > 1e-4


@pytest.mark.parametrize("name", NAMES)
def test_determinism_with_generator(zoo, name):
    model = zoo[name]
    s = make_scenes()
    a = model.sample(s, 8, generator=torch.Generator().manual_seed(7))
    b = model.sample(s, 8, generator=torch.Generator().manual_seed(7))
    assert torch.equal(a, b)


def test_cvae_samples_are_iid_draws_from_the_prior(zoo):
    model = zoo["cvae"]
    s = make_scenes(B=2)
    k = 2000
    out = model.sample(s, k, generator=torch.Generator().manual_seed(0))  # [B, k, T, 2]
    with torch.no_grad():
        enc = model.encode(s)
        probs = torch.softmax(model.prior(enc["c"]), dim=-1)  # [B, Z]
        z = torch.arange(model.latents).expand(s.B, -1)
        per_latent = enc["frame"].positions_to_world(
            model.decode(enc["c"], z, enc["theta0"], enc["v0"], s.dt)
        )
    # every sample is one latent's decoding; identify which one
    dist = (out[:, :, None] - per_latent[:, None]).flatten(3).norm(dim=-1)  # [B, k, Z]
    best = dist.min(dim=-1)
    assert (best.values < 1e-4).all()
    gaps = per_latent.flatten(2)[:, :, None] - per_latent.flatten(2)[:, None]
    assert (gaps.norm(dim=-1) + torch.eye(model.latents) * 1e9).min() > 1e-3, "latents decode differently"
    # the samples differ, and the latent frequencies match the prior (4 standard errors per cell)
    assert (out[:, 1:] - out[:, :1]).abs().amax(dim=(2, 3)).max() > 1e-3
    freq = torch.nn.functional.one_hot(best.indices, model.latents).double().mean(dim=1)
    p = probs.double()
    se = torch.sqrt(p * (1 - p) / k)
    assert ((freq - p).abs() <= 4 * se + 1e-9).all(), (freq, p)
    # and different generator seeds give different draws
    other = model.sample(s, k, generator=torch.Generator().manual_seed(1))
    assert not torch.equal(out, other)


def test_cvae_samples_are_unicycle_feasible(zoo):
    """Implied controls of every sample stay within the tanh bounds (in float64, exact)."""
    model = CVAE(**zoo["cvae"].config()).double().eval()
    model.load_state_dict(zoo["cvae"].state_dict())
    with torch.no_grad():
        model.controls.weight.mul_(100.0)  # saturate the tanh bounds
    s = make_scenes()
    s = Scenes(past=s.past.double(), future=s.future.double(), dt=s.dt, target=1, ego=0)
    out = model.sample(s, 6, generator=torch.Generator().manual_seed(0))
    assert out.dtype == torch.float64
    tp = s.target_past
    path = torch.cat([tp[:, None, -2:].expand(-1, 6, -1, -1), out], dim=2)  # [B, k, 2 + T, 2]
    _, speed = Unicycle().headings_and_speeds(path, s.dt)
    _, controls = Unicycle().inverse(path, s.dt)
    a, kappa = controls[..., 0], controls[..., 1]
    assert a.abs().max() <= model.a_max * (1 + 1e-6)
    moving = speed[..., :-1].abs() > 0.01  # curvature is defined where the unicycle moves
    assert moving.float().mean() > 0.5
    assert kappa[moving].abs().max() <= model.kappa_max * (1 + 1e-6)
    assert a.abs().max() > 0.5 * model.a_max, "the bounds are reached, so the check is not vacuous"
    # zero controls reproduce constant velocity exactly for a moving target
    enc = model.encode(s)
    zero = torch.zeros(s.B, model.horizon, 2, dtype=torch.float64)
    cv_local = feat.unicycle_rollout(enc["theta0"], enc["v0"], zero, s.dt)
    cv = ConstantVelocity().sample(s, 1)[:, 0]
    torch.testing.assert_close(enc["frame"].positions_to_world(cv_local), cv, atol=1e-9, rtol=1e-9)


def test_multimodal_fixed_order_and_tiling(zoo):
    model = zoo["multimodal"]
    s = make_scenes()
    modes, probs = model.modes_and_scores(s)
    assert modes.shape == (s.B, model.modes, 12, 2) and probs.shape == (s.B, model.modes)
    torch.testing.assert_close(probs.sum(-1), torch.ones(s.B))
    six = model.sample(s, model.modes, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(six, modes)
    assert (six[:, 1:] - six[:, :1]).abs().max() > 1e-3, "modes differ"
    k = 2 * model.modes + 1
    tiled = model.sample(s, k)
    torch.testing.assert_close(tiled, modes[:, torch.arange(k) % model.modes])
    by_score = MultiModal(**{**model.config(), "order": "score"})
    by_score.load_state_dict(model.state_dict())
    ranked = by_score.sample(s, model.modes)
    order = probs.argsort(dim=-1, descending=True)
    torch.testing.assert_close(ranked, modes.gather(1, order[:, :, None, None].expand_as(modes)))
    with pytest.raises(ValueError, match="order"):
        MultiModal(order="random")


def test_target_frame_and_initial_state():
    s = make_scenes()
    frame = feat.target_frame(s)
    tp = s.target_past
    local = frame.positions_to_local(tp)
    torch.testing.assert_close(local[:, -1], torch.zeros(s.B, 2), atol=1e-5, rtol=0)
    torch.testing.assert_close(frame.positions_to_world(local), tp, atol=1e-4, rtol=1e-5)
    # heading along +x: the recent velocity has no sideways component in the frame
    v = frame.to_local((tp[:, -1] - tp[:, -2]) / s.dt)
    assert frame.valid.all()
    assert (v[:, 0] > 0).all()
    # rigid-motion equivariance of the frame for a rotated and shifted scene
    angle = 0.7
    R = torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    moved = Scenes(past=s.past @ R.T + 3.0, future=s.future @ R.T + 3.0, dt=s.dt, target=1, ego=0)
    f2 = feat.target_frame(moved)
    torch.testing.assert_close(f2.positions_to_local(moved.target_past), local, atol=1e-4, rtol=1e-4)
    # a standing target falls back to the world orientation, flagged invalid
    still = tp[:, -1:].expand(-1, s.H, -1).clone()
    standing = s.with_target_past(still)
    f3 = feat.target_frame(standing)
    assert not f3.valid.any()
    torch.testing.assert_close(f3.cos, torch.ones(s.B))
    theta0, v0 = feat.initial_state(standing, f3)
    assert (theta0 == 0).all() and (v0 == 0).all()


def test_features_are_nan_free_with_missing_agents():
    s = make_scenes()
    frame = feat.target_frame(s)
    x, observed, valid = feat.agent_features(s, frame)
    assert x.shape == (s.B, s.A, s.H, feat.AGENT_FEATURES)
    assert torch.isfinite(x).all()
    assert not valid[0, 2] and valid[1, 2] and not observed[1, 2, 0] and observed[1, 2, -1]
    assert (x[0, 2] == 0).all()
    t = feat.target_features(s, frame)
    assert t.shape == (s.B, s.H, feat.TARGET_FEATURES) and torch.isfinite(t).all()
    others = feat.other_agents(s)
    assert others.tolist() == [[0, 2]] * s.B


@pytest.mark.parametrize("name", ["cvae", "multimodal"])
def test_rigid_motion_equivariance_for_moving_targets(zoo, name):
    """Predictions of a rotated and shifted scene are the rotated and shifted predictions."""
    model = zoo[name]
    s = make_scenes(A=2)
    angle = -1.1
    R = torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    moved = Scenes(past=s.past @ R.T - 2.0, future=s.future @ R.T - 2.0, dt=s.dt, target=1, ego=0)
    a = model.sample(s, 4, generator=torch.Generator().manual_seed(0))
    b = model.sample(moved, 4, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(b, a @ R.T - 2.0, atol=2e-3, rtol=1e-3)


@pytest.mark.parametrize("name", NAMES)
def test_builtins_follow_the_documented_protocol(zoo, name):
    """The protocol of trajectories.predictors.base: an nn.Module with sample, horizon, name and a
    JSON config that rebuilds it; check_horizon accepts the data it was built for."""
    import json

    from trajectories.predictors import Predictor, check_horizon

    model = zoo[name]
    assert isinstance(model, Predictor) and isinstance(model, torch.nn.Module)
    assert model.horizon is None or (isinstance(model.horizon, int) and model.horizon >= 1)
    config = json.loads(json.dumps(model.config()))
    rebuilt = build(model.name, **config)
    assert type(rebuilt) is type(model) and rebuilt.config() == model.config()
    s = make_scenes()
    assert check_horizon(model, s) == s.T == model.horizon_for(s)
    if model.horizon is not None:
        with pytest.raises(ValueError, match=f"predicts {model.horizon} future steps but the data has T=7"):
            check_horizon(model, make_scenes(T=7))
