"""The local process-pool backend (trajcert/backends/processes.py): it maps, retries and reports."""

from __future__ import annotations

import os
import time

import pytest

from trajcert.backends import ProcessBackend, Task, TaskFailure, make_backend, split_tasks
from trajcert.backends.processes import resolve_workers
from trajcert.backends.tasks import probe_task
from trajcert.store import UsageError


def _square_or_fail(shared: int, payload: int) -> int:
    """A task (module level: spawned workers import it by name): raises for payload 3."""
    if payload == 3:
        raise ValueError(f"bad payload {payload}")
    return shared + payload * payload


def _die_on(shared: int, payload: int) -> int:
    """A task whose worker process dies (as if killed) for payload == shared."""
    if payload == shared:
        os._exit(7)
    return payload


def _call_shared(shared: dict, payload: int) -> tuple[int, int]:
    """A task applying the shared object's function (a closure in the test below) to the payload."""
    return shared["f"](payload), os.getpid()


def _die_or_sleep(shared: int, payload: int) -> int:
    """Payload == shared kills its worker at once; the others take 0.5 s (so they are in flight then)."""
    if payload == shared:
        os._exit(7)
    time.sleep(0.5)
    return payload


def _tasks(n: int) -> list[Task]:
    return split_tasks(list(range(n)), 1, payload=lambda chunk: chunk[0])


def test_workers_run_the_tasks_in_other_processes_at_the_fixed_thread_count() -> None:
    with ProcessBackend(workers=2, threads=1) as backend:
        out = dict(backend.map_tasks(probe_task, _tasks(4), shared={"x": 1}, ordered=True))
    assert sorted(out) == [0, 1, 2, 3]
    assert all(r["threads"] == 1 and r["shared"] == {"x": 1} for r in out.values())
    assert [out[i]["payload"] for i in range(4)] == [0, 1, 2, 3]
    pids = {r["pid"] for r in out.values()}
    assert os.getpid() not in pids and 1 <= len(pids) <= 2


def test_one_worker_runs_in_this_process_at_the_fixed_thread_count() -> None:
    import torch

    before = torch.get_num_threads()
    out = dict(ProcessBackend(workers=1, threads=1).map_tasks(probe_task, _tasks(2), shared=None))
    assert {r["pid"] for r in out.values()} == {os.getpid()}
    assert all(r["threads"] == 1 for r in out.values())
    assert torch.get_num_threads() == before  # restored


@pytest.mark.parametrize("ordered", [True, False])
def test_a_failing_task_is_reported_with_its_items_and_the_rest_kept(ordered: bool) -> None:
    out = dict(ProcessBackend(workers=2).map_tasks(_square_or_fail, _tasks(6), shared=10, ordered=ordered))
    assert sorted(out) == list(range(6))
    failure = out[3]
    assert isinstance(failure, TaskFailure) and failure.items == (3,) and failure.error_type == "ValueError"
    assert "bad payload 3" in failure.message and failure.attempts == 1
    assert {i: r for i, r in out.items() if i != 3} == {i: 10 + i * i for i in (0, 1, 2, 4, 5)}


def test_ordered_results_come_in_task_order() -> None:
    got = [tid for tid, _ in ProcessBackend(workers=2).map_tasks(probe_task, _tasks(5), ordered=True)]
    assert got == [0, 1, 2, 3, 4]


def test_a_dead_worker_is_retried_then_reported_and_the_other_tasks_are_kept() -> None:
    # payload 2 kills its worker on every attempt: after retries + 1 attempts it is a failure;
    # the tasks that were in flight with it are resubmitted and still give their results
    out = dict(ProcessBackend(workers=2).map_tasks(_die_on, _tasks(5), shared=2, retries=1, max_in_flight=2))
    assert sorted(out) == list(range(5))
    assert isinstance(out[2], TaskFailure) and out[2].items == (2,) and out[2].attempts == 2
    assert "worker process died" in out[2].message
    assert {i: out[i] for i in (0, 1, 3, 4)} == {0: 0, 1: 1, 3: 3, 4: 4}


def test_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match="module-level function"):
        list(ProcessBackend(workers=2).map_tasks(lambda s, p: p, _tasks(2)))
    with pytest.raises(ValueError, match="workers"):
        ProcessBackend(workers=0)
    with pytest.raises(ValueError, match="threads"):
        ProcessBackend(threads=0)
    assert resolve_workers("auto") >= 1 and resolve_workers(3) == 3
    assert make_backend("processes", workers=2).workers == 2
    with pytest.raises(UsageError, match="address"):
        make_backend("processes", "127.0.0.1:6379")


def test_workers_from_the_command_line_and_a_config() -> None:
    import argparse

    from trajcert.backends import SerialBackend
    from trajcert.backends.cli_args import add_backend_arguments, add_workers_argument, backend_from_args

    parser = argparse.ArgumentParser()
    add_backend_arguments(parser, "chunks")
    add_workers_argument(parser)
    default = backend_from_args(parser.parse_args([]), {"workers": 1}, default="processes")
    assert isinstance(default, ProcessBackend) and default.workers == 1
    given = backend_from_args(parser.parse_args(["--workers", "3"]), {"workers": 1}, default="processes")
    assert isinstance(given, ProcessBackend) and given.workers == 3
    auto = backend_from_args(parser.parse_args(["--workers", "auto"]), None, default="processes")
    assert isinstance(auto, ProcessBackend) and auto.workers == resolve_workers("auto")
    assert isinstance(
        backend_from_args(parser.parse_args(["--backend", "serial"]), {"workers": 2}), SerialBackend
    )
    with pytest.raises(UsageError, match="--workers 2: only the processes backend"):
        backend_from_args(parser.parse_args(["--backend", "serial", "--workers", "2"]))
    with pytest.raises(SystemExit):
        parser.parse_args(["--workers", "0"])


def test_a_shared_object_that_cannot_be_pickled_runs_in_this_process_with_a_warning() -> None:
    """A user's model built as a closure (notebook 04's ``make``) cannot reach spawned workers: the
    map runs in the driver instead, with the same results, and says so (was: the audit's internal
    error "Can't pickle local object")."""
    offset = 5

    def shift(x: int) -> int:  # a local function: not picklable
        return x + offset

    with ProcessBackend(workers=2, threads=1) as backend:
        with pytest.warns(RuntimeWarning, match="cannot be sent to worker processes"):
            out = dict(backend.map_tasks(_call_shared, _tasks(4), shared={"f": shift}, ordered=True))
        assert {i: r[0] for i, r in out.items()} == {i: i + 5 for i in range(4)}
        assert {r[1] for r in out.values()} == {os.getpid()}
        # a picklable map on the same backend still goes to the workers
        again = dict(backend.map_tasks(probe_task, _tasks(2), shared=None))
        assert os.getpid() not in {r["pid"] for r in again.values()}


def test_a_task_in_flight_when_another_kills_the_pool_is_not_charged_for_it() -> None:
    """Task 1 kills its worker on every attempt while task 0 is still running beside it: only task 1
    fails (was: both were charged an attempt at every break, so task 0 failed too with retries=1)."""
    out = dict(
        ProcessBackend(workers=2).map_tasks(_die_or_sleep, _tasks(4), shared=1, retries=1, max_in_flight=2)
    )
    assert isinstance(out[1], TaskFailure) and out[1].attempts == 2
    assert {i: out[i] for i in (0, 2, 3)} == {0: 0, 2: 2, 3: 3}
