"""The denoised-smoothing study (`trajcert study --config lgap-denoised`) end to end on synthetic data."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from trajcert.cli import main
from trajcert.config import ConfigError
from trajcert.studies.denoised import load_denoised_config, moving_mask, run_denoised_study
from trajectories.datasets import default_data


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ckpt") / "cvae"
    assert (
        main(
            [
                "train",
                "--data",
                "synthetic",
                "--model",
                "cvae",
                "--epochs",
                "2",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    return out


def _config(checkpoint: Path) -> dict:
    return {
        "name": "smoke",
        "data": {"name": "synthetic", "scenes_per_subject": 2},
        "model": [{"name": "cvae", "checkpoint": str(checkpoint), "epochs": 1}],
        "certificate": {"n": 100, "radii": [0.0, 0.5, 1.0], "base_k": 4},
        "setting": [
            {"model": "cvae", "denoiser": "none"},
            {"model": "cvae", "denoiser": "projection:2", "train_sigma": 0.1, "tightness": True},
        ],
        "moving": {"d_max": [0.25], "radii": [0.0, 0.5, 1.0], "iterations": 2, "k": 2, "train_sigma": 0.5},
        "sweep": {
            "noises": ["pos"],
            "sigmas": [0.25, 0.5],
            "denoisers": ["none", "projection:1"],
            "radii": [0.0, 0.5],
            "n": 100,
        },
        "tightness": {"radii": [0.5], "steps": 2, "eot_draws": 4, "select_draws": 16, "targets": 1},
    }


def test_moving_mask_reads_the_last_observed_step() -> None:
    scenes = default_data("synthetic", seed=0, n_synthetic=400)[1]
    p = scenes.target_past
    speed = (p[:, -1] - p[:, -2]).norm(dim=-1) / scenes.dt
    cut = float(speed.median()) + 1e-6
    mask = moving_mask(scenes, cut)
    assert torch.equal(mask, speed >= cut) and 0 < int(mask.sum()) < scenes.B


def test_config_cross_checks_name_the_key(checkpoint: Path) -> None:
    cfg = _config(checkpoint)
    cfg["setting"][0]["model"] = "other"
    with pytest.raises(ConfigError, match=r"setting\[0\]\.model"):
        load_denoised_config(cfg)
    cfg = _config(checkpoint)
    cfg["tightness"]["radii"] = [0.75]
    with pytest.raises(ConfigError, match="tightness.radii"):
        load_denoised_config(cfg)
    cfg = _config(checkpoint)
    cfg["setting"][1]["denoiser"] = "projection:x"
    with pytest.raises(ConfigError, match=r"setting\[1\]\.denoiser"):
        load_denoised_config(cfg)


def test_study_runs_resumes_to_the_same_bytes_and_the_denoiser_tightens(
    checkpoint: Path, tmp_path: Path
) -> None:
    cfg = load_denoised_config(_config(checkpoint))
    out = tmp_path / "study"
    outcome = run_denoised_study(cfg, out, log=lambda m: None)
    rows = outcome.results["tradeoff"]
    assert [r["denoiser"] for r in rows] == ["none", "projection:2"]
    # the projection removes most of the noise the model sees: a much tighter bound at rho = 1
    assert rows[1]["median_bound"][2] < rows[0]["median_bound"][2]
    assert all(
        r["base_ade"] > 0 and r["ratio"] == pytest.approx(r["centre_ade"] / r["base_ade"]) for r in rows
    )
    assert (out / "models" / "cvae-pos0.1-projection2" / "model.pt").is_file()
    assert len(outcome.results["sweep"]) == 4 and (out / "sweep.png").stat().st_size > 1000
    t = outcome.results["tightness"][0]
    assert t["rho"] == 0.5 and 0 <= t["violations"] <= t["covered"]
    m = outcome.results["moving"][0]
    assert m["covered"] <= m["scenes"] and m["median_norm"] > 0
    table = (out / "table.md").read_bytes()
    assert b"Constant velocity (no learning) on the same scenes: clean ADE " in table  # issue 20 item 8
    # issue 20 items 2 and 5: the clean ADE's clustered s.e., the units and the stationary share
    assert all(
        r["centre_ade_se"] > 0 and r["units"] == outcome.results["units"]["independent_units"] for r in rows
    )
    assert f"{rows[0]['centre_ade']:.3f} ± {rows[0]['centre_ade_se']:.3f}".encode() in table
    assert b"evaluated scenes " in table and b"stationary targets (< 0.5 m/s" in table
    results = json.loads((out / "results.json").read_text())
    assert results["scene_ids"] == outcome.results["scene_ids"]
    # resume: nothing recomputed, the same bytes; a different setting is refused naming the key
    again = run_denoised_study(cfg, out, resume=True, log=lambda m: None)
    assert (out / "table.md").read_bytes() == table and again.results["tradeoff"] == rows
    changed = load_denoised_config({**_config(checkpoint), "seed": 1})
    with pytest.raises(ValueError, match="seed"):
        run_denoised_study(changed, out, resume=True, log=lambda m: None)
    with pytest.raises(ValueError, match="--resume|--force"):
        run_denoised_study(cfg, out, log=lambda m: None)
