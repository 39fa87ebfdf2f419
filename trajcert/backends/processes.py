"""The local process-pool backend: tasks in worker processes on this machine (no network, no server).

* ``workers`` processes are started with the ``spawn`` method (nothing of the driver's state is
  inherited but what is passed: safe with torch and with threads in the driver), once per backend:
  they serve every map until :meth:`ProcessBackend.close` (a worker's start, importing torch, costs
  seconds). :meth:`ProcessBackend.start` starts them early, importing the named modules, so that
  this overlaps the driver's own work. A map's shared object is pickled **once** in the driver and
  unpickled once per worker, which keeps it for every task of the map. A shared object that cannot
  be pickled (e.g. a user's model built as a closure) runs that map in the driver instead, with a
  ``RuntimeWarning`` saying so: the same results, one core.
* Every worker computes with ``threads`` torch threads (default 1) and ``OMP_WAIT_POLICY=PASSIVE``
  (inherited from the driver's environment where the CLI set it); the driver computes with the same
  thread count where it runs tasks itself (``workers = 1``: no process is started). Together with
  the tasks' own seeds (fixed per chunk or scene), the results are the same, byte for byte, whatever
  the worker count: floating-point reductions depend on the thread count, not on the process.
* Workers ignore SIGINT: a Ctrl-C reaches the driver, which stops (unfinished tasks are cancelled
  and the workers ended); what it already wrote is kept.
* A task whose worker died (killed, out of memory) is resubmitted on a fresh pool up to ``retries``
  times, then reported as a :class:`TaskFailure` naming its items. Where several tasks were in
  flight when the pool broke, none is charged an attempt: they go again one at a time until each has
  finished or died alone, so a task is never failed for another task's death; an exception raised by the task
  itself is deterministic (same seeds, same inputs) and is reported at once. The other tasks'
  results are kept.

It only maps, retries and reports, like :class:`~trajcert.backends.serial.SerialBackend` and
:class:`~trajcert.backends.ray_backend.RayBackend`: what a task computes is its study's business.
"""

from __future__ import annotations

import contextlib
import functools
import os
import pickle
import warnings
from collections.abc import Generator, Hashable, Iterator, Sequence
from typing import Any

from trajcert.backends.base import Task, TaskFailure, TaskFn, check_map_args, progress_bar, show_counts

__all__ = ["ProcessBackend", "available_cores", "fixed_threads", "resolve_workers"]

#: per worker process: the shared objects of the last maps, by map number (each unpickled once)
_SHARED: dict[int, Any] = {}
_SHARED_KEEP = 2


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity mask where the OS has one), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def resolve_workers(workers: int | str | None) -> int:
    """``"auto"`` (or None) -> :func:`available_cores`; an integer >= 1 as it is. ValueError otherwise."""
    if workers is None or workers == "auto":
        return available_cores()
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f'workers: expected an integer >= 1 or "auto", got {workers!r}')
    return workers


@contextlib.contextmanager
def fixed_threads(threads: int) -> Iterator[None]:
    """Torch computes with ``threads`` intra-op threads inside the block (restored after)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _init_worker(threads: int) -> None:
    """A worker's start: ignore SIGINT (the driver handles Ctrl-C), fix torch's thread count."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch is imported in this process
    import torch

    torch.set_num_threads(threads)


def _import(modules: tuple[str, ...]) -> int:
    """A warm-up task: import ``modules`` (what the coming tasks need); the worker's pid."""
    import importlib

    for name in modules:
        importlib.import_module(name)
    return os.getpid()


def _at_threads(fn: TaskFn, threads: int, shared: Any, payload: Any) -> Any:
    """``fn(shared, payload)`` computed at ``threads`` torch threads (a task run in the driver)."""
    with fixed_threads(threads):
        return fn(shared, payload)


