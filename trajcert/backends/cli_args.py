"""The command-line options that pick a backend: ``--backend serial|processes|ray``, ``--address
ADDR`` and ``--scenes-per-task K`` (or ``--cells-per-task``), shared by the commands that run tasks;
``--workers N|auto`` for the commands whose default backend is the local process pool (the audit)."""

from __future__ import annotations

import argparse
from typing import Any

from trajcert.backends import BACKENDS, Backend, make_backend

__all__ = ["add_backend_arguments", "add_workers_argument", "backend_from_args", "per_task", "workers_value"]


def _positive(name: str):
    def parse(value: str) -> int:
        try:
            v = int(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected an integer >= 1, got {value!r}") from None
        if v < 1:
            raise argparse.ArgumentTypeError(f"{name}: expected an integer >= 1, got {value!r}")
        return v

    return parse


def add_backend_arguments(parser: Any, unit: str = "scenes") -> None:
    """Add ``--backend``, ``--address`` and ``--<unit>-per-task`` to ``parser`` (or an argument group)."""
    parser.add_argument(
        "--backend",
        choices=list(BACKENDS),
        default=None,
        help="where the tasks run: serial (this process), processes (local worker processes, "
        "--workers) or ray (a local Ray, or the cluster at "
        '--address; needs pip install -e ".[ray]"); the same output either way (default serial)',
    )
    parser.add_argument(
        "--address",
        default=None,
        metavar="ADDR",
        help="the Ray cluster's address (HOST:PORT, or auto on a cluster node); default: start a local "
        "Ray on this machine's CPUs (docs/scale-out.md)",
    )
    parser.add_argument(
        f"--{unit}-per-task",
        dest="per_task",
        metavar="K",
        type=_positive(f"--{unit}-per-task"),
        default=None,
        help=f"{unit} per task (default 1); changes the grouping of the work, never a result",
    )


def workers_value(value: str) -> int | str:
    """``--workers``: an integer >= 1 or ``auto``."""
    if value == "auto":
        return value
    return _positive("--workers")(value)


def add_workers_argument(parser: Any, default_text: str = "auto") -> None:
    """Add ``--workers N|auto`` (the processes backend's worker count) to ``parser``."""
    parser.add_argument(
        "--workers",
        type=workers_value,
        default=None,
        metavar="N|auto",
        help="worker processes of the processes backend, 1 torch thread each (auto: one per available "
        f"core; 1: in this process); the same output whatever N (default {default_text})",
    )


def backend_from_args(
    args: argparse.Namespace, config: dict[str, Any] | None = None, default: str = "serial"
) -> Backend:
    """The backend the options ask for (a config's ``backend`` / ``address`` / ``workers`` keys where
    the command line gives none; ``default`` where neither names one); ``--threads N`` makes each
    Ray task reserve N CPUs (and use N torch threads); ``--workers`` sets the processes backend's
    worker count. :class:`trajcert.store.UsageError` for ``ray`` without Ray installed, an address
    without ray, or ``--workers`` with another backend than processes."""
    from trajcert.store import UsageError

    cfg = config or {}
    name = getattr(args, "backend", None) or cfg.get("backend") or default
    address = getattr(args, "address", None) or cfg.get("address") or None
    options: dict[str, Any] = {}
    threads = getattr(args, "threads", None)
    if name == "ray" and threads:
        options["cpus_per_task"] = float(threads)
    workers = getattr(args, "workers", None)
    if workers is not None and name != "processes":
        raise UsageError(f"--workers {workers}: only the processes backend has workers (--backend processes)")
    if name == "processes":
        options["workers"] = workers or cfg.get("workers") or "auto"
    return make_backend(name, address, **options)


def per_task(
    args: argparse.Namespace, config: dict[str, Any] | None = None, key: str = "scenes_per_task"
) -> int:
    """``--<unit>-per-task``, else the config's ``key``, else 1."""
    value = getattr(args, "per_task", None) or (config or {}).get(key) or 1
    return int(value)
