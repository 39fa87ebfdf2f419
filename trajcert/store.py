"""The run store (DESIGN 11): every command's outputs, written so that runs are never lost or mixed.

* :func:`fingerprint` — the canonical settings of a run (every setting that changes a result: method,
  noise, n, alpha, k, band, p, radii, seeds, the model's file hash, the data's identity);
  :func:`diff_fingerprints` names the keys in which two fingerprints differ.
* :class:`JsonlRun` — an append-only JSON-lines output: a sealed header line with the fingerprint,
  then one sealed line per record (:func:`certify.jsonio.seal`: a CRC-32 per line). ``resume``
  continues only a run with the same fingerprint (:class:`RunMismatchError` naming the differing
  keys otherwise) and starts fresh when the file does not exist; a torn last line (an interrupted
  write) is cut off, a damaged or edited line anywhere else is refused (:class:`CorruptRunError`
  naming the file and line). An existing output is replaced only with ``force``
  (:class:`RunExistsError` otherwise), and only once the new run has its first record, so a run
  that fails before that leaves the old file byte for byte as it was.
* :func:`atomic_write` / :func:`staged` — whole files (tables, summaries, reports, configs, npz
  caches) written to a temporary file in the same folder, fsynced and renamed over the target.
* :class:`RunLock` — a lock file (``fcntl.flock``; the holder's pid inside) that refuses a second
  concurrent run on the same output (:class:`RunLockedError`); a lock left by a dead process is
  taken over, and the lock is released when the run ends (or its process dies).
* :class:`RunDir` — a run folder (experiment, audit): ``DIR/manifest.jsonl`` (a :class:`JsonlRun`
  whose header holds the folder's fingerprint and whose records name every file the run wrote),
  the lock ``DIR/.trajcert.lock``; ``force`` deletes only the files the manifest lists.
* ``--out -`` / ``--out /dev/stdout`` (:func:`is_stream`): a :class:`JsonlRun` streams its lines
  (no lock, no rename, no resume); folder runs refuse it.

All errors about usage or input are :class:`UsageError` (a ValueError): the command line prints
the message and exits with status 2.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import hashlib
import json
import os
import socket
import sys
import tempfile
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from certify.jsonio import HEADER_KEY, decode, dumps, encode, loads, seal, unseal

__all__ = [
    "FORMAT_VERSION",
    "CorruptRunError",
    "JsonlRun",
    "RunDir",
    "RunExistsError",
    "RunFile",
    "RunLock",
    "RunLockedError",
    "RunMismatchError",
    "UsageError",
    "array_hash",
    "atomic_write",
    "decode",
    "describe_diff",
    "diff_fingerprints",
    "dumps",
    "encode",
    "file_hash",
    "fingerprint",
    "is_stream",
    "loads",
    "read_run",
    "scenes_hash",
    "staged",
]

#: version of the run-file format (the header's ``trajcert_run`` value)
FORMAT_VERSION = 1


# ------------------------------------------------------------------------------------ errors
class UsageError(ValueError):
    """Bad usage or input: the command line prints the message (no traceback) and exits 2."""


class RunExistsError(UsageError):
    """The output already exists and neither ``--resume`` nor ``--force`` was given."""


class RunMismatchError(UsageError):
    """``--resume`` on an output written with other settings; :attr:`keys` names the differences."""

    def __init__(self, message: str, keys: Sequence[str] = ()) -> None:
        super().__init__(message)
        self.keys = list(keys)


class CorruptRunError(UsageError):
    """A run file whose line (other than a torn last one) is damaged, edited or not a run file."""


class RunLockedError(UsageError):
    """Another live process holds the output's lock."""


