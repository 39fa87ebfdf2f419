"""Users' own predictors: from_callable, the Predictor protocol, --model MODULE:FACTORY (load_model)."""

from __future__ import annotations

import json
import textwrap

import pytest
import torch
from torch import nn

from attacks import ControlActionAttack, WhitenedL2PGD
from certify.percentile import percentile_certificate
from smoothing import PositionNoise, SmoothedPredictor
from trajcert.cli.model_args import add_model_argument, load_factory, load_model, parse_factory
from trajectories import Scenes
from trajectories.predictors import (
    CallablePredictor,
    ConstantVelocity,
    Predictor,
    as_predictor,
    check_horizon,
    from_callable,
)
from trajectories.training import evaluate, save_checkpoint, train


def moving_scenes(
    B: int = 8,
    A: int = 3,
    H: int = 8,
    T: int = 12,
    dt: float = 0.1,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
    accel: float = 1.0,
) -> Scenes:
    """Agents on gently curving paths (acceleration scale ``accel``); agent 2 missing in scene 0."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(H + T, dtype=torch.float64) * dt
    start = torch.randn(B, A, 1, 2, generator=g, dtype=torch.float64) * 4
    vel = torch.randn(B, A, 1, 2, generator=g, dtype=torch.float64) * 3
    acc = torch.randn(B, A, 1, 2, generator=g, dtype=torch.float64) * accel
    path = (start + vel * t[None, None, :, None] + 0.5 * acc * t[None, None, :, None] ** 2).to(dtype)
    past, future = path[:, :, :H].clone(), path[:, :, H:].clone()
    if A > 2:
        past[0, 2] = float("nan")
        future[0, 2] = float("nan")
    return Scenes(
        past=past,
        future=future,
        dt=dt,
        target=1,
        ego=0,
        scene_id=torch.arange(B) + 100,
        group_id=torch.arange(B) % 4,
    )


def user_cv(past: torch.Tensor, dt: float) -> torch.Tensor:
    """A user's constant velocity, plain torch ops: [B, H, 2] -> [B, 12, 2]."""
    v = (past[:, -1] - past[:, -2]) / dt
    steps = torch.arange(1, 13, dtype=past.dtype, device=past.device) * dt
    return past[:, -1, None] + steps[None, :, None] * v[:, None]


# ------------------------------------------------------------------------------------ from_callable
def test_a_plain_function_becomes_a_predictor_equal_to_constant_velocity():
    s = moving_scenes()
    p = from_callable(user_cv, horizon=12)
    assert isinstance(p, Predictor) and p.horizon == 12 and p.inputs["dt"] and not p.inputs["neighbours"]
    out = p.sample(s, 5)
    assert out.shape == (s.B, 5, 12, 2)
    torch.testing.assert_close(out, ConstantVelocity().sample(s, 5))
    assert not p.trainable


def test_inputs_neighbours_and_k_modes_are_passed_and_tiled():
    s = moving_scenes(A=3)
    seen = {}

    def modes(past, neighbours, dt):  # 3 fixed futures per scene
        seen["neighbours"], seen["dt"] = neighbours, dt
        base = user_cv(past, dt)
        return torch.stack([base, base + 1.0, base + 2.0], dim=1)  # [B, 3, T, 2]

    p = from_callable(modes, 12)
    out = p.sample(s, 7)
    assert seen["dt"] == s.dt
    nb = seen["neighbours"]
    assert nb.shape == (s.B, 2, s.H, 2)  # agents 0 and 2, in order, the target (1) left out
    torch.testing.assert_close(nb[:, 0], s.past[:, 0])
    assert torch.isnan(nb[0, 1]).all()  # the missing agent stays NaN
    cv = ConstantVelocity().sample(s, 1)[:, 0]
    for j in range(7):
        torch.testing.assert_close(out[:, j], cv + float(j % 3))


