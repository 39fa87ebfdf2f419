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
import numpy as np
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
[run]
workers = 1  # in this process (tests/test_audit.py checks the worker processes)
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
    # the ranking, on the selection scenes (neither audited nor calibrated on): fewest failed
    # thresholds there, then the smallest median certified ADE bound there
    chosen = rec["chosen_on"]
    assert chosen["setting"] == name and chosen["selection_scenes"] == 6
    ranked = sorted(
        chosen["settings"],
        key=lambda n: (len(chosen["settings"][n]["failed"]), chosen["settings"][n]["median_certified_ade_m"]),
    )
    assert ranked[0] == name
    # the gate is the recommended setting's, and it decides the exit code
    gate = summary["gate"]
    assert all("(the recommended setting)" in g["description"] and g["setting"] == name for g in gate)
    assert [g["name"] for g in gate if not g["passed"]] == rec["settings"][name]["failed"]
    assert code == (0 if all(g["passed"] for g in gate) else 1)
    assert findings[0].startswith(f"Verdict: {'PASS' if code == 0 else 'FAIL'}")
    assert f"for the recommended setting {name}" in findings[0]

    # constant velocity is the model here: never worse than itself unsmoothed, but smoothed (noise on
    # its input) it is, and the warning then names the recommended setting
    cv_first = summary["baseline"][name]["verdict"] == "worse"
    assert cv_first == findings[1].startswith("Constant velocity beats the learned model")
    if cv_first:
        assert f"for the recommended setting {name}" in findings[1] and "without smoothing" not in findings[1]
    head = findings[1 + cv_first]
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
    assert "among 2 settings" in head and "neither audited nor calibrated on" in head
    assert "somewhat optimistic" not in head  # the audited numbers carry no selection
    other = next(n for n in rec["settings"] if n != name)
    assert any(f.startswith(f"Not recommended: {other} ") for f in findings)

    tree = html5lib.HTMLParser(strict=True, namespaceHTMLElements=True).parse(
        (out / "report.html").read_text()
    )
    items = ["".join(li.itertext()) for li in tree.find(f".//{NS}section[@id='findings']").iter(f"{NS}li")]
    assert items[: 2 + cv_first] == findings[: 2 + cv_first]  # verdict, [CV warning], the headline


def test_the_terminal_leads_with_the_verdict_and_units(run: tuple[int, Path, str]) -> None:
    _, out, printed = run
    summary = json.loads((out / "summary.json").read_text())
    lines = printed.splitlines()
    i = summary["findings"].index(summary["headline"])
    assert lines[: i + 1] == summary["findings"][: i + 1] and i in (1, 2)  # [the CV warning] between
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
    _, out, printed = run
    summary = json.loads((out / "summary.json").read_text())
    assert summary["gate"] and default_audit_config()["gate_options"]["min_scenes"] == 20
    rows = {
        x.strip().split(": measured ")[0][7:]: x for x in printed.splitlines() if x.strip().startswith("[")
    }
    for g in summary["gate"]:
        if g["metric"] in SE_METRICS:
            assert not g["passed"] and "4 scenes: a PASS needs at least 20" in g["description"], g
            if g["value"] <= g["threshold"]:  # met, failed for the scene count: the row says so
                assert rows[g["name"]].endswith("(met, but too few scenes for a PASS): FAIL"), rows[g["name"]]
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
    # the recommended setting smooths the same model: worse than constant velocity too, and said
    name = summary["recommendation"]["setting"]
    mine = summary["baseline"][name]
    assert mine["verdict"] == "worse"
    assert f"{num(mine['clean_ade_m'])} m for the recommended setting {name}" in findings[1]
    assert f"over {mine['n_scenes']} independent scenes" in findings[1]
    assert code in (0, 1)


def test_the_warning_fires_for_a_recommended_setting_worse_than_constant_velocity() -> None:
    # vehicles (BOARD 19:31): no warning appeared when the recommended setting, not the base model,
    # was worse than constant velocity; and the s.e. did not say how many independent units it rests on
    from trajcert.report.headline import baseline_warning, headline_finding

    text = baseline_warning(
        model_ade=0.12,
        cv_ade=0.14,
        diff=-0.02,
        se=0.03,
        n=24,
        groups=7,
        base_worse=False,
        recommended=("pos-0.25+projection2", 0.2, 0.06, 0.02, 24, 7),
    )
    assert text.startswith(
        "Constant velocity beats the learned model on the audited data: its clean ADE is 0.14 m"
    )
    assert "0.2 m for the recommended setting pos-0.25+projection2" in text
    assert "s.e. 0.02 m over 7 tracks (the independent units) of 24 scenes" in text
    assert "without smoothing" not in text and "the recommended setting is not worth deploying" in text
    both = baseline_warning(
        model_ade=0.2, cv_ade=0.14, diff=0.06, se=0.01, n=24, recommended=("s", 0.3, 0.16, 0.02, 24, 24)
    )
    assert "0.2 m for the model without smoothing" in both and "over 24 independent scenes" in both
    assert "0.3 m for the recommended setting s" in both and "the learned model is not worth" in both
    head = headline_finding(
        setting="s", description="d", guarantee=None, radius=0.5, radius_m=0.125, bound=0.3, share=0.5,
        n_scenes=24, alpha=0.05, d_max=1.0, diff=0.0, se=0.1, n_paired=24, cv_model=0.2,
        cv_baseline=0.14, cv_diff=0.06, cv_se=0.0377, passes=True, failed=[], n_thresholds=7,
        others=[], cv_n=24, cv_groups=7,
    )  # fmt: skip
    assert "s.e. 0.0377 m over 7 tracks (the independent units) of 24 scenes)" in head


