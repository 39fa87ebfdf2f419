"""Every per-scene entry point takes the user's data (``--data PATH``), model (``--model MODULE:FACTORY``)
and denoiser (``--denoiser``), records them in the output's fingerprint, and refuses a model whose
horizon differs from the data's.

The data is a CSV track table written here from known constant-velocity tracks (under other column
names, mapped with ``--columns``); the user's model is a constant-velocity module in a Python file
written here (imported through ``--model MODULE:FACTORY``), so every loaded window can be checked
through the model: it predicts these tracks exactly.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from certify import read_jsonl
from trajcert.cli import main

DT, PAST, FUTURE = 0.1, 8, 6
LOADING = [
    "--dt",
    str(DT),
    "--past",
    str(PAST),
    "--future",
    str(FUTURE),
    "--stride",
    "10",
    "--columns",
    "track=id,time=t,x=px,y=py",
]
USER_MODULE = "trajcert_test_user_models"

USER_CODE = '''
import torch


class UserCV(torch.nn.Module):
    """Constant velocity written by a user: pasts [B, H, 2] -> futures [B, T, 2]."""

    def __init__(self, horizon):
        super().__init__()
        self.horizon = int(horizon)

    def forward(self, past):
        v = past[:, -1] - past[:, -2]
        steps = torch.arange(1, self.horizon + 1, dtype=past.dtype, device=past.device)
        return past[:, -1:, :] + steps[None, :, None] * v[:, None, :]


def make(horizon):
    return UserCV(horizon)


def make_short():
    return UserCV(3)
'''


def write_tracks(path: Path, n_tracks: int = 6, steps: int = 40) -> Path:
    """A CSV of ``n_tracks`` constant-velocity tracks (columns id, t, px, py), ``steps`` rows each at DT."""
    rows = ["id,t,px,py"]
    for i in range(n_tracks):
        x0, y0, vx, vy = 10.0 * i, 3.0 * i, 1.0 + 0.2 * i, 0.5 - 0.1 * i
        for s in range(steps):
            t = s * DT
            rows.append(f"{i},{t:.3f},{x0 + vx * t:.6f},{y0 + vy * t:.6f}")
    path.write_text("\n".join(rows) + "\n")
    return path


@pytest.fixture
def tracks(tmp_path: Path) -> Path:
    return write_tracks(tmp_path / "tracks.csv")


@pytest.fixture
def user_model(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """``MODULE`` of a user's model file on sys.path (removed again after the test)."""
    folder = tmp_path / "usercode"
    folder.mkdir()
    (folder / f"{USER_MODULE}.py").write_text(USER_CODE)
    monkeypatch.syspath_prepend(str(folder))
    monkeypatch.delitem(sys.modules, USER_MODULE, raising=False)
    return USER_MODULE


def _loaded_test_split(tracks: Path):
    """The held-out side of the CSV, loaded and split as the commands do (split seed 0)."""
    import argparse

    from trajcert.cli.data_args import add_data_arguments, scenes_from_args

    parser = argparse.ArgumentParser()
    add_data_arguments(parser)
    return scenes_from_args(parser.parse_args(["--data", str(tracks), *LOADING]), seed=0)[1]


def _header(path: Path) -> dict:
    return json.loads(path.read_text().splitlines()[0])["fingerprint"]


def _certify(out: Path, data: Path, model: str, *extra: str) -> int:
    return main(
        [
            "certify",
            "--model",
            model,
            "--data",
            str(data),
            *LOADING,
            "--n",
            "60",
            "--radii",
            "0",
            "0.5",
            "--sigma",
            "0.05",
            "--max-scenes",
            "2",
            "--quiet",
            "--out",
            str(out),
            *extra,
        ]
    )


def _attack(out: Path, data: Path, model: str, *extra: str) -> int:
    return main(
        [
            "attack",
            "--model",
            model,
            "--data",
            str(data),
            *LOADING,
            "--attack",
            "control-action",
            "--d-max",
            "0.2",
            "--iterations",
            "3",
            "--k",
            "2",
            "--eval-k",
            "2",
            "--max-scenes",
            "2",
            "--quiet",
            "--out",
            str(out),
            *extra,
        ]
    )


EXPERIMENT_CONFIG = """
name = "entry-points"
[data]
max_test_scenes = 2
[grid]
protocols = ["transfer"]
smoothing = ["none", "pos"]
sigma = [0.05]
applied = ["eval"]
d_max = [0.0, 0.2]
[smoothing]
n = 2
[attack]
iterations = 2
k = 2
[eval]
k = 6
"""


