"""The deployment audit: gate exit codes, report contents, Ctrl-C and --resume."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import html5lib
import numpy as np
import pytest
from helpers import HANG_LINES, HANG_WATCH, hanging_model, interruptible, wait_for

from trajcert.cli import main
from trajcert.studies.audit_config import load_audit_config

TINY = """
[data]
n_synthetic = 120
max_scenes = 6
[model]
name = "cv"
[smoothing]
noises = ["pos"]
sigmas = [0.25]
denoisers = ["none"]
n_eval = 4
[attack]
d_max = [0.5, 1.0]
iterations = 2
k = 4
eot_draws = 2
pgd_radius = 0.25
pgd_steps = 2
[certificate]
n = 120
radii = [0.0, 0.25, 0.5]
[report]
chunk_scenes = 2
worst_scenes = 1
[run]
workers = 1  # in this process: a worker's start costs more than these audits compute (see
             # test_worker_processes_give_the_same_files_and_resume_across_worker_counts)
"""

PASSING_GATE = """
[gate_options]
replace = true
[[gate]]
name = "abstention at rho 0.25"
metric = "abstention_rate"
setting = "pos-0.25"
radius = 0.25
max = 0.5
[[gate]]
name = "inside rate, PGD"
metric = "inside_rate"
setting = "pos-0.25"
attack = "pgd"
min = 0.5
"""

FAILING_GATE = (
    PASSING_GATE
    + """