# ------------------------------------------------------------------------------------ fingerprints
def fingerprint(settings: Mapping[str, Any]) -> dict[str, Any]:
    """The canonical, JSON-ready form of a run's settings (keys sorted at every level, tuples and
    arrays as lists, non-finite floats as "inf"/"-inf"/"nan"; :func:`certify.jsonio.encode`).

    Put in it every setting that changes a result: method, noise, sigma, n, alpha, k, band, p,
    radii, seeds, chunk sizes, the model's identity (:func:`file_hash` of its files) and the data's
    (name, split, :func:`scenes_hash`). Two runs with equal fingerprints produce the same records.
    """
    if not isinstance(settings, Mapping):
        raise TypeError(f"fingerprint: expected a mapping of settings, got {type(settings).__name__}")
    return json.loads(dumps(settings, sort_keys=True))  # canonical: sorted keys, exact floats


def diff_fingerprints(a: Mapping[str, Any], b: Mapping[str, Any]) -> list[str]:
    """Dotted keys (``"model.sha256"``, ``"radii"``) whose values differ between two fingerprints,
    sorted; a key present in only one of them counts as different. Empty: the same run."""
    return [key for key, _, _ in _diff(encode(a), encode(b), "")]


def describe_diff(a: Mapping[str, Any], b: Mapping[str, Any], limit: int = 6) -> str:
    """``"k: 20 -> 5; band: 'dkw' -> 'binomial'"``: the first ``limit`` differences, old -> new."""
    parts = [f"{key}: {_short(x)} -> {_short(y)}" for key, x, y in _diff(encode(a), encode(b), "")]
    more = f"; and {len(parts) - limit} more" if len(parts) > limit else ""
    return "; ".join(parts[:limit]) + more


_MISSING = "<absent>"


def _diff(a: Any, b: Any, prefix: str) -> list[tuple[str, Any, Any]]:
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[tuple[str, Any, Any]] = []
        for k in sorted(set(a) | set(b)):
            key = f"{prefix}.{k}" if prefix else k
            if k not in a or k not in b:
                out.append((key, a.get(k, _MISSING), b.get(k, _MISSING)))
            else:
                out += _diff(a[k], b[k], key)
        return out
    same = (
        a == b
        and type(a) is type(b)
        or (
            isinstance(a, (int, float))
            and isinstance(b, (int, float))
            and not isinstance(a, bool)
            and not isinstance(b, bool)
            and a == b
        )
    )
    return [] if same else [(prefix or "<root>", a, b)]


def _short(x: Any) -> str:
    if isinstance(x, str) and len(x) > 40:  # a hash: its first digits tell two apart
        return repr(x[:12] + "...")
    text = repr(x)
    return text if len(text) <= 60 else text[:57] + "..."


