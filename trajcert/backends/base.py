"""What every execution backend shares (DESIGN 12): tasks, failures, the protocol, the progress bar.

A *task* is one independent unit of work (a few scenes to certify, a few grid cells): a
:class:`Task` names its id, the items it covers (scene ids, cell keys: reported when it fails)
and its payload. A backend runs ``fn(shared, task.payload)`` for each task, where ``shared`` is
the same read-only object for every task (the model, the noise, the scenes and the settings):
the serial backend passes it as it is, the Ray backend puts it in the object store once and
passes a reference. Results come back as ``(task_id, result)`` pairs, or ``(task_id,
TaskFailure)`` for a task that failed (after its retries); the driver, and only the driver,
writes them into the run store.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Generator, Hashable, Sequence
from typing import Any, Protocol, TypeVar, runtime_checkable

__all__ = [
    "check_map_args",
    "Backend",
    "Task",
    "TaskFailure",
    "TaskFn",
    "progress_bar",
    "raise_failures",
    "scene_tasks",
    "show_counts",
    "split_tasks",
]

R = TypeVar("R")

#: a task function: ``fn(shared, payload) -> result``; must be importable by name (module level)
TaskFn = Callable[[Any, Any], Any]


@dataclasses.dataclass(frozen=True)
class Task:
    """One unit of work: ``task_id`` (unique within a map), ``items`` (what it covers, e.g. scene
    ids, for messages) and ``payload`` (the argument besides the shared object)."""

    task_id: Hashable
    items: tuple[Any, ...]
    payload: Any


@dataclasses.dataclass(frozen=True)
class TaskFailure:
    """A task that failed after ``attempts`` tries: its ``items`` (scene ids, cells), the error's
    type name and message."""

    task_id: Hashable
    items: tuple[Any, ...]
    error_type: str
    message: str
    attempts: int
    #: the exception itself where it could be brought back (None for a lost worker or node)
    exception: BaseException | None = dataclasses.field(default=None, compare=False, repr=False)

    def describe(self) -> str:
        shown = ", ".join(str(i) for i in self.items[:8]) + (" ..." if len(self.items) > 8 else "")
        return f"task {self.task_id} (items {shown}) failed after {self.attempts} attempt(s): {self.error_type}: {self.message}"


@runtime_checkable
class Backend(Protocol):
    """Runs independent tasks and yields their results as they finish.

    ``map_tasks(fn, tasks, shared=..., max_in_flight=..., retries=..., ordered=...)`` yields one
    ``(task_id, result | TaskFailure)`` per task. At most ``max_in_flight`` tasks are submitted
    and unfinished at any time (None: the backend's default). ``retries``: how many times a task
    whose worker or node died is resubmitted before it is reported as a :class:`TaskFailure`
    (an exception raised by ``fn`` itself is deterministic, given the task's seeds, and is reported
    at once). ``ordered``: yield in the order of ``tasks`` (buffering at most ``max_in_flight``
    finished results) instead of as they finish.
    """

    name: str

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
    ) -> Generator[tuple[Hashable, Any], None, None]: ...

    def close(self) -> None: ...

    def __enter__(self) -> Backend: ...

    def __exit__(self, *exc: object) -> None: ...


def split_tasks(
    items: Sequence[Any], size: int, payload: Callable[[list[Any]], Any] | None = None
) -> list[Task]:
    """Consecutive tasks of ``size`` items each (the last may be shorter), ids 0, 1, ...

    ``payload(chunk)`` builds each task's payload (default: the chunk itself). The split changes
    only how work is grouped: per-item seeds make every item's result independent of it.
    ValueError for ``size < 1``.
    """
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise ValueError(f"split_tasks: expected a task size (items per task) >= 1, got {size!r}")
    chunks = [list(items[i : i + size]) for i in range(0, len(items), size)]
    make = payload or (lambda chunk: chunk)
    return [Task(task_id=k, items=tuple(c), payload=make(c)) for k, c in enumerate(chunks)]


def scene_tasks(rows_and_ids: Sequence[tuple[int, int]], scenes_per_task: int) -> list[Task]:
    """Tasks of ``scenes_per_task`` consecutive ``(row, scene_id)`` pairs (items: the scene ids)."""
    if isinstance(scenes_per_task, bool) or not isinstance(scenes_per_task, int) or scenes_per_task < 1:
        raise ValueError(f"--scenes-per-task: expected an integer >= 1, got {scenes_per_task!r}")
    pairs = [(int(r), int(s)) for r, s in rows_and_ids]
    return [
        Task(
            task_id=k,
            items=tuple(s for _, s in pairs[i : i + scenes_per_task]),
            payload=pairs[i : i + scenes_per_task],
        )
        for k, i in enumerate(range(0, len(pairs), scenes_per_task))
    ]


def check_map_args(backend: str, retries: int, max_in_flight: int | None) -> None:
    """ValueError naming ``backend`` unless ``retries >= 0`` and ``max_in_flight`` is None or >= 1."""
    if retries < 0:
        raise ValueError(f"{backend}: retries must be >= 0, got {retries!r}")
    if max_in_flight is not None and max_in_flight < 1:
        raise ValueError(f"{backend}: max_in_flight must be >= 1, got {max_in_flight!r}")


def progress_bar(total: int, *, desc: str, enabled: bool, initial: int = 0) -> Any:
    """The driver's one progress bar over tasks (tqdm); :func:`show_counts` sets its
    ``in flight`` / ``failed`` postfix."""
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, disable=not enabled, unit="task")


def show_counts(bar: Any, in_flight: int, failed: int) -> None:
    """Show ``in flight=k failed=f`` beside the bar's done / total."""
    bar.set_postfix_str(f"in flight={in_flight} failed={failed}", refresh=False)


def raise_failures(failures: Sequence[TaskFailure], what: str) -> None:
    """Raise one error naming every failed task's items (no-op for none): ValueError when every
    failure was a ValueError raised by the task itself (bad input: exit status 2), RuntimeError
    otherwise (a lost worker or node after its retries, or a bug: exit status 3)."""
    if not failures:
        return
    items = [i for f in failures for i in f.items]
    shown = ", ".join(str(i) for i in items[:20]) + (" ..." if len(items) > 20 else "")
    text = f"{what}: {len(failures)} task(s) failed, covering {len(items)} item(s) ({shown}); " + "; ".join(
        f.describe() for f in failures[:3]
    )
    if len(failures) > 3:
        text += f"; and {len(failures) - 3} more"
    first = failures[0].exception
    if all(isinstance(f.exception, ValueError) for f in failures):
        raise ValueError(text) from first
    raise RuntimeError(text) from first
