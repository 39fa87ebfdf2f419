"""``trajcert study --threat``: the certified study's threat-set stage on synthetic data."""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
from test_study import TINY, checkpoint  # noqa: F401 (the module-scoped checkpoint fixture)

from certify import read_jsonl
from certify.jsonio import loads
from certify.threat_certificate import threat_view
from trajcert import cli
from trajcert.studies import certified


def test_the_threat_stage(checkpoint: Path, tmp_path: Path) -> None:  # noqa: F811
    path = tmp_path / "tiny.toml"
    path.write_text(TINY.format(checkpoint=checkpoint))
    out = tmp_path / "run"
    start = time.perf_counter()
    assert (
        cli.main(["study", "--config", str(path), "--out", str(out), "--quiet", "--threat", "0.1,0.02"]) == 0
    )
    seconds = time.perf_counter() - start
    results = loads((out / "results.json").read_text())
    th = results["threat"]
    assert [t["d_max"] for t in th["threats"]] == [0.02, 0.1]
    rho = [math.sqrt(10) * d / 0.25 for d in (0.02, 0.1)]
    assert all(g >= r for g, r in zip(th["grid"], rho)) and len(th["grid"]) == 2
    for m in certified.METHODS:
        cert = read_jsonl(out / f"threat_certificates_{m}.jsonl")
        view = threat_view(cert)
        assert view.R == 2 and view.B == 4
        st = th["statements"][m]
        assert st["threat_statement"].startswith(
            ("For every realistic perturbation", "No realistic threat set")
        )
    labels = [c["label"] for c in th["checks"]]
    assert labels == ["transfer d_max=0.5", "adaptive d_max=0.5", "PGD rho=0.5"]
    for rec in th["checks"]:
        for m in certified.METHODS:
            rows = rec["methods"][m]
            assert [r["threat"]["d_max"] for r in rows] == [0.02, 0.1]
            for r in rows:  # the 0.5 m attacks mostly leave these small sets, and say why
                assert r["in_threat_set"] + sum(r["outside_kinds"].values()) == r["scenes"] == 4
                assert r["covered"] <= r["in_threat_set"]
    table = (out / "threat.md").read_text()
    assert "For every realistic perturbation" in table or "No realistic threat set" in table
    assert "| transfer d_max=0.5 | 0.02 |" in table
    # the stage resumes: a second run with --resume computes nothing new
    assert (
        cli.main(
            ["study", "--config", str(path), "--out", str(out), "--quiet", "--threat", "0.02,0.1", "--resume"]
        )
        == 0
    )
    assert loads((out / "results.json").read_text())["threat"] == th
    assert seconds > 0


def test_threat_needs_a_study_with_threat_sets(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        cli.main(["study", "--config", "lgap-denoised", "--out", str(tmp_path / "x"), "--threat", "0.25"])
        == 2
    )
    assert "threat" in capsys.readouterr().err
