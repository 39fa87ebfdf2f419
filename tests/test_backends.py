"""The execution backends without Ray: task splitting, the serial backend, failures, make_backend,
and certify runs through a backend (byte-identical to the plain serial run whatever the task size).

The Ray backend itself is tested in tests/test_ray.py (marked ``ray``: loopback-only namespace)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from certify.jsonio import bind_prefix, checksum, seal
from smoothing import noise_from_name
from trajcert.backends import (
    RAY_EXTRA_HINT,
    RayBackend,
    SerialBackend,
    Task,
    TaskFailure,
    make_backend,
    raise_failures,
    scene_tasks,
    split_tasks,
)
from trajcert.store import UsageError
from trajcert.studies.certify_run import CertifyShared, certify_task, certify_to_jsonl
from trajectories.datasets import default_data
from trajectories.predictors import ConstantVelocity

RADII = [0.0, 0.5]


@pytest.fixture(scope="module")
def scenes():
    return default_data("synthetic", seed=0)[1][:7]


def _half(shared: int, x: int) -> float:
    if x == 3:
        raise ValueError(f"item {x} is bad")
    if x == 5:
        raise KeyError("a bug")
    return x / shared


class NaNOn(ConstantVelocity):
    """Constant velocity, but non-finite predictions for the scenes in ``bad``."""

    def __init__(self, bad: set[int]) -> None:
        super().__init__()
        self.bad = bad

    def sample(self, scenes, k, generator=None):
        out = super().sample(scenes, k, generator)
        mask = torch.tensor([int(s) in self.bad for s in scenes.scene_id.tolist()])
        out[mask] = float("nan")
        return out


def test_split_tasks_covers_every_item_once_in_order() -> None:
    items = list(range(11))
    for size in (1, 3, 4, 11, 20):
        tasks = split_tasks(items, size)
        assert [t.task_id for t in tasks] == list(range(len(tasks)))
        assert [i for t in tasks for i in t.payload] == items
        assert all(len(t.items) == size for t in tasks[:-1]) and 1 <= len(tasks[-1].items) <= size
    assert split_tasks([], 3) == []
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="items per task"):
            split_tasks(items, bad)  # type: ignore[arg-type]


def test_scene_tasks_name_their_scene_ids() -> None:
    pairs = [(0, 10), (1, 11), (2, 12), (3, 13), (4, 14)]
    tasks = scene_tasks(pairs, 2)
    assert [t.items for t in tasks] == [(10, 11), (12, 13), (14,)]
    assert [p for t in tasks for p in t.payload] == pairs
    with pytest.raises(ValueError, match="--scenes-per-task"):
        scene_tasks(pairs, 0)


def test_serial_backend_reports_failures_with_their_items_and_runs_the_rest() -> None:
    tasks = [Task(task_id=f"t{x}", items=(x,), payload=x) for x in range(7)]
    out = list(SerialBackend(fail_fast=False).map_tasks(_half, tasks, shared=2))
    with pytest.raises(ValueError, match="item 3 is bad"):  # the default: stop at the first error
        list(SerialBackend().map_tasks(_half, tasks, shared=2))
    assert [tid for tid, _ in out] == [f"t{x}" for x in range(7)]  # in order, every task
    good = {tid: r for tid, r in out if not isinstance(r, TaskFailure)}
    assert good == {f"t{x}": x / 2 for x in (0, 1, 2, 4, 6)}
    bad = [r for _, r in out if isinstance(r, TaskFailure)]
    assert [(f.items, f.error_type) for f in bad] == [((3,), "ValueError"), ((5,), "KeyError")]
    assert "item 3 is bad" in bad[0].describe() and "t3" in bad[0].describe()
    with pytest.raises(
        RuntimeError, match=r"2 task\(s\) failed.*\(3, 5\)"
    ):  # a bug among them: not bad input
        raise_failures(bad, "test")
    with pytest.raises(ValueError, match=r"1 task\(s\) failed.*item 3 is bad"):
        raise_failures(bad[:1], "test")
    raise_failures([], "test")  # nothing failed: no error


def test_make_backend_names_and_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    assert isinstance(make_backend("serial"), SerialBackend)
    with pytest.raises(UsageError, match="expected one of serial, processes, ray"):
        make_backend("dask")
    with pytest.raises(UsageError, match="--address.*--backend ray"):
        make_backend("serial", address="10.0.0.1:6379")
    monkeypatch.setattr("trajcert.backends.ray_available", lambda: False)
    with pytest.raises(UsageError, match=r'Ray is not installed.*pip install -e "\.\[ray\]"'):
        make_backend("ray")
    assert 'pip install -e ".[ray]"' in RAY_EXTRA_HINT


def test_ray_backend_checks_its_arguments_before_starting_anything() -> None:
    with pytest.raises(ValueError, match="num_cpus"):
        RayBackend(address="127.0.0.1:1", num_cpus=2)
    with pytest.raises(ValueError, match="cpus_per_task"):
        RayBackend(cpus_per_task=0)
    backend = RayBackend(num_cpus=1)
    assert backend.node_ip_address == "127.0.0.1"  # a Ray started here binds to loopback
    tasks = [Task(0, (0,), 0)]
    with pytest.raises(ValueError, match="module-level function"):
        next(backend.map_tasks(lambda shared, x: x, tasks))
    assert not backend._started


def test_certify_task_gives_the_lines_of_the_serial_run(scenes, tmp_path: Path) -> None:
    noise = noise_from_name("pos", 0.25)
    out = tmp_path / "serial.jsonl"
    list(
        certify_to_jsonl(
            "percentile",
            ConstantVelocity(),
            scenes,
            noise,
            out,
            radii=RADII,
            n=50,
            alpha=0.05,
            seed=4,
            progress=False,
        )
    )
    header, *lines = out.read_text().splitlines()
    ids = scenes.scene_id.tolist()
    shared = CertifyShared("percentile", ConstantVelocity(), scenes, noise, tuple(RADII), 50, 0.05, 4, None)
    payload = [(b, ids[b]) for b in (5, 2, 0)]  # any grouping, any order: each scene's own seed
    got = {r.scene_id: r.certificate.records() for r in certify_task(shared, payload)}
    for b in (5, 2, 0):  # sealed at the scene's line of the serial run, bound to its header
        (record,) = got[ids[b]]
        assert seal(record, bind=bind_prefix(checksum(header + "\n"), 2 + b)) == lines[b] + "\n"


@pytest.mark.parametrize("scenes_per_task", [1, 3, 7])
def test_certify_through_the_serial_backend_is_byte_identical(
    scenes, tmp_path: Path, scenes_per_task: int
) -> None:
    noise = noise_from_name("pos", 0.25)
    kw = dict(radii=RADII, n=50, alpha=0.05, seed=4, progress=False)
    plain, tasks = tmp_path / "plain.jsonl", tmp_path / "tasks.jsonl"
    list(certify_to_jsonl("percentile", ConstantVelocity(), scenes, noise, plain, **kw))
    certs = list(
        certify_to_jsonl(
            "percentile",
            ConstantVelocity(),
            scenes,
            noise,
            tasks,
            backend=SerialBackend(),
            scenes_per_task=scenes_per_task,
            **kw,
        )
    )
    assert len(certs) == scenes.B
    assert tasks.read_bytes() == plain.read_bytes()


def test_a_failed_task_names_its_scenes_keeps_the_rest_and_resumes(scenes, tmp_path: Path) -> None:
    noise = noise_from_name("pos", 0.25)
    ids = scenes.scene_id.tolist()
    kw = dict(radii=RADII, n=50, alpha=0.05, seed=4, progress=False, identity={"model": {"name": "cv"}})
    reference, out = tmp_path / "ref.jsonl", tmp_path / "out.jsonl"
    list(certify_to_jsonl("percentile", ConstantVelocity(), scenes, noise, reference, **kw))
    with pytest.raises(ValueError, match=rf"1 task\(s\) failed.*\({ids[2]}, {ids[3]}\).*non-finite"):
        list(
            certify_to_jsonl(
                "percentile",
                NaNOn({ids[3]}),
                scenes,
                noise,
                out,
                scenes_per_task=2,
                backend=SerialBackend(fail_fast=False),
                **kw,
            )
        )
    kept = [json.loads(x)["scene_id"] for x in out.read_text().splitlines()[1:]]
    assert kept == [i for i in ids if i not in (ids[2], ids[3])]  # every other scene, in scene order
    list(certify_to_jsonl("percentile", ConstantVelocity(), scenes, noise, out, resume=True, **kw))
    assert out.read_bytes() == reference.read_bytes()


def test_backend_options_from_the_command_line_and_a_config(monkeypatch: pytest.MonkeyPatch) -> None:
    import argparse

    from trajcert.backends.cli_args import add_backend_arguments, backend_from_args, per_task

    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, default=None)
    add_backend_arguments(parser, "cells")
    args = parser.parse_args([])
    assert isinstance(backend_from_args(args), SerialBackend) and per_task(args) == 1
    assert per_task(args, {"cells_per_task": 3}, key="cells_per_task") == 3
    assert (
        per_task(parser.parse_args(["--cells-per-task", "5"]), {"cells_per_task": 3}, "cells_per_task") == 5
    )
    with pytest.raises(SystemExit):
        parser.parse_args(["--cells-per-task", "0"])
    with pytest.raises(UsageError, match="--backend ray"):  # an address needs the ray backend
        backend_from_args(parser.parse_args(["--address", "10.1.2.3:6379"]))
    ray = backend_from_args(
        parser.parse_args(["--threads", "4"]), {"backend": "ray", "address": "10.1.2.3:6379"}
    )
    assert isinstance(ray, RayBackend) and ray.address == "10.1.2.3:6379" and ray.cpus_per_task == 4.0
    assert ray.node_ip_address is None  # a remote cluster: Ray picks the interface that reaches it
    local = backend_from_args(parser.parse_args(["--backend", "ray", "--address", "127.0.0.1:6379"]))
    assert isinstance(local, RayBackend) and local.node_ip_address == "127.0.0.1"
    monkeypatch.setattr("trajcert.backends.ray_available", lambda: False)
    with pytest.raises(UsageError, match=r"pip install -e \"\.\[ray\]\""):
        backend_from_args(parser.parse_args(["--backend", "ray"]))


def test_certify_cli_backend_options(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from trajcert.cli import main

    base = ["certify", "--model", "cv", "--n", "40", "--radii", "0", "0.5", "--max-scenes", "5", "--quiet"]
    plain, tasks = tmp_path / "plain.jsonl", tmp_path / "tasks.jsonl"
    assert main([*base, "--out", str(plain)]) == 0
    assert main([*base, "--out", str(tasks), "--backend", "serial", "--scenes-per-task", "2"]) == 0
    assert tasks.read_bytes() == plain.read_bytes()
    monkeypatch.setattr("trajcert.backends.ray_available", lambda: False)
    capsys.readouterr()
    assert main([*base, "--out", str(tmp_path / "ray.jsonl"), "--backend", "ray"]) == 2
    err = capsys.readouterr().err
    assert 'Ray is not installed; install the optional extra: pip install -e ".[ray]"' in err
    assert "Traceback" not in err and not (tmp_path / "ray.jsonl").exists()


ATTACK_CLI = [
    "attack", "--model", "cv", "--attack", "pgd", "--radius", "0.5", "--iterations", "3",
    "--smoothing", "pos", "--sigma", "0.25", "--n", "4", "--adaptive", "--max-scenes", "5", "--quiet",
]  # fmt: skip


def test_attack_cli_backend_options(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # issue 13: trajcert attack takes --backend / --address / --scenes-per-task like certify; the
    # grouping of the scenes into tasks never changes a byte of the output
    from trajcert.cli import main

    plain, tasks = tmp_path / "plain.jsonl", tmp_path / "tasks.jsonl"
    assert main([*ATTACK_CLI, "--out", str(plain)]) == 0
    assert main([*ATTACK_CLI, "--out", str(tasks), "--backend", "serial", "--scenes-per-task", "2"]) == 0
    assert tasks.read_bytes() == plain.read_bytes()
    assert len(plain.read_text().splitlines()) == 1 + 5
    monkeypatch.setattr("trajcert.backends.ray_available", lambda: False)
    capsys.readouterr()
    assert main([*ATTACK_CLI, "--out", str(tmp_path / "ray.jsonl"), "--backend", "ray"]) == 2
    err = capsys.readouterr().err
    assert 'pip install -e ".[ray]"' in err and "Traceback" not in err
    assert not (tmp_path / "ray.jsonl").exists()


def test_attack_failures_are_reported_with_scene_ids_and_the_rest_kept(tmp_path: Path) -> None:
    # a scene whose attack fails (here: a model returning NaN for one scene) is named once the
    # other scenes' lines are written; --resume then redoes only that scene
    import torch

    from trajcert.studies.attack_run import AttackSpec, attack_to_jsonl
    from trajectories.datasets import default_data
    from trajectories.predictors import ConstantVelocity

    class Broken(ConstantVelocity):
        def sample(self, scenes, k, generator=None):  # type: ignore[override]
            out = super().sample(scenes, k, generator=generator)
            bad = (scenes.scene_id == int(scenes_all.scene_id[2])).reshape(-1, *[1] * (out.dim() - 1))
            return torch.where(bad, torch.full_like(out, float("nan")), out)

    scenes_all = default_data("synthetic", seed=0)[1][:5]
    sids = [int(i) for i in scenes_all.scene_id]
    spec = AttackSpec(attack="control-action", d_max=0.5, iterations=2, k=2)
    out = tmp_path / "attack.jsonl"
    # the serial default fails fast, naming the scene, and keeps the lines written before it
    with pytest.raises(ValueError, match=rf"scene_id {sids[2]}: the model returned non-finite"):
        list(attack_to_jsonl(spec, Broken(), scenes_all, out, progress=False, scenes_per_task=2))
    assert [json.loads(x)["scene_id"] for x in out.read_text().splitlines()[1:]] == sids[:2]
    # as on Ray: the failed task is reported after the others are written
    out2 = tmp_path / "attack2.jsonl"
    with pytest.raises(
        ValueError, match=rf"1 task\(s\) failed, covering 2 item\(s\) \({sids[2]}, {sids[3]}\)"
    ):
        run = attack_to_jsonl(
            spec,
            Broken(),
            scenes_all,
            out2,
            progress=False,
            scenes_per_task=2,
            backend=SerialBackend(fail_fast=False),
        )
        list(run)
    assert [json.loads(x)["scene_id"] for x in out2.read_text().splitlines()[1:]] == [*sids[:2], sids[4]]
    good = list(attack_to_jsonl(spec, ConstantVelocity(), scenes_all, out2, progress=False, resume=True))
    assert [r["scene_id"] for r in good] == sids[2:4]  # only the failed task's scenes are redone
    assert [json.loads(x)["scene_id"] for x in out2.read_text().splitlines()[1:]] == sids