def _run_task(fn: TaskFn, key: int, blob: bytes, payload: Any) -> Any:
    if key not in _SHARED:
        while len(_SHARED) >= _SHARED_KEEP:
            _SHARED.pop(next(iter(_SHARED)))
        _SHARED[key] = pickle.loads(blob)
    return fn(_SHARED[key], payload)


def _check_fn(fn: TaskFn) -> None:
    module, name = getattr(fn, "__module__", None), getattr(fn, "__qualname__", "")
    if not module or "." in name or "<" in name or module == "__main__":
        raise ValueError(
            f"ProcessBackend: the task function {fn!r} must be a module-level function of an importable "
            "module (spawned workers import it by name), not a lambda, closure or a function of __main__"
        )


class ProcessBackend:
    """Tasks in ``workers`` local processes (``"auto"``: one per available core), each computing with
    ``threads`` torch threads; ``workers = 1`` runs the tasks in this process at ``threads`` threads
    (the same numbers, without the start-up cost). Results come as tasks finish, or in task order
    with ``ordered=True``. ``fail_fast`` (as the serial backend's): an exception raised by a task
    propagates at once instead of being reported as a :class:`TaskFailure`."""

    name = "processes"

    def __init__(self, workers: int | str | None = "auto", threads: int = 1, fail_fast: bool = False) -> None:
        self.workers = resolve_workers(workers)
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"ProcessBackend: threads must be an integer >= 1, got {threads!r}")
        self.threads = threads
        self.fail_fast = fail_fast
        self._executor: Any = None
        self._maps = 0

    def start(self, modules: Sequence[str] = ()) -> None:
        """Start the workers now (no-op with one worker, or when they run) and have each import
        ``modules`` in the background, so that their start overlaps the driver's work."""
        if self.workers == 1 or self._executor is not None:
            return
        pool = self._pool()
        for _ in range(self.workers):
            pool.submit(_import, tuple(modules))

    def _pool(self) -> Any:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        if self._executor is None:
            self._executor = ProcessPoolExecutor(
                max_workers=self.workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_init_worker,
                initargs=(self.threads,),
            )
        return self._executor

    def _abort(self) -> None:
        """End the workers now (a broken pool, or a map stopped with tasks still running)."""
        if self._executor is not None:
            _stop(self._executor)
            self._executor = None

    def map_tasks(
        self,
        fn: TaskFn,
        tasks: Sequence[Task],
        *,
        shared: Any = None,
        max_in_flight: int | None = None,
        retries: int = 3,
        ordered: bool = False,
        progress: bool = False,
        desc: str = "tasks",
        initial: int = 0,
    ) -> Generator[tuple[Hashable, Any], None, None]:
        """Yield ``(task_id, result | TaskFailure)`` for every task (the :class:`Backend` protocol)."""
        _check_fn(fn)
        check_map_args("ProcessBackend", retries, max_in_flight)
        tasks = list(tasks)
        if not tasks:
            return
        in_process = self.workers == 1 or (len(tasks) == 1 and self._executor is None)
        blob = b""
        if not in_process:
            try:
                blob = pickle.dumps(shared, protocol=pickle.HIGHEST_PROTOCOL)  # once per map
            except (pickle.PicklingError, AttributeError, TypeError) as err:
                warnings.warn(
                    f"ProcessBackend ({desc}): the map's shared inputs cannot be sent to worker processes "
                    f"({type(err).__name__}: {err}); its {len(tasks)} task(s) run in this process instead, "
                    f"at {self.threads} torch thread(s): the same results, without the second core. A model "
                    "built inside a function (a closure) cannot be pickled; define its class or function at "
                    "module level to use the workers",
                    RuntimeWarning,
                    stacklevel=2,
                )
                in_process = True
        if in_process:
            from trajcert.backends.serial import SerialBackend

            yield from SerialBackend(self.fail_fast).map_tasks(
                functools.partial(_at_threads, fn, self.threads),
                tasks,
                shared=shared,
                progress=progress,
                desc=desc,
                initial=initial,
            )
            return
        bar = progress_bar(initial + len(tasks), desc=desc, enabled=progress, initial=initial)
        try:
            yield from self._pooled(fn, tasks, blob, max_in_flight or 2 * self.workers, retries, ordered, bar)
        finally:
            bar.close()

    def _pooled(
        self,
        fn: TaskFn,
        tasks: list[Task],
        blob: bytes,
        limit: int,
        retries: int,
        ordered: bool,
        bar: Any,
    ) -> Generator[tuple[Hashable, Any], None, None]:
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        self._maps += 1
        key = self._maps
        attempts = [0] * len(tasks)
        suspects: set[int] = set()  # in flight when a pool broke among several: not yet charged
        queue = list(range(len(tasks)))  # indices still to submit, in task order
        pending: dict[Any, int] = {}
        buffer: dict[int, Any] = {}
        finished = oldest = failed = 0
        clean = False
        try:
            while finished < len(tasks):
                pool = self._pool()
                # after a pool broke with several tasks in flight, the suspects run one at a time, so
                # that the next death is charged to the task that caused it and no other
                cap = 1 if suspects else limit
                while queue and len(pending) < cap and (not ordered or queue[0] < oldest + limit):
                    index = queue.pop(0)
                    attempts[index] += 1
                    pending[pool.submit(_run_task, fn, key, blob, tasks[index].payload)] = index
                show_counts(bar, len(pending), failed)
                done, _ = wait(list(pending), return_when=FIRST_COMPLETED)
                results: list[tuple[int, Any]] = []
                broken = False
                for future in done:
                    index = pending.pop(future)
                    err = future.exception()
                    if isinstance(err, BrokenProcessPool):
                        broken = True
                        pending[future] = index  # handled with the pool's other unfinished tasks below
                    elif err is not None:
                        if self.fail_fast:
                            raise err
                        task = tasks[index]
                        failure = TaskFailure(
                            task.task_id, task.items, type(err).__name__, str(err), attempts[index], err
                        )
                        results.append((index, failure))
                    else:
                        results.append((index, future.result()))
                if broken:  # a worker died; with one task in flight it is that task's attempt, with
                    # several the culprit is unknown: none is charged, all go again one at a time
                    self._abort()
                    inflight = sorted(pending.values())
                    pending.clear()
                    if len(inflight) > 1:
                        for index in inflight:
                            attempts[index] -= 1
                        suspects.update(inflight)
                        queue.extend(inflight)
                    elif attempts[inflight[0]] <= retries:
                        queue.append(inflight[0])
                    else:
                        index = inflight[0]
                        suspects.discard(index)
                        task = tasks[index]
                        message = f"a worker process died; gave up after {attempts[index]} attempt(s)"
                        failure = TaskFailure(
                            task.task_id, task.items, "BrokenProcessPool", message, attempts[index], None
                        )
                        results.append((index, failure))
                    queue.sort()
                for index, result in sorted(results, key=lambda r: r[0]):
                    suspects.discard(index)
                    failed += isinstance(result, TaskFailure)
                    finished += 1
                    bar.update(1)
                    if ordered:
                        buffer[index] = result
                    else:
                        yield tasks[index].task_id, result
                show_counts(bar, len(pending), failed)
                while ordered and oldest in buffer:
                    yield tasks[oldest].task_id, buffer.pop(oldest)
                    oldest += 1
            clean = True
        finally:
            if not clean and pending:  # stopped early (Ctrl-C, an error, the caller closed the map)
                self._abort()

    def close(self) -> None:
        """End the workers (they finish nothing more; a map in progress was already stopped)."""
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None

    def __enter__(self) -> ProcessBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _stop(pool: Any) -> None:
    """Cancel what was not started and end the workers (also those in the middle of a task)."""
    processes = list(getattr(pool, "_processes", {}).values())  # before shutdown forgets them
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        with contextlib.suppress(Exception):
            if p.is_alive():
                p.terminate()
    for p in processes:
        with contextlib.suppress(Exception):
            p.join(timeout=5)
