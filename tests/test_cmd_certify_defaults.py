"""`trajcert certify` derives the bounded mean's v_max and alpha-trimming's box from the training split."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from trajcert.cli import main

BASE = ["--model", "cv", "--n", "60", "--radii", "0", "0.5", "--max-scenes", "3", "--quiet"]


def _header(path: Path) -> dict:
    return json.loads(path.read_text().splitlines()[0])


def test_bounded_mean_v_max_comes_from_the_training_split_and_is_recorded(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "bm.jsonl"
    assert main(["certify", "--method", "bounded-mean", "--out", str(out), *BASE]) == 0
    err = capsys.readouterr().err
    assert "v_max =" in err and "derived from the training split" in err
    derived = float(err.split("v_max = ")[1].split(" m/s")[0])
    # the derived value is the one in the header's fingerprint (and so in the certificate) ...
    header = json.dumps(_header(out))
    assert f'"v_max": {derived}' in header or f'"v_max":{derived}' in header
    # ... and --v-max overrides it (another fingerprint)
    out2 = tmp_path / "bm2.jsonl"
    assert main(["certify", "--method", "bounded-mean", "--v-max", "7.5", "--out", str(out2), *BASE]) == 0
    assert "derived from the training split" not in capsys.readouterr().err
    assert "7.5" in json.dumps(_header(out2)) and _header(out) != _header(out2)


def test_alpha_trimming_box_is_calibrated_not_one_metre(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "at.jsonl"
    assert main(["certify", "--method", "alpha-trim", "--out", str(out), *BASE]) == 0
    err = capsys.readouterr().err
    assert "eps_y =" in err and "calibrated on the training split" in err
    header = json.dumps(_header(out))
    assert "eps_y" in header