def file_hash(path: str | os.PathLike) -> str:
    """SHA-256 (hex) of a file's bytes; for a folder, of the sorted relative names and hashes of
    every regular file in it (a checkpoint folder: ``model.pt`` and ``config.json``)."""
    p = Path(path)
    if p.is_dir():
        h = hashlib.sha256()
        for q in sorted(q for q in p.rglob("*") if q.is_file()):
            h.update(q.relative_to(p).as_posix().encode() + b"\0" + file_hash(q).encode() + b"\n")
        return h.hexdigest()
    if not p.is_file():
        raise UsageError(f"file_hash: {p} is not a file or folder")
    h = hashlib.sha256()
    with open(p, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def array_hash(*arrays: Any) -> str:
    """SHA-256 (hex) of arrays (numpy, torch or nested lists): dtype, shape and bytes of each."""
    h = hashlib.sha256()
    for a in arrays:
        if hasattr(a, "detach"):
            a = a.detach().cpu().numpy()
        x = np.ascontiguousarray(np.asarray(a))
        if x.dtype == object:
            raise TypeError("array_hash: expected numeric arrays, got an object array")
        h.update(f"{x.dtype.str}{x.shape}".encode())
        h.update(x.tobytes())
    return h.hexdigest()


def scenes_hash(scenes: Any) -> str:
    """SHA-256 (hex) of a :class:`trajectories.scene.Scenes` batch: every array field (pasts,
    futures, ids, info arrays) and every scalar field, in field order. Equal hashes: the same data."""
    h = hashlib.sha256()
    fields = dataclasses.fields(scenes) if dataclasses.is_dataclass(scenes) else []
    if not fields:
        raise TypeError(f"scenes_hash: expected a Scenes dataclass, got {type(scenes).__name__}")
    for f in fields:
        value = getattr(scenes, f.name)
        h.update(f.name.encode() + b"=")
        if isinstance(value, Mapping):
            for k in sorted(value):
                h.update(str(k).encode() + b":" + _value_hash(value[k]).encode())
        else:
            h.update(_value_hash(value).encode())
    return h.hexdigest()


def _value_hash(value: Any) -> str:
    if hasattr(value, "detach") or isinstance(value, np.ndarray):
        return array_hash(value)
    try:
        text = dumps(value, sort_keys=True)
    except TypeError:
        text = repr(value)
    return hashlib.sha256(text.encode()).hexdigest()


# ------------------------------------------------------------------------------------ whole files
_STDOUT_NAMES = {"-", "/dev/stdout", "/dev/fd/1", "/proc/self/fd/1"}


def is_stream(path: str | os.PathLike) -> bool:
    """True for ``-``, ``/dev/...`` and ``/proc/...`` paths and existing non-regular files (a pipe,
    a terminal): outputs that are streamed, never locked, renamed, re-read or resumed."""
    text = os.fspath(path)
    if text in _STDOUT_NAMES or text.startswith(("/dev/", "/proc/")):
        return True
    p = Path(text)
    return p.exists() and not p.is_dir() and not p.is_file()


def _fsync_dir(directory: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def staged(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path beside ``path`` (same suffix) for writers that need a file name
    (``np.savez``, ``savefig``); on a clean exit it is fsynced and renamed over ``path``, on an
    exception it is removed and ``path`` is untouched."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(
        prefix=f".{target.stem}.", suffix=f".tmp{target.suffix}", dir=target.parent
    )
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, target)
        _fsync_dir(target.parent)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write(path: str | os.PathLike, data: str | bytes) -> None:
    """Write a whole file atomically: temp file in the same folder, fsync, ``os.replace``. Readers
    see the old or the new content, never a part; a failure leaves the old file as it was. A
    stream path (:func:`is_stream`) is written directly."""
    raw = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    if is_stream(path):
        _stream_write(os.fspath(path), raw)
        return
    with staged(path) as tmp:
        tmp.write_bytes(raw)


def _stream_write(path: str, raw: bytes) -> None:
    if path in _STDOUT_NAMES:
        sys.stdout.flush()
        sys.stdout.buffer.write(raw) if hasattr(sys.stdout, "buffer") else sys.stdout.write(raw.decode())
        sys.stdout.flush()
    else:
        with open(path, "wb") as f:
            f.write(raw)


# ------------------------------------------------------------------------------------ lock
class RunLock:
    """An exclusive lock on an output, held in the lock file ``path`` (``fcntl.flock``).

    ``acquire`` raises :class:`RunLockedError` (naming the holder's pid) while another process
    holds it; a lock file left by a process that died is simply taken over (the kernel drops a dead
    process's flock). ``release`` (or leaving the ``with`` block) removes the lock file.
    """

    def __init__(self, path: str | os.PathLike, what: str | None = None) -> None:
        self.path = Path(path)
        self.what = what or str(self.path)
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> RunLock:
        if self._fd is not None:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(100):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as err:
                holder = os.pread(fd, 200, 0).decode("utf-8", "replace").split()
                os.close(fd)
                if err.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                    raise
                pid = holder[0] if holder else "unknown"
                raise RunLockedError(
                    f"{self.what} is being written by another trajcert run (pid {pid}, lock file {self.path}); "
                    "wait for it to finish or use another --out"
                ) from None
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # the previous holder removed the file between our open and lock: retry
                os.close(fd)
                continue
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)
            self._fd = fd
            return self
        raise RunLockedError(f"{self.what}: could not take the lock file {self.path}")  # pragma: no cover

    def release(self) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        os.close(self._fd)  # closing drops the flock
        self._fd = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:  # pragma: no cover - safety net
        with contextlib.suppress(Exception):
            self.release()


