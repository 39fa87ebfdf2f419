"""Training loop, evaluation, checkpoints and the ``trajcert train`` command."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest
import torch
from torch import nn

from smoothing import PositionNoise, SmoothedPredictor
from trajcert.cli import main
from trajectories import Scenes
from trajectories.predictors import CVAE, ConstantVelocity, MultiModal, Predictor
from trajectories.training import build_model, evaluate, load_checkpoint, save_checkpoint, train


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of ``trajcert.cli.main(argv)`` (argparse exits count too)."""
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code if isinstance(exc.code, int) else 1
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def tiny_scenes(B: int = 24, H: int = 8, T: int = 12, seed: int = 0) -> Scenes:
    """Two agents on gently curving paths (a learnable, non-constant-velocity future)."""
    g = torch.Generator().manual_seed(seed)
    dt = 0.1
    t = torch.arange(H + T, dtype=torch.float32) * dt
    start = torch.randn(B, 2, 1, 2, generator=g) * 3
    vel = torch.randn(B, 2, 1, 2, generator=g) * 2
    acc = torch.randn(B, 2, 1, 2, generator=g)
    path = start + vel * t[None, None, :, None] + 0.5 * acc * t[None, None, :, None] ** 2
    return Scenes(
        past=path[:, :, :H], future=path[:, :, H:], dt=dt, target=1, ego=0, group_id=torch.arange(B) % 3
    )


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
    small = {
        "cvae": {"hidden": 16, "neighbour_hidden": 8, "latents": 4},
        "multimodal": {"hidden": 16, "heads": 2, "layers": 1},
    }[name]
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
    history = train(
        model, scenes, scenes, epochs=2, batch_size=4, noise=noise, progress=False, log=tmp_path / "log.jsonl"
    )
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
    for model in (
        CVAE(hidden=16, neighbour_hidden=8, latents=5),
        MultiModal(hidden=16, heads=2, layers=1),
        ConstantVelocity(spread=0.5),
    ):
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
    rc = main(
        [
            "train",
            "--data",
            "synthetic",
            "--model",
            "multimodal",
            "--epochs",
            "1",
            "--max-train",
            "64",
            "--out",
            str(out),
            "--no-progress",
            "--model-config",
            '{"hidden": 16, "heads": 2, "layers": 1}',
        ]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    assert "ADE" in printed and "minADE_6" in printed and "FDE" in printed
    metrics = json.loads((out / "metrics.json").read_text())
    # --max-train 64 scenes, of which whole subjects (about 15%) are the validation split
    assert metrics["n_train"] + metrics["n_val"] == 64 and 0 < metrics["n_val"] < 20
    assert metrics["epochs"] == 1 and metrics["best_epoch"] == 1 and metrics["smoothing"] is None
    assert metrics["horizon"] == 12 and metrics["n_nonfinite"] == 0
    assert all(math.isfinite(metrics[k]) for k in ("ade", "min_ade_6", "fde"))
    assert metrics["min_ade_6"] <= metrics["ade"] + 1e-9
    model, info = load_checkpoint(out)
    assert isinstance(model, MultiModal) and info["extra"]["data"] == "synthetic"
    (line,) = [json.loads(x) for x in (out / "history.jsonl").read_text().splitlines()]
    assert line["epoch"] == 1 and math.isfinite(line["train_loss"]) and math.isfinite(line["val_min_ade"])


def test_cli_train_with_smoothing_records_the_noise(tmp_path):
    out = tmp_path / "pos"
    rc = main(
        [
            "train",
            "--data",
            "synthetic",
            "--model",
            "cvae",
            "--epochs",
            "1",
            "--max-train",
            "32",
            "--smoothing",
            "pos",
            "--sigma",
            "0.1",
            "--out",
            str(out),
            "--no-progress",
            "--model-config",
            '{"hidden": 16, "neighbour_hidden": 8, "latents": 4}',
        ]
    )
    assert rc == 0
    _, info = load_checkpoint(out)
    assert info["extra"]["noise"] == {"kind": "position", "sigma": 0.1}


def test_cli_train_refuses_smoothing_without_sigma(tmp_path, capsys):
    rc, _, err = run_cli(
        [
            "train",
            "--data",
            "synthetic",
            "--model",
            "cv",
            "--smoothing",
            "ctrl",
            "--out",
            str(tmp_path / "x"),
        ],
        capsys,
    )
    assert rc == 2 and "--sigma" in err and "Traceback" not in err


def test_cosine_schedule_and_bad_arguments():
    scenes = tiny_scenes(B=8)
    model = build_model("multimodal", seed=0, hidden=8, heads=2, layers=1)
    history = train(model, scenes, epochs=2, batch_size=4, lr_schedule="cosine", progress=False)
    assert len(history["epoch"]) == 2
    with pytest.raises(ValueError, match="lr_schedule"):
        train(model, scenes, epochs=1, lr_schedule="warp", progress=False)
    with pytest.raises(ValueError, match="batch_size"):
        train(model, scenes, epochs=1, batch_size=0, progress=False)


# ------------------------------------------------------------------------------------ model selection
def straight_scenes(B: int, speed_factor: float, seed: int = 0, T: int = 12) -> Scenes:
    """Targets moving straight at constant velocity v in the past; their future moves at
    ``speed_factor * v`` (so :class:`Linear`'s best ``w`` is ``speed_factor - 1``)."""
    g = torch.Generator().manual_seed(seed)
    dt, H = 0.1, 8
    start = torch.randn(B, 2, 1, 2, generator=g) * 3
    vel = torch.randn(B, 2, 1, 2, generator=g) * 2 + 1
    past = start + vel * (torch.arange(H, dtype=torch.float32) * dt)[None, None, :, None]
    steps = torch.arange(1, T + 1, dtype=torch.float32) * dt
    future = past[:, :, -1:] + speed_factor * vel * steps[None, None, :, None]
    return Scenes(past=past, future=future, dt=dt, target=1, ego=0, group_id=torch.arange(B) % 4)


def test_early_stopping_keeps_the_best_epochs_weights(tmp_path):
    """Training pulls w towards 1 (futures at twice the speed), validation is best at w = 0:
    starting at w = -0.55, validation improves for a few epochs, then gets worse."""
    fit, val = straight_scenes(32, 2.0), straight_scenes(16, 1.0, seed=1)
    model = Linear()
    with torch.no_grad():
        model.w.fill_(-0.55)
    weights: dict[int, torch.Tensor] = {}
    records: list[dict] = []

    def log(record: dict) -> None:  # called after the epoch's validation, before any restoring
        weights[record["epoch"]] = model.w.detach().clone()
        records.append(record)

    history = train(
        model, fit, val, epochs=30, batch_size=32, lr=0.1, grad_clip=None, progress=False, log=log, patience=3
    )
    vals = history["val_min_ade"]
    best = history["best_epoch"]
    assert best == 1 + vals.index(min(vals))
    assert 2 <= best <= 10, vals  # validation improved for a while ...
    assert vals[best] > vals[best - 1] and vals[-1] > vals[best - 1]  # ... and then got worse
    # early stopping: 3 epochs without improvement after the best one
    assert history["stopped_early"] and history["epoch"] == list(range(1, best + 4))
    # the model holds exactly the best epoch's weights, not the last epoch's
    assert torch.equal(model.w.detach(), weights[best])
    assert not torch.equal(model.w.detach(), weights[history["epoch"][-1]])
    assert [r["best"] for r in records] == [e <= best for e in history["epoch"]]
    # without selection the last epoch is kept (the old behaviour, on request)
    last = Linear()
    with torch.no_grad():
        last.w.fill_(-0.55)
    train(
        last,
        fit,
        val,
        epochs=len(history["epoch"]),
        batch_size=32,
        lr=0.1,
        grad_clip=None,
        progress=False,
        select=None,
    )
    assert torch.equal(last.w.detach(), weights[history["epoch"][-1]])


def test_val_fraction_carves_whole_groups_and_history_has_both_curves(tmp_path):
    scenes = tiny_scenes(B=24)  # group_id = index % 3: 3 groups of 8
    model = Linear()
    history = train(
        model, scenes, epochs=3, batch_size=8, lr=0.01, progress=False, val_fraction=0.34, out_dir=tmp_path
    )
    assert history["n_train"] == 16 and history["n_val"] == 8 and len(history["val_groups"]) == 1
    (val_group,) = history["val_groups"]
    val_pasts = scenes.target_past[scenes.group_id == val_group]
    for past in model.seen:  # no validation scene was trained on
        dist = (past[:, None] - val_pasts[None]).flatten(2).norm(dim=-1).min(dim=1).values
        assert (dist > 1e-6).all()
    lines = [json.loads(x) for x in (tmp_path / "history.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [1, 2, 3]
    for r, loss, val in zip(lines, history["train_loss"], history["val_min_ade"]):
        assert math.isfinite(r["train_loss"]) and r["train_loss"] == loss
        assert math.isfinite(r["val_min_ade"]) and r["val_min_ade"] == val
        assert {"val_ade", "val_fde", "val_min_fde", "val_nonfinite", "best", "time_s"} <= set(r)
    with pytest.raises(ValueError, match="either val_scenes or val_fraction"):
        train(Linear(), scenes, scenes, epochs=1, progress=False, val_fraction=0.2)
    with pytest.raises(ValueError, match="patience needs validation"):
        train(Linear(), scenes, epochs=1, progress=False, patience=2)
    with pytest.raises(ValueError, match="patience needs a selection metric"):
        train(Linear(), scenes, scenes, epochs=1, progress=False, patience=2, select=None)
    with pytest.raises(ValueError, match="select must be one of"):
        train(Linear(), scenes, scenes, epochs=1, progress=False, select="accuracy")
    with pytest.raises(ValueError, match="learning rate"):
        train(Linear(), scenes, epochs=1, progress=False, lr=float("nan"))


# ------------------------------------------------------------------------------------ horizons
def test_build_model_takes_the_horizon_from_the_data_and_mismatches_are_refused():
    long = tiny_scenes(B=6, T=18)
    assert build_model("cvae", scenes=long, hidden=8, neighbour_hidden=4, latents=2).horizon == 18
    assert build_model("multimodal", scenes=long, hidden=8, heads=2, layers=1).horizon == 18
    assert build_model("cv", scenes=long).horizon is None  # follows any data
    with pytest.raises(
        ValueError, match="build_model: the model 'cvae' predicts 12 future steps but the data has T=18"
    ):
        build_model("cvae", scenes=long, horizon=12)
    twelve = CVAE(hidden=8, neighbour_hidden=4, latents=2)  # the old default horizon
    with pytest.raises(
        ValueError, match="evaluate: the model 'cvae' predicts 12 future steps but the data has T=18"
    ):
        evaluate(twelve, long)  # the old code scored 12 of the 18 steps
    with pytest.raises(ValueError, match="train: .*predicts 12 future steps"):
        train(twelve, long, epochs=1, progress=False)
    with pytest.raises(ValueError, match="predicts 12 future steps"):
        evaluate(SmoothedPredictor(twelve, PositionNoise(0.1), n=2), long)
    fitted = build_model("cvae", scenes=long, hidden=8, neighbour_hidden=4, latents=2)
    out = evaluate(fitted, long, k=2)
    assert out["n"] == 6 and math.isfinite(out["ade"])


# ------------------------------------------------------------------------------------ non-finite outputs
class BrokenOn(Predictor):
    """Constant velocity, but NaN (or inf) for the scenes whose target starts right of x = 0."""

    name = "test-broken"

    def __init__(self, value: float = float("nan")) -> None:
        super().__init__()
        self.value = value

    def sample(self, scenes: Scenes, k: int, generator: torch.Generator | None = None) -> torch.Tensor:
        out = ConstantVelocity().sample(scenes, k).clone()
        bad = scenes.target_past[:, 0, 0] > 0
        out[bad, :, -1] = self.value  # only the last step: its ADE would still be "finite" elsewhere
        return out


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_evaluate_reports_scenes_with_non_finite_predictions(value):
    s = tiny_scenes(B=20)
    s = Scenes(past=s.past, future=s.future, dt=s.dt, target=1, ego=0, scene_id=torch.arange(20) + 1000)
    bad = (s.target_past[:, 0, 0] > 0).nonzero().flatten()
    assert 0 < len(bad) < 20
    good = evaluate(ConstantVelocity(), s, batch_size=7)
    broken = evaluate(BrokenOn(value), s, batch_size=7)
    assert good["n_nonfinite"] == 0 and good["nonfinite_scenes"] == [] and math.isfinite(good["ade"])
    assert broken["n_nonfinite"] == len(bad)
    assert broken["nonfinite_scenes"] == (bad + 1000).tolist()  # scene ids, across batches
    assert broken["n"] == 20  # the broken scenes are not dropped from the count
    for name in ("ade", "min_ade", "fde", "min_fde"):
        assert math.isnan(broken[name])  # never a better score than the good model's
    # validation with a broken model never selects it: NaN is never the best epoch
    assert not broken["ade"] <= good["ade"]


# ------------------------------------------------------------------------------------ CLI probes
@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [
        ("--max-train", "-700", "argument --max-train: expected an integer >= 1, got -700"),
        ("--max-train", "0", "argument --max-train: expected an integer >= 1, got 0"),
        ("--lr", "nan", "argument --lr: expected a finite number > 0, got nan"),
        ("--lr", "-1", "argument --lr: expected a finite number > 0, got -1"),
        ("--epochs", "-3", "argument --epochs: expected an integer >= 0, got -3"),
        ("--val-fraction", "1.5", "argument --val-fraction: expected a finite number in [0, 1), got 1.5"),
    ],
)
def test_cli_train_refuses_bad_numbers(tmp_path, capsys, flag, value, message):
    out = tmp_path / "run"
    rc, _, err = run_cli(["train", "--model", "cv", "--out", str(out), "--no-progress", flag, value], capsys)
    assert rc == 2 and message in err.strip().splitlines()[-1]
    assert "Traceback" not in err and not out.exists()


def test_cli_train_refuses_a_bad_model_config_key(tmp_path, capsys):
    out = tmp_path / "run"
    rc, _, err = run_cli(
        [
            "train",
            "--model",
            "cvae",
            "--epochs",
            "1",
            "--out",
            str(out),
            "--no-progress",
            "--model-config",
            '{"hidden": 16, "wings": 2}',
        ],
        capsys,
    )
    assert rc == 2 and "Traceback" not in err
    # one line of error after the data line every command prints first (split, stationary share)
    (line,) = [x for x in err.splitlines() if x.strip() and not x.startswith("data: synthetic: ")]
    assert "--model-config: unknown key wings for the 'cvae' model; it takes horizon, hidden" in line


def test_cli_train_refuses_a_horizon_that_differs_from_the_data(tmp_path, capsys):
    rc, _, err = run_cli(
        [
            "train",
            "--model",
            "multimodal",
            "--horizon",
            "8",
            "--epochs",
            "1",
            "--max-train",
            "16",
            "--out",
            str(tmp_path / "run"),
            "--no-progress",
        ],
        capsys,
    )
    assert rc == 2 and "predicts 8 future steps but the data has T=12" in err and "Traceback" not in err


USER_FACTORY = '''
import torch
from torch import nn


class Gain(nn.Module):
    """Constant velocity with a learnable speed gain."""

    def __init__(self, horizon, gain=0.5):
        super().__init__()
        self.horizon = horizon
        self.gain = nn.Parameter(torch.tensor(float(gain)))

    def forward(self, past, dt):
        v = (past[:, -1] - past[:, -2]) / dt
        steps = torch.arange(1, self.horizon + 1, dtype=past.dtype) * dt
        return past[:, -1, None] + steps[None, :, None] * (self.gain * v)[:, None]


def make(horizon, gain=0.5):
    return Gain(horizon, gain)


def plain(horizon):
    def cv(past, dt):
        v = (past[:, -1] - past[:, -2]) / dt
        steps = torch.arange(1, horizon + 1, dtype=past.dtype) * dt
        return past[:, -1, None] + steps[None, :, None] * v[:, None]
    return cv, horizon


def broken(horizon):
    def fn(past, dt):
        out = plain(horizon)[0](past, dt)
        return torch.where((past[:, -1, 0] > 0)[:, None, None], torch.full_like(out, float("nan")), out)
    return fn, horizon
'''


def test_cli_train_a_users_module_factory(tmp_path, monkeypatch, capsys):
    module = f"trajcert_train_factory_{tmp_path.name.replace('-', '_')}"
    (tmp_path / f"{module}.py").write_text(USER_FACTORY)
    monkeypatch.syspath_prepend(str(tmp_path))
    from trajcert.cli.model_args import load_model

    out = tmp_path / "user"
    rc, printed, err = run_cli(
        [
            "train",
            "--model",
            f"{module}:make",
            "--epochs",
            "3",
            "--max-train",
            "64",
            "--lr",
            "0.05",
            "--out",
            str(out),
            "--no-progress",
        ],
        capsys,
    )
    assert rc == 0, err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["model"] == f"{module}:make" and metrics["epochs"] == 3 and math.isfinite(metrics["ade"])
    assert len((out / "history.jsonl").read_text().splitlines()) == 3
    with pytest.raises(ValueError, match="load them with --model"):
        load_model(str(out))  # a checkpoint never imports code by itself
    model, _ = load_model(f"{module}:make", weights=out)
    assert float(model.module.gain.detach()) != 0.5  # the trained weights
    # a plain function: nothing to train, evaluated only (no checkpoint to write)
    plain = tmp_path / "plain"
    rc, printed, err = run_cli(
        ["train", "--model", f"{module}:plain", "--out", str(plain), "--no-progress"], capsys
    )
    assert rc == 0, err
    assert (
        json.loads((plain / "metrics.json").read_text())["epochs"] == 0 and not (plain / "model.pt").exists()
    )
    # a model that fails on some scenes: reported, and the metrics are NaN
    rc, printed, err = run_cli(
        ["train", "--model", f"{module}:broken", "--out", str(tmp_path / "broken"), "--no-progress"], capsys
    )
    metrics = json.loads((tmp_path / "broken" / "metrics.json").read_text())
    assert (
        rc == 0 and metrics["n_nonfinite"] > 0 and len(metrics["nonfinite_scenes"]) == metrics["n_nonfinite"]
    )
    assert (
        math.isnan(metrics["ade"]) and f"{metrics['n_nonfinite']} of {metrics['n_test']} test scenes" in err
    )


def test_refit_trains_again_on_every_scene_for_the_best_number_of_epochs():
    fit, val = straight_scenes(32, 2.0), straight_scenes(16, 1.0, seed=1)
    records: list[dict] = []
    model = Linear()
    with torch.no_grad():
        model.w.fill_(-0.55)
    history = train(
        model,
        fit,
        val,
        epochs=12,
        batch_size=16,
        lr=0.1,
        grad_clip=None,
        progress=False,
        refit=True,
        log=records.append,
    )
    best = history["best_epoch"]
    assert 2 <= best < 12 and history["refit"]["epochs"] == best and history["refit"]["n_train"] == 48
    assert [r["phase"] for r in records] == ["fit"] * 12 + ["refit"] * best
    # exactly a fresh run from the same initial weights on train + validation for `best` epochs
    ref = Linear()
    with torch.no_grad():
        ref.w.fill_(-0.55)
    train(ref, Scenes.cat([fit, val]), epochs=best, batch_size=16, lr=0.1, grad_clip=None, progress=False)
    assert torch.equal(model.w.detach(), ref.w.detach())


def test_cli_train_refit(tmp_path, capsys):
    out = tmp_path / "refit"
    rc, printed, err = run_cli(
        [
            "train",
            "--model",
            "multimodal",
            "--epochs",
            "2",
            "--max-train",
            "64",
            "--refit",
            "--out",
            str(out),
            "--no-progress",
            "--model-config",
            '{"hidden": 8, "heads": 2, "layers": 1}',
        ],
        capsys,
    )
    assert rc == 0, err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["refit"] == metrics["best_epoch"] and "refitted on 64 scenes" in printed
    phases = [json.loads(x)["phase"] for x in (out / "history.jsonl").read_text().splitlines()]
    assert phases == ["fit", "fit"] + ["refit"] * metrics["best_epoch"]
