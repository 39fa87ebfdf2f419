"""The run store through the commands (issue 10, sections 2 and 4): no mixing, no loss, exit codes.

Each test is a probe that the code before the run store failed: ``--resume`` with other settings
mixed two runs in one file, ``--resume`` on a missing file was a traceback, ``--out`` overwrote or
truncated files, ``audit --out DIR`` deleted ``DIR/work`` with foreign files, two concurrent runs
both "succeeded", ``--out /dev/stdout`` hung, and a crash and a failed gate both exited 1.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from helpers import HANG_LINES, HANG_WATCH, hanging_model, interruptible, wait_for

from trajcert import cli
from trajcert.cli import main
from trajcert.studies.grid import dump_toml, load_config, read_results
from trajectories.predictors import ConstantVelocity
from trajectories.training import save_checkpoint

ROOT = Path(__file__).resolve().parents[1]
BASE = ["--n", "60", "--radii", "0", "0.5", "--max-scenes", "3", "--quiet"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def _certify(out: Path | str, *extra: str, model: str = "cv") -> int:
    return main(["certify", "--model", model, "--out", str(out), *BASE, *extra])


def _err(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def _ckpt(tmp_path: Path, name: str, spread: float) -> str:
    return str(save_checkpoint(ConstantVelocity(spread=spread), tmp_path / name, extra={"data": "synthetic"}))


# ------------------------------------------------------------------------------------ certify
@pytest.mark.parametrize(
    ("first", "second", "key"),
    [
        (["--k", "20"], ["--k", "5"], "options.k"),
        (["--band", "dkw"], ["--band", "binomial"], "options.band"),
        (["--p", "0.5"], ["--p", "0.7"], "options.p"),
        (["--split-seed", "0"], ["--split-seed", "1"], "data.scenes_sha256"),
        (["--sigma", "0.25"], ["--sigma", "0.5"], "noise"),
        (["--chunk-size", "16"], ["--chunk-size", "32"], "options.chunk_size"),
    ],
)
def test_certify_resume_with_other_settings_is_refused_naming_the_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], first: list[str], second: list[str], key: str
) -> None:
    out = tmp_path / "c.jsonl"
    assert _certify(out, *first) == 0
    before = out.read_bytes()
    capsys.readouterr()
    assert _certify(out, *second, "--resume") == 2
    err = _err(capsys)
    assert "written with other settings" in err and key in err, err
    assert out.read_bytes() == before  # nothing mixed in


def test_certify_resume_with_another_model_file_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "c.jsonl"
    a, b = _ckpt(tmp_path, "a", 0.5), _ckpt(tmp_path, "b", 0.7)
    assert _certify(out, model=a) == 0
    before = out.read_bytes()
    capsys.readouterr()
    assert _certify(out, "--resume", model=b) == 2
    assert re.search(
        r"other settings \(model\.config_sha256: '[0-9a-f]{12}\.\.\.' -> '[0-9a-f]{12}\.\.\.'\)", _err(capsys)
    )
    assert out.read_bytes() == before
    # the same model copied elsewhere is the same model: resuming is fine
    import shutil

    shutil.copytree(a, tmp_path / "copy")
    assert _certify(out, "--resume", model=str(tmp_path / "copy")) == 0


def test_certify_resume_with_another_eth_ucy_scene_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], eth_dir: Path
) -> None:
    scenes = (
        sorted(p.stem for p in eth_dir.glob("*.txt"))[:2] or sorted(p.name for p in eth_dir.iterdir())[:2]
    )
    assert len(scenes) == 2
    out = tmp_path / "c.jsonl"
    names = [f"eth:{Path(s).stem}" for s in scenes]
    assert _certify(out, "--data", names[0]) == 0, _err(capsys)
    capsys.readouterr()
    assert _certify(out, "--data", names[1], "--resume") == 2
    err = _err(capsys)
    assert "data.name" in err and "data.scenes_sha256" in err


def test_certify_resume_on_a_missing_output_starts_fresh(tmp_path: Path) -> None:
    out, ref = tmp_path / "new" / "c.jsonl", tmp_path / "ref.jsonl"
    assert _certify(out, "--resume") == 0
    assert _certify(ref) == 0
    assert out.read_bytes() == ref.read_bytes()


def test_certify_never_overwrites_without_force(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "c.jsonl"
    out.write_text("my notes, not a certificate file\n")
    assert _certify(out) == 2
    assert "already exists; use --resume to continue it or --force to replace it" in _err(capsys)
    assert out.read_text() == "my notes, not a certificate file\n"
    assert _certify(out, "--resume") == 2  # not a run file: not continued, not repaired
    assert "not a trajcert run file" in _err(capsys)
    assert out.read_text() == "my notes, not a certificate file\n"
    assert _certify(out, "--force") == 0
    assert json.loads(out.read_text().splitlines()[0])["kind"] == "certify"
    assert _certify(out, "--force", "--resume") == 2  # one or the other


def test_a_failing_run_leaves_the_existing_output_byte_for_byte(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "c.jsonl"
    assert _certify(out, "--seed", "1") == 0
    before = out.read_bytes()
    assert _certify(out, "--force", "--data", "eth:no-such-scene") == 2  # fails before any scene
    assert out.read_bytes() == before
    original = ConstantVelocity.sample

    def broken(self, scenes, k, generator=None):
        return original(self, scenes, k, generator) * float("nan")

    monkeypatch.setattr(ConstantVelocity, "sample", broken)
    capsys.readouterr()
    assert _certify(out, "--force", "--seed", "2") == 2  # the model fails on the first scene
    assert "non-finite predictions" in _err(capsys)
    assert out.read_bytes() == before


def test_a_tampered_middle_line_is_refused_and_a_torn_tail_repaired(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, ref = tmp_path / "c.jsonl", tmp_path / "ref.jsonl"
    assert _certify(ref) == 0
    lines = ref.read_text().splitlines(keepends=True)
    number = re.search(r'"lower":\[+(-?[0-9]+\.[0-9]+)', lines[2]).group(1)
    out.write_text(lines[0] + lines[1] + lines[2].replace(number, number + "1", 1) + lines[3][:40])
    before = out.read_bytes()
    assert _certify(out, "--resume") == 2
    assert re.search(r"c\.jsonl, line 3: checksum mismatch", _err(capsys))
    assert out.read_bytes() == before  # refused: not recomputed, not kept silently
    out.write_text(lines[0] + lines[1] + lines[2] + lines[3][:40])  # only a torn tail
    assert _certify(out, "--resume") == 0
    assert out.read_bytes() == ref.read_bytes()


LOCKER = textwrap.dedent("""
    import sys, time
    from trajcert.store import RunLock
    with RunLock(sys.argv[1]):
        print("locked", flush=True)
        time.sleep(120)
