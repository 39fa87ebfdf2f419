"""The audit's planner section without the planner extra: skipped with a sentence saying why, an
``enabled = true`` refused at config time, and default audits' config fingerprints unchanged
(the section itself, in the planner environment: tests/test_planner_audit.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_cli_runs import AUDIT as TINY_AUDIT  # a two-scene audit: seconds

from trajcert.cli import main
from trajcert.planner import extra_installed
from trajcert.studies.audit_config import fingerprint_config, load_audit_config

absent = pytest.mark.skipif(extra_installed(), reason="the planner extra is installed here")


def _audit(tmp_path: Path, planner: str = "") -> tuple[int, Path]:
    cfg = tmp_path / "audit.toml"
    cfg.write_text(TINY_AUDIT + planner)
    out = tmp_path / "report"
    return main(["audit", "--config", str(cfg), "--out", str(out), "--quiet"]), out


@absent
def test_an_audit_without_the_extra_says_the_planner_section_was_skipped(tmp_path: Path) -> None:
    code, out = _audit(tmp_path)
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    planner = summary["planner"]
    assert planner["status"] == "skipped"
    assert "planner extra (CommonRoad) is not installed" in planner["reason"]
    assert planner["reason"] in summary["findings"]
    assert not any(k.startswith("A planner in the loop") for k in summary["tables"])
    assert "planner extra (CommonRoad) is not installed" in (out / "report.html").read_text()


def test_a_planner_section_turned_off_says_so(tmp_path: Path) -> None:
    code, out = _audit(tmp_path, "[planner]\nenabled = false\n")
    summary = json.loads((out / "summary.json").read_text())
    assert code == 0 and summary["planner"]["status"] == "skipped"
    assert "not run ([planner] enabled = false)" in summary["planner"]["reason"]


@absent
def test_a_required_planner_section_without_the_extra_is_refused_at_config_time(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    code, out = _audit(tmp_path, "[planner]\nenabled = true\n")
    err = capsys.readouterr().err
    assert code == 2 and "planner.enabled" in err and "pip install" in err and "Traceback" not in err
    assert not (out / "work").exists()


@pytest.mark.parametrize("bad", ['enabled = "yes"', "enabled = 1", 'episodes = "all"', "n = 10"])
def test_bad_planner_keys_name_the_key(bad: str, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    code, _ = _audit(tmp_path, f"[planner]\n{bad}\n")
    assert code == 2 and f"planner.{bad.split()[0]}" in capsys.readouterr().err


def test_the_default_planner_keys_leave_the_config_fingerprint_unchanged() -> None:
    assert "planner" not in fingerprint_config(load_audit_config())
    cfg = load_audit_config(overrides={"planner.episodes": "replay"})
    assert fingerprint_config(cfg)["planner"]["episodes"] == "replay"
