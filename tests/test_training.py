"""Training loop, evaluation, checkpoints and the ``trajcert train`` command."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest
import torch
from torch import nn

from trajcert.cli import main
from trajectories import Scenes
from trajectories.predictors import CVAE, ConstantVelocity, MultiModal, Predictor
from trajectories.training import build_model, evaluate, load_checkpoint, save_checkpoint, train


def tiny_scenes(B: int = 24, H: int = 8, T: int = 12, seed: int = 0) -> Scenes:
    """Two agents on gently curving paths (a learnable, non-constant-velocity future)."""
    g = torch.Generator().manual_seed(seed)
    dt = 0.1
    t = torch.arange(H + T, dtype=torch.float32) * dt
    start = torch.randn(B, 2, 1, 2, generator=g) * 3
    vel = torch.randn(B, 2, 1, 2, generator=g) * 2
    acc = torch.randn(B, 2, 1, 2, generator=g)
    path = start + vel * t[None, None, :, None] + 0.5 * acc * t[None, None, :, None] ** 2
    return Scenes(past=path[:, :, :H], future=path[:, :, H:], dt=dt, target=1, ego=0,
                  group_id=torch.arange(B) % 3)


class Linear(Predictor):
    """A tiny trainable predictor that records the batches its loss sees."""

    name = "test-linear"

    def __init__(self, horizon: int = 12) -> None:
        super().__init__()
        self.horizon = horizon
        self.w = nn.Parameter(torch.zeros(2))
        self.seen: list[torch.Tensor] = []

    def sample(self, scenes: Scenes, k: int, generator: torch.Generator | None = None) -> torch.Tensor:
        p = scenes.target_past
        v = (p[:, -1] - p[:, -2]) / scenes.dt
        t = torch.arange(1, self.horizon + 1, dtype=p.dtype) * scenes.dt
        out = p[:, -1, None] + t[None, :, None] * (v[:, None] * (1 + self.w))
        return out[:, None].expand(-1, k, -1, -1)

    def loss(self, scenes: Scenes) -> torch.Tensor:
        self.seen.append(scenes.target_past.detach().clone())
        err = self.sample(scenes, 1)[:, 0] - scenes.target_future
        return err.pow(2).nanmean()


@pytest.mark.parametrize("name", ["cvae", "multimodal"])
def test_a_few_steps_reduce_the_loss(name):
    scenes = tiny_scenes(B=16)
    small = {"cvae": {"hidden": 16, "neighbour_hidden": 8, "latents": 4},
             "multimodal": {"hidden": 16, "heads": 2, "layers": 1}}[name]
    model = build_model(name, seed=0, **small)
    with torch.no_grad():
        before = float(model.loss(scenes))
    history = train(model, scenes, epochs=15, batch_size=scenes.B, lr=1e-2, progress=False)
    with torch.no_grad():
        after = float(model.loss(scenes))
    assert len(history["train_loss"]) == 15 and all(math.isfinite(x) for x in history["train_loss"])
    assert after < before - 0.1 * abs(before), (before, after)


def test_training_is_seeded_and_restores_the_global_rng():
    scenes = tiny_scenes(B=8)
    states = []
    for seed in (0, 0, 1):
        model = build_model("multimodal", seed=seed, hidden=8, heads=2, layers=1)
        state = torch.random.get_rng_state()
        train(model, scenes, epochs=1, batch_size=4, seed=seed, progress=False)
        assert torch.equal(torch.random.get_rng_state(), state)
        states.append(model.state_dict())
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])
    assert any(not torch.equal(states[0][k], states[2][k]) for k in states[0])


def test_constant_velocity_returns_immediately():
    history = train(ConstantVelocity(), tiny_scenes(), tiny_scenes(seed=1), epochs=5, progress=False)
    assert history["epoch"] == [] and history["train_loss"] == []


def test_noise_is_applied_once_per_batch_with_a_generator(tmp_path):
    scenes = tiny_scenes(B=10)
    calls: list[tuple[int, Any]] = []

    def noise(batch: Scenes, generator: torch.Generator) -> Scenes:
        calls.append((batch.B, generator))
        eps = torch.randn(batch.target_past.shape, generator=generator)
        return batch.with_target_past(batch.target_past + 0.01 * eps)

    model = Linear()
    history = train(model, scenes, scenes, epochs=2, batch_size=4, noise=noise, progress=False,
                    log=tmp_path / "log.jsonl")
    assert [b for b, _ in calls] == [4, 4, 2] * 2  # one draw per batch, 3 batches per epoch
    assert all(isinstance(g, torch.Generator) for _, g in calls)
    assert len(model.seen) == 6
    # the model trained on the noisy batches, not the clean ones
    clean = scenes.target_past
    for past in model.seen:
        dist = (past[:, None] - clean[None]).flatten(2).norm(dim=-1).min(dim=1).values
        assert (dist > 1e-4).all() and (dist < 1.0).all()
    lines = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [1, 2] and history["epoch"] == [1, 2]
    assert all(math.isfinite(r["val_ade"]) for r in lines)


def test_evaluate_hand_computed():
    # target moves at 1 m/s along x; its future keeps going: ConstantVelocity is exact
    dt = 0.1
    past = torch.zeros(2, 1, 4, 2)
    past[..., 0] = torch.arange(4) * dt
    future = torch.zeros(2, 1, 3, 2)
    future[..., 0] = (4 + torch.arange(3)) * dt
    future[1, 0, :, 1] = 0.3  # scene 1 is 0.3 m off sideways at every step
    future[1, 0, 2] = float("nan")  # and its last step is missing
    s = Scenes(past=past, future=future, dt=dt, target=0)
    out = evaluate(ConstantVelocity(), s, k=3)
    assert out["n"] == 2 and out["k"] == 3
    assert out["ade"] == pytest.approx(0.15, abs=1e-6)
    assert out["min_ade"] == pytest.approx(0.15, abs=1e-6)
    assert out["fde"] == pytest.approx(0.15, abs=1e-6)  # (0 + 0.3) / 2 at each scene's last observed step


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    for model in (CVAE(hidden=16, neighbour_hidden=8, latents=5), MultiModal(hidden=16, heads=2, layers=1),
                  ConstantVelocity(spread=0.5)):
        with torch.no_grad():
            for p in model.parameters():
                p.add_(torch.randn_like(p) * 0.1)
        d = tmp_path / model.name
        save_checkpoint(model, d, extra={"noise": {"kind": "position", "sigma": 0.1}})
        spec = json.loads((d / "config.json").read_text())
        assert spec["name"] == model.name and spec["config"] == model.config()
        loaded, info = load_checkpoint(d)
        assert type(loaded) is type(model) and info["extra"]["noise"]["sigma"] == 0.1
        s = tiny_scenes(B=4)
        a = model.eval().sample(s, 3, generator=torch.Generator().manual_seed(0))
        b = loaded.sample(s, 3, generator=torch.Generator().manual_seed(0))
        assert torch.equal(a, b)


def test_checkpoint_errors_name_the_file(tmp_path):
    model = CVAE(hidden=16, neighbour_hidden=8, latents=5)
    d = save_checkpoint(model, tmp_path / "ok")
    # missing files
    with pytest.raises(ValueError, match="missing checkpoint file .*config.json"):
        load_checkpoint(tmp_path / "nowhere")
    (tmp_path / "nomodel").mkdir()
    (tmp_path / "nomodel" / "config.json").write_text((d / "config.json").read_text())
    with pytest.raises(ValueError, match="missing checkpoint file .*model.pt"):
        load_checkpoint(tmp_path / "nomodel")
    # a corrupt model file
    bad = save_checkpoint(model, tmp_path / "corrupt")
    (bad / "model.pt").write_bytes(b"\x00not a torch file" * 10)
    with pytest.raises(ValueError, match="corrupt model file .*model.pt"):
        load_checkpoint(bad)
    # a corrupt config
    bad = save_checkpoint(model, tmp_path / "badjson")
    (bad / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupt config file .*config.json"):
        load_checkpoint(bad)
    # a state dict that does not match the config (different hidden size)
    bad = save_checkpoint(model, tmp_path / "mismatch")
    spec = json.loads((bad / "config.json").read_text())
    spec["config"]["hidden"] = 32
    (bad / "config.json").write_text(json.dumps(spec))
    with pytest.raises(ValueError, match="model.pt does not match the 'cvae' model"):
        load_checkpoint(bad)
    # a config naming another model
    spec["name"], spec["config"] = "multimodal", {}
    (bad / "config.json").write_text(json.dumps(spec))
    with pytest.raises(ValueError, match="does not match the 'multimodal' model"):
        load_checkpoint(bad)
    # an unknown model or argument
    spec["name"], spec["config"] = "cvae", {"wings": 2}
    (bad / "config.json").write_text(json.dumps(spec))
    with pytest.raises(ValueError, match="config.json does not build a model"):
        load_checkpoint(bad)


def test_cli_train_on_tiny_synthetic_data(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["train", "--data", "synthetic", "--model", "multimodal", "--epochs", "1", "--max-train", "64",
               "--out", str(out), "--no-progress", "--model-config", '{"hidden": 16, "heads": 2, "layers": 1}'])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "ADE" in printed and "minADE_6" in printed and "FDE" in printed
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["n_train"] == 64 and metrics["epochs"] == 1 and metrics["smoothing"] is None
    assert all(math.isfinite(metrics[k]) for k in ("ade", "min_ade_6", "fde"))
    assert metrics["min_ade_6"] <= metrics["ade"] + 1e-9
    model, info = load_checkpoint(out)
    assert isinstance(model, MultiModal) and info["extra"]["data"] == "synthetic"
    assert len((out / "history.jsonl").read_text().splitlines()) == 1


def test_cli_train_with_smoothing_records_the_noise(tmp_path):
    out = tmp_path / "pos"
    rc = main(["train", "--data", "synthetic", "--model", "cvae", "--epochs", "1", "--max-train", "32",
               "--smoothing", "pos", "--sigma", "0.1", "--out", str(out), "--no-progress",
               "--model-config", '{"hidden": 16, "neighbour_hidden": 8, "latents": 4}'])
    assert rc == 0
    _, info = load_checkpoint(out)
    assert info["extra"]["noise"] == {"kind": "position", "sigma": 0.1}
    with pytest.raises(SystemExit, match="--sigma"):
        main(["train", "--data", "synthetic", "--model", "cv", "--smoothing", "ctrl", "--out", str(tmp_path / "x")])


def test_cosine_schedule_and_bad_arguments():
    scenes = tiny_scenes(B=8)
    model = build_model("multimodal", seed=0, hidden=8, heads=2, layers=1)
    history = train(model, scenes, epochs=2, batch_size=4, lr_schedule="cosine", progress=False)
    assert len(history["epoch"]) == 2
    with pytest.raises(ValueError, match="lr_schedule"):
        train(model, scenes, epochs=1, lr_schedule="warp", progress=False)
    with pytest.raises(ValueError, match="batch_size"):
        train(model, scenes, epochs=1, batch_size=0, progress=False)
