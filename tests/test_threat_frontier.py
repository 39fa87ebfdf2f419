"""The threat-set frontier study (`trajcert study --config lgap-threat`) on synthetic data, and its
selection rule (validation only)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from trajcert.config import ConfigError
from trajcert.studies.threat_frontier import load_frontier_config, run_frontier_study, select_settings


def _config() -> dict:
    return {
        "name": "tiny",
        "data": {"name": "synthetic", "max_val_scenes": 6, "max_test_scenes": 6},
        "base": {"epochs": 1, "k": 4},
        "certificate": {"n": 80, "summary": "sample", "k": 1},
        "threat": {"d_max": [0.25, 0.5]},
        "setting": [
            {"sigma": 0.5, "denoiser": "anchored:2:0,1,-1"},
            {"noise": "pos", "sigma": 0.5, "denoiser": "none", "n": 120},
            {"sigma": 0.5, "denoiser": "projection:1", "train_sigma": 0.25, "stability": 1.0},
        ],
    }


@pytest.mark.slow
def test_the_study_certifies_every_setting_on_both_splits_and_resumes(tmp_path: Path) -> None:
    cfg = load_frontier_config(_config())
    out = run_frontier_study(cfg, tmp_path / "run", log=lambda _: None)
    rows = out.results["rows"]
    assert [len(rows[s]) for s in ("val", "test")] == [3, 3]
    for split in ("val", "test"):
        anchored, plain = rows[split][0], rows[split][1]
        # the anchored fit reads one free step: its threat radius is d / sigma, exactly
        assert anchored["radius_upper"] == pytest.approx([0.5, 1.0], rel=1e-6)
        assert anchored["radius_lower"] == pytest.approx([0.5, 1.0], rel=1e-6)
        # position noise without a denoiser: sqrt(H - fixed) d / sigma (H = 12 observed steps)
        assert plain["radius_upper"] == pytest.approx([math.sqrt(10) * 0.5, math.sqrt(10)], rel=1e-6)
        assert [r["n_draws"] for r in rows[split]] == [80, 120, 80]  # a setting's own n
        assert plain["name"].endswith(" n120")
        for r in rows[split]:
            assert r["ratio"] == pytest.approx(r["centre_ade"] / r["base_ade"])
            assert len(r["median_bound"]) == 2 and all(0 <= f <= 1 for f in r["finite_share"])
    assert (tmp_path / "run" / "models" / "cvae-base" / "model.pt").is_file()
    assert any(p.name.startswith("cvae-steps0.25") for p in (tmp_path / "run" / "models").iterdir())
    table = (tmp_path / "run" / "table.md").read_text()
    assert "Validation (6 scenes" in table and "Test (6 scenes" in table
    # issue 20 items 2 and 5: each split's independent units and stationary share, in the table and results
    assert (
        table.count("The 6 evaluated scenes are independent units") == 2
        and "stationary targets (< 0.5 m/s" in table
    )
    assert (tmp_path / "run" / "frontier.png").stat().st_size > 0
    results = json.loads((tmp_path / "run" / "results.json").read_text())
    assert [c["d_max"] for c in results["chosen"]] == [0.25, 0.5]
    assert results["units"]["test"]["scenes"] == 6 and "stationary_share" in results["units"]["val"]
    # each median bound's standard error over the scenes' units: in results.json and after "±" in the table
    se = results["median_bound_se"]
    assert [len(se[s]) for s in ("val", "test")] == [3, 3] and all(len(x) == 2 for x in se["test"])
    finite = [v for row in se["test"] for v in row if v is not None and math.isfinite(v)]
    assert finite and all(v >= 0 for v in finite) and " ± " in table
    assert "abstains ± " not in table  # a median that abstains has no standard error
    again = run_frontier_study(cfg, tmp_path / "run", resume=True, log=lambda _: None)
    assert again.results["rows"] == out.results["rows"]  # every record read back, nothing recomputed


def test_selection_reads_validation_rows_only_and_prefers_the_ratio() -> None:
    val = [
        {"index": 0, "name": "tight-but-inaccurate", "median_bound": [0.8, 1.5], "ratio": 3.0},
        {"index": 1, "name": "accurate", "median_bound": [1.2, math.inf], "ratio": 1.2},
        {"index": 2, "name": "abstains", "median_bound": [math.inf, math.inf], "ratio": 1.0},
    ]
    chosen = select_settings(val, [0.25, 0.5], max_ratio=1.5)
    assert [c["index"] for c in chosen] == [1, 0]  # d = 0.5: nobody meets the ratio with a finite bound
    assert [c["meets_ratio"] for c in chosen] == [True, False]
    none = select_settings(val[2:], [0.25], max_ratio=1.5)
    assert none[0]["index"] is None and not none[0]["meets_ratio"]
    assert np.isfinite(chosen[0]["d_max"])


def test_bad_configs_name_the_key() -> None:
    with pytest.raises(ConfigError, match="setting\\[0\\].denoiser"):
        load_frontier_config({"setting": [{"denoiser": "projection:9"}]})
    with pytest.raises(ConfigError, match="certificate.k"):
        load_frontier_config({"certificate": {"summary": "sample", "k": 5}})
    with pytest.raises(ConfigError, match="setting\\[0\\].k"):
        load_frontier_config({"setting": [{"summary": "sample", "k": 20}]})
    with pytest.raises(ConfigError, match="distinct settings"):
        load_frontier_config({"setting": [{"sigma": 0.5}, {"sigma": 0.5}]})


@pytest.mark.parametrize(
    "name",
    [
        "lgap-threat",
        "lgap-threat-fixed0",
        "lgap-threat-mode",
        "lgap-threat-small",
        "lgap-threat-start",
        "dut-threat",
        "dut-threat-fixed0",
        "dut-threat-mode",
        "dut-threat-small",
    ],
)
def test_builtin_frontier_configs_load(name: str) -> None:
    # the DUT configs name the DUT tracks by the path a checkout beside ../shared resolves (the
    # config checks the data path exists): skip them where that folder is absent (a clean clone in CI)
    if name.startswith("dut") and not Path("../shared/data/dut").exists():
        pytest.skip(f"{name}: its data.name ../shared/data/dut is absent from {Path.cwd()}")
    cfg = load_frontier_config(name)
    assert cfg["study"] == "frontier" and cfg["name"] == name
    assert cfg["threat"]["d_max"] == [0.25, 0.5, 1.0]


def test_the_fixed0_frontier_uses_the_same_split_and_models_as_lgap_threat() -> None:
    main, free = load_frontier_config("lgap-threat"), load_frontier_config("lgap-threat-fixed0")
    assert main["threat"]["fixed"] == 2 and free["threat"]["fixed"] == 0
    assert free["data"] == main["data"] and free["seed"] == main["seed"]
    # every model is one lgap-threat trains (its models/ folder), certified as it is
    assert all(s["checkpoint"].startswith("runs/lgap-threat/models/") for s in free["setting"])
    assert free["base"]["checkpoint"] == "runs/lgap-threat/models/cvae-base"
    small = load_frontier_config("lgap-threat-small")  # the same split and base, sequential settings only
    assert small["data"] == main["data"] and small["threat"] == main["threat"]
    assert small["base"]["checkpoint"] == free["base"]["checkpoint"]
    assert all(s["n"] == "auto" and s["n_max"] == 30000 for s in small["setting"])


def test_a_missing_checkpoint_is_refused_naming_its_key(tmp_path: Path) -> None:
    cfg = load_frontier_config(
        {"setting": [{"sigma": 0.5}, {"sigma": 1.0, "checkpoint": str(tmp_path / "nope")}]}
    )
    with pytest.raises(ValueError, match=r"setting\[1\]\.checkpoint.*holds no model.pt"):
        run_frontier_study(cfg, tmp_path / "run", log=lambda _: None)
    assert not (tmp_path / "run").exists()  # refused before anything was written


def test_a_sequential_setting_certifies_with_anytime_valid_boxes_and_records_its_draws() -> None:
    import torch

    from certify import SequentialPlan, sequential_percentile_certificate
    from smoothing import StepPositionNoise, denoiser_from_spec
    from trajcert.studies.threat_frontier import evaluate_setting, setting_name
    from trajectories.predictors import ConstantVelocity
    from trajectories.scene import Scenes

    g = torch.Generator().manual_seed(0)
    B, H, T, dt = 5, 12, 6, 0.1
    vel = torch.randn(B, 1, 1, 2, generator=g, dtype=torch.float64)
    past = vel * torch.arange(H, dtype=torch.float64)[None, None, :, None] * dt
    fut = past[:, :, -1:] + vel * torch.arange(1, T + 1, dtype=torch.float64)[None, None, :, None] * dt
    scenes = Scenes(past=past, future=fut, dt=dt, target=0, scene_id=torch.arange(B))
    cfg = load_frontier_config(
        {
            "threat": {"d_max": [0.05, 0.1]},
            "certificate": {"summary": "sample", "k": 1},
            "setting": [{"sigma": 0.1, "denoiser": "anchored:2:0,1,-1", "n": "auto", "n_max": 1600}],
        }
    )
    s = cfg["setting"][0]
    assert setting_name(s).endswith(" n auto<=1600")
    rec = evaluate_setting(ConstantVelocity(), scenes, s, cfg, seed=3)
    assert rec["n_draws"] == "auto" and rec["max_draws"] <= 1600
    assert 100 <= rec["mean_draws"] <= rec["max_draws"]
    assert sum(rec["stopped_by"].values()) == B and rec["cpu_s"] >= 0
    assert rec["radius_upper"] == pytest.approx([0.5, 1.0], rel=1e-6)  # d / sigma: one free step read
    # the record's bounds are those of the sequential certificate itself, at the grid of the radii
    noise = StepPositionNoise(0.1, fixed=2)
    cert = sequential_percentile_certificate(
        ConstantVelocity(),
        scenes,
        noise,
        rec["grid"],
        alpha=cfg["certificate"]["alpha"],
        plan=SequentialPlan(n_max=1600, tolerance=0.05),
        summary="sample",
        k=1,
        seed=3,
        denoiser=denoiser_from_spec("anchored:2:0,1,-1", noise),
    )
    assert rec["mean_draws"] == pytest.approx(float(np.mean(cert.per_scene["n"])))
    assert all(math.isfinite(b) for b in rec["median_bound"])
    with pytest.raises(ConfigError, match="setting\\[0\\].n"):
        load_frontier_config({"setting": [{"n": "many"}]})


def test_the_mode_setting_certifies_the_models_most_likely_trajectory() -> None:
    import torch

    from trajcert.studies.threat_frontier import ModeOf, setting_name
    from trajectories.predictors import ConstantVelocity
    from trajectories.scene import Scenes

    class _Modal(ConstantVelocity):  # samples spread around the constant-velocity mode
        def mode(self, scenes: Scenes) -> torch.Tensor:
            return super().sample(scenes, 1)

        def sample(self, scenes: Scenes, k: int, generator: torch.Generator | None = None) -> torch.Tensor:
            m = self.mode(scenes)
            return m + torch.randn(m.shape[0], k, *m.shape[2:], generator=generator, dtype=m.dtype)

    g = torch.Generator().manual_seed(0)
    past = torch.randn(4, 1, 12, 2, generator=g, dtype=torch.float64).cumsum(2) * 0.1
    scenes = Scenes(past=past, future=past[:, :, -6:] + 1.0, dt=0.1, target=0, scene_id=torch.arange(4))
    model = _Modal()
    draws = ModeOf(model).sample(scenes, 5)
    assert draws.shape == (4, 5, 6, 2) and torch.equal(draws, model.mode(scenes).expand(-1, 5, -1, -1))
    with pytest.raises(ValueError, match="has no mode"):
        ModeOf(ConstantVelocity())
    cfg = load_frontier_config(
        {
            "threat": {"d_max": [0.05]},
            "certificate": {"summary": "sample", "k": 1, "n": 400},
            "setting": [
                {"sigma": 0.1, "denoiser": "anchored:2:0,1,-1"},
                {"sigma": 0.1, "denoiser": "anchored:2:0,1,-1", "point": "mode"},
            ],
        }
    )
    assert setting_name(cfg["setting"][1]).endswith(" base mode")
    from trajcert.studies.threat_frontier import evaluate_setting

    spread, mode = (evaluate_setting(model, scenes, s, cfg, seed=1) for s in cfg["setting"])
    # the samples' own spread (std 1 m) widens every box; the mode's boxes carry the input noise only
    assert mode["median_abd"][0] < 0.5 < spread["median_abd"][0]
    with pytest.raises(ConfigError, match="setting\\[0\\].point"):
        load_frontier_config({"certificate": {"summary": "mean", "k": 20}, "setting": [{"point": "mode"}]})