def test_a_sampling_function_gets_k_and_the_generator():
    s = moving_scenes()

    def noisy(past, k, generator):
        mean = user_cv(past, 0.1)
        return mean[:, None] + torch.randn((past.shape[0], k, 12, 2), generator=generator)

    p = from_callable(noisy, 12)
    assert p.inputs["sampling"]
    a = p.sample(s, 4, generator=torch.Generator().manual_seed(3))
    b = p.sample(s, 4, generator=torch.Generator().manual_seed(3))
    c = p.sample(s, 4, generator=torch.Generator().manual_seed(4))
    assert a.shape == (s.B, 4, 12, 2) and torch.equal(a, b) and not torch.equal(a, c)
    with pytest.raises(ValueError, match="must return k=4 samples"):
        from_callable(
            lambda past, k, generator: user_cv(past, 0.1)[:, None].expand(-1, 2, -1, -1), 12
        ).sample(s, 4)


def test_wrong_shapes_and_bad_arguments_are_refused():
    s = moving_scenes()
    with pytest.raises(ValueError, match=r"expected futures \[B=8, T=12, 2\].*got \(8, 10, 2\)"):
        from_callable(lambda past: past[:, -1:].expand(-1, 10, -1), 12).sample(s, 2)
    with pytest.raises(ValueError, match="horizon"):
        from_callable(user_cv, 0)
    with pytest.raises(ValueError, match="already a Predictor"):
        from_callable(ConstantVelocity(), 12)
    with pytest.raises(ValueError, match="function or a torch.nn.Module"):
        from_callable(42, 12)
    with pytest.raises(ValueError, match="k >= 1"):
        from_callable(user_cv, 12).sample(s, 0)


def test_horizon_mismatch_is_refused_by_check_horizon_and_evaluate():
    p = from_callable(user_cv, 12)
    long = moving_scenes(T=18)
    with pytest.raises(
        ValueError, match="where-it-is: the model 'callable' predicts 12 future steps but the data has T=18"
    ):
        check_horizon(p, long, "where-it-is")
    with pytest.raises(ValueError, match="evaluate: .*predicts 12 future steps.*T=18"):
        evaluate(p, long)
    smoothed = SmoothedPredictor(p, PositionNoise(0.1), n=2)
    with pytest.raises(ValueError, match="predicts 12 future steps"):
        check_horizon(smoothed, long)
    assert check_horizon(p, moving_scenes(T=12)) == 12
    assert check_horizon(ConstantVelocity(), long) == 18  # follows the data


def test_gradients_flow_through_a_differentiable_function():
    s = moving_scenes()
    past = s.past.clone().requires_grad_(True)
    sc = Scenes(past=past, future=s.future, dt=s.dt, target=1, ego=0)
    out = from_callable(user_cv, 12).sample(sc, 3)
    (grad,) = torch.autograd.grad(out.sum(), past)
    target = grad[torch.arange(s.B), 1]
    assert (target[:, -2:].abs().sum(dim=(1, 2)) > 0).all()
    assert (grad[:, 0] == 0).all()  # the ego is not read


class UserNet(nn.Module):
    """A user's module: velocity scaled by a learnable gain (a plain nn.Module, not a Predictor)."""

    horizon = 12

    def __init__(self) -> None:
        super().__init__()
        self.gain = nn.Parameter(torch.tensor(0.5))

    def forward(self, past: torch.Tensor, dt: float) -> torch.Tensor:
        v = (past[:, -1] - past[:, -2]) / dt
        steps = torch.arange(1, 13, dtype=past.dtype) * dt
        return past[:, -1, None] + steps[None, :, None] * (self.gain * v)[:, None]


def test_a_module_is_a_submodule_and_trains():
    s = moving_scenes(B=32, accel=0.0)  # constant velocity: the best gain is 1
    net = UserNet()
    p = as_predictor(net)  # the module's own .horizon
    assert isinstance(p, CallablePredictor) and p.horizon == 12 and p.trainable
    assert set(p.state_dict()) == {"module.gain"}
    p.train()
    assert net.training
    p.eval()
    assert not net.training  # eval and train reach the module
    before = evaluate(p, s)["ade"]
    history = train(p, s, epochs=20, batch_size=32, lr=0.05, progress=False)
    after = evaluate(p, s)["ade"]
    assert len(history["epoch"]) == 20 and after < 0.2 * before, (before, after)
    assert abs(float(net.gain.detach()) - 1.0) < 0.1


