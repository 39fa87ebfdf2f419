"""The audit leads with what a user acts on (issue 19 part 2, issue 23 items 6 and 9): the verdict,
then one headline naming the recommended setting and why (read back from the report), the gate of
the recommended setting deciding the exit code, the terminal verdict-first with units on every
value, and gates that get easier with fewer scenes saying so (and not passing)."""

from __future__ import annotations

import json
import math
import re
import textwrap
from pathlib import Path

import html5lib
import pytest

from trajcert.cli import main
from trajcert.report.findings import num
from trajcert.report.headline import RECOMMEND_PREFIX
from trajcert.studies.audit_config import SE_METRICS, default_audit_config, gate_entries

NS = "{http://www.w3.org/1999/xhtml}"

#: two smoothing settings (plain and denoised) of constant velocity, a tiny run under the default gate
TINY = """
[data]
n_synthetic = 160
max_scenes = 4
[model]
name = "cv"
[smoothing]
noises = ["pos"]
sigmas = [0.25]
denoisers = ["none", "projection:2"]
n_eval = 4
[attack]
d_max = [0.5, 1.0]
iterations = 2
k = 2
eot_draws = 2
pgd_radius = 0.25
pgd_steps = 2
statistic_pgd_steps = 1
statistic_pgd_draws = 4
statistic_pgd_select_draws = 8
[certificate]
n = 100
radii = [0.0, 0.25, 0.5]
k = 2
[conformal]
calibration_scenes = 12
[report]
chunk_scenes = 2
worst_scenes = 1
"""


def _audit(folder: Path, extra: str = "", model: str | None = None) -> tuple[int, Path]:
    cfg = folder / "audit.toml"
    cfg.write_text(TINY + extra)
    out = folder / "report"
    args = ["audit", "--config", str(cfg), "--out", str(out), "--quiet"]
    return main([*args, *(["--model", model] if model else [])]), out


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, Path, str]:
    folder = tmp_path_factory.mktemp("headline")
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code, out = _audit(folder)
    return code, out, buf.getvalue()


def test_the_default_gate_names_the_recommended_setting() -> None:
    cfg = default_audit_config()
    assert {g["setting"] for g in gate_entries(cfg)} == {"recommended"}
    # the default audit audits what a user would choose: plain smoothing, the denoised setting of
    # docs/results.md (its model trained through the denoiser) and no smoothing (always compared)
    assert cfg["smoothing"]["denoisers"] == ["none", "projection:2"]
    assert cfg["model"]["train_through"] > 0


def test_verdict_then_headline_read_back_from_the_report(run: tuple[int, Path, str]) -> None:
    code, out, _ = run
    summary = json.loads((out / "summary.json").read_text())
    findings, rec = summary["findings"], summary["recommendation"]
    name = rec["setting"]
    assert name in ("pos-0.25", "pos-0.25+projection2")
    # the ranking: fewest failed thresholds, then the smallest median certified ADE bound
    ranked = sorted(
        rec["settings"],
        key=lambda n: (len(rec["settings"][n]["failed"]), rec["settings"][n]["median_certified_ade_m"]),
    )
    assert ranked[0] == name
    # the gate is the recommended setting's, and it decides the exit code
    gate = summary["gate"]
    assert all("(the recommended setting)" in g["description"] and g["setting"] == name for g in gate)
    assert [g["name"] for g in gate if not g["passed"]] == rec["settings"][name]["failed"]
    assert code == (0 if all(g["passed"] for g in gate) else 1)
    assert findings[0].startswith(f"Verdict: {'PASS' if code == 0 else 'FAIL'}")
    assert f"for the recommended setting {name}" in findings[0]

    head = findings[1]  # constant velocity is the model here: never worse than itself
    assert head == summary["headline"] and head.startswith(f"{RECOMMEND_PREFIX}{name} (")
    # the guarantee clause is the threat-set statement of the recommended setting where it certifies
    # a set; else the whitened ball's bound, and the statement (why no set is) follows
    statement = summary["threat"][name]["threat_statement"]
    d_max = summary["threat"][name]["threat_d_max"]  # "nan" (JSON) where no set is certified
    if isinstance(d_max, float) and math.isfinite(d_max):
        assert statement.startswith("For every realistic perturbation")
        assert statement.rstrip(".")[:1].lower() + statement.rstrip(".")[1:] in head
    else:
        assert "for every perturbation with ||delta||_w <= 0.25" in head and statement in findings[2:]
    # ... then smoothing against none under the worst attack, with the table's numbers
    row = next(
        r
        for r in summary["tables"][
            "Smoothing against no smoothing under the worst attack (paired over scenes)"
        ]
        if r["setting"] == name and r["d_max (m)"] == 1.0
    )
    assert (
        f"under the worst attack at d_max = 1 m it is {'' if row['smoothing is'] == 'worse' else 'not '}"
        in (head.replace("it is better", "it is not"))
    )
    assert f"s.e. {num(row['s.e. (m)'])} m" in head
    # ... constant velocity's clean ADE, the gate, and the selection over the settings
    base = summary["baseline"][name]
    assert f"against {num(base['cv_clean_ade_m'])} m" in head
    assert ("meets all" in head) == rec["passes"]
    assert "among 2 settings" in head and "somewhat optimistic" in head
    other = next(n for n in rec["settings"] if n != name)
    assert any(f.startswith(f"Not recommended: {other} ") for f in findings)

    tree = html5lib.HTMLParser(strict=True, namespaceHTMLElements=True).parse(
        (out / "report.html").read_text()
    )
    items = ["".join(li.itertext()) for li in tree.find(f".//{NS}section[@id='findings']").iter(f"{NS}li")]
    assert items[:2] == findings[:2]  # the report reads: verdict, then the headline


