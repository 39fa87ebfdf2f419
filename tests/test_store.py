"""The run store (trajcert.store, DESIGN 11) and the one JSON encoder (certify.jsonio)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from certify import jsonio
from trajcert import store
from trajcert.store import (
    CorruptRunError,
    JsonlRun,
    RunDir,
    RunExistsError,
    RunLock,
    RunLockedError,
    RunMismatchError,
    atomic_write,
    diff_fingerprints,
    fingerprint,
    read_run,
)

FP = {
    "method": "percentile",
    "n": 100,
    "alpha": 0.05,
    "k": 20,
    "band": "dkw",
    "p": 0.5,
    "radii": [0.0, 0.5],
    "model": {"sha256": "ab" * 32},
    "data": {"name": "synthetic", "split": "group"},
}


# ------------------------------------------------------------------------------------ JSON
def test_json_round_trips_non_finite_floats_exactly() -> None:
    value = {
        "a": [1.0, math.inf, -math.inf, math.nan, 0.1 + 0.2],
        "b": np.array([[1.5, np.inf]]),
        "c": np.float32(2.5),
        "d": np.int64(3),
        "e": True,
        "f": None,
        "g": "text",
        "h": (1, 2),
    }
    text = jsonio.dumps(value)
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON token {c}"))
    back = jsonio.loads(text)
    assert back["a"][:3] == [1.0, math.inf, -math.inf] and math.isnan(back["a"][3])
    assert back["a"][4] == 0.1 + 0.2  # repr precision, bit-exact
    assert back["b"] == [[1.5, math.inf]] and back["c"] == 2.5 and back["d"] == 3
    assert back["e"] is True and back["f"] is None and back["g"] == "text" and back["h"] == [1, 2]
    with pytest.raises(TypeError, match="cannot write object"):
        jsonio.dumps({"x": object()})


def test_a_sealed_line_detects_any_change() -> None:
    line = jsonio.seal({"scene_id": 7, "lower": [1.25, -math.inf]})
    assert line.endswith("\n") and line.count("\n") == 1
    assert jsonio.unseal(line) == {"scene_id": 7, "lower": [1.25, "-inf"]}
    with pytest.raises(ValueError, match="checksum mismatch"):
        jsonio.unseal(line.replace("1.25", "1.26"))
    with pytest.raises(ValueError):
        jsonio.unseal(line[: len(line) // 2])  # torn
    with pytest.raises(ValueError, match="no 'crc32' checksum"):
        jsonio.unseal('{"scene_id": 7}\n')


# ------------------------------------------------------------------------------------ fingerprints
def test_fingerprint_is_canonical_and_diff_names_the_keys() -> None:
    a = fingerprint(FP)
    assert list(a) == sorted(a) and json.loads(json.dumps(a)) == a
    assert fingerprint(dict(reversed(list(FP.items())))) == a
    b = fingerprint({**FP, "k": 5, "band": "binomial", "model": {"sha256": "cd" * 32}})
    assert diff_fingerprints(a, b) == ["band", "k", "model.sha256"]
    assert diff_fingerprints(a, a) == []
    assert diff_fingerprints(a, {**a, "radii": [0, 0.5]}) == []  # 0 == 0.0
    assert diff_fingerprints(a, {**a, "extra": 1}) == ["extra"]
    assert "k: 20 -> 5" in store.describe_diff(a, b)


def test_file_hash_of_files_and_folders(tmp_path: Path) -> None:
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "model.pt").write_bytes(b"weights")
    (tmp_path / "m" / "config.json").write_text("{}")
    h = store.file_hash(tmp_path / "m")
    assert h == store.file_hash(tmp_path / "m") and len(h) == 64
    (tmp_path / "m" / "model.pt").write_bytes(b"weightz")
    assert store.file_hash(tmp_path / "m") != h
    with pytest.raises(store.UsageError, match="not a file"):
        store.file_hash(tmp_path / "missing")


# ------------------------------------------------------------------------------------ JsonlRun
def _write(path: Path, records: list[dict], fp: dict = FP, **kw) -> None:
    with JsonlRun(path, fp, kind="test", **kw) as run:
        for r in records:
            run.append(r)


def test_a_run_file_has_a_header_and_sealed_records(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    _write(path, [{"i": 0, "v": math.inf}, {"i": 1, "v": 0.5}])
    header, records, lines = read_run(path)
    assert header["kind"] == "test" and header["fingerprint"] == fingerprint(FP)
    assert records == [{"i": 0, "v": math.inf}, {"i": 1, "v": 0.5}] and len(lines) == 3
    assert not Path(f"{path}.lock").exists()  # the lock is released


def test_resume_continues_the_same_run_and_a_missing_file_starts_fresh(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    with JsonlRun(path, FP, kind="test", resume=True) as run:  # missing: fresh
        assert run.records == [] and not run.resumed
        run.append({"i": 0})
    with JsonlRun(path, FP, kind="test", resume=True) as run:
        assert run.resumed and run.records == [{"i": 0}]
        run.append({"i": 1})
    assert [r["i"] for r in read_run(path)[1]] == [0, 1]


@pytest.mark.parametrize(
    "key, value",
    [
        ("k", 5),
        ("band", "binomial"),
        ("p", 0.9),
        ("model", {"sha256": "cd" * 32}),
        ("data", {"name": "eth:hotel"}),
    ],
)
def test_resume_with_other_settings_is_refused_naming_the_key(
    tmp_path: Path, key: str, value: object
) -> None:
    path = tmp_path / "r.jsonl"
    _write(path, [{"i": 0}])
    before = path.read_bytes()
    with pytest.raises(RunMismatchError, match=rf"other settings \({key}") as err:
        JsonlRun(path, {**FP, key: value}, kind="test", resume=True)
    assert err.value.keys and err.value.keys[0].split(".")[0] == key
    assert path.read_bytes() == before


def test_no_overwrite_without_force_and_a_failing_forced_run_keeps_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    _write(path, [{"i": 0}])
    before = path.read_bytes()
    with pytest.raises(RunExistsError, match="already exists; use --resume .* or --force"):
        JsonlRun(path, FP, kind="test")
    with pytest.raises(RuntimeError), JsonlRun(path, {**FP, "k": 1}, kind="test", force=True):
        raise RuntimeError("the run fails before its first record")
    assert path.read_bytes() == before
    _write(path, [{"i": 5}], {**FP, "k": 1}, force=True)
    assert read_run(path)[1] == [{"i": 5}]


def test_a_torn_last_line_is_repaired(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    _write(path, [{"i": 0}, {"i": 1}])
    full = path.read_bytes()
    lines = full.splitlines(keepends=True)
    for torn in (lines[2][:-1], lines[2][: len(lines[2]) // 2], b'{"i": 1, "crc3\n'):
        path.write_bytes(lines[0] + lines[1] + torn)
        with JsonlRun(path, FP, kind="test", resume=True) as run:
            assert run.records == [{"i": 0}]
            assert path.read_bytes() == lines[0] + lines[1]  # cut back to the last good line
            run.append({"i": 1})
        assert path.read_bytes() == full


@pytest.mark.parametrize("where", [1, 2])
def test_a_tampered_line_is_refused_naming_file_and_line(tmp_path: Path, where: int) -> None:
    path = tmp_path / "r.jsonl"
    _write(path, [{"i": 0, "v": 1.5}, {"i": 1, "v": 2.5}, {"i": 2, "v": 3.5}])
    lines = path.read_text().splitlines(keepends=True)
    lines[where] = lines[where].replace(".5", ".7")
    path.write_text("".join(lines))
    before = path.read_bytes()
    with pytest.raises(CorruptRunError, match=rf"r.jsonl, line {where + 1}: checksum mismatch"):
        JsonlRun(path, FP, kind="test", resume=True)
    assert path.read_bytes() == before  # refused, not repaired or recomputed
    lines[where] = '{"i": 1}\n'  # valid JSON without a checksum
    path.write_text("".join(lines))
    with pytest.raises(CorruptRunError, match=rf"line {where + 1}: .*no 'crc32' checksum"):
        JsonlRun(path, FP, kind="test", resume=True)


def test_a_foreign_file_is_not_resumed(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    path.write_text('{"scene_id": 1}\n')
    with pytest.raises(CorruptRunError, match="line 1"):
        JsonlRun(path, FP, kind="test", resume=True)
    _write(tmp_path / "s.jsonl", [{"i": 0}])
    with pytest.raises(RunMismatchError, match="holds a 'test' run, not 'other'"):
        JsonlRun(tmp_path / "s.jsonl", FP, kind="other", resume=True)


def test_reorder_rewrites_in_the_given_order(tmp_path: Path) -> None:
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    _write(a, [{"i": 0}, {"i": 1}, {"i": 2}])
    with JsonlRun(b, FP, kind="test") as run:
        for i in (2, 0, 1):
            run.append({"i": i})
        run.reorder(lambda r: r["i"], [0, 1, 2])
    assert a.read_bytes() == b.read_bytes()


def test_streaming_to_stdout(capsys: pytest.CaptureFixture[str]) -> None:
    with JsonlRun("-", FP, kind="test") as run:
        run.append({"i": 0})
    out = capsys.readouterr().out
    header, records = jsonio.read_records(out)
    assert header["kind"] == "test" and records == [{"i": 0}]
    with pytest.raises(store.UsageError, match="--resume needs a regular output file"):
        JsonlRun("/dev/stdout", FP, kind="test", resume=True)


# ------------------------------------------------------------------------------------ atomic writes
def test_atomic_write_failure_leaves_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "table.md"
    atomic_write(path, "old\n")
    with pytest.raises(RuntimeError), store.staged(path) as tmp:
        tmp.write_text("half")
        raise RuntimeError("crash while writing")
    assert path.read_text() == "old\n" and sorted(p.name for p in tmp_path.iterdir()) == ["table.md"]
    atomic_write(path, b"new\n")
    assert path.read_text() == "new\n"


# ------------------------------------------------------------------------------------ lock
HOLD = textwrap.dedent("""
    import sys, time
    from trajcert.store import RunLock
    with RunLock(sys.argv[1]):
        print("locked", flush=True)
        time.sleep(60)
