"""The attack's acceleration limit from data, robust to position glitches and the same in every
command (issue 20 item 1): per track, glitches repaired, capped per agent type."""

from __future__ import annotations

import contextlib
import json
import warnings

import numpy as np
import pandas as pd
import pytest

from attacks import a_max_from_data
from certify.calibration import data_defaults
from trajectories.datasets import load_tracks
from trajectories.datasets.plausibility import DataWarning
from trajectories.kinematics import kinematic_limits, track_sequences

DT = 0.1


def urban(glitch: str | None = None, size: float = 3.0, seconds: float = 10.0, seed: int = 0) -> pd.DataFrame:
    """12 cars at 10 Hz with smoothly varying accelerations (amplitude 0.5-2.5 m/s^2) around 15 m/s,
    2 cm of position jitter, at UTM scale; car3 gets a position ``glitch`` of ``size`` metres at
    t = 5 s: "jump" (every later position offset), "spike" (one sample off) or "stretch" (six)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(round(seconds / DT))) * DT
    parts = []
    for i in range(12):
        amp, w, ph = rng.uniform(0.5, 2.5), rng.uniform(0.2, 0.6), rng.uniform(0, 6)
        v = 15 + np.cumsum(amp * np.sin(w * t + ph)) * DT
        s = np.cumsum(v) * DT
        th = rng.uniform(0, 2 * np.pi)
        x = 350000 + 100 * i + s * np.cos(th) + 0.02 * rng.standard_normal(len(t))
        y = 5600000 + s * np.sin(th) + 0.02 * rng.standard_normal(len(t))
        if i == 3 and glitch is not None:
            k = len(t) // 2
            rows = {"jump": slice(k, None), "spike": slice(k, k + 1), "stretch": slice(k, k + 6)}[glitch]
            x[rows] += size
        parts.append(pd.DataFrame({"track": f"car{i}", "time": t, "x": x, "y": y, "type": "car"}))
    return pd.concat(parts, ignore_index=True)


@pytest.mark.parametrize("glitch", ["jump", "spike", "stretch"])
def test_one_position_glitch_moves_a_max_by_less_than_20_percent(glitch: str) -> None:
    """Main read 2.79 m/s^2 on the clean table and 15.8 / 8.5 / 28.8 with the glitch (it sat in ~30
    overlapping windows: 3.5 % of them, above the 99th percentile of per-window extremes)."""
    clean = data_defaults(load_tracks(urban())).a_max
    dirty = data_defaults(load_tracks(urban(glitch)))
    assert dirty.a_max == pytest.approx(clean, rel=0.2)
    assert dirty.kinematics["repaired"] >= 1 and 1.0 < clean < 4.0


def test_every_command_derives_the_same_a_max() -> None:
    """``trajcert attack`` (attacks.a_max_from_data) and the audit (data_defaults) on one split: the
    same number (main: 5 / 95 percentiles against 1 / 99, 2.42 against 2.79 on the clean table)."""
    for glitch in (None, "stretch"):
        s = load_tracks(urban(glitch))
        assert data_defaults(s).a_max == a_max_from_data(s) == kinematic_limits(s).a_max


def test_windows_of_one_track_count_once() -> None:
    s = load_tracks(urban())
    ts = track_sequences(s)
    assert len(ts.positions) == 12 and s.B > 12 * 50  # 12 tracks from hundreds of windows
    assert all(len(p) == 100 for p in ts.positions)  # each track whole again (10 s at 0.1 s)
    assert {t for t in ts.types} == {"car"}
    assert kinematic_limits(s).tracks == 12


def test_a_track_beyond_the_physical_limit_is_capped_and_named() -> None:
    """A smooth (not glitched) 2 s burst of 14 m/s^2: no repair, but more than a car can; it counts
    at the car's cap and the warning names the track."""
    df = urban()
    t = np.arange(100) * DT
    a = np.where((t >= 4) & (t < 6), 14.0, 0.0)
    v = 10 + np.cumsum(a) * DT
    rocket = pd.DataFrame(
        {"track": "rocket", "time": t, "x": 349000 + np.cumsum(v) * DT, "y": 5600500.0, "type": "car"}
    )
    s = load_tracks(pd.concat([df, rocket], ignore_index=True))
    with pytest.warns(DataWarning, match=r"track 'rocket' \(car\) at 1[34](\.\d+)? m/s\^2 \(cap 9\)"):
        k = kinematic_limits(s, low=0, high=100)  # the extremes themselves: the cap binds
    assert k.a_max == pytest.approx(9.0) and len(k.capped) == 1 and k.per_kind["car"]["capped"] == 1


