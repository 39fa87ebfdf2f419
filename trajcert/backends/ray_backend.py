"""The Ray backend: tasks as ``ray.remote`` calls on a local Ray or an existing cluster (DESIGN 12).

* The shared object (model, noise, scenes, settings) is put in the object store **once**
  (``ray.put``) and every task gets a reference to it; a worker deserializes it once and keeps it
  for the next tasks of the same map.
* At most ``max_in_flight`` tasks are unfinished at a time (default: twice the cluster's task
  slots); results are yielded as they finish, or in task order with ``ordered=True`` (then at most
  ``max_in_flight`` finished results wait in the driver).
* A task whose worker or node dies is resubmitted by Ray up to ``retries`` times (``max_retries``)
  and then reported as a :class:`TaskFailure` naming its items; an exception raised by the task
  itself is deterministic (same seeds, same inputs) and is reported at once. The other tasks'
  results are kept.
* Inside a task: ``OMP_WAIT_POLICY=PASSIVE`` is set before torch is first imported in the worker,
  ``torch.set_num_threads`` is set to the task's CPU share (Ray sets ``OMP_NUM_THREADS``, but a
  reused worker's torch may keep another count), and a task that was given a GPU
  (``gpus_per_task``; by default one GPU per task where the cluster has GPUs) sees
  :func:`task_device` ``"cuda"``.

A Ray started here (``address=None``) binds to ``127.0.0.1`` unless ``node_ip_address`` says
otherwise, has no dashboard, and sends no usage statistics (``RAY_USAGE_STATS_ENABLED=0`` unless
set); token authentication follows ``RAY_AUTH_MODE`` / ``RAY_AUTH_TOKEN_PATH`` (docs/scale-out.md).
"""

from __future__ import annotations

import contextlib
import importlib
import os
import socket
from collections.abc import Generator, Hashable, Sequence
from typing import Any

from trajcert.backends.base import Task, TaskFailure, TaskFn, check_map_args, progress_bar, show_counts

__all__ = ["RayBackend", "check_address", "task_device"]

#: per worker process: the shared objects already fetched, by object id (the last few maps)
_SHARED_CACHE: dict[str, Any] = {}
_SHARED_KEEP = 2
_DEVICE = "cpu"


def task_device() -> str:
    """``"cuda"`` inside a Ray task that was given a GPU, else ``"cpu"``."""
    return _DEVICE


def _execute(fn_name: tuple[str, str], box: list[Any], payload: Any, cpus: float) -> Any:
    """Run one task in a Ray worker. ``fn_name`` is (module, name) so that nothing imports torch
    before ``OMP_WAIT_POLICY`` is set; ``box`` holds the shared object's reference (a list, so that
    Ray passes the reference instead of fetching the object for every task)."""
    global _DEVICE
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"  # read when OpenMP is loaded: before torch's import
    import ray
    import torch

    torch.set_num_threads(max(1, int(cpus)))
    _DEVICE = "cuda" if ray.get_gpu_ids() else "cpu"
    ref = box[0]
    key = ref.hex() if ref is not None else ""
    if key not in _SHARED_CACHE:
        while len(_SHARED_CACHE) >= _SHARED_KEEP:
            _SHARED_CACHE.pop(next(iter(_SHARED_CACHE)))
        _SHARED_CACHE[key] = ray.get(ref) if ref is not None else None
    fn = getattr(importlib.import_module(fn_name[0]), fn_name[1])
    return fn(_SHARED_CACHE[key], payload)


def _fn_name(fn: TaskFn) -> tuple[str, str]:
    module, name = getattr(fn, "__module__", None), getattr(fn, "__qualname__", "")
    if not module or "." in name or "<" in name or module == "__main__":
        raise ValueError(
            f"RayBackend: the task function {fn!r} must be a module-level function of an importable "
            "module (workers import it by name), not a lambda, closure or a function of __main__"
        )
    return module, name


def check_address(address: str, timeout: float = 10.0) -> None:
    """:class:`trajcert.store.UsageError` (exit status 2) unless something accepts a TCP connection
    at the cluster address ``HOST:PORT`` (also after a ``ray://`` scheme) within ``timeout``
    seconds. Ray's own connect keeps retrying for about 15 minutes where nothing listens; this
    says so at once. ``"auto"`` and ``"local"`` are not probed (Ray finds those itself)."""
    from trajcert.store import UsageError

    if address in ("auto", "local"):
        return
    host, sep, port = address.split("://")[-1].rpartition(":")
    if not sep or not host or not port.isdigit():
        raise UsageError(
            f"--address {address}: expected HOST:PORT of a Ray cluster's head (e.g. 10.0.0.5:6379) or auto"
        )
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            pass
    except OSError as err:
        reason = "no answer" if isinstance(err, TimeoutError) else (err.strerror or type(err).__name__)
        raise UsageError(
            f"--address {address}: no Ray cluster answers there ({reason}); start one there "
            f"(ray start --head --port {port}) or leave out --address to run a local Ray"
        ) from None


def _default_node_ip(address: str | None) -> str | None:
    """127.0.0.1 for a Ray started here or a cluster on this machine's loopback; else Ray's choice."""
    if address is None:
        return "127.0.0.1"
    host = address.split("://")[-1].rsplit(":", 1)[0]
    return "127.0.0.1" if host in ("127.0.0.1", "localhost") else None


