"""The serial backend: every task in this process, one after the other (today's behaviour)."""

from __future__ import annotations

from collections.abc import Generator, Hashable, Sequence
from typing import Any

from trajcert.backends.base import Task, TaskFailure, TaskFn, progress_bar, show_counts

__all__ = ["SerialBackend"]


class SerialBackend:
    """Runs ``fn(shared, payload)`` for each task in order, in this process and its torch threads.

    ``fail_fast`` (default, today's behaviour): an exception raised by a task propagates at once
    (work already yielded is kept). ``fail_fast=False``: it is reported as a :class:`TaskFailure`
    (with the exception) and the remaining tasks still run, as on Ray. There are no workers to
    lose, so ``retries`` and ``max_in_flight`` have nothing to bound. Results come in task order.
    """

    name = "serial"

    def __init__(self, fail_fast: bool = True) -> None:
        self.fail_fast = fail_fast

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
        bar = progress_bar(initial + len(tasks), desc=desc, enabled=progress, initial=initial)
        failed = 0
        try:
            for task in tasks:
                show_counts(bar, 1, failed)
                try:
                    result: Any = fn(shared, task.payload)
                except Exception as err:  # reported with the task's items; the rest still run
                    if self.fail_fast:
                        raise
                    failed += 1
                    result = TaskFailure(task.task_id, task.items, type(err).__name__, str(err), 1, err)
                bar.update(1)
                show_counts(bar, 0, failed)
                yield task.task_id, result
        finally:
            bar.close()

    def close(self) -> None:
        """Nothing to release."""

    def __enter__(self) -> SerialBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
