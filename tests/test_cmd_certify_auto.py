"""``trajcert certify --n auto``: the anytime-valid certificates through the command line (built-in
synthetic data, ``--model cv``): each line records the draws its scene used, the runs are
reproducible and resumable like fixed-n runs, and the options that only make sense together are
checked."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from certify import read_jsonl
from trajcert.cli import main

BASE = [
    "--model",
    "cv",
    "--radii",
    "0",
    "0.5",
    "--max-scenes",
    "3",
    "--quiet",
    "--n",
    "auto",
    "--n-max",
    "800",
]


def _certify(out: Path, *extra: str) -> int:
    return main(["certify", "--out", str(out), *BASE, *extra])


@pytest.mark.parametrize(
    ("method", "extra"),
    [("percentile", []), ("bounded-mean", ["--v-max", "20"]), ("alpha-trim", ["--eps-y", "3"])],
)
def test_every_method_records_the_draws_each_scene_used(
    tmp_path: Path, method: str, extra: list[str]
) -> None:
    out = tmp_path / "c.jsonl"
    assert _certify(out, "--method", method, *extra) == 0
    header = json.loads(out.read_text().splitlines()[0])
    assert header["fingerprint"]["options"]["sequential"] == {"tolerance": 0.05, "width": None}
    cert = read_jsonl(out)
    n = cert.per_scene["n"]
    assert cert.n == 800 and np.all((n >= 100) & (n <= 800))
    assert set(cert.per_scene["stopped_by"]) <= {"width", "tolerance", "out of reach", "n_max"}
    assert "stopping time" in cert.statement
    if method == "bounded-mean":
        assert cert.params["confidence"] == "betting"  # the default with --n auto


def test_auto_runs_are_byte_identical_resumable_and_differ_from_fixed_n(tmp_path: Path) -> None:
    a, b, fixed = tmp_path / "a.jsonl", tmp_path / "b.jsonl", tmp_path / "f.jsonl"
    assert _certify(a, "--width", "0.05") == 0
    assert _certify(b, "--width", "0.05") == 0
    assert a.read_bytes() == b.read_bytes()
    lines = a.read_text().splitlines(keepends=True)
    b.write_text("".join(lines[:2]) + lines[2][:25])  # one scene done, the next torn
    assert _certify(b, "--width", "0.05", "--resume") == 0
    assert a.read_bytes() == b.read_bytes()
    assert _certify(b, "--width", "0.1", "--resume") == 2  # other settings: refused
    assert main(["certify", "--out", str(fixed), *BASE[:-4], "--n", "800"]) == 0
    assert json.loads(fixed.read_text().splitlines()[0])["fingerprint"]["options"].get("sequential") is None


def test_bad_combinations_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "x.jsonl"
    with pytest.raises(SystemExit) as e:
        main(["certify", "--model", "cv", "--out", str(out), "--n", "many"])
    assert e.value.code == 2 and "'auto'" in capsys.readouterr().err
    code = main(
        ["certify", "--model", "cv", "--out", str(out), "--method", "bounded-mean", "--confidence", "betting"]
    )
    assert code == 2 and "needs --n auto" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert _certify(out, "--device", "cuda") == 2
        assert "no CUDA device" in capsys.readouterr().err
    assert _certify(out, "--device", "nonsense") == 2
    assert not out.exists()