# ----------------------------------------------------------------------------- the default attack
def test_the_nested_choice_uses_the_reported_evaluation_and_the_clean_input() -> None:
    # issue 19: the reported attacked ADE (the audited predictor's evaluation at the prediction seed)
    # dipped ~1% from d_max = 0.25 to 0.5 m because the nested choice used the attack's own
    # evaluation. Chosen by the reported one (common random numbers: a scene's draws do not depend on
    # its past), with the clean input as the budget-0 candidate, it is a maximum over nested sets.
    from attacks import ControlActionAttack
    from smoothing import noise_from_name
    from trajcert.studies.audit_chunk import _evaluation, _predict, nested_best, smoothed_predictor
    from trajectories.datasets import default_data
    from trajectories.predictors import ConstantVelocity

    _, test = default_data("synthetic", n_synthetic=80)
    scenes = test[:6]
    smoothed = smoothed_predictor(ConstantVelocity(), noise_from_name("pos", 0.25), 4)
    runs = {
        d: ControlActionAttack(ConstantVelocity(), d, iterations=2, k=1, seed=i).run(scenes)
        for i, d in enumerate((0.25, 0.5, 1.0))
    }
    measure = _evaluation(smoothed, 2, 11)
    kept = nested_best(runs, measure, scenes)
    clean, _ = _predict(smoothed, scenes, 2, 11)
    reported = [_predict(smoothed, kept[d].scenes, 2, 11)[0] for d in (0.25, 0.5, 1.0)]
    raw = [measure(runs[d]) for d in (0.25, 0.5, 1.0)]
    for j, d in enumerate((0.25, 0.5, 1.0)):
        best = np.maximum.reduce([clean, *raw[: j + 1]])  # the max over every budget <= d and d = 0
        np.testing.assert_allclose(reported[j], best, rtol=0, atol=1e-12)
        assert bool((kept[d].max_displacement <= d + 1e-6).all())
    assert np.all(np.diff(np.stack([clean, *reported]), axis=0) >= 0)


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


@pytest.mark.slow
def test_the_default_attack_does_not_weaken_as_d_max_grows(tmp_path: Path) -> None:
    # issue 19: at 30 iterations the unsmoothed CVAE's attacked ADE was lower at d_max = 0.5 m than at
    # 0.25 m (0.61 against 0.67 m), and after nesting by the attack's own evaluation plain smoothing
    # still dipped ~1%. The default audit's attacks (its [attack] section, its settings, its CVAEs
    # trained on the fly), on 12 scenes with the certificate side kept small: the reported attacked
    # ADE is non-decreasing in d_max from the clean ADE on, for every setting and both attacks, per
    # scene (the chunk records) and so in the table's means
    cfg = tmp_path / "audit.toml"
    cfg.write_text(
        textwrap.dedent(
            f"""\
            [data]
            max_scenes = 12
            [model]
            cache_dir = "{tmp_path / "cache"}"
            [certificate]
            n = 100
            [attack]
            statistic_pgd_steps = 0
            [threat]
            enabled = false
            [gate_options]
            min_scenes = 0
            selection_scenes = 0
            """
        )
    )
    out = tmp_path / "report"
    assert main(["audit", "--config", str(cfg), "--out", str(out), "--quiet"]) in (0, 1)
    summary = json.loads((out / "summary.json").read_text())
    rows = summary["tables"]["ADE (mean over samples) versus d_max"]
    settings = {r["setting"] for r in rows}
    assert settings == {"none", "pos-0.25", "pos-0.25+projection2"}
    for name in settings:
        mine = sorted((r for r in rows if r["setting"] == name), key=lambda r: r["d_max"])
        assert [r["d_max"] for r in mine] == [0.0, 0.25, 0.5, 1.0]
        for key in ("transfer ADE", "adaptive ADE"):
            values = [r[key] for r in mine]
            assert all(b >= a for a, b in zip(values, values[1:], strict=False)), (name, key, values)
    for line in (out / "work" / "chunks.jsonl").read_text().splitlines()[1:]:
        chunk = json.loads(line)
        if "settings" not in chunk:
            continue
        base = [np.array(chunk["base"]["clean_ade"], dtype=float)]
        base += [np.array(chunk["base"]["transfer"][d]["ade"], dtype=float) for d in ("0.25", "0.5", "1.0")]
        assert np.all(np.diff(np.stack(base), axis=0) >= 0), chunk["chunk"]
        for name, rec in chunk["settings"].items():
            for kind in ("transfer", "adaptive"):
                per = [np.array(rec["clean"]["ade"], dtype=float)]
                per += [
                    np.array(rec["attacks"][f"{kind}:{d:g}"]["ade"], dtype=float) for d in (0.25, 0.5, 1.0)
                ]
                assert np.all(np.diff(np.stack(per), axis=0) >= 0), (chunk["chunk"], name, kind)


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