def test_the_terminal_leads_with_the_verdict_and_units(run: tuple[int, Path, str]) -> None:
    _, out, printed = run
    summary = json.loads((out / "summary.json").read_text())
    lines = printed.splitlines()
    assert lines[0] == summary["findings"][0] and lines[1] == summary["headline"]
    rows = [x.strip() for x in lines if x.strip().startswith(("[PASS]", "[FAIL]"))]
    assert len(rows) == len(summary["gate"])
    units = {
        "conformal_coverage_shortfall": r"measured (\S+ s\.e\.|nan), allowed <= 3 s\.e\.",
        "robust_coverage_shortfall": r"measured (\S+ s\.e\.|nan), allowed <= 3 s\.e\.",
        "worst_attack_excess": r"measured (-?\S+ m|nan), allowed <= 0 m",
        "abstention_rate": r"measured (\S+%|nan), allowed <= 10%",
        "collision_free_rate": r"measured (\S+%|nan), required >= 80%",
        "inside_rate": r"measured (\S+%|nan), required >= 90%",
        "certified_ade_ratio": r"measured (\S+x clean ADE|nan), allowed <= 2x clean ADE",
    }
    for row, g in zip(rows, summary["gate"], strict=True):
        assert row.startswith(f"[{'PASS' if g['passed'] else 'FAIL'}] {g['name']}: ")
        assert re.search(units[g["metric"]], row), row
    # the gate names say what their numbers are
    names = {g["metric"]: g["name"] for g in summary["gate"]}
    assert "shortfall" in names["conformal_coverage_shortfall"]
    assert "minus 2 s.e." in names["worst_attack_excess"]


def test_gates_resting_on_a_standard_error_need_enough_scenes(run: tuple[int, Path, str]) -> None:
    # issue 23 item 6: "smoothing not worse than no smoothing" passed an 8-scene audit only because
    # its uncertainty was large. With fewer than gate_options.min_scenes scenes such a threshold
    # never passes, and the gate row and the finding say why.
    _, out, _ = run
    summary = json.loads((out / "summary.json").read_text())
    assert summary["gate"] and default_audit_config()["gate_options"]["min_scenes"] == 20
    for g in summary["gate"]:
        if g["metric"] in SE_METRICS:
            assert not g["passed"] and "4 scenes: a PASS needs at least 20" in g["description"], g
    name = summary["recommendation"]["setting"]
    sentence = next(f for f in summary["findings"] if f.startswith(f"Smoothing against no smoothing ({name}"))
    if "not distinguishable" in sentence or "within 2 standard errors" in sentence:
        assert "with only 4 scenes (fewer than 20)" in sentence and "may still be up to" in sentence


def test_min_scenes_zero_lets_the_thresholds_pass_on_their_numbers(tmp_path: Path) -> None:
    code, out = _audit(tmp_path, "[gate_options]\nmin_scenes = 0\n")
    summary = json.loads((out / "summary.json").read_text())
    for g in summary["gate"]:
        if g["metric"] in SE_METRICS and math.isfinite(g["value"]):
            assert g["passed"] == (g["value"] <= g["threshold"]), g
            assert "a PASS needs at least" not in g["description"]
    assert code == (0 if all(g["passed"] for g in summary["gate"]) else 1)