[[gate]]
name = "impossible certified ADE"
metric = "certified_ade_median"
setting = "pos-0.25"
radius = 0.25
max = 0.001
"""
)


def _config(tmp_path: Path, gate: str, name: str = "audit.toml") -> Path:
    path = tmp_path / name
    path.write_text(TINY + gate)
    return path


def test_gate_passes_and_report_is_complete(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "report"
    code = main(["audit", "--config", str(_config(tmp_path, PASSING_GATE)), "--out", str(out), "--quiet"])
    assert code == 0
    assert "[PASS] abstention at rho 0.25" in capsys.readouterr().out
    for name in (
        "report.html",
        "summary.json",
        "certificates.jsonl",
        "config.toml",
        "certified_ade_pos-0.25.png",
        "certified_accuracy_pos-0.25.png",
        "ade_vs_dmax.png",
        "variance_vs_error_pos-0.25.png",
        "variance_roc_pos-0.25.png",
    ):
        assert (out / name).exists(), name
    text = (out / "report.html").read_text()
    html5lib.HTMLParser(strict=True).parse(text)
    for section in ("configuration", "gate", "summary", "figures", "worst-scenes", "versions"):
        assert f'id="{section}"' in text
    assert "http://" not in text and "https://" not in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["summary"]["gate verdict"] == "PASS"
    stationary = summary["summary"][
        "stationary targets of the audited scenes (< 0.5 m/s over the observed past)"
    ]
    assert re.fullmatch(r"\d+ of \d+ \(\d+%\)", stationary)  # issue 20 item 5: every command reports it
    assert len(summary["gate"]) == 2 and all(g["passed"] for g in summary["gate"])
    # one certificate line per audited scene and setting
    assert len((out / "certificates.jsonl").read_text().splitlines()) == 6
    # the saved config reproduces the run's configuration
    again = load_audit_config(out / "config.toml")
    assert again["certificate"]["radii"] == [0.0, 0.25, 0.5]


def test_gate_failure_gives_nonzero_exit(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "report"
    code = main(["audit", "--config", str(_config(tmp_path, FAILING_GATE)), "--out", str(out), "--quiet"])
    assert code == 1
    printed = capsys.readouterr().out
    assert "[FAIL] impossible certified ADE" in printed and "[PASS] abstention at rho 0.25" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["summary"]["gate verdict"] == "FAIL"
    assert "FAIL" in (out / "report.html").read_text()


def test_bad_gate_config_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad = PASSING_GATE.replace("radius = 0.25\nmax = 0.5", "radius = 0.3\nmax = 0.5")
    code = main(["audit", "--config", str(_config(tmp_path, bad)), "--out", str(tmp_path / "r"), "--quiet"])
    assert code == 2
    assert "gate[0].radius" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown config key 'attack.itrations'"):
        load_audit_config(overrides={"attack": {"itrations": 3}})


def test_ctrl_c_then_resume_gives_the_same_report(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # the model stops once the chunk log holds its header and one chunk, and the signal is sent
    # only then: the audit is interrupted at the same point however loaded the machine is
    config = _config(tmp_path, PASSING_GATE)
    model = hanging_model(tmp_path, "hang_audit")
    args = ["audit", "--config", str(config), "--model", model, "--quiet"]
    interrupted = tmp_path / "interrupted"
    chunks = interrupted / "work" / "chunks.jsonl"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1", HANG_WATCH: str(chunks)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "trajcert", *args, "--out", str(interrupted)],
        cwd=tmp_path,
        env={**env, HANG_LINES: "2"},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=interruptible,
    )
    try:
        wait_for(Path(f"{chunks}.hanging"), proc)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:  # never leave the stopped run behind
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert "--resume" in err
    assert chunks.read_text().count("\n") == 2  # the run's header and one of the three chunks
    assert not (interrupted / "report.html").exists()

    monkeypatch.chdir(tmp_path)
    assert main([*args, "--out", str(interrupted), "--resume"]) == 0
    fresh = tmp_path / "fresh"
    assert main([*args, "--out", str(fresh)]) == 0
    log = chunks.read_text().splitlines()
    assert len(log) == 1 + 3 and log[:2] == (fresh / "work" / "chunks.jsonl").read_text().splitlines()[:2]
    assert (interrupted / "report.html").read_bytes() == (fresh / "report.html").read_bytes()
    assert (interrupted / "certificates.jsonl").read_bytes() == (fresh / "certificates.jsonl").read_bytes()


def test_worker_processes_give_the_same_files_and_resume_across_worker_counts(tmp_path: Path) -> None:
    """Two settings (a selection chunk and two calibrations beside the chunks): 2 worker processes,
    interrupted after one chunk and resumed, write the same files byte for byte as 1 (in process)."""
    from trajcert.backends import ProcessBackend
    from trajcert.studies.audit import run_audit

    path = tmp_path / "two.toml"
    path.write_text(TINY.replace('denoisers = ["none"]', 'denoisers = ["none", "projection:2"]'))
    cfg = load_audit_config(str(path))
    quiet = {"progress": False, "log": lambda _m: None}
    ref = run_audit(cfg, tmp_path / "one", backend=ProcessBackend(workers=1), **quiet)
    assert ref.computed_chunks == 3 and (tmp_path / "one" / "work" / "selection.jsonl").exists()
    with ProcessBackend(workers=2) as backend:
        with pytest.raises(KeyboardInterrupt):
            run_audit(cfg, tmp_path / "two", backend=backend, stop_after=1, **quiet)
        again = run_audit(cfg, tmp_path / "two", backend=backend, resume=True, **quiet)
    assert again.resumed_chunks >= 1 and again.resumed_chunks + again.computed_chunks == 3
    files = ["summary.json", "certificates.jsonl", "report.html", "work/chunks.jsonl", "work/selection.jsonl"]
    files += sorted(p.name for p in (tmp_path / "one").glob("*.png"))
    for name in files:
        assert (tmp_path / "two" / name).read_bytes() == (tmp_path / "one" / name).read_bytes(), name


# ------------------------------------------------------------------------------ config-time probes
def test_default_toml_is_the_schema_default() -> None:
    from trajcert import config
    from trajcert.studies.audit_config import SCHEMA

    assert config.validate(SCHEMA, config.read_toml("default", "audit")) == config.validate(
        SCHEMA, config.defaults(SCHEMA)
    )
    assert load_audit_config() == config.load(SCHEMA, "default", command="audit")


PROBES = {
    "attack.pgd_radius": "[attack]\npgd_radius = inf\n",
    "smoothing.sigmas[1]": "[smoothing]\nsigmas = [0.25, inf]\n",
    "certificate.radii[2]": "[certificate]\nradii = [0.0, 0.5, inf]\n",
    "certificate.radii[0]": "[certificate]\nradii = [nan]\n",
    "attack.d_max[0]": "[attack]\nd_max = [inf]\n",
    "'gate'": "gate = []\n",
    "gate[0].max": '[[gate]]\nmetric = "abstention_rate"\nsetting = "pos-0.25"\nradius = 0.25\nmax = nan\n',
    "gate[0].min": '[[gate]]\nmetric = "inside_rate"\nsetting = "pos-0.25"\nmin = -inf\n',
    "attack.iterations": "[attack]\niterations = 2.5\n",
    "certificate.n": "[certificate]\nn = 1e3\n",
}


@pytest.mark.parametrize("key", list(PROBES))
def test_bad_values_are_refused_at_config_time(
    key: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(PROBES[key])
    out = tmp_path / "r"
    assert main(["audit", "--config", str(path), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert key in err and "Traceback" not in err
    assert not (out / "work").exists()  # refused before any work


def _tiny_run(
    tmp_path: Path, replace: dict[str, str] | None = None, gate: str = PASSING_GATE
) -> tuple[int, dict]:
    """A 2-scene audit of TINY with some of its lines replaced; (exit code, summary.json)."""
    text = TINY.replace("max_scenes = 6", "max_scenes = 2")
    for old, new in (replace or {}).items():
        assert old in text
        text = text.replace(old, new)
    tmp_path.mkdir(parents=True, exist_ok=True)
    cfg = tmp_path / "audit.toml"
    cfg.write_text(text + gate)
    out = tmp_path / "report"
    code = main(["audit", "--config", str(cfg), "--out", str(out), "--quiet"])
    return code, json.loads((out / "summary.json").read_text())


def test_alpha_trim_with_the_default_k_runs(tmp_path: Path) -> None:
    # before: alpha-trimming's one-sample summary with k = 4 crashed in the middle of the run
    code, summary = _tiny_run(tmp_path, {"n = 120": 'method = "alpha-trim"\nn = 120'})
    assert code in (0, 1)
    assert summary["summary"]["certificate"].startswith("alpha-trim")
    lines = [json.loads(x) for x in (tmp_path / "report" / "certificates.jsonl").read_text().splitlines()]
    assert len(lines) == 2 and all(x["method"] == "alpha-trimming" for x in lines)
    assert all(x["params"]["summary"] == "mean" and x["params"]["k"] == 4 for x in lines)


def test_an_attack_that_ran_no_iteration_fails_the_gate(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    code, summary = _tiny_run(tmp_path / "normal")
    assert code == 0 and not any(g["metric"] == "attacks_ran" for g in summary["gate"])
    for name, replace in (
        ("iterations", {"iterations = 2": "iterations = 0"}),
        ("pgd", {"pgd_steps = 2": "pgd_steps = 0"}),
    ):
        capsys.readouterr()
        code, summary = _tiny_run(tmp_path / name, replace)
        assert code == 1, name
        row = [g for g in summary["gate"] if g["metric"] == "attacks_ran"]
        assert len(row) == 1 and not row[0]["passed"] and summary["summary"]["gate verdict"] == "FAIL"
        assert ("transfer:0.5" in row[0]["description"]) == (name == "iterations")
        assert ("pos-0.25/pgd" in row[0]["description"]) == (name == "pgd")
        assert "[FAIL] every attack ran at least one optimisation step" in capsys.readouterr().out


def test_gate_rows_are_typed_records_that_read_like_dicts() -> None:
    import math as _math

    from certify.jsonio import dumps
    from trajcert.studies.audit_records import AttackRecord, CheckRecord, GateRow

    row = GateRow(
        name="n",
        metric="inside_rate",
        comparison=">=",
        threshold=0.9,
        value=_math.nan,
        passed=False,
        description="d",
    )
    assert row["passed"] is False and row.threshold == 0.9 and dict(row)["metric"] == "inside_rate"
    assert list(row) == [
        "name",
        "metric",
        "comparison",
        "threshold",
        "value",
        "passed",
        "description",
        "setting",
        "unit",
    ]
    assert json.loads(dumps(row))["value"] == "nan"
    with pytest.raises(KeyError):
        row["nope"]
    check = CheckRecord.from_chunks(
        [
            {
                "rho_adv": [0.1, "inf"],
                "radius_index": [0, -1],
                "covered": [True, False],
                "inside": [True, False],
                "empirical_ade": [1.0, 2.0],
                "certified_ade": [3.0, None],
            },
            {
                "rho_adv": [0.2],
                "radius_index": [1],
                "covered": [True],
                "inside": [False],
                "empirical_ade": [1.5],
                "certified_ade": [2.5],
            },
        ]
    )
    assert check.rho_adv.tolist() == [0.1, _math.inf, 0.2] and _math.isnan(check.certified_ade[1])
    assert check.n_covered == 2 and check.violations == 1 and check.inside_rate() == 0.5
    attack = AttackRecord(kind="transfer", d_max=0.5, ade=check.empirical_ade, u=check.rho_adv, check=check)
    assert attack.key == ("transfer", 0.5) and attack.label == "transfer:0.5"
    assert (
        AttackRecord(kind="pgd", d_max=None, ade=check.empirical_ade, u=check.rho_adv, check=check).label
        == "pgd"
    )


def test_certificate_aimed_attack_is_checked_and_in_the_robust_tube(tmp_path: Path) -> None:
    # issue 12: the robust tube's coverage is measured under the certificate-aimed attack too
    # (attacks.StatisticPGD at the smallest grid radius >= attack.pgd_radius), and it is checked
    # against the certificate like every other attack; statistic_pgd_steps = 0 turns it off
    extra = "statistic_pgd_steps = 3\nstatistic_pgd_draws = 8\nstatistic_pgd_select_draws = 32\n"
    conformal = "[conformal]\ncalibration_scenes = 12\n"
    code, summary = _tiny_run(
        tmp_path / "on", {"pgd_steps = 2": "pgd_steps = 2\n" + extra}, gate=PASSING_GATE + conformal
    )
    assert code == 0
    tables = summary["tables"]
    rows = [
        r
        for r in tables["Certified versus empirical (inside-the-certificate rate)"]
        if r["attack"] == "statistic-pgd"
    ]
    assert len(rows) == 1
    rho = rows[0]["median ||delta||_w"]
    assert 0.2 < rho <= 0.25 + 1e-6  # the attack moved the input, within the certified radius 0.25
    regions = [r["region"] for r in tables["Conformal coverage of the true future, clean and under attack"]]
    assert "robust tube under statistic-pgd" in regions
    code, summary = _tiny_run(
        tmp_path / "off",
        {"pgd_steps = 2": "pgd_steps = 2\nstatistic_pgd_steps = 0"},
        gate=PASSING_GATE + conformal,
    )
    assert code == 0
    tables = summary["tables"]
    attacks = [r["attack"] for r in tables["Certified versus empirical (inside-the-certificate rate)"]]
    assert "statistic-pgd" not in attacks and "pgd" in attacks
    regions = [r["region"] for r in tables["Conformal coverage of the true future, clean and under attack"]]
    assert not any("statistic-pgd" in r for r in regions) and "robust tube under pgd" in regions


@pytest.mark.parametrize(
    ("method", "key", "option"),
    [("alpha-trim", "alpha-trimming eps_y", "eps_y"), ("bounded-mean", "bounded-mean v_max", "v_max")],
)
def test_box_defaults_come_from_the_training_split(
    tmp_path: Path, method: str, key: str, option: str
) -> None:
    # issue 11: the audit derives alpha-trimming's box and the bounded mean's speed from the training
    # split (certify.calibration.data_defaults), reports them, and uses them in every certificate;
    # values given in the config win, and so does attack.a_max
    from certify.calibration import data_defaults
    from smoothing import PositionNoise
    from trajcert.seeds import derive_seed
    from trajcert.studies.audit_setup import load_audit_data
    from trajectories.predictors import ConstantVelocity

    code, summary = _tiny_run(tmp_path / "derived", {"n = 120": f'method = "{method}"\nn = 120'})
    assert code == 0
    (label,) = [k for k in summary["summary"] if k.startswith(key)]
    assert "training split" in label
    lines = [
        json.loads(x)
        for x in (tmp_path / "derived" / "report" / "certificates.jsonl").read_text().splitlines()
    ]
    train, _ = load_audit_data(load_audit_config(tmp_path / "derived" / "audit.toml"))
    seed = derive_seed(0, "data-defaults", "pos-0.25")  # the audit's stream for the setting pos-0.25
    ref = data_defaults(train, predictor=ConstantVelocity(), noise=PositionNoise(0.25), warn=False, seed=seed)
    if option == "v_max":
        assert summary["summary"][label] == pytest.approx(ref.v_max)
        assert all(x["params"]["v_max"] == pytest.approx(ref.v_max) for x in lines)
    else:
        used = np.asarray(lines[0]["params"]["eps_y"])[:, 0]
        assert used.shape == (len(ref.eps_y),) and used[-1] > used[0] > 0  # per step, widening
        assert f"{used[0]:.3g} / {used[-1]:.3g}" == summary["summary"][label]
    a_label = "attack a_max (m/s^2, training split)"
    assert summary["summary"][a_label] == pytest.approx(ref.a_max)

    given = {
        "n = 120": f'method = "{method}"\nn = 120\n{option} = 3.5',
        "k = 4\neot": "k = 4\na_max = 2.5\neot",
    }
    code, summary = _tiny_run(tmp_path / "given", given)
    assert code in (0, 1) and not any(k.startswith(key) for k in summary["summary"])
    assert summary["summary"]["attack a_max (m/s^2, config)"] == 2.5
    lines = [
        json.loads(x) for x in (tmp_path / "given" / "report" / "certificates.jsonl").read_text().splitlines()
    ]
    assert all(np.all(np.asarray(x["params"][option]) == 3.5) for x in lines)


def test_resume_refuses_a_user_model_whose_source_changed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    # issue 23 item 13: before, the audit resumed across an edit of the user's model file ("2
    # computed, 1 resumed": two models in one report, no warning)
    monkeypatch.chdir(tmp_path)
    spec = hanging_model(tmp_path, "usermodel_audit")  # constant velocity, unless told to stop
    args = ["audit", "--config", str(_config(tmp_path, PASSING_GATE)), "--model", spec, "--out", "report"]
    assert main([*args, "--quiet"]) == 0
    chunks = (tmp_path / "report" / "work" / "chunks.jsonl").read_bytes()
    source = tmp_path / "usermodel_audit.py"
    source.write_text(source.read_text().replace("time.sleep(600)", "time.sleep(60)"))  # another model file
    capsys.readouterr()
    assert main([*args, "--quiet", "--resume"]) == 2
    err = capsys.readouterr().err
    assert "model.source.usermodel_audit" in err and "Traceback" not in err
    assert (tmp_path / "report" / "work" / "chunks.jsonl").read_bytes() == chunks


def test_the_audit_reestimates_on_10_n_and_states_the_checks_power(tmp_path: Path) -> None:
    # issue 23 items 1-2: n_check = 0 means 10 n (it meant n: a 30%-too-small box went unnoticed),
    # the check's power and the attacks beyond the radius grid are in the table and the findings
    from trajcert.studies.audit_config import default_audit_config, reestimate_draws

    cfg = default_audit_config()
    assert cfg["certificate"]["n_check"] == 0 and reestimate_draws(cfg) == 10 * cfg["certificate"]["n"]
    cfg["certificate"]["n_check"] = 700
    assert reestimate_draws(cfg) == 700
    code, summary = _tiny_run(tmp_path)
    assert code == 0
    rows = summary["tables"]["Certified versus empirical (inside-the-certificate rate)"]
    assert all(0 < r["detects past the edge (probability)"] < 0.1 for r in rows)  # 1200 draws: ~0.07
    assert all(r["detects past the edge (m)"] > 0 for r in rows if r["covered scenes"])  # NaN where none is
    beyond = sum(r["beyond the grid"] for r in rows)
    (finding,) = [f for f in summary["findings"] if f.startswith("Inside-the-certificate check")]
    assert "1200 fresh draws" in finding and "the first 120" in finding
    assert f"{beyond} of {2 * len(rows)} attacked scenes lie beyond the radius grid" in finding


def test_an_infinite_conformal_region_never_passes_the_gate(tmp_path: Path) -> None:
    # issue 20 item 3: with 4 calibration scenes the conformal quantile's index exceeds m, the region
    # is the whole plane and covers 100%; the gate said PASS. Now the metric is NaN (fails) and the
    # finding says how many calibration scenes a finite region needs (9 at alpha = 0.1).
    gate = """
[conformal]
calibration_scenes = 4
[gate_options]
replace = true
[[gate]]
name = "clean conformal coverage"
metric = "conformal_coverage_shortfall"
setting = "pos-0.25"
max = 3.0
[[gate]]
name = "robust conformal coverage"
metric = "robust_coverage_shortfall"
setting = "pos-0.25"
max = 3.0
"""
    code, summary = _tiny_run(tmp_path, gate=gate)
    assert code == 1
    rows = {g["name"]: g for g in summary["gate"]}
    assert not rows["clean conformal coverage"]["passed"] and not rows["robust conformal coverage"]["passed"]
    findings = [f for f in summary["findings"] if "needs at least 9 calibration scenes" in f]
    assert len(findings) == 2 and all("with 4 calibration scenes" in f for f in findings)
