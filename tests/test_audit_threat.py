"""The audit's threat sets: the threat-set statement leads the findings and is in summary.json and the
report; found attacks are checked against the sets (inside the set? inside the box?)."""

from __future__ import annotations

import html
import json
from pathlib import Path

import pytest
from test_audit import PASSING_GATE, TINY

from certify import read_jsonl
from trajcert.cli import main

THREAT = """
[threat]
d_max = [0.02, 0.5]
"""


def test_the_statement_leads_and_reads_back_from_the_report(tmp_path: Path) -> None:
    cfg = tmp_path / "audit.toml"
    cfg.write_text(TINY + PASSING_GATE + THREAT)
    out = tmp_path / "report"
    assert main(["audit", "--config", str(cfg), "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    entry = summary["threat"]["pos-0.25"]
    statement = entry["threat_statement"]
    assert statement.startswith("For every realistic perturbation with d_max <= 0.02 m (every perturbation")
    assert (
        "on 50% of the scenes" in statement
        and "alpha = 0.05" in statement
        and "setting pos-0.25" in statement
    )
    assert entry["threat_d_max"] == 0.02 and [t["threat"]["d_max"] for t in entry["threats"]] == [0.02, 0.5]
    # right after the verdict (and the constant-velocity warning, where the smoothed model is worse
    # than constant velocity), as the headline's guarantee (the recommended setting's statement)
    findings = summary["findings"]
    head = findings[2] if findings[1].startswith("Constant velocity beats") else findings[1]
    assert head.startswith("Recommended: deploy pos-0.25 (") and summary["headline"] == head
    assert f": {statement[0].lower()}{statement[1:].rstrip('.')}; under the worst attack" in head
    report = (out / "report.html").read_text()
    assert html.escape(head, quote=False) in report or head in report
    # the control-action attack at 0.5 m against the 0.5 m set: each scene in the set or said why not
    attacks = {a["attack"]: a for a in entry["attacks"]}
    assert set(attacks) == {"transfer d_max=0.5", "adaptive d_max=0.5"}
    for a in attacks.values():
        assert a["in_threat_set"] + sum(a["outside"].values()) == a["scenes"] == 6
        assert a["outside_the_box"] <= a["checked"] <= a["in_threat_set"]
    rows = summary["tables"]["Threat sets: the certified ADE bound for every perturbation in the set"]
    assert [r["d_max (m)"] for r in rows] == [0.02, 0.5]


def test_threat_sets_can_be_turned_off(tmp_path: Path) -> None:
    cfg = tmp_path / "audit.toml"
    cfg.write_text(
        TINY.replace("max_scenes = 6", "max_scenes = 2") + PASSING_GATE + "[threat]\nenabled = false\n"
    )
    out = tmp_path / "report"
    assert main(["audit", "--config", str(cfg), "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert "threat" not in summary
    assert "threat_sets" not in read_jsonl(out / "certificates.jsonl").params


@pytest.mark.parametrize("bad", ["[threat]\nd_max = [0.5, 0.25]\n", "[threat]\nfixed = -1\n"])
def test_bad_threat_config(tmp_path: Path, bad: str, capsys: pytest.CaptureFixture) -> None:
    cfg = tmp_path / "audit.toml"
    cfg.write_text(TINY + bad)
    assert main(["audit", "--config", str(cfg), "--out", str(tmp_path / "r"), "--quiet"]) == 2
    assert "threat." in capsys.readouterr().err
