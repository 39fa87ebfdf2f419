"""The audit report a safety engineer can act on (issue 12, item 4): verdict and findings first, the
findings match the tables, the default gate adds to / is replaced by the user's, the loaded model's
own configuration at the end, stale figures of the run removed (only manifest files). The report as a
real browser shows it: tests/test_report_browser.py."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import html5lib
import numpy as np
import pytest

from trajcert.cli import main
from trajcert.report.findings import num
from trajcert.studies.audit_config import gate_entries, load_audit_config

NS = "{http://www.w3.org/1999/xhtml}"

TINY = """
[data]
n_synthetic = 160
max_scenes = 4
[model]
name = "cv"
[smoothing]
noises = ["pos"]
sigmas = [0.25]
denoisers = ["none"]
n_eval = 4
[attack]
d_max = [1.0]
iterations = 2
k = 2
eot_draws = 2
pgd_radius = 0.25
pgd_steps = 2
[certificate]
n = 100
radii = [0.0, 0.25, 0.5]
k = 2
[conformal]
calibration_scenes = 12
[report]
chunk_scenes = 2
worst_scenes = 1
[run]
workers = 1  # in this process (tests/test_audit.py checks the worker processes)
"""

USER_GATE = """
[[gate]]
name = "abstention at rho 0.25"
metric = "abstention_rate"
setting = "pos-0.25"
radius = 0.25
max = 0.5
"""


def _audit(
    tmp_path: Path, extra: str = "", args: tuple[str, ...] = (), name: str = "report"
) -> tuple[int, Path]:
    cfg = tmp_path / f"{name}.toml"
    cfg.write_text(TINY + extra)
    out = tmp_path / name
    code = main(["audit", "--config", str(cfg), "--out", str(out), "--quiet", *args])
    return code, out


@pytest.fixture(scope="module")
def default_gate_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, Path]:
    """A tiny audit under the default gate plus one user entry (the default gate is kept)."""
    return _audit(tmp_path_factory.mktemp("audit"), USER_GATE)


def test_user_gate_entries_add_to_the_default_gate_or_replace_it(tmp_path: Path) -> None:
    defaults = gate_entries(load_audit_config())
    assert len(defaults) >= 6
    metrics = {g["metric"] for g in defaults}
    assert {
        "certified_ade_ratio",
        "worst_attack_excess",
        "robust_coverage_shortfall",
        "collision_free_rate",
        "conformal_coverage_shortfall",
    } <= metrics
    path = tmp_path / "g.toml"
    path.write_text(USER_GATE)
    added = gate_entries(load_audit_config(path))
    assert added[:-1] == defaults and added[-1]["name"] == "abstention at rho 0.25"
    path.write_text("[gate_options]\nreplace = true\n" + USER_GATE)
    assert [g["name"] for g in gate_entries(load_audit_config(path))] == ["abstention at rho 0.25"]
    path.write_text("[gate_options]\nreplace = true\n")
    with pytest.raises(ValueError, match="'gate'"):
        load_audit_config(path)
    # the example gate file in the repository is a valid user config
    example = Path(__file__).resolve().parents[1] / "examples" / "gate.toml"
    cfg = load_audit_config(example)
    assert cfg["gate_options"]["replace"] is True and len(gate_entries(cfg)) >= 3


def test_default_gate_run_reports_findings_first(default_gate_run: tuple[int, Path]) -> None:
    code, out = default_gate_run
    summary = json.loads((out / "summary.json").read_text())
    gate = summary["gate"]
    assert code == (0 if all(g["passed"] for g in gate) else 1)
    assert [g["name"] for g in gate][:-1] == [g["name"] for g in gate_entries(load_audit_config())]
    assert gate[-1]["name"] == "abstention at rho 0.25"
    findings = summary["findings"]
    assert isinstance(findings, list) and all(isinstance(f, str) and f for f in findings)
    verdict = "PASS" if code == 0 else "FAIL"
    assert findings[0].startswith(f"Verdict: {verdict}")
    failed = [g["name"] for g in gate if not g["passed"]]
    assert all(name in findings[0] for name in failed)
    for start in (
        "Certified (pos-0.25",
        "Tightness (pos-0.25",
        "Smoothing against no smoothing (pos-0.25",
        "Certified collision checks (pos-0.25",
        "Conformal region for the real road user (pos-0.25",
        "Robust conformal tube (pos-0.25",
        "Variance proxy (pos-0.25",
    ):
        assert any(f.startswith(start) for f in findings), start

    tree = html5lib.HTMLParser(strict=True, namespaceHTMLElements=True).parse(
        (out / "report.html").read_text()
    )
    sections = [s.get("id") for s in tree.iter(f"{NS}section")]
    assert sections.index("findings") == 0 and sections.index("configuration") == len(sections) - 2
    items = ["".join(li.itertext()) for li in tree.find(f".//{NS}section[@id='findings']").iter(f"{NS}li")]
    assert items == findings
    rows = tree.find(f".//{NS}section[@id='gate']").findall(f".//{NS}tbody/{NS}tr")
    texts = ["".join(row[1].itertext()) for row in rows]
    assert all(re.fullmatch(r"measured .+, (allowed <=|required >=) .+: (PASS|FAIL)", t) for t in texts), (
        texts
    )
    glossary = [dt.text for dt in tree.find(f".//{NS}section[@id='glossary']").iter(f"{NS}dt")]
    assert glossary[0] == "pos-0.25" and "rho" in glossary and "tightness ratio" in glossary
    # figures for every setting and worst scenes with their tube
    assert (out / "certified_ade_pos-0.25.png").exists() and list(out.glob("scene_pos-0.25_*.png"))


def test_findings_state_the_numbers_of_the_tables(default_gate_run: tuple[int, Path]) -> None:
    _, out = default_gate_run
    summary = json.loads((out / "summary.json").read_text())
    tables, findings = summary["tables"], summary["findings"]

    def sentence(start: str) -> str:
        return next(f for f in findings if f.startswith(start))

    row = next(
        r
        for r in tables["Smoothing against no smoothing under the worst attack (paired over scenes)"]
        if r["setting"] == "pos-0.25" and r["d_max (m)"] == 1.0
    )
    s = sentence("Smoothing against no smoothing (pos-0.25")
    for key in ("mean worst ADE smoothed (m)", "mean ADE no smoothing (m)", "s.e. (m)"):
        assert f"{num(row[key])} m" in s, key
    assert f"smoothing is {row['smoothing is']}" in s
    gate = {g["metric"]: g for g in summary["gate"]}
    excess = gate["worst_attack_excess"]
    assert excess["value"] == pytest.approx(row["paired difference (m)"] - 2 * row["s.e. (m)"])
    assert excess["passed"] == (row["paired difference (m)"] - 2 * row["s.e. (m)"] <= 0)

    cert_row = next(
        r for r in tables["Certified ADE bound over the radius grid"] if r["setting"] == "pos-0.25"
    )
    assert f"{num(cert_row['rho=0.25: median bound (m)'])} m" in sentence("Certified (pos-0.25")
    assert "||delta||_w <= 0.25" in sentence("Certified (pos-0.25") and "0.0625 m" in sentence(
        "Certified (pos-0.25"
    )

    tube = next(
        r
        for r in tables["Certified tubes and collision checks against the ego's recorded future"]
        if r["setting"] == "pos-0.25" and r["rho"] == 0.25
    )
    coll = sentence("Certified collision checks (pos-0.25")
    assert f"{100 * tube['certified collision-free']:.1f}".rstrip("0").rstrip(".") + "%" in coll
    assert gate["collision_free_rate"]["value"] == pytest.approx(tube["certified collision-free"])

    conf = [
        r
        for r in tables["Conformal coverage of the true future, clean and under attack"]
        if r["setting"] == "pos-0.25"
    ]
    clean = conf[0]
    assert f"{100 * clean['coverage']:.1f}".rstrip("0").rstrip(".") + "%" in sentence("Conformal region")
    shortfall = (clean["stated level"] - clean["coverage"]) / clean["s.e."]
    assert gate["conformal_coverage_shortfall"]["value"] == pytest.approx(shortfall)
    robust = [r for r in conf[1:] if r["scenes"] > 0]
    if robust:
        worst = max((r["stated level"] - r["coverage"]) / r["s.e."] for r in robust)
        assert gate["robust_coverage_shortfall"]["value"] == pytest.approx(worst)
    proxy = tables[next(t for t in tables if t.startswith("Variance proxy from 100"))][0]
    p = sentence("Variance proxy (pos-0.25")
    assert proxy["draws"] == 100 and f"AUROC {num(proxy['AUROC'])}" in p and proxy["reading"] in p
    # the verdict is the permutation test's (issue 23 item 4): "too few scenes" below 6 paired scenes
    assert f"permutation p = {num(proxy['permutation p'])}" in p
    if proxy["permutation p"] <= 0.05:
        assert proxy["reading"] in ("better than chance", "worse than chance")
    else:
        assert proxy["reading"] in ("no better than chance", "too few scenes")


def test_smoothing_worse_than_none_fails_the_default_gate() -> None:
    """A constructed audit where the smoothed model is worse than no smoothing under the worst attack:
    the finding says so and the default gate fails on it."""
    from test_audit_guarantees import audit_data

    from trajcert.studies.audit_findings import comparison_sentence
    from trajcert.studies.audit_gate import evaluate_gate
    from trajcert.studies.audit_guarantees import worst_attack_comparison

    rng = np.random.default_rng(3)
    none = rng.uniform(0.1, 0.2, 24)  # the case: 0.12 m without smoothing, 0.72 m and more with it
    data = audit_data(none, none + rng.normal(0.6, 0.05, 24), none + rng.normal(0.8, 0.05, 24))
    cfg = load_audit_config(
        overrides={
            "attack": {"d_max": [1.0]},
            "certificate": {"radii": [0.0, 0.5]},
            "smoothing": {"noises": ["pos"], "sigmas": [0.25], "denoisers": ["none"]},
        }
    )
    rows = {g.metric: g for g in evaluate_gate(data, cfg)}
    row = rows["worst_attack_excess"]
    c = worst_attack_comparison(data, "pos-0.25", 1.0)
    assert c.diff > 0.5 and row.value == pytest.approx(c.diff - 2 * c.se) and not row.passed
    assert row.comparison == "<=" and row.threshold == 0.0
    assert "smoothing is worse than no smoothing" in comparison_sentence(c)
    # without derived results the conformal and collision metrics are not measurable: never a pass
    assert all(
        not rows[m].passed and math.isnan(rows[m].value)
        for m in ("collision_free_rate", "conformal_coverage_shortfall", "robust_coverage_shortfall")
    )
    # the same scenes with smoothing better than none pass that threshold
    better = audit_data(none + 0.5, none + 0.1, none + 0.2)
    assert {g.metric: g for g in evaluate_gate(better, cfg)}["worst_attack_excess"].passed


def test_loaded_model_config_is_shown_and_stale_figures_removed(tmp_path: Path) -> None:
    from trajcert.store import RunDir, read_run
    from trajectories.predictors import ConstantVelocity
    from trajectories.training import save_checkpoint

    ckpt = save_checkpoint(ConstantVelocity(spread=0.37), tmp_path / "ckpt")
    code, out = _audit(tmp_path, "[gate_options]\nreplace = true\n" + USER_GATE, ("--model", str(ckpt)))
    assert code in (0, 1)
    tree = html5lib.HTMLParser(strict=True, namespaceHTMLElements=True).parse(
        (out / "report.html").read_text()
    )
    pres = [pre.text for pre in tree.find(f".//{NS}section[@id='configuration']").iter(f"{NS}pre")]
    assert (
        "[model]" not in pres[0] and "[certificate]" in pres[0]
    )  # the unused training defaults are not shown
    assert json.loads(pres[1])["config"]["spread"] == 0.37  # the loaded model's own configuration

    # an earlier report of this run wrote a figure this one does not; a user put a file of their own
    header, _, _ = read_run(out / "manifest.jsonl", repair=False)
    assert header is not None
    fp = header["fingerprint"]
    with RunDir(out, fp, kind="audit", resume=True) as run:
        run.write_bytes("scene_pos-0.25_999999.png", (out / "ade_vs_dmax.png").read_bytes())
    (out / "my_notes.png").write_bytes(b"not the tool's")
    (out / "notes.txt").write_text("mine")
    assert (
        main(
            [
                "audit",
                "--config",
                str(tmp_path / "report.toml"),
                "--out",
                str(out),
                "--quiet",
                "--resume",
                "--model",
                str(ckpt),
            ]
        )
        == code
    )
    assert not (out / "scene_pos-0.25_999999.png").exists()
    assert (out / "my_notes.png").read_bytes() == b"not the tool's" and (
        out / "notes.txt"
    ).read_text() == "mine"
    assert (out / "ade_vs_dmax.png").exists()