""")


def test_a_second_concurrent_run_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "c.jsonl"
    proc = subprocess.Popen(
        [sys.executable, "-c", LOCKER, f"{out}.lock"], stdout=subprocess.PIPE, text=True, cwd=ROOT, env=ENV
    )
    try:
        assert proc.stdout.readline().strip() == "locked"
        assert _certify(out) == 2
        assert f"is being written by another trajcert run (pid {proc.pid}" in _err(capsys)
        assert not out.exists()
    finally:
        proc.kill()
        proc.wait()
    assert _certify(out) == 0  # the holder is gone: its stale lock file is taken over


def test_out_dev_stdout_streams_the_same_bytes_in_process(
    tmp_path: Path, capsysbinary: pytest.CaptureFixture[bytes]
) -> None:
    ref = tmp_path / "ref.jsonl"
    assert _certify(ref) == 0
    capsysbinary.readouterr()
    for target in ("/dev/stdout", "-"):
        assert _certify(target) == 0
        assert capsysbinary.readouterr().out == ref.read_bytes()  # header and lines, as in the file
    assert not Path("/dev/stdout.lock").exists() and not list(tmp_path.glob("*.lock"))
    assert _certify("-", "--resume") == 2
    assert b"--resume needs a regular output file" in capsysbinary.readouterr().err


@pytest.mark.slow
def test_out_dev_stdout_does_not_hang_in_a_real_process(tmp_path: Path) -> None:
    ref = tmp_path / "ref.jsonl"
    assert _certify(ref) == 0
    for target in ("/dev/stdout", "-"):
        proc = subprocess.run(
            [sys.executable, "-m", "trajcert", "certify", "--model", "cv", "--out", target, *BASE],
            cwd=tmp_path,
            env=ENV,
            capture_output=True,
            timeout=240,
        )
        assert proc.returncode == 0, proc.stderr
        assert proc.stdout == ref.read_bytes()
        assert not list(tmp_path.glob("*.lock"))


# ------------------------------------------------------------------------------------ exit codes
def test_help_documents_the_exit_codes(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    text = capsys.readouterr().out
    for code in ("0 ", "1 ", "2 ", "3 ", "130"):
        assert f"\n  {code}" in text
    assert "gate failed" in text and "internal error" in text
    with pytest.raises(SystemExit) as exc:
        main(["certify", "--help"])
    assert exc.value.code == 0 and "exit status" in capsys.readouterr().out


def test_exit_code_2_for_bad_input_and_3_for_an_internal_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    assert _certify(tmp_path / "a.jsonl", "--data", "eth:no-such-scene") == 2
    err = _err(capsys)
    assert err.count("\n") == 1 and err.startswith("trajcert certify: ")
    with pytest.raises(SystemExit) as exc:  # argparse: 2 as well
        _certify(tmp_path / "b.jsonl", "--n", "zero")
    assert exc.value.code == 2

    import trajcert.studies.certify_run as runner

    def bug(*args, **kwargs):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(runner, "make_certificate", bug)
    assert _certify(tmp_path / "c.jsonl") == 3
    err = _err(capsys)
    assert "internal error: ZeroDivisionError: a bug" in err and "--debug" in err
    path = re.search(r"traceback written to (\S+);", err).group(1)
    assert "ZeroDivisionError" in Path(path).read_text() and "Traceback" in Path(path).read_text()
    Path(path).unlink()
    with pytest.raises(ZeroDivisionError):
        main(["certify", "--model", "cv", "--out", str(tmp_path / "d.jsonl"), *BASE, "--debug"])


def test_exit_code_130_on_keyboard_interrupt(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import trajcert.studies.certify_run as runner

    real = runner.make_certificate
    calls = []

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(runner, "make_certificate", interrupted)
    out = tmp_path / "c.jsonl"
    assert _certify(out) == 130
    # the data line every command prints first (issue 20: split and stationary share), then one line
    lines = [x for x in _err(capsys).splitlines() if x.strip()]
    assert lines[0].startswith("data: synthetic: ") and len(lines) == 2
    err = lines[1]
    assert "interrupted" in err and "--resume" in err
    assert len(out.read_text().splitlines()) == 2  # the header and the finished scene are kept
    assert not Path(f"{out}.lock").exists()


@pytest.mark.slow
def test_sigint_exits_130_and_the_resumed_file_is_byte_identical(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the model stops once the output holds the header and one scene, and the signal is sent only
    # then: the run is interrupted at the same point however loaded the machine is
    model = hanging_model(tmp_path, "hang_certify")
    args = ["certify", "--model", model, "--n", "2000", "--radii", "0", "0.5", "--max-scenes", "4"]
    args += ["--quiet", "--seed", "7"]
    out, ref = tmp_path / "c.jsonl", tmp_path / "ref.jsonl"
    env = {**ENV, HANG_WATCH: str(out), HANG_LINES: "2"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "trajcert", *args, "--out", str(out)],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=interruptible,
    )
    try:
        wait_for(Path(f"{out}.hanging"), proc)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:  # never leave the stopped run behind
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err and "--resume" in err
    assert out.read_text().count("\n") == 2  # the header and the one finished scene are kept
    monkeypatch.chdir(tmp_path)
    assert main([*args, "--out", str(out), "--resume"]) == 0
    assert main([*args, "--out", str(ref)]) == 0
    assert out.read_text().count("\n") == 5
    assert out.read_bytes() == ref.read_bytes()


# ------------------------------------------------------------------------------------ audit
AUDIT = """
[data]
n_synthetic = 120
max_scenes = 2
[model]
name = "cv"
[smoothing]
noises = ["pos"]
sigmas = [0.25]
denoisers = ["none"]
n_eval = 4
[attack]
d_max = [0.5]
iterations = 2
k = 4
eot_draws = 2
pgd_radius = 0.25
pgd_steps = 2
[certificate]
n = 120
radii = [0.0, 0.25, 0.5]
[report]
chunk_scenes = 1
worst_scenes = 1
[gate_options]
replace = true
[[gate]]
name = "abstention at rho 0.25"
metric = "abstention_rate"
setting = "pos-0.25"
radius = 0.25
max = 1.0
"""


def _audit(tmp_path: Path, out: Path, *extra: str) -> int:
    cfg = tmp_path / "audit.toml"
    if not cfg.exists():
        cfg.write_text(AUDIT)
    return main(["audit", "--config", str(cfg), "--out", str(out), "--quiet", *extra])


@pytest.mark.slow
def test_audit_resume_with_another_model_or_config_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "report"
    a, b = _ckpt(tmp_path, "a", 0.5), _ckpt(tmp_path, "b", 0.7)
    assert _audit(tmp_path, out, "--model", a) == 0
    files = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    capsys.readouterr()
    assert _audit(tmp_path, out, "--model", b, "--resume") == 2
    assert "model.config_sha256" in _err(capsys)
    assert _audit(tmp_path, out, "--model", a, "--resume", "--seed", "3") == 2
    assert "config.seed" in _err(capsys)
    # refused before anything was written: config.toml and every other file unchanged
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == files
    assert _audit(tmp_path, out, "--model", a, "--resume") == 0  # the same run: nothing to redo


@pytest.mark.slow
def test_audit_keeps_files_it_did_not_write(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "report"
    (out / "work").mkdir(parents=True)
    (out / "work" / "mine.txt").write_text("a user's file")
    (out / "notes.md").write_text("notes")
    assert _audit(tmp_path, out) == 0
    assert _audit(tmp_path, out) == 2  # an audit is there: neither --resume nor --force
    assert "use --resume to continue it or --force to replace it" in _err(capsys)
    assert _audit(tmp_path, out, "--force") == 0
    assert (out / "work" / "mine.txt").read_text() == "a user's file" and (
        out / "notes.md"
    ).read_text() == "notes"
    assert (out / "report.html").exists()


@pytest.mark.slow
def test_audit_outputs_are_byte_identical_between_two_runs(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    assert _audit(tmp_path, a, "--seed", "5") == 0
    assert _audit(tmp_path, b, "--seed", "5") == 0
    for name in (
        "summary.json",
        "report.html",
        "certificates.jsonl",
        "config.toml",
        "work/chunks.jsonl",
        "manifest.jsonl",
    ):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    summary = json.loads((a / "summary.json").read_text())
    assert summary["summary"]["gate verdict"] == "PASS"


@pytest.mark.slow
def test_audit_refuses_stdout_and_resume_on_a_missing_folder_starts_fresh(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    assert _audit(tmp_path, Path("/dev/stdout")) == 2
    assert "writes a folder" in _err(capsys)
    out = tmp_path / "new"
    assert _audit(tmp_path, out, "--resume") == 0 and (out / "summary.json").exists()


# ------------------------------------------------------------------------------------ experiment
def _tiny_experiment(tmp_path: Path) -> Path:
    cfg = load_config(
        {
            "name": "tiny",
            "data": {"name": "synthetic", "n_synthetic": 48, "max_test_scenes": 4},
            "models": {"names": ["cv"], "cv": {"spread": 0.5}},
            "grid": {"smoothing": ["none", "pos"], "sigma": [0.5], "applied": ["eval"], "d_max": [0.0, 0.5]},
            "smoothing": {"n": 3},
            "attack": {"iterations": 2, "k": 3},
            "adaptive": {"n": 2, "eot_draws": 5, "k": 2},
            "eval": {"k": 6},
        }
    )
    path = tmp_path / "tiny.toml"
    path.write_text(dump_toml(cfg))
    return path


def test_experiment_needs_resume_or_force_and_keeps_foreign_files(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    cfg, out = _tiny_experiment(tmp_path), tmp_path / "run"
    args = ["experiment", "--config", str(cfg), "--out", str(out), "--no-progress"]
    assert cli.main(args) == 0
    csv_before = (out / "results.csv").read_bytes()
    first = [{k: v for k, v in r.items() if k != "seconds"} for r in read_results(out / "results.csv")]
    assert len(first) == 8
    (out / "attacks" / "mine.txt").write_text("a user's file")
    capsys.readouterr()
    assert cli.main(args) == 2
    assert "--resume" in _err(capsys) and (out / "results.csv").read_bytes() == csv_before
    assert cli.main([*args, "--resume"]) == 0
    assert "cells_computed=0" in capsys.readouterr().out
    assert cli.main([*args, "--split", "none", "--resume"]) == 2  # another config: refused
    assert "data.split" in _err(capsys)
    assert cli.main([*args, "--force"]) == 0
    assert (out / "attacks" / "mine.txt").read_text() == "a user's file"
    again = [{k: v for k, v in r.items() if k != "seconds"} for r in read_results(out / "results.csv")]
    assert again == first  # the same run again: the same numbers (but the timings)
    assert cli.main(["experiment", "--config", str(cfg), "--out", "/dev/stdout"]) == 2
    assert "writes a folder" in _err(capsys)