class RayBackend:
    """Tasks on Ray: a local Ray (``address=None``: started here with ``num_cpus`` CPUs, on
    127.0.0.1) or an existing cluster (``address="HOST:PORT"`` or ``"auto"``).

    ``cpus_per_task``: CPUs each task reserves (torch's thread count in it). ``gpus_per_task``:
    GPUs each task requests; None: 1 where the cluster has GPUs, else 0. ``retries``: default
    resubmissions of a task whose worker or node died. ``init_kwargs``: more ``ray.init`` keywords.
    If Ray is already initialized in this process it is used as it is (and left running).
    """

    name = "ray"

    def __init__(
        self,
        address: str | None = None,
        num_cpus: int | None = None,
        *,
        cpus_per_task: float = 1.0,
        gpus_per_task: float | None = None,
        node_ip_address: str | None = None,
        init_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if num_cpus is not None and address is not None:
            raise ValueError(
                f"RayBackend: num_cpus={num_cpus} is for a Ray started here; a cluster at {address!r} "
                "has its own CPUs (give one of address and num_cpus)"
            )
        if num_cpus is not None and (isinstance(num_cpus, bool) or int(num_cpus) < 1):
            raise ValueError(f"RayBackend: num_cpus must be an integer >= 1, got {num_cpus!r}")
        if not cpus_per_task > 0:
            raise ValueError(f"RayBackend: cpus_per_task must be > 0, got {cpus_per_task!r}")
        if gpus_per_task is not None and gpus_per_task < 0:
            raise ValueError(f"RayBackend: gpus_per_task must be >= 0, got {gpus_per_task!r}")
        self.address = address
        self.num_cpus = num_cpus
        self.cpus_per_task = float(cpus_per_task)
        self.gpus_per_task = gpus_per_task
        self.node_ip_address = node_ip_address if node_ip_address is not None else _default_node_ip(address)
        self.init_kwargs = dict(init_kwargs or {})
        self._started = False

    # ---------------------------------------------------------------- cluster
    def _ray(self) -> Any:
        import ray

        if not ray.is_initialized():
            if self.address is not None:
                check_address(self.address)  # before ray.init, which retries for minutes
            os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
            # "local": always a new Ray here (never one found in /tmp/ray or RAY_ADDRESS)
            kwargs: dict[str, Any] = {"address": self.address or "local", "ignore_reinit_error": True}
            if self.address is None:
                kwargs.update(num_cpus=self.num_cpus, include_dashboard=False)
            if self.node_ip_address is not None:
                kwargs["_node_ip_address"] = self.node_ip_address
            kwargs.update(self.init_kwargs)
            ray.init(**kwargs)
            self._started = True
        return ray

    def slots(self) -> int:
        """How many tasks the cluster can run at once (its CPUs / ``cpus_per_task``, at least 1)."""
        ray = self._ray()
        cpus = float(ray.cluster_resources().get("CPU", 1.0))
        return max(1, int(cpus // self.cpus_per_task))

    def _gpus(self, ray: Any) -> float:
        if self.gpus_per_task is not None:
            return float(self.gpus_per_task)
        return 1.0 if float(ray.cluster_resources().get("GPU", 0.0)) > 0 else 0.0

    # ---------------------------------------------------------------- tasks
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
        name = _fn_name(fn)
        check_map_args("RayBackend", retries, max_in_flight)
        tasks = list(tasks)
        if not tasks:
            return
        ray = self._ray()
        limit = max_in_flight or 2 * self.slots()
        remote = ray.remote(_execute).options(
            num_cpus=self.cpus_per_task,
            num_gpus=self._gpus(ray),
            max_retries=int(retries),
            retry_exceptions=False,
        )
        box = [ray.put(shared) if shared is not None else None]  # once, shared by every task
        pending: dict[Any, int] = {}
        buffer: dict[int, Any] = {}
        next_index = oldest = failed = 0
        bar = progress_bar(initial + len(tasks), desc=desc, enabled=progress, initial=initial)
        try:
            while oldest < len(tasks):
                while (
                    next_index < len(tasks)
                    and len(pending) < limit
                    and (not ordered or next_index < oldest + limit)
                ):
                    task = tasks[next_index]
                    pending[remote.remote(name, box, task.payload, self.cpus_per_task)] = next_index
                    next_index += 1
                show_counts(bar, len(pending), failed)
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    index = pending.pop(ref)
                    result = self._get(ray, ref, tasks[index], retries)
                    failed += isinstance(result, TaskFailure)
                    bar.update(1)
                    if not ordered:
                        oldest += 1
                        yield tasks[index].task_id, result
                    else:
                        buffer[index] = result
                show_counts(bar, len(pending), failed)
                while ordered and oldest in buffer:
                    yield tasks[oldest].task_id, buffer.pop(oldest)
                    oldest += 1
        finally:
            for ref in pending:  # the driver stopped early (Ctrl-C, an error): drop unfinished work
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
            bar.close()

    @staticmethod
    def _get(ray: Any, ref: Any, task: Task, retries: int) -> Any:
        from ray.exceptions import RayError, RayTaskError

        try:
            return ray.get(ref)
        except RayTaskError as err:  # raised by the task function: deterministic, not retried
            cause = err.cause if isinstance(getattr(err, "cause", None), BaseException) else None
            message = str(cause) if cause is not None else str(err).strip().splitlines()[-1]
            kind = type(cause).__name__ if cause is not None else type(err).__name__
            return TaskFailure(task.task_id, task.items, kind, message, 1, cause)
        except RayError as err:  # worker or node lost after Ray's retries, object lost, cancelled
            text = " ".join(str(err).split())[:300]
            return TaskFailure(task.task_id, task.items, type(err).__name__, text, retries + 1, None)

    def close(self) -> None:
        """Shut down a Ray this backend started (an existing cluster, or a Ray initialized by the
        caller, is left running)."""
        if self._started:
            import ray

            ray.shutdown()
            self._started = False

    def __enter__(self) -> RayBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
