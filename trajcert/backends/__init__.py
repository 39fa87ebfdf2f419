"""Execution backends (DESIGN 12): where the independent tasks of a run are computed.

* :class:`SerialBackend` — in this process, one task after the other (the default).
* :class:`ProcessBackend` — local worker processes (``spawn``), one per core by default, each at a
  fixed torch thread count (``--backend processes --workers N|auto``; the audit's default).
* :class:`RayBackend` — ``ray.remote`` tasks on a local Ray or an existing cluster
  (``--backend ray --address HOST:PORT``); needs the optional extra: ``pip install -e ".[ray]"``.

All yield ``(task_id, result | TaskFailure)`` as tasks finish (:class:`Backend`); the driver is
the only writer of the run store, and per-item seeds make the outputs byte-identical whichever
backend, task size or worker computed them. See docs/scale-out.md.
"""

from __future__ import annotations

import importlib.util
from typing import Any

from trajcert.backends.base import (
    Backend,
    Task,
    TaskFailure,
    TaskFn,
    raise_failures,
    scene_tasks,
    split_tasks,
)
from trajcert.backends.processes import ProcessBackend
from trajcert.backends.ray_backend import RayBackend
from trajcert.backends.serial import SerialBackend

__all__ = [
    "BACKENDS",
    "RAY_EXTRA_HINT",
    "Backend",
    "ProcessBackend",
    "RayBackend",
    "SerialBackend",
    "Task",
    "TaskFailure",
    "TaskFn",
    "make_backend",
    "raise_failures",
    "ray_available",
    "scene_tasks",
    "split_tasks",
]

#: ``--backend`` names
BACKENDS: tuple[str, ...] = ("serial", "processes", "ray")

RAY_EXTRA_HINT = 'install the optional extra: pip install -e ".[ray]" (or pip install "ray>=2.9")'


def ray_available() -> bool:
    """Whether the ``ray`` package can be imported here."""
    return importlib.util.find_spec("ray") is not None


def make_backend(name: str, address: str | None = None, **options: Any) -> Backend:
    """The backend called ``name`` (:data:`BACKENDS`): ``"serial"``, ``"processes"`` (local worker
    processes; ``options``: ``workers``, ``threads``, :class:`ProcessBackend`), or ``"ray"`` on the
    cluster at ``address`` (None: a local Ray on this machine's CPUs; ``options`` go to :class:`RayBackend`).

    :class:`trajcert.store.UsageError` (exit status 2) for an unknown name, an ``address`` with the
    serial backend, or ``"ray"`` when Ray is not installed (naming the extra to install).
    """
    from trajcert.store import UsageError

    if name == "serial":
        if address is not None:
            raise UsageError(
                f"--address {address}: only the ray backend connects to a cluster (--backend ray)"
            )
        if options:
            raise UsageError(f"the serial backend takes no options, got {', '.join(sorted(options))}")
        return SerialBackend()
    if name == "processes":
        if address is not None:
            raise UsageError(
                f"--address {address}: only the ray backend connects to a cluster (--backend ray)"
            )
        try:
            return ProcessBackend(**options)
        except (TypeError, ValueError) as err:
            raise UsageError(f"--backend processes: {err}") from None
    if name == "ray":
        if not ray_available():
            raise UsageError(f"--backend ray: Ray is not installed; {RAY_EXTRA_HINT}")
        return RayBackend(address=address, **options)
    raise UsageError(f"--backend {name!r}: expected one of {', '.join(BACKENDS)}")