# ------------------------------------------------------------------------------------ JSON-lines runs
def _header(kind: str, fp: Mapping[str, Any]) -> dict[str, Any]:
    return {HEADER_KEY: FORMAT_VERSION, "kind": kind, "fingerprint": fp}


def read_run(
    path: str | os.PathLike, *, repair: bool = False
) -> tuple[dict[str, Any] | None, list[dict[str, Any]], list[str]]:
    """(header, records, raw lines) of a run file written by :class:`JsonlRun`.

    A torn last line (no newline, or not JSON: an interrupted write) is dropped, and with
    ``repair=True`` cut off the file. Any other damaged line, a line whose checksum does not match,
    or a file that does not start with a run header raises :class:`CorruptRunError` naming the file
    and the line. ``header`` is None for an empty file (or one whose only line was torn). Records
    are decoded (:func:`certify.jsonio.decode`); raw lines are the exact text (for rewriting).
    """
    p = Path(path)
    data = p.read_bytes()
    lines = data.splitlines(keepends=True)
    good: list[str] = []
    records: list[dict[str, Any]] = []
    header: dict[str, Any] | None = None
    keep = 0  # bytes of the good prefix
    head = f'{{"{HEADER_KEY}":'.encode()
    for i, raw in enumerate(lines):
        # a torn tail is only ever the last line, and a torn first line is a prefix of a header:
        # anything else (a foreign file) is refused, never cut
        last = i == len(lines) - 1 and (i > 0 or head.startswith(raw[: len(head)]))
        try:
            line = raw.decode("utf-8")
        except UnicodeDecodeError:
            line = None
        if line is None or not line.endswith("\n"):
            if last:
                break  # torn tail
            raise CorruptRunError(
                f"{p}, line {i + 1}: not a complete UTF-8 line; the file is not a trajcert "
                "run file or was damaged, and is not used"
            )
        try:
            rec = unseal(line)
        except ValueError as err:
            if last and _not_json(line):
                break  # torn tail that happened to end in a newline
            if i == 0:
                raise CorruptRunError(
                    f"{p}, line 1: not a trajcert run file ({err}); "
                    "use another --out, or --force to replace it"
                ) from None
            raise CorruptRunError(
                f"{p}, line {i + 1}: {err}; the file was changed or damaged after it was written and is not used "
                "(move it away, or use --force to replace it)"
            ) from None
        if i == 0:
            if HEADER_KEY not in rec:
                raise CorruptRunError(
                    f"{p}, line 1: not a trajcert run file (no header line); "
                    "use another --out, or --force to replace it"
                )
            header = rec
        elif HEADER_KEY in rec:
            raise CorruptRunError(f"{p}, line {i + 1}: a second header line; two runs were mixed in one file")
        else:
            records.append(decode(rec))
        good.append(line)
        keep += len(raw)
    if repair and keep != len(data):
        with open(p, "rb+") as f:
            f.truncate(keep)
            f.flush()
            os.fsync(f.fileno())
    return header, records, good


def _not_json(line: str) -> bool:
    try:
        json.loads(line)
    except ValueError:
        return True
    return False