""")


def test_a_second_run_is_refused_while_the_lock_is_held(tmp_path: Path) -> None:
    lock = tmp_path / "out.jsonl.lock"
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(lock)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    try:
        assert proc.stdout.readline().strip() == "locked"
        with pytest.raises(RunLockedError, match=rf"another trajcert run \(pid {proc.pid}"):
            JsonlRun(tmp_path / "out.jsonl", FP, kind="test")
        assert not (tmp_path / "out.jsonl").exists()
    finally:
        proc.kill()
        proc.wait()
    # the holder died: its lock file is left behind and taken over
    assert lock.exists()
    _write(tmp_path / "out.jsonl", [{"i": 0}])
    assert not lock.exists()


def test_a_stale_lock_file_of_a_dead_pid_is_taken_over(tmp_path: Path) -> None:
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    lock = tmp_path / "x.lock"
    lock.write_text(f"{dead.stdout.strip()} host\n")
    with RunLock(lock) as held:
        assert held.held and lock.read_text().split()[0] == str(os.getpid())
        with pytest.raises(RunLockedError):
            RunLock(lock).acquire()  # a second holder in the same process is refused too
    assert not lock.exists()


# ------------------------------------------------------------------------------------ run folders
def test_run_dir_force_deletes_only_the_files_it_wrote(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with RunDir(out, FP, kind="t") as d:
        d.write_text("report.html", "<html/>")
        with d.jsonl("work/chunks.jsonl", kind="chunks") as run:
            run.append({"chunk": 0})
    (out / "work" / "mine.txt").write_text("a user's file")
    (out / "notes.md").write_text("a user's notes")
    with pytest.raises(RunExistsError, match="use --resume .* or --force"):
        RunDir(out, FP, kind="t")
    with RunDir(out, {**FP, "k": 3}, kind="t", force=True) as d:
        assert not (out / "report.html").exists() and not (out / "work" / "chunks.jsonl").exists()
        assert (out / "work" / "mine.txt").read_text() == "a user's file"
        assert (out / "notes.md").exists()


def test_run_dir_force_with_a_damaged_manifest_deletes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with RunDir(out, FP, kind="t") as d:
        d.write_text("report.html", "<html/>")
    manifest = out / RunDir.MANIFEST
    manifest.write_text(manifest.read_text().replace("report.html", "../../etc.html"))
    with pytest.raises(CorruptRunError, match="nothing was deleted"):
        RunDir(out, FP, kind="t", force=True)
    assert (out / "report.html").read_text() == "<html/>"


def test_run_dir_resume_checks_the_fingerprint(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with RunDir(out, FP, kind="t", resume=True) as d:  # nothing there: fresh
        assert not d.resumed
        with d.jsonl("chunks.jsonl", kind="chunks") as run:
            run.append({"chunk": 0})
    with pytest.raises(RunMismatchError, match=r"model\.sha256"):
        RunDir(out, {**FP, "model": {"sha256": "ef" * 32}}, kind="t", resume=True)
    with RunDir(out, FP, kind="t", resume=True) as d:
        assert d.resumed
        with d.jsonl("chunks.jsonl", kind="chunks") as run:
            assert run.records == [{"chunk": 0}]


def test_run_dir_refuses_unrecorded_outputs_and_streams(tmp_path: Path) -> None:
    (tmp_path / "summary.json").write_text("{}")
    with pytest.raises(RunExistsError, match="summary.json"):
        RunDir(tmp_path, FP, kind="t", outputs=["summary.json", "report.html"])
    with pytest.raises(store.UsageError, match="writes a folder"):
        RunDir("/dev/stdout", FP, kind="t")
    assert (tmp_path / "summary.json").read_text() == "{}"


def test_lock_is_released_when_a_run_dir_fails_to_open(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with RunDir(out, FP, kind="t") as d:
        d.write_text("a.txt", "x")
    with pytest.raises(RunMismatchError):
        RunDir(out, {**FP, "n": 1}, kind="t", resume=True)
    assert not (out / RunDir.LOCK).exists()
    t = time.time()
    with RunDir(out, FP, kind="t", resume=True):
        pass
    assert time.time() - t < 5