def test_as_predictor_forms():
    assert as_predictor((user_cv, 12)).horizon == 12
    assert as_predictor(user_cv, horizon=12).horizon == 12
    cv = ConstantVelocity()
    assert as_predictor(cv) is cv
    with pytest.raises(ValueError, match="has no horizon"):
        as_predictor(user_cv)
    with pytest.raises(ValueError, match=r"expected \(fn, horizon\)"):
        as_predictor((user_cv, 12, 3))
    with pytest.raises(ValueError, match="horizon is 12, expected 18"):
        as_predictor(ConstantVelocity(horizon=12), horizon=18)


# ------------------------------------------------------------------------------------ through the API
def test_a_user_predictor_is_smoothed_attacked_and_certified_like_the_builtin():
    """The user's function gives exactly what the built-in constant velocity gives, at every stage."""
    s = moving_scenes(B=6, dtype=torch.float64)
    user, builtin = from_callable(user_cv, 12), ConstantVelocity()
    noise = PositionNoise(0.2)
    # smoothed
    su = SmoothedPredictor(user, noise, n=16)
    sb = SmoothedPredictor(builtin, noise, n=16)
    a = su.sample(s, 3, generator=torch.Generator().manual_seed(0))
    b = sb.sample(s, 3, generator=torch.Generator().manual_seed(0))
    assert a.shape == (s.B, 3, 12, 2)
    torch.testing.assert_close(a, b)
    # attacked (gradients flow through the user's torch ops), plain and smoothed (EOT)
    for pu, pb in ((user, builtin), (su, sb)):
        ru = WhitenedL2PGD(pu, noise, 1.0, steps=5, k=2, eot_draws=2).run(s)
        rb = WhitenedL2PGD(pb, noise, 1.0, steps=5, k=2, eot_draws=2).run(s)
        torch.testing.assert_close(ru.delta, rb.delta)
        assert ru.feasibility.ok and float(ru.ade.mean()) > float(ru.clean_ade.mean()) + 0.05
    rc = ControlActionAttack(user, d_max=0.5, iterations=5, k=2).run(s)
    assert rc.feasibility.ok and float(rc.ade.mean()) > float(rc.clean_ade.mean())
    # certified
    cu = percentile_certificate(user, s, noise, radii=[0.5], n=200, alpha=0.01, k=1, seed=1)
    cb = percentile_certificate(builtin, s, noise, radii=[0.5], n=200, alpha=0.01, k=1, seed=1)
    assert cu.lower.shape == (s.B, 1, 12, 2) and not cu.abstain.any()
    assert (cu.lower <= cu.upper).all()
    assert (cu.lower == cb.lower).all() and (cu.upper == cb.upper).all()


# ------------------------------------------------------------------------------------ MODULE:FACTORY
USER_MODULE = """
import torch
from torch import nn

LOADED = []


def cv(past, dt):
    v = (past[:, -1] - past[:, -2]) / dt
    steps = torch.arange(1, 13, dtype=past.dtype) * dt
    return past[:, -1, None] + steps[None, :, None] * v[:, None]


def make():
    LOADED.append(1)
    return cv, 12


def make_for(horizon):
    def fn(past, dt):
        v = (past[:, -1] - past[:, -2]) / dt
        steps = torch.arange(1, horizon + 1, dtype=past.dtype) * dt
        return past[:, -1, None] + steps[None, :, None] * v[:, None]
    return fn, horizon


class Gain(nn.Module):
    def __init__(self, horizon, gain=0.5):
        super().__init__()
        self.horizon = horizon
        self.gain = nn.Parameter(torch.tensor(float(gain)))

    def forward(self, past, dt):
        v = (past[:, -1] - past[:, -2]) / dt
        steps = torch.arange(1, self.horizon + 1, dtype=past.dtype) * dt
        return past[:, -1, None] + steps[None, :, None] * (self.gain * v)[:, None]


def gain(horizon, gain=0.5):
    return Gain(horizon, gain)


not_callable = 3
"""


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    name = f"trajcert_user_models_{tmp_path.name.replace('-', '_')}"
    (tmp_path / f"{name}.py").write_text(textwrap.dedent(USER_MODULE))
    monkeypatch.syspath_prepend(str(tmp_path))
    return name