def test_curvature_limits_are_stated_per_agent_type() -> None:
    cars = load_tracks(urban())
    k = kinematic_limits(cars)
    assert (k.kappa_max, k.delta_kappa_max) == (0.2, 0.05)  # the study's values for cars
    peds = urban().assign(type="pedestrian", x=lambda d: d.x / 10.0, y=lambda d: d.y / 10.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        kp = kinematic_limits(load_tracks(peds))
    assert (kp.kappa_max, kp.delta_kappa_max) == (1.0, 0.25)
    d = data_defaults(cars)
    assert (d.kappa_max, d.delta_kappa_max) == (0.2, 0.05) and d.kinematics["tracks"] == 12


def test_attack_prints_the_a_max_it_uses_and_the_study_grid_derives_it_on_the_same_split(
    tmp_path, capsys
) -> None:
    """``trajcert attack`` says which a_max it attacks with (main printed none) and the study grid
    takes it from the same training split (main: from the whole table, test scenes included)."""
    from trajcert.cli import main
    from trajcert.studies.grid_compute import load_data
    from trajcert.studies.grid_config import load_config

    urban("stretch").to_csv(tmp_path / "u.csv", index=False)
    out = tmp_path / "a.jsonl"
    fast = ["--iterations", "2", "--k", "2", "--eval-k", "2", "--max-scenes", "2", "--quiet"]
    data = ["--data", str(tmp_path / "u.csv"), "--split-seed", "3"]
    assert main(["attack", "--model", "cv", *data, "--out", str(out), "--attack", "control-action",
                 "--d-max", "0.3", *fast]) == 0  # fmt: skip
    a_max = json.loads(out.read_text().splitlines()[0])["fingerprint"]["attack"]["a_max"]
    err = capsys.readouterr().err
    assert f"attack: a_max = {a_max:.4f} m/s^2 (from the training split's " in err
    cfg = load_config({"data": {"name": str(tmp_path / "u.csv"), "split_seed": 3, "max_train_scenes": 20}})
    train, test, full_train = load_data(cfg)
    assert train.B == 20 < full_train.B
    assert a_max_from_data(full_train) == pytest.approx(a_max) == data_defaults(full_train).a_max
    everything = load_tracks(urban("stretch"))
    assert full_train.B + test.B == everything.B and a_max_from_data(everything) != pytest.approx(a_max)


def test_the_audit_prints_the_a_max_that_trajcert_attack_uses_on_the_same_split(tmp_path) -> None:
    """The audit says on stderr which a_max it attacks with and the share of stationary targets
    (main printed neither); the number is the one ``trajcert attack`` prints for the same split."""
    from trajcert.studies.audit import run_audit
    from trajcert.studies.audit_config import load_audit_config
    from trajcert.studies.inputs import load_data_source

    urban("stretch").to_csv(tmp_path / "u.csv", index=False)
    cfg = load_audit_config(
        None,
        {
            "data": {"name": str(tmp_path / "u.csv"), "max_scenes": 1},
            "model": {"name": "cv"},
            "smoothing": {"noises": ["pos"], "sigmas": [0.25]},
            "attack": {"iterations": 1, "pgd_steps": 1, "statistic_pgd_steps": 0},
            "certificate": {"n": 50},
            "report": {"chunk_scenes": 1},
        },
    )
    lines: list[str] = []
    with contextlib.suppress(KeyboardInterrupt):  # stopped after the first chunk
        run_audit(cfg, tmp_path / "audit", progress=False, log=lines.append, stop_after=1)
    train, _ = load_data_source(str(tmp_path / "u.csv"), seed=cfg["data"].get("split_seed", 0), split="group")
    line = next(x for x in lines if "attack a_max" in x)
    assert (
        f"attack a_max = {a_max_from_data(train):.4f} m/s^2 (from the training split's {train.B} windows)"
        in line
    )
    assert "stationary targets (< 0.5 m/s over the observed past): 0 (0%)" in line
