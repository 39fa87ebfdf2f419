"""The audit's planner section end to end, in the planner environment: a tiny audit whose report,
findings and summary.json carry the closed-loop numbers in words first."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytestmark = pytest.mark.planner
pytest.importorskip("commonroad_rp", reason="needs the planner extra (pip install -e '.[planner]')")

from test_cli_runs import AUDIT as TINY_AUDIT  # noqa: E402  (a two-scene audit: seconds)

from trajcert.cli import main  # noqa: E402

PLANNER = """
[planner]
enabled = true
max_scenes = 1
n = 100
"""


def _audit(tmp_path: Path, extra: str, resume: bool = False) -> dict:
    cfg = tmp_path / "audit.toml"
    cfg.write_text(TINY_AUDIT + PLANNER + extra)
    out = tmp_path / "report"
    assert main(["audit", "--config", str(cfg), "--out", str(out), "--quiet"]) == 0
    if resume:  # the report stage again, closed loops included: the same files
        first = (out / "summary.json").read_bytes()
        assert main(["audit", "--config", str(cfg), "--out", str(out), "--quiet", "--resume"]) == 0
        assert (out / "summary.json").read_bytes() == first
    summary = json.loads((out / "summary.json").read_text())
    summary["html"] = (out / "report.html").read_text()
    return summary


def test_the_audit_drives_the_planner_on_the_recorded_ego(tmp_path: Path) -> None:
    s = _audit(tmp_path, 'episodes = "replay"\n', resume=True)
    p = s["planner"]
    assert p["status"] == "ran" and p["episodes"] == 1 and p["setting"] == "pos-0.25" and p["d_max"] == [0.5]
    assert p["text"].startswith("A CommonRoad reactive planner drove the ego through 1 audited scene(s)")
    assert "d_max = 0.5 m the planner driving on the certified tube" in p["text"]
    assert p["text"] in s["findings"] and s["findings"].index(p["text"]) > 0
    variants = {r["variant"] for r in p["rows"]}
    assert {"plain-clean", "blind", "reach", "plain-attacked", "certified", "robust"} <= variants
    cert = next(r for r in p["rows"] if r["variant"] == "certified")
    assert cert["episodes"] == 1 and cert["ego_caused"] in (0, 1)
    # sigma = 0.25 m: the threat set of 0.5 m is far beyond what 100 draws certify, and the words say so
    assert cert["abstained_steps"] > 0 and "the certificate abstained at" in p["text"]
    table = next(k for k in s["tables"] if k.startswith("A planner in the loop (pos-0.25)"))
    assert len(s["tables"][table]) == len(p["rows"]) and table in s["html"]


def test_the_audit_says_where_no_audited_scene_needs_the_ego_to_react(tmp_path: Path) -> None:
    # the synthetic targets are pedestrians: no lead-vehicle candidate (a lead must drive >= 1.5 m/s)
    s = _audit(tmp_path, "")
    p = s["planner"]
    assert p["status"] == "ran" and p["episodes"] == 0 and p["rows"] == []
    assert p["text"].startswith("The planner section found no audited scene where the ego must react")
    assert p["text"] in s["findings"]