def _experiment(out: Path, data: Path, model: str, *extra: str) -> int:
    """The grid on the user's data and model; ``out`` names the results file inside the run folder."""
    config = out.parent / "experiment.toml"
    config.write_text(EXPERIMENT_CONFIG)
    return main(
        [
            "experiment",
            "--config",
            str(config),
            "--out",
            str(out.parent / "run"),
            "--no-progress",
            "--data",
            str(data),
            *LOADING,
            "--model",
            model,
            *extra,
        ]
    )


ENTRY_POINTS = {"certify": _certify, "attack": _attack}


@pytest.mark.parametrize("command", sorted(ENTRY_POINTS))
def test_user_data_and_user_model_run_and_are_in_the_fingerprint(
    command: str, tmp_path: Path, tracks: Path, user_model: str
) -> None:
    out = tmp_path / f"{command}.jsonl"
    assert ENTRY_POINTS[command](out, tracks, f"{user_model}:make") == 0
    fp = _header(out)
    assert fp["data"]["name"] == str(tracks) and fp["data"]["format"] == "tracks"
    assert fp["data"]["loading"]["past"] == PAST and fp["data"]["loading"]["future"] == FUTURE
    assert fp["data"]["loading"]["columns"] == {"track": "id", "time": "t", "x": "px", "y": "py"}
    assert fp["model"]["factory"] == f"{user_model}:make" and len(fp["model"]["config"]) >= 0
    assert "denoiser" not in fp  # no denoiser: no key (the fingerprints of older runs are unchanged)
    lines = [json.loads(x) for x in out.read_text().splitlines()[1:]]
    assert len(lines) == 2
    if command == "attack":
        # the user's constant-velocity model predicts the loaded constant-velocity windows exactly,
        # so the windows are the tracks written above (in scene-local coordinates)
        assert all(r["ade_before"] < 1e-3 for r in lines)
        assert all(r["ade_after"] > r["ade_before"] for r in lines)
        assert all(len(r["perturbed_past"]) == PAST for r in lines)
    else:
        cert = read_jsonl(out)
        assert cert.lower.shape == (2, 2, FUTURE, 2)
        # the smoothed statistic of the user's constant velocity on exact constant-velocity tracks is
        # centred on the true future of the windows loaded here in the same way (sigma 5 cm)
        test = _loaded_test_split(tracks)
        rows = [test.scene_id.tolist().index(i) for i in cert.scene_id.tolist()]
        truth = test.target_future[rows].double().numpy()
        # step t + 1 ahead: x_H + e_H + (t + 1)(v + e_H - e_{H-1}), std sigma sqrt((t + 2)^2 + (t + 1)^2); the
        # sample median of 60 draws has standard error sqrt(pi / 2) std / sqrt(60): allow 4 of them
        t = np.arange(FUTURE)[None, :, None]
        se = 0.05 * np.sqrt((t + 2.0) ** 2 + (t + 1.0) ** 2) * np.sqrt(np.pi / 2) / np.sqrt(60)
        assert np.all(np.abs(cert.center - truth) < 4 * se)
        assert np.abs(cert.center - truth).max() > 0  # smoothed: not the clean prediction itself