class JsonlRun:
    """An append-only JSON-lines output with the run's fingerprint in its header line.

    Parameters
    ----------
    path : the output file, or ``-`` / ``/dev/stdout`` to stream (:func:`is_stream`).
    fingerprint : the run's settings (:func:`fingerprint` is applied).
    kind : what writes it (``"certify"``, ``"audit-chunks"``, ...): part of the header.
    resume : continue an existing file with the same kind and fingerprint (its records are in
        :attr:`records`); a missing file starts fresh. Refused for streams.
    force : replace an existing file (once the first record is appended or the run is closed).
    lock : hold :class:`RunLock` on ``path + ".lock"`` while open (a :class:`RunDir` locks for it).
    fsync : fsync after every appended line (default).

    Use as a context manager: leaving the block normally creates the file (header only when no
    record was appended); leaving it with an exception writes nothing more and releases the lock.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        fingerprint_: Mapping[str, Any],
        *,
        kind: str,
        resume: bool = False,
        force: bool = False,
        lock: bool = True,
        fsync: bool = True,
    ) -> None:
        self.path = Path(os.fspath(path))
        self.kind = kind
        self.fingerprint = fingerprint(fingerprint_)
        self.stream = is_stream(path)
        self.fsync = fsync
        self.records: list[dict[str, Any]] = []
        self._lines: list[str] = []
        self._file: IO[str] | None = None
        self._pending_replace = True  # the file is (re)created at the first write
        self._closed = False
        self.resumed = False
        self.lock = None if (self.stream or not lock) else RunLock(Path(f"{self.path}.lock"), str(self.path))
        if self.stream:
            if resume:
                raise UsageError(f"--resume needs a regular output file, not the stream {self.path}")
            return
        if self.path.is_dir():
            raise UsageError(f"output {self.path} is a folder; expected a file")
        if self.lock is not None:
            self.lock.acquire()
        try:
            self._open_existing(resume, force)
        except BaseException:
            self._release()
            raise

    def _open_existing(self, resume: bool, force: bool) -> None:
        if not self.path.exists():
            return
        if not resume:
            if not force:
                raise RunExistsError(
                    f"output {self.path} already exists; use --resume to continue it or --force to replace it"
                )
            return  # replaced lazily
        header, records, lines = read_run(self.path, repair=True)
        if header is None:  # empty, or only a torn header: nothing to continue
            return
        if header.get(HEADER_KEY) != FORMAT_VERSION:
            raise RunMismatchError(
                f"--resume: {self.path} was written in run-file format {header.get(HEADER_KEY)!r}, this version "
                f"writes {FORMAT_VERSION}; use another --out, or --force to replace it",
                [HEADER_KEY],
            )
        if header.get("kind") != self.kind:
            raise RunMismatchError(
                f"--resume: {self.path} holds a {header.get('kind')!r} run, not {self.kind!r}; "
                "use another --out, or --force to replace it",
                ["kind"],
            )
        old = header.get("fingerprint", {})
        keys = diff_fingerprints(old, self.fingerprint)
        if keys:
            raise RunMismatchError(
                f"--resume: {self.path} was written with other settings ({describe_diff(old, self.fingerprint)}); "
                "use the same settings, another --out, or --force to replace it",
                keys,
            )
        self.records, self._lines = records, lines[1:]
        self._pending_replace = False
        self.resumed = True

    # ---------------------------------------------------------------- writing
    def _header_line(self) -> str:
        return seal(_header(self.kind, self.fingerprint))

    def _ensure_open(self, first: str = "") -> None:
        if self._file is not None:
            if first:
                self._write(first)
            return
        if self.stream:
            to_stdout = os.fspath(self.path) in _STDOUT_NAMES
            self._file = sys.stdout if to_stdout else open(self.path, "w", encoding="utf-8")  # noqa: SIM115
            self._write(self._header_line() + first)
            return
        if self._pending_replace:
            atomic_write(self.path, self._header_line() + first)
            self._pending_replace = False
            first = ""
        self._file = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 (closed in close())
        if first:
            self._write(first)

    def _write(self, text: str) -> None:
        assert self._file is not None
        self._file.write(text)
        self._file.flush()
        if self.fsync and not self.stream:
            os.fsync(self._file.fileno())

    def append(self, record: Mapping[str, Any]) -> None:
        """Seal ``record`` (:func:`certify.jsonio.seal`) and append it as one line, flushed."""
        if self._closed:
            raise ValueError(f"JsonlRun {self.path}: already closed")
        line = seal(record)
        self._ensure_open(line)
        self.records.append(loads(dumps(record)))  # as read back on resume
        self._lines.append(line)

    def reorder(self, key: Callable[[dict[str, Any]], Any], order: Sequence[Any]) -> None:
        """Rewrite the file (atomically, header first) with its records sorted by the position of
        ``key(record)`` in ``order``, so that a resumed run ends byte-identical to an uninterrupted
        one. ValueError if a record's key is not in ``order``. A stream must already be in order."""
        pos = {k: i for i, k in enumerate(order)}
        keys = [key(r) for r in self.records]
        missing = [k for k in keys if k not in pos]
        if missing:
            raise ValueError(
                f"{self.path}: records {missing[:5]} are not among this run's {len(order)} items"
            )
        perm = sorted(range(len(keys)), key=lambda i: pos[keys[i]])
        if perm == list(range(len(keys))):
            return
        if self.stream:
            raise ValueError(f"{self.path}: a streamed run cannot be reordered")
        self._close_file()
        self.records = [self.records[i] for i in perm]
        self._lines = [self._lines[i] for i in perm]
        atomic_write(self.path, self._header_line() + "".join(self._lines))
        self._pending_replace = False

    def _close_file(self) -> None:
        if self._file is not None and self._file is not sys.stdout:
            self._file.close()
        self._file = None

    def _release(self) -> None:
        if self.lock is not None:
            self.lock.release()

    def close(self) -> None:
        """Create the file if nothing was written yet (header only), close it, release the lock."""
        if self._closed:
            return
        try:
            self._ensure_open()
            self._close_file()
        finally:
            self._closed = True
            self._release()

    def abort(self) -> None:
        """Close without creating anything more (an existing output stays as it is)."""
        if self._closed:
            return
        self._close_file()
        self._closed = True
        self._release()

    def __enter__(self) -> JsonlRun:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


