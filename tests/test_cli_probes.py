"""Issue 23's probes of the run store and the inputs through the commands (items 14-17, 19).

Each failed on the code before: certify wrote through a symlinked lock file into its target, ran
unlocked beside a run on the same file reached through a symbolic link, resumed a file with a
line spliced in from a run with other settings, created its output mode 0600 whatever the umask,
and exited 3 (internal error) where the user's input or disk was at fault.
"""

from __future__ import annotations

import errno
import json
import os
import re
import resource
import stat
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from trajcert.cli import main
from trajcert.store import RunLock

BASE = ["--n", "60", "--radii", "0", "0.5", "--quiet"]


def _certify(out: Path | str, *extra: str, scenes: int = 2) -> int:
    return main(["certify", "--model", "cv", "--out", str(out), *BASE, "--max-scenes", str(scenes), *extra])


def _code(call: Callable[[], int]) -> int | str | None:
    """The exit status of ``call()``, whether returned or raised by argparse (SystemExit)."""
    try:
        return call()
    except SystemExit as exc:
        return exc.code


def _err(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err and "internal error" not in err
    return err


# ------------------------------------------------------------------------------------ item 14
def test_certify_never_writes_through_a_symlinked_lock(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    (tmp_path / "runs").mkdir()
    out = tmp_path / "runs" / "out.jsonl"
    Path(f"{out}.lock").symlink_to("../victim.txt")
    assert _certify(out) == 2
    assert "is a symbolic link" in _err(capsys)
    assert victim.read_text() == "precious\n" and not out.exists()


def test_certify_through_a_symlinked_out_is_locked_against_a_run_on_the_real_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    real = tmp_path / "real.jsonl"
    link = tmp_path / "link.jsonl"
    link.symlink_to(real)
    with RunLock(Path(f"{real}.lock")):  # another run writes the real file
        assert _certify(link) == 2
    assert "being written by another trajcert run" in _err(capsys)
    assert not real.exists()
    assert _certify(link) == 0 and link.is_symlink() and len(real.read_text().splitlines()) == 3


def test_certify_resume_through_a_symlinked_out_keeps_the_link(tmp_path: Path) -> None:
    real = tmp_path / "store" / "c.jsonl"
    real.parent.mkdir()
    link = tmp_path / "c.jsonl"
    link.symlink_to(real)
    assert _certify(link, scenes=2) == 0
    assert _certify(link, "--resume", scenes=4) == 0
    assert _certify(tmp_path / "ref.jsonl", scenes=4) == 0
    assert link.is_symlink() and real.read_bytes() == (tmp_path / "ref.jsonl").read_bytes()


# ------------------------------------------------------------------------------------ item 15
def test_certify_resume_refuses_a_line_spliced_in_from_a_run_with_other_settings(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ours, theirs = tmp_path / "k20.jsonl", tmp_path / "k5.jsonl"
    assert _certify(ours, "--k", "20", scenes=2) == 0
    assert _certify(theirs, "--k", "5", scenes=3) == 0
    spliced = ours.read_text() + theirs.read_text().splitlines(keepends=True)[3]  # its third scene
    ours.write_text(spliced)
    capsys.readouterr()
    assert _certify(ours, "--k", "20", "--resume", scenes=3) == 2
    err = _err(capsys)
    assert "k20.jsonl, line 4: checksum mismatch" in err and "copied in from another run" in err
    assert ours.read_text() == spliced  # refused, nothing changed


def test_certify_resume_refuses_a_duplicated_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "c.jsonl"
    assert _certify(out, scenes=2) == 0
    lines = out.read_text().splitlines(keepends=True)
    out.write_text("".join([*lines, lines[1]]))
    capsys.readouterr()
    assert _certify(out, "--resume", scenes=3) == 2
    assert "line 4: this run's line 2 repeated or moved here" in _err(capsys)


# ------------------------------------------------------------------------------------ item 19 (modes)
def test_certify_output_respects_the_umask(tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        assert _certify(tmp_path / "c.jsonl") == 0
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(tmp_path / "c.jsonl").st_mode) == 0o644


# ------------------------------------------------------------------------------------ item 13
USER_MODEL = """\
import torch

SPEED = {speed}


def make(horizon):
    def predict(past):  # [B, H, 2] -> [B, T, 2]: constant velocity, scaled
        v = (past[:, -1] - past[:, -2]) * SPEED
        steps = torch.arange(1, horizon + 1, dtype=past.dtype)
        return past[:, -1, None, :] + steps[None, :, None] * v[:, None, :]

    return predict, horizon
"""


@pytest.mark.parametrize("command", ["certify", "attack"])
def test_resume_refuses_a_user_model_whose_source_changed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], command: str
) -> None:
    monkeypatch.chdir(tmp_path)
    module = f"usermodel_{command}"
    (tmp_path / f"{module}.py").write_text(USER_MODEL.format(speed=1.0))
    out = tmp_path / "out.jsonl"
    extra = BASE if command == "certify" else ["--attack", "control-action", "--d-max", "0.5", "--quiet"]
    if command == "attack":
        extra += ["--iterations", "3", "--k", "4", "--eval-k", "4"]

    def run(scenes: int, *more: str) -> int:
        args = [command, "--model", f"{module}:make", "--out", str(out), "--max-scenes", str(scenes)]
        return main([*args, *extra, *more])

    assert run(2) == 0
    assert run(3, "--resume") == 0  # the same source: resumed
    before = out.read_bytes()
    (tmp_path / f"{module}.py").write_text(USER_MODEL.format(speed=1.5))  # one constant changed
    capsys.readouterr()
    assert run(4, "--resume") == 2
    err = _err(capsys)
    assert f"model.source.{module}" in err and "other settings" in err
    assert out.read_bytes() == before


# ------------------------------------------------------------------------------------ item 17
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _limited(limit: int) -> Callable[[], None]:
    """``preexec_fn``: files the child writes may not grow past ``limit`` bytes (RLIMIT_FSIZE:
    a write beyond it fails with EFBIG, as a full disk fails with ENOSPC)."""

    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


def _cli(args: list[str], cwd: Path, limit: int) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, "-m", "trajcert", *args]
    return subprocess.run(
        command, cwd=cwd, env=ENV, capture_output=True, text=True, preexec_fn=_limited(limit)
    )


