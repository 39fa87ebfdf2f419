"""``trajcert certify --threat``: threat radii join the grid before sampling, every line records the
threat sets and the scene's radius bounds, and the run states the result for the whole sets."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from certify import read_jsonl
from certify.threat_certificate import threat_view
from trajcert.cli import main

BASE = ["--model", "cv", "--n", "200", "--radii", "0", "0.5", "--max-scenes", "4", "--quiet", "--k", "1"]


def test_threat_sets_in_the_grid_the_lines_and_the_statement(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "c.jsonl"
    assert main(["certify", "--out", str(out), "--sigma", "0.5", "--threat", "0.05,0.1", *BASE]) == 0
    err = capsys.readouterr().err
    cert = read_jsonl(out)
    rho = [math.sqrt(10) * d / 0.5 for d in (0.05, 0.1)]  # synthetic scenes: H = 12, two pinned points
    for r in rho:
        assert any(r <= g <= r * 1.001 for g in cert.radii), (r, cert.radii)
    assert [s["threat"]["d_max"] for s in cert.params["threat_sets"]] == [0.05, 0.1]
    assert np.allclose(cert.per_scene["threat_radius"], np.array(rho)[None], rtol=1e-6)
    view = threat_view(cert)
    assert view.R == 2 and view.params["threats"][1]["d_max"] == 0.1
    assert "For every realistic perturbation with d_max <= 0.1 m" in err
    assert "threat d_max = 0.05 m: rho_T <= 0.3162" in err
    # the threats are part of the fingerprint: resuming with other threats is refused
    assert main(["certify", "--out", str(out), "--sigma", "0.5", "--threat", "0.05", "--resume", *BASE]) == 2
    assert "threats" in capsys.readouterr().err
    # a bad budget is refused by the parser
    with pytest.raises(SystemExit) as info:
        main(["certify", "--out", str(tmp_path / "d.jsonl"), "--threat", "0.1,x", *BASE])
    assert info.value.code == 2


def test_no_threat_keeps_the_file_as_before(tmp_path: Path) -> None:
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    assert main(["certify", "--out", str(a), *BASE]) == 0
    assert main(["certify", "--out", str(b), "--threat-fixed", "3", *BASE]) == 0  # no --threat: no effect
    assert a.read_bytes() == b.read_bytes()
    assert "threat_sets" not in read_jsonl(a).params