#: another name of :class:`JsonlRun` (the run store's one append-only file type)
RunFile = JsonlRun


# ------------------------------------------------------------------------------------ run folders
class RunDir:
    """A run folder with a manifest of the files the run wrote and a lock.

    ``DIR/manifest.jsonl`` is a :class:`JsonlRun` (kind ``"<kind>-manifest"``) whose header holds
    the folder's fingerprint and whose records are ``{"file": relative path}``, each appended
    *before* the file is written. ``resume`` continues a folder with the same fingerprint
    (:class:`RunMismatchError` naming the keys otherwise; a folder without manifest starts fresh);
    without ``resume`` or ``force`` a folder holding a manifest or any of ``outputs`` is refused;
    ``force`` deletes the files the manifest lists (nothing else: files the tool did not write are
    never deleted) and starts fresh. ``DIR/.trajcert.lock`` refuses a concurrent run.
    """

    MANIFEST = "manifest.jsonl"
    LOCK = ".trajcert.lock"

    def __init__(
        self,
        path: str | os.PathLike,
        fingerprint_: Mapping[str, Any],
        *,
        kind: str,
        resume: bool = False,
        force: bool = False,
        outputs: Iterable[str] = (),
    ) -> None:
        if is_stream(path):
            raise UsageError(
                f"--out {os.fspath(path)}: this command writes a folder of files; "
                "give a folder path (streaming to standard output is not possible)"
            )
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise UsageError(f"--out {self.path} is a file; expected a folder")
        self.kind = kind
        self.fingerprint = fingerprint(fingerprint_)
        self.path.mkdir(parents=True, exist_ok=True)
        self.lock = RunLock(self.path / self.LOCK, str(self.path))
        self.lock.acquire()
        self.files: set[str] = set()
        try:
            self.resumed = self._open(resume, force, list(outputs))
        except BaseException:
            self.lock.release()
            raise

    def _open(self, resume: bool, force: bool, outputs: list[str]) -> bool:
        manifest = self.path / self.MANIFEST
        kind = f"{self.kind}-manifest"
        if manifest.exists() and not resume:
            if not force:
                raise RunExistsError(
                    f"{self.path} already holds a {self.kind} run ({manifest}); use --resume to "
                    "continue it or --force to replace it"
                )
            self._delete_recorded(manifest)
        elif not manifest.exists() and not force:
            existing = [o for o in outputs if (self.path / o).exists()]
            if existing:
                raise RunExistsError(
                    f"{self.path} already holds {', '.join(existing)} (not from a recorded run); "
                    "use --force to overwrite them, or another --out"
                )
        self.manifest = JsonlRun(
            manifest, self.fingerprint, kind=kind, resume=resume, force=force, lock=False
        )
        self.files = {str(r["file"]) for r in self.manifest.records}
        return self.manifest.resumed

    def _delete_recorded(self, manifest: Path) -> None:
        try:
            _, records, _ = read_run(manifest, repair=False)
        except CorruptRunError as err:
            raise CorruptRunError(
                f"--force: {err} — so it cannot tell which files the earlier run wrote; nothing was deleted "
                f"(remove {self.path} by hand, or use another --out)"
            ) from None
        names = sorted({str(r["file"]) for r in records}, reverse=True)
        for name in names:
            target = (self.path / name).resolve()
            if self.path.resolve() not in target.parents:
                raise CorruptRunError(
                    f"{manifest}: lists {name!r}, outside {self.path}; not deleting anything"
                )
        for name in names:
            (self.path / name).unlink(missing_ok=True)
        for name in names:  # folders the run created and left empty
            parent = (self.path / name).parent
            while parent != self.path and parent.is_dir() and not any(parent.iterdir()):
                parent.rmdir()
                parent = parent.parent
        manifest.unlink()

    def register(self, name: str | os.PathLike) -> Path:
        """Record ``name`` (relative to the folder) in the manifest; returns its path."""
        rel = Path(name)
        if rel.is_absolute():
            rel = rel.relative_to(self.path)
        text = rel.as_posix()
        if text not in self.files:
            self.manifest.append({"file": text})
            self.files.add(text)
        return self.path / rel

    def write_text(self, name: str, text: str) -> Path:
        """Register and atomically write a text file; returns its path."""
        path = self.register(name)
        atomic_write(path, text)
        return path

    def write_bytes(self, name: str, data: bytes) -> Path:
        path = self.register(name)
        atomic_write(path, data)
        return path

    @contextlib.contextmanager
    def staged(self, name: str) -> Iterator[Path]:
        """Register ``name`` and yield a temporary path renamed over it on success (:func:`staged`)."""
        path = self.register(name)
        with staged(path) as tmp:
            yield tmp

    def jsonl(self, name: str, *, kind: str, fsync: bool = True) -> JsonlRun:
        """A :class:`JsonlRun` in the folder, with the folder's fingerprint, resumed with the folder."""
        path = self.register(name)
        return JsonlRun(
            path, self.fingerprint, kind=kind, resume=self.resumed, force=True, lock=False, fsync=fsync
        )

    def append_text(self, name: str, text: str) -> None:
        """Register and append to a text file (a log)."""
        path = self.register(name)
        with open(path, "a", encoding="utf-8") as f:
            f.write(text)

    def close(self) -> None:
        self.manifest.close()
        self.lock.release()

    def abort(self) -> None:
        self.manifest.abort()
        self.lock.release()

    def __enter__(self) -> RunDir:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def resumed_scene_ids(run: JsonlRun, ids: Sequence[int], out: str | os.PathLike) -> set[int]:
    """The scene ids a resumed per-scene run already holds; :class:`RunMismatchError` when a line
    holds a scene that is not among ``ids`` (another data set, split or subset)."""
    wanted = {int(i) for i in ids}
    for number, rec in enumerate(run.records, start=2):
        if int(rec["scene_id"]) not in wanted:
            raise RunMismatchError(
                f"--resume: line {number} of {os.fspath(out)} holds scene_id {rec['scene_id']}, which is not "
                f"among this run's {len(wanted)} scenes (different data, split or --max-scenes?)",
                ["scene_id"],
            )
    return {int(r["scene_id"]) for r in run.records}
