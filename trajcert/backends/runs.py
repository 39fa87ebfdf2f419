"""The driver's side of a backend run: tasks out, results into the run store (the only writer).

:func:`certify_into` sends the scenes still to do of a certify run to a backend in tasks of
``scenes_per_task`` scenes and appends each finished scene's lines to the :class:`JsonlRun` as
its task comes back (in task order for a streamed output, which cannot be reordered afterwards;
as they finish otherwise — the caller puts the file in scene order at the end with
:meth:`JsonlRun.reorder`, so the bytes are those of the serial run). Everything appended is
flushed and fsynced, so an interrupted run resumes (``--resume``) with the scenes it finished.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator, Sequence
from typing import Any

from trajcert.backends.base import Backend, TaskFailure
from trajcert.backends.tasks import CertifyShared, certify_task, scene_tasks

__all__ = ["certify_into"]


def certify_into(
    run: Any,
    backend: Backend,
    shared: CertifyShared,
    todo: Sequence[tuple[int, int]],
    *,
    scenes_per_task: int = 1,
    max_in_flight: int | None = None,
    retries: int = 3,
    failures: list[TaskFailure] | None = None,
    seen: set[str] | None = None,
    progress: bool = False,
    desc: str = "certify",
    done: int = 0,
) -> Iterator[Any]:
    """Certify the ``(row, scene_id)`` pairs ``todo`` on ``backend`` and append their lines to
    ``run`` (a :class:`trajcert.store.JsonlRun`); yields each scene's certificate once its lines
    are written. Failed tasks (after their retries) are added to ``failures`` (the other scenes'
    lines are kept). Certificate warnings are re-issued here, once per distinct message
    (``seen``). ``done``: scenes already in the run (the progress bar starts there, in tasks)."""
    tasks = scene_tasks(todo, scenes_per_task)
    failures = failures if failures is not None else []
    seen = seen if seen is not None else set()
    results = backend.map_tasks(
        certify_task,
        tasks,
        shared=shared,
        max_in_flight=max_in_flight,
        retries=retries,
        ordered=bool(getattr(run, "stream", False)),
        progress=progress,
        desc=desc,
        initial=math.ceil(done / scenes_per_task),
    )
    for _, result in results:
        if isinstance(result, TaskFailure):
            failures.append(result)
            continue
        for scene in result:
            for category, text in scene.warnings:
                if text not in seen:
                    seen.add(text)
                    warnings.warn(
                        f"scene_id {scene.scene_id} (and possibly later scenes): {text}",
                        category,
                        stacklevel=2,
                    )
            for rec in scene.certificate.records():
                run.append(rec)
            yield scene.certificate
