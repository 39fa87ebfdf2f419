"""The experiment grid (``trajcert experiment``): the smoke config end to end, resume, config errors."""

from __future__ import annotations

import functools
import math
import re
import shutil
import time
from pathlib import Path

import pytest

from trajcert import cli
from trajcert.studies import grid as experiment
from trajcert.studies.grid import (
    RESULT_FIELDS,
    Cell,
    CellResult,
    ExperimentError,
    Setting,
    cells,
    dump_toml,
    load_config,
    read_results,
    render_table,
    run_experiment,
    settings,
)

TABLES = ("table_transfer.md", "table_adaptive.md", "table_transfer.tex", "table_adaptive.tex")


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """The smoke models are tiny: one torch thread is as fast and does not thrash a shared CPU
    (with 2 threads on a loaded 2-core machine a smoke run took 10x longer). Restored afterwards."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """One complete smoke run through the CLI: its folder, config, wall time."""
    out = tmp_path_factory.mktemp("smoke")
    start = time.perf_counter()
    rc = cli.main(["experiment", "--config", "smoke", "--out", str(out), "--no-progress"])
    seconds = time.perf_counter() - start
    assert rc == 0
    return {"out": out, "config": load_config("smoke"), "seconds": seconds}


def _md_cells(text: str) -> list[list[str]]:
    """Body rows of the markdown table (cells stripped), header and separator dropped."""
    lines = [ln for ln in text.splitlines() if ln.startswith("|")]
    return [[c.strip() for c in ln.strip("|").split("|")] for ln in lines[2:]]


def _tables(out: Path) -> dict[str, str]:
    return {name: (out / name).read_text() for name in TABLES}


def test_smoke_writes_every_cell_and_four_tables(smoke: dict) -> None:
    out, cfg = smoke["out"], smoke["config"]
    assert smoke["seconds"] < 120, f"smoke run took {smoke['seconds']:.0f} s (budget 120 s on 2 cores)"
    rows = read_results(out / "results.csv")
    # 2 models x 2 protocols x (none + 2 smoothings x 1 sigma x 2 applied) x 2 d_max
    assert len(cells(cfg)) == 2 * 2 * 5 * 2
    assert len(rows) == len(cells(cfg))
    assert {experiment.row_key(r) for r in rows} == {c.key for c in cells(cfg)}
    for name in TABLES + ("config.toml", "log.txt"):
        assert (out / name).is_file(), name
    for r in rows:
        assert math.isfinite(r["ade"]) and r["ade"] > 0
        assert r["min_ade_6"] <= r["ade"] + 1e-9  # the best of 6 samples beats their mean
        assert r["n_infeasible"] == 0
        assert r["n_scenes"] == cfg["data"]["max_test_scenes"]
    # the clean (d_max = 0) cells use the same seed in both protocols, so the tables agree there
    by_key = {experiment.row_key(r): r for r in rows}
    for c in cells(cfg):
        if c.protocol == "adaptive" and c.d_max == 0:
            twin = Cell("transfer", c.model, c.setting, c.d_max)
            assert by_key[c.key]["ade"] == by_key[twin.key]["ade"]
        # without smoothing both protocols attack the same base model
        if c.protocol == "adaptive" and c.setting.smoothing == "none":
            twin = Cell("transfer", c.model, c.setting, c.d_max)
            assert by_key[c.key]["ade"] == by_key[twin.key]["ade"]
    # the resolved config is written and reads back to the same config
    assert load_config(out / "config.toml") == cfg
    # every row is a typed CellResult; the file format (its columns, in order) is unchanged
    assert RESULT_FIELDS == [
        "protocol",
        "model",
        "smoothing",
        "sigma",
        "applied",
        "d_max",
        "ade",
        "min_ade_6",
        "fde",
        "attack_ade",
        "max_displacement_mean",
        "max_displacement_max",
        "n_violated",
        "n_reset",
        "n_infeasible",
        "n_scenes",
        "eval_k",
        "seconds",
    ]
    for r in rows:
        assert CellResult.from_row(r).as_row() == r


@pytest.mark.parametrize("protocol", ["transfer", "adaptive"])
def test_tables_bold_the_lowest_csv_value_per_column(smoke: dict, protocol: str) -> None:
    out, cfg = smoke["out"], smoke["config"]
    rows = [r for r in read_results(out / "results.csv") if r["protocol"] == protocol]
    body = _md_cells((out / f"table_{protocol}.md").read_text())
    rows_cfg = settings(cfg)
    assert len(body) == len(rows_cfg)
    columns = [(m, d) for m in cfg["models"]["names"] for d in cfg["grid"]["d_max"]]
    tex_body = [
        ln
        for ln in (out / f"table_{protocol}.tex").read_text().splitlines()
        if ln.endswith("\\\\") and not ln.startswith((" &", "smoothing"))
    ]
    assert len(tex_body) == len(rows_cfg)
    by_key = {experiment.row_key(r): r for r in rows}
    for j, (model, d) in enumerate(columns):
        values = [by_key[Cell(protocol, model, s, float(d)).key]["ade"] for s in rows_cfg]
        best = min(values)
        for i, v in enumerate(values):
            md = body[i][3 + j]
            tex = tex_body[i].rstrip("\\ ").split(" & ")[3 + j]
            assert md.strip("*") == f"{v:.3f}"
            assert (md.startswith("**") and md.endswith("**")) == (v == best), (protocol, model, d, i)
            assert tex.startswith("\\textbf{") == (v == best)
        assert sum(c[3 + j].startswith("**") for c in body) >= 1


def test_second_run_recomputes_nothing_and_keeps_tables(smoke: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    out = smoke["out"]
    before = _tables(out)
    csv_before = (out / "results.csv").read_text()

    def forbidden(*args, **kwargs):
        raise AssertionError("a resumed complete run must not train or attack")

    import attacks
    from trajectories import training

    monkeypatch.setattr(training, "train", forbidden)
    monkeypatch.setattr(attacks.ControlActionAttack, "run", forbidden)
    stats = run_experiment("smoke", out, progress=False)
    assert stats["cells_computed"] == 0 and stats["trained"] == 0 and stats["attack_chunks_computed"] == 0
    assert stats["cells_skipped"] == len(cells(smoke["config"]))
    assert _tables(out) == before
    assert (out / "results.csv").read_text() == csv_before


def test_interrupted_run_resumes_to_the_same_results(smoke: dict, tmp_path: Path) -> None:
    full = smoke["out"]
    n_cells = len(cells(smoke["config"]))
    out = tmp_path / "interrupted"
    out.mkdir()
    shutil.copytree(full / "models", out / "models")  # reuse trained models (tests load_checkpoint too)
    first = run_experiment("smoke", out, progress=False, max_cells=7)  # stop after 7 cells
    assert first["cells_computed"] == 7 and first["trained"] == 0
    assert len(read_results(out / "results.csv")) == 7
    # a kill in the middle of writing a row (results.jsonl is the store; results.csv is derived from
    # it and rewritten whole), and a lost attack chunk
    with open(out / "results.jsonl", "a") as fh:
        fh.write('{"protocol":"adaptive","model":"cvae","smoothing":"pos","sigma":0.5,"ap')
    with open(out / "results.csv", "a") as fh:
        fh.write("adaptive,cvae,pos,0.5,ev")
    chunks = sorted((out / "attacks").rglob("*.npz"))
    assert chunks
    chunks[-1].unlink()
    second = run_experiment("smoke", out, progress=False)
    assert second["cells_skipped"] == 7 and second["cells_computed"] == n_cells - 7
    got = {experiment.row_key(r): r for r in read_results(out / "results.csv")}
    want = {experiment.row_key(r): r for r in read_results(full / "results.csv")}
    assert set(got) == set(want)
    for key in want:
        for field in ("ade", "min_ade_6", "fde", "attack_ade", "max_displacement_max"):
            assert got[key][field] == want[key][field], (key, field)
    assert _tables(out) == _tables(full)


def test_bad_config_keys_give_clear_errors(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[attack]\niteratons = 3\n')
    assert cli.main(["experiment", "--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "attack.iteratons" in capsys.readouterr().err
    cases = {
        "grid.sigma[1]": {"grid": {"sigma": [0.5, -1.0]}},
        "eval.k": {"eval": {"k": "twenty"}},
        "smoothing.ctrl_order": {"smoothing": {"ctrl_order": 3}},
        "grid.smoothing[0]": {"grid": {"smoothing": ["gauss"]}},
        "models.names": {"models": {"names": ["no-such-model"]}},
        "'seeed'": {"seeed": 1},
        "smoothing.noise_initial_state": {"smoothing": {"noise_initial_state": "no"}},
        "grid.d_max": {"grid": {"d_max": []}},
        # config-time probes (issue 10): no attack without iterations, no truncated counts, no inf/NaN
        "attack.iterations": {"attack": {"iterations": 0}},
        "smoothing.n": {"smoothing": {"n": 2.5}},
        "grid.sigma[0]": {"grid": {"sigma": [math.inf]}},
        "grid.d_max[1]": {"grid": {"d_max": [0.0, math.nan]}},
        "adaptive.step_scale": {"adaptive": {"step_scale": math.inf}},
        "training.lr": {"training": {"lr": math.nan}},
    }
    for key, raw in cases.items():
        with pytest.raises(ExperimentError, match=re.escape(key)):
            load_config(raw)
    with pytest.raises(ExperimentError, match="unknown config 'nope'"):
        load_config("nope")


def test_resume_refuses_a_different_config(smoke: dict, tmp_path: Path) -> None:
    out = tmp_path / "o"
    out.mkdir()
    (out / "config.toml").write_text((smoke["out"] / "config.toml").read_text())
    with pytest.raises(ExperimentError, match="eval.k"):
        experiment.Experiment(load_config("smoke", {"eval.k": 8}), out, progress=False)


@pytest.mark.parametrize("name", ["smoke", "paper-lgap"])
def test_builtin_configs_round_trip_through_toml(name: str, tmp_path: Path) -> None:
    cfg = load_config(name)
    path = tmp_path / "c.toml"
    path.write_text(dump_toml(cfg))
    assert load_config(path) == cfg


def test_paper_config_is_the_study_grid() -> None:
    cfg = load_config("paper-lgap")
    assert cfg["data"]["name"] == "lgap" and cfg["models"]["names"] == ["cvae", "multimodal"]
    assert cfg["grid"]["smoothing"] == ["none", "pos", "ctrl"]
    assert cfg["grid"]["sigma"] == [0.25, 0.5, 1.0] and cfg["grid"]["d_max"] == [0.0, 0.25, 0.5, 1.0]
    assert cfg["grid"]["applied"] == ["eval", "train_eval"]
    assert cfg["smoothing"]["n"] == 20 and cfg["smoothing"]["noise_initial_state"] is False
    assert cfg["attack"]["iterations"] == 100 and cfg["attack"]["k"] == 20
    assert cfg["attack"]["options"]["region"] == "polyline"  # the study's constraint
    assert len(settings(cfg)) == 13


def test_render_table_marks_ties_and_missing_cells() -> None:
    cfg = load_config(
        {
            "models": {"names": ["cv"]},
            "grid": {"smoothing": ["none", "pos"], "sigma": [0.5], "applied": ["eval"], "d_max": [0.0, 1.0]},
        }
    )
    rows = []
    for s, d, v in [
        (Setting("none"), 0.0, 1.0),
        (Setting("pos", 0.5, "eval"), 0.0, 1.0),
        (Setting("none"), 1.0, 2.5),
    ]:
        rows.append(
            {
                "protocol": "transfer",
                "model": "cv",
                "smoothing": s.smoothing,
                "sigma": s.sigma,
                "applied": s.applied or "",
                "d_max": d,
                "ade": v,
            }
        )
    body = _md_cells(render_table(rows, cfg, "transfer", "md"))
    assert body[0][3:] == ["**1.000**", "**2.500**"]
    assert body[1][3:] == ["**1.000**", "–"]
    assert body[1][:3] == ["position", "0.5", "eval"]
    tex = render_table(rows, cfg, "transfer", "tex")
    assert tex.count("\\textbf{1.000}") == 2 and "--" in tex


def _tiny_cv_config(**data: object) -> dict:
    """Constant velocity (nothing to train) on synthetic scenes: a fast check of the protocols."""
    return {
        "name": "tiny",
        "data": {"name": "synthetic", "n_synthetic": 48, "max_test_scenes": 4, **data},
        "models": {"names": ["cv"], "cv": {"spread": 0.5}},
        "grid": {"smoothing": ["none", "pos"], "sigma": [0.5], "applied": ["eval"], "d_max": [0.0, 0.5]},
        "smoothing": {"n": 3},
        "attack": {"iterations": 2, "k": 3},
        "adaptive": {"n": 2, "eot_draws": 5, "k": 2},
        "eval": {"k": 6},
    }


def test_transfer_attacks_the_base_model_and_adaptive_the_smoothed_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import attacks
    from smoothing import PositionNoise, SmoothedPredictor
    from trajectories.predictors import ConstantVelocity

    built = []
    original = attacks.ControlActionAttack.__init__

    def recording(self, predictor, d_max, **kwargs):
        built.append((predictor, d_max, kwargs))
        original(self, predictor, d_max, **kwargs)

    monkeypatch.setattr(attacks.ControlActionAttack, "__init__", recording)
    stats = run_experiment(_tiny_cv_config(), tmp_path, progress=False)
    assert stats["cells_computed"] == 2 * 2 * 2  # protocols x rows x d_max
    # one attack on the base model (shared by the transfer rows and the unsmoothed adaptive row),
    # one on the smoothed model; none at d_max = 0
    assert len(built) == 2
    (base, d0, kw0), (smoothed, d1, kw1) = built
    assert isinstance(base, ConstantVelocity) and d0 == 0.5 and kw0["k"] == 3 and "eot_draws" not in kw0
    assert isinstance(smoothed, SmoothedPredictor) and d1 == 0.5
    assert isinstance(smoothed.noise, PositionNoise) and smoothed.noise.sigma == 0.5 and smoothed.n == 2
    assert kw1["eot_draws"] == 5 and kw1["k"] == 2 and kw1["iterations"] == 2
    assert kw0["seed"] != kw1["seed"]
    rows = {experiment.row_key(r): r for r in read_results(tmp_path / "results.csv")}
    transfer = rows[Cell("transfer", "cv", Setting("pos", 0.5, "eval"), 0.5).key]
    adaptive = rows[Cell("adaptive", "cv", Setting("pos", 0.5, "eval"), 0.5).key]
    base_row = rows[Cell("transfer", "cv", Setting("none"), 0.5).key]
    assert transfer["attack_ade"] == base_row["attack_ade"]  # the transferred attack's own score
    assert adaptive["attack_ade"] != transfer["attack_ade"]


def test_adaptive_step_scale_multiplies_only_the_adaptive_attacks_steps(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import attacks

    built = []
    original = attacks.ControlActionAttack.__init__

    @functools.wraps(original)  # keeps the signature that validates attack.options
    def recording(self, predictor, d_max, **kwargs):
        built.append(kwargs)
        original(self, predictor, d_max, **kwargs)

    monkeypatch.setattr(attacks.ControlActionAttack, "__init__", recording)
    cfg = _tiny_cv_config()
    cfg["attack"]["options"] = {"lr_a": 0.2}
    cfg["adaptive"]["step_scale"] = 10.0
    run_experiment(cfg, tmp_path / "scaled", progress=False)
    (base_kw, smoothed_kw) = built
    assert base_kw["lr_a"] == 0.2 and "lr_kappa" not in base_kw  # transfer: as configured
    assert smoothed_kw["lr_a"] == pytest.approx(2.0) and smoothed_kw["lr_kappa"] == pytest.approx(0.1)
    built.clear()
    run_experiment(_tiny_cv_config(), tmp_path / "default", progress=False)  # default scale 1
    assert built[1]["lr_a"] == pytest.approx(0.4) and built[1]["lr_kappa"] == pytest.approx(0.01)
    with pytest.raises(ExperimentError, match="adaptive.step_scale"):
        load_config({**_tiny_cv_config(), "adaptive": {"step_scale": 0}})


def test_worst_of_attacks_script_takes_the_per_scene_envelope(tmp_path: Path) -> None:
    import importlib.util
    import json

    script = Path(__file__).resolve().parents[1] / "trajcert" / "studies" / "worst_of_attacks.py"
    spec = importlib.util.spec_from_file_location("worst_of_attacks", script)
    worst_of_attacks = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(worst_of_attacks)

    run_experiment(_tiny_cv_config(), tmp_path / "a", progress=False)
    cfg = _tiny_cv_config()
    cfg["grid"]["protocols"] = ["adaptive"]
    cfg["adaptive"]["step_scale"] = 10.0
    run_experiment(cfg, tmp_path / "b", progress=False)
    out = tmp_path / "worst.json"
    assert (
        worst_of_attacks.main(
            [str(tmp_path / "a"), str(tmp_path / "b"), "--d-max", "0.5", "--json", str(out)]
        )
        == 0
    )
    rows = json.loads(out.read_text())
    assert [r["row"] for r in rows] == ["none", "pos-0.5-eval"]
    none, pos = rows
    assert none["diff_vs_unsmoothed"] == 0 and set(pos["mean_ade"]) == {
        "a:transfer",
        "a:adaptive",
        "b:adaptive",
    }
    assert pos["worst"] >= max(pos["mean_ade"].values()) - 1e-9
    assert sum(pos["worst_share"].values()) == pytest.approx(1.0)
    assert pos["se"] > 0
    with pytest.raises(SystemExit, match="no config.toml"):
        worst_of_attacks.main([str(tmp_path / "nothing")])


def test_split_none_evaluates_on_the_training_data(tmp_path: Path) -> None:
    from trajectories.datasets import default_data

    cfg = load_config(_tiny_cv_config(max_test_scenes=0, split="none"))
    ex = experiment.Experiment(cfg, tmp_path, progress=False)
    train, test = ex.data
    full, _ = default_data("synthetic", seed=0, n_synthetic=48, split="none")
    assert train.B == test.B == full.B == 48
    grouped = experiment.Experiment(
        load_config(_tiny_cv_config(max_test_scenes=0)), tmp_path / "g", progress=False
    )
    g_train, g_test = grouped.data
    assert g_train.B + g_test.B == 48
    assert not set(g_train.group_id.tolist()) & set(g_test.group_id.tolist())


def test_the_tables_state_the_constant_velocity_baseline_on_the_same_scenes(smoke: dict) -> None:
    """Issue 20 item 8: every study says what extrapolating the last velocity achieves on its scenes
    (main's tables had no baseline), with the standard error over the independent units."""
    from trajcert.studies.grid_compute import load_data
    from trajectories.metrics import ade
    from trajectories.predictors import ConstantVelocity

    test = load_data(smoke["config"])[1]
    cv = ade(ConstantVelocity().sample(test, 1), test.target_future).double()
    want = f"Constant velocity (no learning) on the same scenes: clean ADE {cv.mean().item():.3f} m (s.e. "
    for name in TABLES:
        text = (smoke["out"] / name).read_text()
        assert want in text, name
    assert (
        f"over {test.B} scenes)" in (smoke["out"] / "table_transfer.md").read_text()
    )  # synthetic: independent
    # issue 20 items 2 and 5: the units, the stationary share and each entry's clustered s.e.
    text = (smoke["out"] / "table_transfer.md").read_text()
    assert f"The {test.B} evaluated scenes are independent units (no tracks named)" in text
    assert "stationary targets (< 0.5 m/s over the observed past): " in text
    assert "Standard error of an entry " in text
    assert '"ade_se"' in (smoke["out"] / "results.jsonl").read_text()
    assert "ade_se" not in (smoke["out"] / "results.csv").read_text()  # its columns unchanged