def test_load_model_module_factory(user_module):
    s = moving_scenes(dtype=torch.float64)
    model, info = load_model(f"{user_module}:make", scenes=s)
    assert info == {"kind": "factory", "spec": f"{user_module}:make", "weights": None}
    assert isinstance(model, Predictor) and model.horizon == 12
    torch.testing.assert_close(model.sample(s, 2), ConstantVelocity().sample(s, 2))
    # a factory with a horizon parameter gets the data's
    long = moving_scenes(T=18)
    model, _ = load_model(f"{user_module}:make_for", scenes=long)
    assert model.horizon == 18 and model.sample(long, 1).shape == (long.B, 1, 18, 2)
    # the user's model, smoothed and certified after loading
    cert = percentile_certificate(model, long, PositionNoise(0.1), radii=[0.25], n=100, alpha=0.05, k=1)
    assert cert.lower.shape == (long.B, 1, 18, 2) and torch.isfinite(torch.as_tensor(cert.upper)).all()
    # a fixed-horizon factory on data of another length is refused
    with pytest.raises(
        ValueError, match=r"--model .*:make: the model .* predicts 12 future steps but the data has T=18"
    ):
        load_model(f"{user_module}:make", scenes=long)


def test_load_model_other_forms_and_errors(user_module, tmp_path):
    model, info = load_model("cv")
    assert isinstance(model, ConstantVelocity) and info["kind"] == "builtin"
    with pytest.raises(ValueError, match="an untrained 'cvae' cannot be used"):
        load_model("cvae")
    d = save_checkpoint(ConstantVelocity(spread=0.3), tmp_path / "ckpt")
    model, info = load_model(str(d))
    assert info["kind"] == "checkpoint" and model.spread == 0.3
    with pytest.raises(ValueError, match="not a checkpoint directory, a built-in model"):
        load_model(str(tmp_path / "nowhere"))
    with pytest.raises(ValueError, match="cannot import module 'no_such_module_xyz'"):
        load_model("no_such_module_xyz:make")
    with pytest.raises(ValueError, match="has no attribute 'missing'"):
        load_model(f"{user_module}:missing")
    with pytest.raises(ValueError, match="not a callable factory"):
        load_model(f"{user_module}:not_callable")
    with pytest.raises(ValueError, match=r"cannot be called with \[.horizon., .wings.\]"):
        load_factory(f"{user_module}:gain", horizon=12, config={"wings": 1})
    with pytest.raises(ValueError, match="--weights is for"):
        load_model("cv", weights=d)
    assert parse_factory("a.b:c.d") == ("a.b", "c.d") and parse_factory("runs/x") is None


def test_factory_weights_round_trip_and_checkpoints_never_import_code(user_module, tmp_path):
    s = moving_scenes(dtype=torch.float64)
    model, _ = load_model(f"{user_module}:gain", scenes=s, config={"gain": 0.8})
    assert float(model.module.gain.detach()) == pytest.approx(0.8)
    d = save_checkpoint(model, tmp_path / "trained", extra={"factory": f"{user_module}:gain"})
    with pytest.raises(
        ValueError, match=f"weights of your own model {user_module}:gain; load them with --model"
    ):
        load_model(str(d))
    again, info = load_model(f"{user_module}:gain", scenes=s, weights=d)
    assert float(again.module.gain.detach()) == pytest.approx(0.8) and info["weights"] == str(d)
    torch.testing.assert_close(again.sample(s, 1), model.sample(s, 1))


def test_add_model_argument_documents_the_opt_in():
    import argparse

    parser = argparse.ArgumentParser()
    add_model_argument(parser)
    text = " ".join(parser.format_help().split())
    assert "MODULE:FACTORY" in text and "RUNS ITS CODE" in text and "--weights" in text
    args = parser.parse_args(["--model", "cv"])
    assert args.model == "cv" and args.weights is None
    assert json.dumps(vars(args), default=str)