@pytest.mark.parametrize("command", sorted(ENTRY_POINTS))
def test_denoiser_is_in_the_fingerprint_and_resume_with_another_is_refused(
    command: str, tmp_path: Path, tracks: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / f"{command}.jsonl"
    extra = ["--smoothing", "pos", "--sigma", "0.05", "--n", "4"] if command == "attack" else []
    assert ENTRY_POINTS[command](out, tracks, "cv", *extra, "--denoiser", "projection:1") == 0
    assert _header(out)["denoiser"] == {"name": "projection", "degree": 1}
    if command == "certify":
        assert read_jsonl(out).denoiser == {"name": "projection", "degree": 1}
    else:
        recs = [json.loads(x) for x in out.read_text().splitlines()[1:]]
        # a linear denoiser under position noise: the projected norm, never above the plain whitened norm
        assert all(0 <= r["projected_norm"] <= r["whitened_norm"] + 1e-9 for r in recs)
    before = out.read_bytes()
    capsys.readouterr()
    assert ENTRY_POINTS[command](out, tracks, "cv", *extra, "--denoiser", "projection:2", "--resume") == 2
    err = capsys.readouterr().err
    assert "other settings" in err and "denoiser.degree: 1 -> 2" in err
    assert ENTRY_POINTS[command](out, tracks, "cv", *extra, "--resume") == 2
    assert "denoiser" in capsys.readouterr().err  # no denoiser now: the key differs
    assert out.read_bytes() == before


@pytest.mark.parametrize("command", sorted(ENTRY_POINTS))
def test_a_model_with_another_horizon_is_refused_naming_both(
    command: str, tmp_path: Path, tracks: Path, user_model: str, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / f"{command}.jsonl"
    assert ENTRY_POINTS[command](out, tracks, f"{user_model}:make_short") == 2
    err = capsys.readouterr().err
    assert f"predicts 3 future steps but the data has T={FUTURE}" in err and "Traceback" not in err
    assert not out.exists()
    # a checkpoint of a built-in model trained for another horizon, on the built-in data
    from trajectories.predictors import ConstantVelocity
    from trajectories.training import save_checkpoint

    ckpt = save_checkpoint(ConstantVelocity(horizon=5), tmp_path / "ckpt", extra={"data": "synthetic"})
    run = ["--model", str(ckpt), "--max-scenes", "1", "--quiet", "--out", str(out)]
    args = ["--attack", "control-action", "--d-max", "0.2"] if command == "attack" else ["--n", "20"]
    assert main([command, *run, *args]) == 2
    assert "predicts 5 future steps but the data has T=12" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("command", sorted(ENTRY_POINTS))
def test_bad_denoiser_and_unknown_model_are_usage_errors(
    command: str, tmp_path: Path, tracks: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / f"{command}.jsonl"
    with pytest.raises(SystemExit) as exc:
        ENTRY_POINTS[command](out, tracks, "cv", "--denoiser", "projection:x")
    assert exc.value.code == 2 and "bad denoiser 'projection:x'" in capsys.readouterr().err
    assert ENTRY_POINTS[command](out, tracks, "nomodule_here_xyz:make") == 2
    assert "cannot import module 'nomodule_here_xyz'" in capsys.readouterr().err
    assert not out.exists()


def test_help_says_that_module_factory_runs_user_code(capsys: pytest.CaptureFixture[str]) -> None:
    for command in ENTRY_POINTS:
        with pytest.raises(SystemExit):
            main([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert (
            "RUNS ITS CODE" in text and "--denoiser" in text and "--data PATH" in text and "--columns" in text
        )


def test_a_learned_denoiser_is_identified_by_its_weights_not_its_path(tmp_path: Path, tracks: Path) -> None:
    import shutil

    import torch

    from smoothing import LearnedDenoiser

    torch.manual_seed(0)
    denoiser = LearnedDenoiser(H=PAST, dt=DT, hidden=8, layers=1)
    with torch.no_grad():  # not the identity: the last layer starts at zero
        for p in denoiser.parameters():
            p.add_(0.01 * torch.randn_like(p))
    denoiser.save(tmp_path / "den")
    shutil.copytree(tmp_path / "den", tmp_path / "moved")
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    assert _certify(a, tracks, "cv", "--denoiser", str(tmp_path / "den")) == 0
    fp = _header(a)["denoiser"]
    assert fp["name"] == "learned" and fp["weights_sha256"] == denoiser.weights_sha256() and "path" not in fp
    assert _certify(b, tracks, "cv", "--denoiser", str(tmp_path / "moved")) == 0
    assert _header(a) == _header(b)  # the same weights elsewhere: the same run
    before = a.read_bytes()
    assert _certify(a, tracks, "cv", "--denoiser", str(tmp_path / "moved"), "--resume") == 0
    assert a.read_bytes() == before  # continued (nothing left to do), not refused
    records = read_jsonl(a)
    assert records.denoiser["weights_sha256"] == denoiser.weights_sha256()
    denoiser.net[0].bias.data += 0.1
    denoiser.save(tmp_path / "other")
    assert _certify(a, tracks, "cv", "--denoiser", str(tmp_path / "other"), "--resume") == 2


def _manifest(run: Path) -> dict:
    return json.loads((run / "manifest.jsonl").read_text().splitlines()[0])["fingerprint"]


def test_experiment_takes_user_data_model_and_a_denoiser_axis(
    tmp_path: Path, tracks: Path, user_model: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from trajcert.studies.grid import read_results

    spec = f"{user_model}:make"
    assert _experiment(tmp_path / "x", tracks, spec, "--denoiser", "none", "projection:1") == 0
    run = tmp_path / "run"
    fp = _manifest(run)
    assert fp["config"]["data"]["name"] == str(tracks) and fp["config"]["data"]["loading"]["future"] == FUTURE
    assert fp["config"]["grid"]["denoiser"] == ["none", "projection:1"]
    assert fp["models"][spec]["factory"] == spec
    rows = read_results(run / "results.csv")
    denoised = [r for r in rows if r.get("denoiser") == "projection:1"]
    plain = [r for r in rows if r["smoothing"] == "pos" and "denoiser" not in r]
    assert len(denoised) == len(plain) == 2 and len(rows) == 6  # side by side: none, pos, pos + projection
    # the user's constant velocity predicts the exact tracks: clean ADE 0 unsmoothed; the projection
    # denoiser removes most of the smoothing noise's effect on the velocity (shared draws, paired)
    clean = {(r["smoothing"], r.get("denoiser")): r["ade"] for r in rows if r["d_max"] == 0}
    assert clean["none", None] < 1e-4
    assert clean["pos", "projection:1"] < clean["pos", None]
    table = (run / "table_transfer.md").read_text()
    assert "| denoiser |" in table and "projection:1" in table
    capsys.readouterr()
    assert _experiment(tmp_path / "x", tracks, spec, "--denoiser", "none", "kalman:cv", "--resume") == 2
    assert "grid.denoiser" in capsys.readouterr().err


def test_experiment_refuses_a_model_with_another_horizon(
    tmp_path: Path, tracks: Path, user_model: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _experiment(tmp_path / "x", tracks, f"{user_model}:make_short") == 2
    err = capsys.readouterr().err
    assert f"predicts 3 future steps but the data has T={FUTURE}" in err and "Traceback" not in err
    assert not (tmp_path / "run" / "manifest.jsonl").exists()  # refused before the run folder is made


AUDIT_CONFIG = """
[data]
max_scenes = 4
[smoothing]
noises = ["pos"]
sigmas = [0.25]
n_eval = 4
[attack]
d_max = [0.5]
iterations = 2
k = 4
eot_draws = 2
pgd_radius = 0.25
pgd_steps = 2
[certificate]
n = 120
radii = [0.0, 0.25]
[conformal]
calibration_scenes = 6
[proxy]
n_draws = 100
[report]
chunk_scenes = 2
worst_scenes = 1
[gate_options]
replace = true
[[gate]]
name = "abstention at rho 0.25"
metric = "abstention_rate"
setting = "pos-0.25"
radius = 0.25
max = 0.5
"""


def _audit(tmp_path: Path, data: Path, model: str, *extra: str) -> int:
    config = tmp_path / "audit.toml"
    config.write_text(AUDIT_CONFIG)
    return main(
        [
            "audit",
            "--config",
            str(config),
            "--out",
            str(tmp_path / "audit"),
            "--quiet",
            "--data",
            str(data),
            *LOADING,
            "--model",
            model,
            *extra,
        ]
    )


def test_audit_takes_user_data_model_and_denoisers(
    tmp_path: Path, user_model: str, capsys: pytest.CaptureFixture[str]
) -> None:
    tracks = write_tracks(tmp_path / "tracks12.csv", n_tracks=12)
    spec = f"{user_model}:make"
    assert _audit(tmp_path, tracks, spec, "--denoiser", "none", "projection:1") == 0
    out = tmp_path / "audit"
    fp = _manifest(out)
    assert fp["config"]["smoothing"]["denoisers"] == ["none", "projection:1"]
    assert fp["config"]["data"]["name"] == str(tracks) and fp["config"]["data"]["loading"]["past"] == PAST
    assert fp["model"]["factory"] == spec
    certs = [json.loads(x) for x in (out / "certificates.jsonl").read_text().splitlines()]
    denoisers = {json.dumps(c.get("denoiser")) for c in certs if "denoiser" in c}
    assert json.dumps({"name": "projection", "degree": 1}) in denoisers and "null" in denoisers
    summary = json.loads((out / "summary.json").read_text())
    bounds = {
        r["setting"]: r["rho=0: median bound (m)"]
        for r in summary["tables"]["Certified ADE bound over the radius grid"]
    }
    # the user's constant velocity on exact constant-velocity tracks: the degree-1 projection removes
    # the noise's effect on the extrapolated velocity, so the denoised certificate is much tighter
    assert set(bounds) == {"pos-0.25", "pos-0.25+projection1"}
    assert bounds["pos-0.25+projection1"] < 0.5 * bounds["pos-0.25"]
    capsys.readouterr()
    assert _audit(tmp_path, tracks, spec, "--denoiser", "none", "kalman:cv", "--resume") == 2
    assert "smoothing.denoisers" in capsys.readouterr().err


def test_audit_refuses_a_model_with_another_horizon(
    tmp_path: Path, user_model: str, capsys: pytest.CaptureFixture[str]
) -> None:
    tracks = write_tracks(tmp_path / "tracks12.csv", n_tracks=12)
    assert _audit(tmp_path, tracks, f"{user_model}:make_short") == 2
    err = capsys.readouterr().err
    assert f"predicts 3 future steps but the data has T={FUTURE}" in err and "Traceback" not in err
    assert not (tmp_path / "audit").exists()