def test_a_model_worse_than_constant_velocity_is_said_first(tmp_path: Path) -> None:
    # the learned model is worse than constant velocity on the audited data: that leads the findings
    (tmp_path / "standstill_model.py").write_text(
        textwrap.dedent(
            """\
            import torch

            def make():
                def predict(past):  # 3 m to the side of the target's last observed point, standing
                    return (past[:, -1:, :] + torch.tensor([0.0, 3.0])).expand(-1, 12, -1).clone()
                return predict, 12
            """
        )
    )
    import sys

    sys.path.insert(0, str(tmp_path))
    try:
        replace = (
            "[gate_options]\nreplace = true\n[[gate]]\nname = 'abstention'\nmetric = 'abstention_rate'\n"
        )
        replace += "setting = 'pos-0.25'\nradius = 0.25\nmax = 1.0\n"
        code, out = _audit(tmp_path, replace, model="standstill_model:make")
    finally:
        sys.path.remove(str(tmp_path))
    summary = json.loads((out / "summary.json").read_text())
    findings = summary["findings"]
    assert findings[0].startswith("Verdict:")
    assert findings[1].startswith("Constant velocity beats the learned model on the audited data")
    base = summary["baseline"]["base"]
    assert base["verdict"] == "worse" and f"{num(base['cv_clean_ade_m'])} m" in findings[1]
    assert findings[2].startswith(RECOMMEND_PREFIX)
    assert code in (0, 1)


# ----------------------------------------------------------------------------- the default attack
def test_a_larger_budget_keeps_the_stronger_perturbation_of_a_smaller_one() -> None:
    import dataclasses

    import torch

    from attacks import ControlActionAttack
    from trajcert.studies.audit_chunk import nested_best
    from trajectories.datasets import default_data
    from trajectories.predictors import ConstantVelocity

    _, test = default_data("synthetic", n_synthetic=80)
    scenes = test[:4]
    runs = {d: ControlActionAttack(ConstantVelocity(), d, iterations=2, k=1).run(scenes) for d in (0.25, 0.5)}
    weak = runs[0.5].ade.clone()
    weak[0] = runs[0.25].ade[0] - 1.0  # the larger budget's optimisation "ended worse" on scene 0
    runs[0.5] = dataclasses.replace(runs[0.5], ade=weak)
    kept = nested_best(runs)
    assert kept[0.25] is runs[0.25]
    past = kept[0.5].scenes.target_past
    take = runs[0.25].ade > weak  # where the smaller budget's perturbation is the stronger one
    assert bool(take[0])
    for b in range(scenes.B):
        source = runs[0.25] if take[b] else runs[0.5]  # the smaller budget's is within 0.5 m too
        assert torch.equal(past[b], source.scenes.target_past[b])
        assert float(kept[0.5].ade[b]) == float(source.ade[b])
    assert bool((kept[0.5].ade >= kept[0.25].ade).all())
    assert bool((kept[0.5].max_displacement <= 0.5 + 1e-6).all())


def test_the_report_names_its_version_and_links_every_figure(run: tuple[int, Path, str]) -> None:
    # issue 23 item 10: the footer read "Generated by trajcert on not recorded"; a ~32,000 px page
    # had no navigation by setting
    import importlib.metadata

    _, out, _ = run
    tree = html5lib.HTMLParser(strict=True, namespaceHTMLElements=True).parse(
        (out / "report.html").read_text()
    )
    footer = "".join(tree.find(f".//{NS}footer").itertext())
    version = importlib.metadata.version("trajcert")
    assert footer.startswith(f"Generated by trajcert {version} (date not recorded, so that two runs")
    assert "on not recorded" not in footer
    section = tree.find(f".//{NS}section[@id='figures']")
    links = [a.get("href") for a in section.find(f"{NS}nav").iter(f"{NS}a")]
    ids = {f.get("id") for f in section.iter(f"{NS}figure")}
    assert links and {h[1:] for h in links} == ids
    for name in ("pos-0.25", "pos-0.25+projection2"):  # every setting's figures are reachable
        slug = re.sub(r"[^A-Za-z0-9_-]+", "-", f"certified_ade_{name}")
        assert f"#figure-{slug}" in links, name