def test_certify_on_a_full_disk_exits_2_and_keeps_the_finished_scenes(tmp_path: Path) -> None:
    out, ref = tmp_path / "c.jsonl", tmp_path / "ref.jsonl"
    args = ["certify", "--model", "cv", *BASE, "--max-scenes", "4", "--seed", "3"]
    done = _cli([*args, "--out", str(out)], tmp_path, limit=7000)  # room for the header and a scene or so
    assert done.returncode == 2, done.stderr
    assert "File too large (EFBIG)" in done.stderr and "--resume" in done.stderr
    assert "Traceback" not in done.stderr and "internal error" not in done.stderr
    assert 0 < out.stat().st_size <= 7000
    assert main([*args, "--out", str(out), "--resume"]) == 0  # on a disk with room again
    assert main([*args, "--out", str(ref)]) == 0
    assert out.read_bytes() == ref.read_bytes()


def test_train_on_a_full_disk_exits_2(tmp_path: Path) -> None:
    out = tmp_path / "run"
    args = ["train", "--model", "cvae", "--epochs", "1", "--max-train", "16", "--no-progress", "--k", "1"]
    done = _cli([*args, "--out", str(out)], tmp_path, limit=20000)  # the checkpoint does not fit
    assert done.returncode == 2, done.stderr
    assert "(EFBIG)" in done.stderr and "Traceback" not in done.stderr
    assert not (out / "model.pt").exists() and not (out / "metrics.json").exists()


