"""What the loader checks and reports about a user's table (issue 20 items 5, 6; issue 23 item 8):
stationary targets, frame numbers read as seconds, implausible speeds per agent type, and messages
in command-line syntax that name every missing column and the types that exist."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from trajcert.cli import main
from trajectories.datasets import load_tracks
from trajectories.datasets.plausibility import DataWarning

RATE = 25.0


def highway(frames: int = 250, seed: int = 0, parked: int = 0, jitter: float = 0.05) -> pd.DataFrame:
    """Cars at 25-33 m/s on three lanes (time column in frames at 25 Hz), plus ``parked`` cars
    standing on the shoulder with ``jitter`` metres of position noise; with a recorded speed."""
    rng = np.random.default_rng(seed)
    f = np.arange(frames)
    parts = []
    for i in range(6):
        v = 25.0 + 8.0 * rng.random()
        x = 100.0 * i + v * f / RATE
        parts.append(
            pd.DataFrame({"id": f"car{i}", "frame": f, "x": x, "y": 3.5 * (i % 3), "cls": "car", "v": v})
        )
    for j in range(parked):
        xy = np.array([50.0 * j, -5.0]) + jitter * rng.standard_normal((frames, 2))
        parts.append(
            pd.DataFrame(
                {"id": f"parked{j}", "frame": f, "x": xy[:, 0], "y": xy[:, 1], "cls": "car", "v": 0.0}
            )
        )
    return pd.concat(parts, ignore_index=True)


COLS = {"track": "id", "time": "frame", "type": "cls"}


# ---------------------------------------------------------------------- item 5: stationary targets
def test_min_speed_uses_the_speed_over_the_past_and_drops_jittering_parked_cars() -> None:
    df = highway(parked=3)
    one_step = load_tracks(df, columns=COLS, frame_rate=RATE, dt=0.1, past=12, future=18)
    names = one_step.meta["track_names"]
    parked = np.array([names[int(k)].startswith("parked") for k in one_step.info["track"]])
    tp = one_step.target_past.double()
    jitter_speed = ((tp[:, -1] - tp[:, -2]).norm(dim=-1) / 0.1).numpy()
    assert np.median(jitter_speed[parked]) > 0.5  # what the one-step difference of main saw
    # the speed over the observed past: jitter averages out
    assert float(one_step.info["target_speed"][parked].max()) < 0.2
    moving = load_tracks(df, columns=COLS, frame_rate=RATE, dt=0.1, past=12, future=18, min_speed=0.5)
    assert {moving.meta["track_names"][int(k)] for k in moving.info["track"]} == {f"car{i}" for i in range(6)}
    assert moving.meta["counts"]["slow_filtered"] == int(parked.sum())
    # the share of stationary targets is counted when they are kept
    c = one_step.meta["counts"]
    assert c["stationary"] == int(parked.sum()) and one_step.meta["stationary_speed"] == 0.5


def test_the_recorded_speed_column_is_used_where_there_is_one() -> None:
    df = highway(parked=2)
    df.loc[df["id"] == "car0", "v"] = 0.2  # the recorded speed says car0 stands (a bad column)
    s = load_tracks(df, columns={**COLS, "speed": "v"}, frame_rate=RATE, dt=0.1, past=12, future=18)
    names = s.meta["track_names"]
    speed = {names[int(k)]: float(v) for k, v in zip(s.info["track"], s.info["target_speed"])}
    assert speed["car0"] == pytest.approx(0.2) and speed["parked0"] == 0.0
    assert s.meta["recorded_speed"] and s.meta["counts"]["stationary"] == sum(
        1 for k in s.info["track"] if names[int(k)] in ("car0", "parked0", "parked1")
    )


def test_data_inspect_reports_the_share_of_stationary_targets(tmp_path: Path, capsys) -> None:
    highway(parked=3).to_csv(tmp_path / "h.csv", index=False)
    args = ["data", "inspect", str(tmp_path / "h.csv"), "--columns", "track=id,time=frame,type=cls"]
    assert main([*args, "--frame-rate", "25", "--dt", "0.1"]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("stationary targets"))
    assert "< 0.5 m/s" in line and "--min-speed" in line
    s = load_tracks(tmp_path / "h.csv", columns=COLS, frame_rate=RATE, dt=0.1)
    c = s.meta["counts"]
    assert f"{c['stationary']} of {c['kept']} windows ({c['stationary'] / c['kept']:.0%})" in line


# ---------------------------------------------------------------------- item 6: the time column
def test_an_integer_time_column_without_a_frame_rate_is_refused(tmp_path: Path, capsys) -> None:
    df = highway()
    with pytest.raises(ValueError, match=r"time column 'frame' holds whole numbers.*--frame-rate FPS"):
        load_tracks(df, columns=COLS)
    df.to_csv(tmp_path / "h.csv", index=False)
    assert (
        main(["data", "inspect", str(tmp_path / "h.csv"), "--columns", "track=id,time=frame,type=cls"]) == 2
    )
    assert "--frame-rate" in capsys.readouterr().err
    # with the rate the cars drive at 25-33 m/s
    s = load_tracks(df, columns=COLS, frame_rate=RATE, dt=0.1)
    assert float(s.info["target_speed"].min()) > 24.0 and float(s.info["target_speed"].max()) < 34.0


def test_implausible_speeds_are_warned_per_agent_type() -> None:
    df = highway()
    with pytest.warns(DataWarning, match=r"type 'car' \(car\).*implausibly slow.*--frame-rate"):
        load_tracks(df, columns=COLS, frame_rate=1.0)  # frames read as whole seconds: 1.2 m/s cars
    cm = df.assign(x=df["x"] * 100.0, y=df["y"] * 100.0)  # centimetres
    with pytest.warns(DataWarning, match=r"type 'car'.*above the 70 m/s no car reaches"):
        load_tracks(cm, columns=COLS, frame_rate=RATE, dt=0.1)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        load_tracks(df, columns=COLS, frame_rate=RATE, dt=0.1)  # plausible: no warning
        peds = df.assign(cls="pedestrian", x=df["x"] / 20.0)  # 1.25-1.65 m/s
        load_tracks(peds, columns=COLS, frame_rate=RATE, dt=0.1)


# ---------------------------------------------------------------------- issue 23 item 8: messages
def test_every_missing_column_is_named_in_command_line_syntax() -> None:
    df = highway().rename(columns={"id": "vehicle", "frame": "t_s"})
    with pytest.raises(ValueError) as e:
        load_tracks(df)
    text = str(e.value)
    assert "columns 'track' and 'time' not found" in text
    assert "--columns track=COLUMN,time=COLUMN" in text and "vehicle, t_s" in text


def test_target_types_that_do_not_exist_list_the_types_that_do(tmp_path: Path, capsys) -> None:
    df = highway(parked=1)
    df.loc[df["id"] == "car5", "cls"] = "truck"
    with pytest.raises(
        ValueError, match=r"no track has target type veh .*types are car \(6 tracks\), truck \(1 track\)"
    ):
        load_tracks(df, columns=COLS, frame_rate=RATE, target_types="veh")
    with pytest.warns(DataWarning, match="no track has type bus"):
        s = load_tracks(df, columns=COLS, frame_rate=RATE, target_types=["truck", "bus"], dt=0.1)
    assert {s.meta["track_names"][int(k)] for k in s.info["track"]} == {"car5"}
    df.to_csv(tmp_path / "h.csv", index=False)
    cols = ["--columns", "track=id,time=frame,type=cls", "--frame-rate", "25"]
    assert main(["data", "inspect", str(tmp_path / "h.csv"), *cols, "--target-types", "veh"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "car (6 tracks)" in err and "load_tracks" not in err


def test_data_inspect_on_a_missing_folder_names_no_internal_function(tmp_path: Path, capsys) -> None:
    assert main(["data", "inspect", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"trajcert data: error: {tmp_path / 'nowhere'}: no such file or folder"


def test_every_command_reports_the_share_of_stationary_targets(tmp_path: Path, capsys) -> None:
    """train, certify and attack load tables through scenes_from_args: it prints the share."""
    import argparse

    from trajcert.cli.data_args import add_data_arguments, scenes_from_args

    highway(parked=3).to_csv(tmp_path / "h.csv", index=False)
    parser = argparse.ArgumentParser()
    add_data_arguments(parser)
    args = parser.parse_args(
        [
            "--data",
            str(tmp_path / "h.csv"),
            "--columns",
            "track=id,time=frame,type=cls",
            "--frame-rate",
            "25",
            "--dt",
            "0.1",
        ]
    )
    train, test = scenes_from_args(args)
    err = capsys.readouterr().err
    c = load_tracks(tmp_path / "h.csv", columns=COLS, frame_rate=RATE, dt=0.1).meta["counts"]
    assert f"stationary targets (< 0.5 m/s over the observed past): {c['stationary']} (" in err
    assert f"{train.B + test.B} windows (dt 0.1 s) of 9 tracks, 9 groups (by track)" in err


def test_the_audit_names_data_not_a_config_key_when_the_user_passed_data(tmp_path: Path, capsys) -> None:
    highway().rename(columns={"frame": "t"}).to_csv(tmp_path / "h.csv", index=False)
    for command in (["audit", "--model", "cv"], ["certify", "--model", "cv", "--sigma", "0.1"]):
        out = tmp_path / command[0]
        assert main([*command, "--data", str(tmp_path / "h.csv"), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert "config key" not in err and "load_tracks" not in err, err
        assert f"--data {tmp_path / 'h.csv'}: columns 'track' and 'time' not found" in err
        assert err.count(str(tmp_path / "h.csv")) == 1  # the path said once
