"""Every study states what its numbers rest on (issue 20 items 2 and 5): the independent units of
its scenes (tracks, not overlapping windows), the share of stationary targets, and its headline
means with standard errors clustered over the units (main: none of this in the studies)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from certify.clustered import cluster_bootstrap_se
from trajcert.studies.grid_tables import render_table
from trajcert.studies.study_units import mean_se, median_se, study_units
from trajectories.datasets import load_tracks
from trajectories.datasets.synthetic import highway_tracks


def _with_parked(n_moving: int = 4, n_parked: int = 2):
    """Windows (stride 1) of ``n_moving`` highway cars and ``n_parked`` parked ones (2 cm jitter)."""
    df = highway_tracks(n_moving, seed=3, duration=8.0, accel=1.5, lane_change=1.0)
    rng = np.random.default_rng(0)
    t = np.round(np.arange(0, 8.0, 0.1), 1)
    parked = [
        pd.DataFrame(
            {
                "scene": 0,
                "track": 100 + k,
                "time": t,
                "x": 50.0 + 10 * k + rng.normal(0, 0.02, t.size),
                "y": -3.5 + rng.normal(0, 0.02, t.size),
                "type": "car",
            }
        )
        for k in range(n_parked)
    ]
    return load_tracks(pd.concat([df, *parked], ignore_index=True), past=10, future=20)


def test_units_are_tracks_and_the_stationary_share_is_counted() -> None:
    s = _with_parked()
    u = study_units(s)
    assert u.tracks and u.units == 6 and u.scenes == s.B > 6
    # the loader's own count of stationary windows (< 0.5 m/s over the observed past)
    assert u.stationary == s.meta["counts"]["stationary"] > 0
    names = np.asarray(s.meta["track_names"])[s.info["track"].numpy()]
    parked = np.isin(names, ["100", "101"])
    assert u.stationary == int(parked.sum())
    text = u.sentence()
    assert f"The {s.B} evaluated scenes come from 6 independent tracks" in text
    assert (
        f"stationary targets (< 0.5 m/s over the observed past): {u.stationary} ({u.stationary / s.B:.0%})"
        in text
    )
    assert u.summary()["stationary_share"] == pytest.approx(u.stationary / s.B)


def test_scenes_without_tracks_are_their_own_units() -> None:
    s = _with_parked()
    s.info.pop("track")
    u = study_units(s)
    assert not u.tracks and u.units == s.B and "are independent units (no tracks named)" in u.sentence()


def test_the_standard_errors_cluster_over_tracks() -> None:
    s = _with_parked()
    err = (s.target_future[:, -1] - s.target_past[:, -1]).norm(dim=-1).double().numpy()  # per window
    track = s.info["track"].numpy()
    c = mean_se(err, s)
    naive = err.std(ddof=1) / math.sqrt(err.size)
    assert c.groups == 6 and c.se >= cluster_bootstrap_se(err, track, draws=2000, seed=0) > 2 * naive
    m = median_se(err, s, seed=0)
    assert math.isfinite(m) and m == pytest.approx(
        cluster_bootstrap_se(err, track, statistic=np.median, draws=2000, seed=0)
    )
    # a median that abstains in some resample has no finite standard error
    half = np.where(np.isin(track, np.unique(track)[:3]), np.inf, err)
    assert math.isnan(median_se(half, s, seed=0))
    assert math.isnan(median_se(np.full(err.size, np.inf), s, seed=0))  # every scene abstains: no s.e.


def test_the_grid_caption_states_the_entries_clustered_standard_errors() -> None:
    from test_experiment import _tiny_cv_config

    from trajcert.studies.grid_config import load_config

    cfg = load_config(_tiny_cv_config())
    row = {
        "protocol": "transfer",
        "model": cfg["models"]["names"][0],
        "smoothing": "none",
        "sigma": None,
        "applied": "",
        "d_max": float(cfg["grid"]["d_max"][0]),
        "ade": 1.0,
        "ade_se": 0.125,
        "n_groups": 7,
    }
    text = render_table([row], cfg, "transfer")
    assert "Standard error of an entry 0.125 to 0.125 m (cluster-robust over the 7 independent units" in text
    old = {k: v for k, v in row.items() if k not in ("ade_se", "n_groups")}  # a run recorded before it
    assert "Standard error" not in render_table([old], cfg, "transfer")


def test_every_command_on_built_in_data_prints_the_stationary_share(capsys: pytest.CaptureFixture) -> None:
    """train / certify / attack on a built-in data set (scenes_from_args) print the share too (main:
    only track tables said it)."""
    import argparse

    from trajcert.cli.data_args import scenes_from_args
    from trajectories.datasets.summary import target_speed

    train, test = scenes_from_args(argparse.Namespace(data="synthetic", split="group", seed=0))
    err = capsys.readouterr().err
    still = int((np.concatenate([target_speed(train), target_speed(test)]) < 0.5).sum())
    assert f"data: synthetic: {train.B} training and {test.B} held-out scenes" in err
    assert f"stationary targets (< 0.5 m/s over the observed past): {still} (" in err