def test_a_read_only_disk_exits_2(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import trajcert.store.files as files

    def read_only(*args: object, **kwargs: object) -> None:
        raise OSError(errno.EROFS, "Read-only file system", str(tmp_path / "c.jsonl"))

    monkeypatch.setattr(files.tempfile, "mkstemp", read_only)  # where the first output is created
    assert _certify(tmp_path / "c.jsonl") == 2
    err = _err(capsys)
    assert "Read-only file system (EROFS)" in err and "c.jsonl" in err


def test_a_tampered_learned_denoiser_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from smoothing.denoisers import LearnedDenoiser

    folder = tmp_path / "den"
    LearnedDenoiser(H=12, dt=0.1).save(folder)
    weights = (folder / "denoiser.pt").read_bytes()
    spec = ["--noise", "pos", "--sigma", "0.25", "--denoiser", str(folder)]
    (folder / "denoiser.pt").write_bytes(weights[: len(weights) // 2])  # a truncated copy
    assert _code(lambda: _certify(tmp_path / "a.jsonl", *spec)) == 2  # argparse reads --denoiser
    assert "corrupt weights file" in _err(capsys)
    (folder / "denoiser.pt").write_bytes(weights)
    config = json.loads((folder / "denoiser.json").read_text())
    config["config"]["depth"] = 3  # a key the architecture does not have
    (folder / "denoiser.json").write_text(json.dumps(config))
    assert _code(lambda: _certify(tmp_path / "b.jsonl", *spec)) == 2
    assert "not a denoiser config" in _err(capsys)


INT_MODEL = """\
import torch


def make(horizon):
    def predict(past):  # whole-metre integer positions: a bug in the user's model
        return past[:, -1:, :].repeat(1, horizon, 1).round().to(torch.int64)

    return predict, horizon
"""


def test_a_model_returning_integers_exits_2(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "intmodel_probe.py").write_text(INT_MODEL)
    args = ["--model", "intmodel_probe:make", "--max-scenes", "2", "--quiet"]
    assert main(["certify", *args, "--n", "60", "--radii", "0", "--out", str(tmp_path / "c.jsonl")]) == 2
    assert "returned futures of dtype torch.int64; expected floating-point positions" in _err(capsys)
    attack = ["attack", *args, "--attack", "control-action", "--d-max", "0.5", "--iterations", "2"]
    assert main([*attack, "--out", str(tmp_path / "a.jsonl")]) == 2
    assert "dtype torch.int64" in _err(capsys)


@pytest.mark.parametrize(
    "command",
    [
        ["certify", "--model", "cv", "--out", "c.jsonl"],
        ["attack", "--model", "cv", "--out", "a.jsonl"],
        ["train", "--model", "cv", "--out", "run"],
        ["audit", "--out", "audit"],
        ["study", "--config", "lgap-certified", "--out", "study"],
    ],
)
@pytest.mark.parametrize("value", [str(2**64), "-1", "1e3"])
def test_an_out_of_range_seed_is_refused_naming_seed(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    command: list[str],
    value: str,
) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main([*command, "--seed", value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"argument --seed: expected an integer seed in [0, 2**63 - 1], got '{value}'" in err
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_split_seed_is_checked_too(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["certify", "--model", "cv", "--out", "-", "--split-seed", str(2**63)])
    assert "argument --split-seed: expected an integer seed" in capsys.readouterr().err


@pytest.mark.parametrize(
    "command", [["data", "inspect"], ["train", "--model", "cv", "--out", "run", "--data"]]
)
def test_a_device_as_data_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], command: list[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    assert main([*command, "/dev/zero"]) == 2
    err = _err(capsys)
    assert "/dev/zero: not a regular file or a folder" in err and "not found" not in err  # it exists


# ------------------------------------------------------------------------------------ item 16
@pytest.mark.parametrize("p", ["1e-9", "0.9999999"])
@pytest.mark.parametrize("band", ["dkw", "binomial"])
def test_an_unusable_percentile_level_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], p: str, band: str
) -> None:
    out = tmp_path / "c.jsonl"
    assert _certify(out, "--p", p, "--band", band) == 2  # was an OverflowError (exit 3) or minutes of looping
    err = _err(capsys)
    assert f"--p {float(p)}: percentile level p = {float(p)}: 60 draws cannot bound that percentile" in err
    assert re.search(r"use p in \[0\.\d+, 0\.\d+\]", err) and not out.exists()
    assert _certify(out, "--p", "0.6", "--band", band) == 0  # a usable level still runs


def test_a_ray_address_where_nothing_listens_is_refused_at_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("ray")
    # nothing listens on 127.0.0.1:1; Ray's own connect retried there for ~15 minutes before exit 3.
    # The probe refuses before Ray is started (no server, no cluster: fine outside a namespace).
    assert _certify(tmp_path / "c.jsonl", "--backend", "ray", "--address", "127.0.0.1:1") == 2
    err = _err(capsys)
    assert "--address 127.0.0.1:1: no Ray cluster answers there (Connection refused)" in err
    from trajcert.backends.ray_backend import check_address
    from trajcert.store import UsageError

    with pytest.raises(UsageError, match="expected HOST:PORT"):
        check_address("127.0.0.1")
    check_address("auto")  # Ray finds that one itself
