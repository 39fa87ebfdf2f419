"""Ray backend against the serial backend on the same cores, and the projected cluster wall time.

Measured side by side in one run (inside a loopback-only network namespace, see below):

* ``certify`` of the first ``--scenes`` (64) held-out L-GAP scenes at n = ``--n`` (2000) with the
  trained CVAE (``runs/lgap-cvae``; the constant-velocity model where it is absent, said so):
  the serial backend with ``--cpus`` (2) torch threads, then Ray on ``--cpus`` CPUs (one CPU and
  one torch thread per task, ``--scenes-per-task`` scenes per task) and Ray on 1 CPU.
  Printed: the overhead ratio ``T(ray, 2 CPUs) / T(serial, 2 cores)`` (target <= 1.15: Ray cannot
  be faster than the cores it has; the point is that it costs almost nothing) and the task
  throughput scaling ``T(ray, 1 CPU) / T(ray, 2 CPUs)`` (target >= 1.7). Ray's start-up and the
  workers' first import of torch are one-off costs outside the timed maps (a warm-up map runs first).
* The smoke grid (``trajcert experiment --config smoke``) the same three ways, twice: the whole run
  (its tiny models trained in the driver, a serial part) and its tasks only (the models of the
  first run loaded, so that only the attack chunks and the cells, the tasks, are timed).
* The projected wall time of the full ``paper-lgap`` grid on all 247 held-out scenes for 8, 32 and
  128 CPUs, from the measured per-task costs (assumptions printed with the numbers).

Ray is started only inside a network namespace with nothing but loopback::

    unshare -n sh -c 'ip link set lo up; python benchmarks/ray_scaling.py'

It exits (status 2) outside one, and skips with a message where /work/shared/data is absent.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import socket
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Run as a script, this file's folder comes first on sys.path and its name would shadow the
# `certify` package: put the repository root there instead.
if sys.path and Path(sys.path[0] or ".").resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(ROOT)

OVERHEAD_TARGET = 1.15
SCALING_TARGET = 1.7
# The paper-lgap grid's serial costs on 64 held-out scenes, measured by its run (docs/results.md:
# 2675 s wall on this machine, 1 torch thread): training 6 min (14 models: 2 base + 12 noisy, on
# the 777 training scenes: independent of the number of evaluated scenes), attacks 37 min,
# evaluation 2 min (both linear in the number of evaluated scenes).
GRID_TRAIN_S, GRID_ATTACK_S, GRID_EVAL_S, GRID_SCENES, GRID_MODELS = 360.0, 2220.0, 120.0, 64, 14
GRID_ATTACK_KEYS = 78  # (model, attacked setting, d_max > 0): 2 x 3 transfer + 2 x 12 x 3 adaptive
HELD_OUT = 247
PROBE_TASKS = 400


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--checkpoint", default=str(ROOT / "runs" / "lgap-cvae"))
    p.add_argument("--scenes", type=int, default=64)
    p.add_argument("--n", type=int, default=2000)
    p.add_argument("--cpus", type=int, default=2)
    p.add_argument("--scenes-per-task", type=int, default=2)
    p.add_argument("--sigma", type=float, default=0.25)
    return p.parse_args(argv)


def loopback_only() -> str | None:
    others = [name for _, name in socket.if_nameindex() if name != "lo"]
    if others:
        return (
            f"interfaces {', '.join(others)} are present: run inside a loopback-only namespace, "
            "unshare -n sh -c 'ip link set lo up; python benchmarks/ray_scaling.py'"
        )
    return None


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    reason = loopback_only()
    if reason:
        print(f"ray_scaling: refusing to start Ray: {reason}", file=sys.stderr)
        return 2
    if not Path("/work/shared/data").is_dir():
        print("ray_scaling: skipped: /work/shared/data (the L-GAP data) is absent")
        return 0
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the CLI: before torch is imported
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if "RAY_AUTH_MODE" not in os.environ:  # token authentication with a throwaway token (docs/scale-out.md)
        import secrets

        token = Path(tempfile.mkdtemp(prefix="ray-bench-auth-")) / "auth_token"
        token.write_text(secrets.token_hex(32))
        os.environ.update(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN_PATH=str(token))

    import torch

    from smoothing import noise_from_name
    from trajcert.backends import RayBackend, SerialBackend, Task
    from trajcert.backends.tasks import probe_task
    from trajcert.studies.certify_run import certify_to_jsonl
    from trajcert.studies.grid import run_experiment
    from trajectories.datasets import default_data
    from trajectories.predictors import ConstantVelocity

    ckpt = Path(args.checkpoint)
    if (ckpt / "model.pt").is_file():
        from trajectories.training import load_checkpoint

        model, _ = load_checkpoint(ckpt)
        what = f"trained CVAE ({ckpt})"
    else:
        model, what = ConstantVelocity(), f"ConstantVelocity (no checkpoint at {ckpt})"
    model.eval()
    scenes = default_data("lgap", seed=0, split="group")[1][: args.scenes]
    noise = noise_from_name("pos", args.sigma)
    radii = [0.0, 0.25, 0.5, 1.0]
    tmp = Path(tempfile.mkdtemp(prefix="ray-bench-"))
    print(
        f"certify: {scenes.B} held-out L-GAP scenes, n={args.n}, {what}, position noise {args.sigma} m, "
        f"{args.scenes_per_task} scenes per task; machine: {os.cpu_count()} cores, load "
        f"{os.getloadavg()[0]:.1f} at start"
    )

    def certify(out: Path, backend, threads: int | None = None, warm_up: bool = False) -> float:
        if threads is not None:
            torch.set_num_threads(threads)
        start = time.perf_counter()
        todo, n = (scenes[: 2 * args.cpus], 20) if warm_up else (scenes, args.n)
        certs = certify_to_jsonl(
            "percentile",
            model,
            todo,
            noise,
            out,
            radii=radii,
            n=n,
            alpha=0.05,
            seed=0,
            progress=False,
            backend=backend,
            scenes_per_task=1 if warm_up else args.scenes_per_task,
            identity={"model": {"benchmark": what}},
        )
        for _ in certs:
            pass
        return time.perf_counter() - start

    def grid(out: Path, backend=None, models: Path | None = None) -> float:
        """Wall time of the smoke grid; with ``models`` (a finished run's ``models/``) the trained
        models are loaded instead of trained, so that only the attack chunks and cells (the tasks) count."""
        if models is not None:
            out.mkdir(parents=True)
            shutil.copytree(models, out / "models")
        start = time.perf_counter()
        run_experiment("smoke", out, force=models is None, progress=False, backend=backend, cells_per_task=4)
        return time.perf_counter() - start

    serial = certify(tmp / "serial.jsonl", SerialBackend(), threads=args.cpus)
    print(f"  serial backend, {args.cpus} torch threads:      {serial:8.1f} s")
    grid(tmp / "grid-serial-warm")  # the grid's code, once, in this process (as the workers get below)
    grid_serial = grid(tmp / "grid-serial")
    trained = tmp / "grid-serial" / "models"
    tasks_serial = grid(tmp / "grid-serial-tasks", models=trained)
    grids: dict[int, float] = {}
    grid_tasks: dict[int, float] = {}
    timings: dict[int, float] = {}
    probe_s = 0.0
    for cpus in (args.cpus, 1):
        with RayBackend(num_cpus=cpus) as backend:
            start = time.perf_counter()
            list(backend.map_tasks(probe_task, [Task(i, (i,), i) for i in range(2 * cpus)]))
            certify(tmp / f"warm{cpus}.jsonl", backend, warm_up=True)  # workers import the certify code
            started = time.perf_counter() - start
            timings[cpus] = certify(tmp / f"ray{cpus}.jsonl", backend)
            grid(tmp / f"grid-warm{cpus}", backend)  # the grid's task code, once, in every worker
            grids[cpus] = grid(tmp / f"grid-ray{cpus}", backend)
            grid_tasks[cpus] = grid(tmp / f"grid-ray{cpus}-tasks", backend, models=trained)
            if cpus == args.cpus:  # Ray's own cost per task: empty tasks through the same machinery
                probes = [Task(i, (i,), i) for i in range(PROBE_TASKS)]
                t0 = time.perf_counter()
                list(backend.map_tasks(probe_task, probes, shared="x"))
                probe_s = (time.perf_counter() - t0) * cpus / PROBE_TASKS  # CPU-seconds per task
        same = (tmp / f"ray{cpus}.jsonl").read_bytes() == (tmp / "serial.jsonl").read_bytes()
        print(
            f"  ray backend, {cpus} CPU(s) (1 thread per task): {timings[cpus]:8.1f} s   "
            f"(start-up and warm-up {started:.1f} s, outside; output byte-identical to serial: {same})"
        )
    overhead = timings[args.cpus] / serial
    scaling = timings[1] / timings[args.cpus]
    print(
        f"overhead ratio T(ray, {args.cpus} CPUs) / T(serial, {args.cpus} cores) = {overhead:.3f} "
        f"(target <= {OVERHEAD_TARGET}): {'PASS' if overhead <= OVERHEAD_TARGET else 'FAIL'}"
    )
    print(
        f"task throughput scaling 1 -> {args.cpus} CPUs = {scaling:.2f}x "
        f"(target >= {SCALING_TARGET}x): {'PASS' if scaling >= SCALING_TARGET else 'FAIL'}"
    )
    print(
        f"smoke grid (trajcert experiment --config smoke, 40 cells, 10 attack chunks, 6 tiny models trained in "
        f"the driver, 4 cells per task): serial {grid_serial:.1f} s, ray {args.cpus} CPUs {grids[args.cpus]:.1f} s, "
        f"ray 1 CPU {grids[1]:.1f} s; overhead ratio {grids[args.cpus] / grid_serial:.3f} "
        f"(target <= {OVERHEAD_TARGET}), scaling 1 -> {args.cpus} CPUs {grids[1] / grids[args.cpus]:.2f}x"
    )
    t_over, t_scale = grid_tasks[args.cpus] / tasks_serial, grid_tasks[1] / grid_tasks[args.cpus]
    print(
        f"smoke grid tasks only (the trained models loaded, so only the attack chunks and cells run): serial "
        f"{tasks_serial:.2f} s, ray {args.cpus} CPUs {grid_tasks[args.cpus]:.2f} s, ray 1 CPU {grid_tasks[1]:.2f} s; "
        f"overhead ratio {t_over:.3f} (target <= {OVERHEAD_TARGET}): {'PASS' if t_over <= OVERHEAD_TARGET else 'FAIL'}, "
        f"scaling 1 -> {args.cpus} CPUs {t_scale:.2f}x (target >= {SCALING_TARGET}x): "
        f"{'PASS' if t_scale >= SCALING_TARGET else 'FAIL'}"
    )

    # ---------------------------------------------------------------- projection
    tasks = math.ceil(scenes.B / args.scenes_per_task)
    per_task = timings[1] / tasks  # one CPU: the measured cost of one task, Ray's overhead included
    overhead_per_task = probe_s  # CPU-seconds per task, measured with empty tasks
    scale = HELD_OUT / GRID_SCENES
    work = (GRID_ATTACK_S + GRID_EVAL_S) * scale  # CPU-seconds, linear in the scenes
    grid_tasks = GRID_ATTACK_KEYS * math.ceil(HELD_OUT / 8)  # tasks of 8 scenes
    train_task = GRID_TRAIN_S / GRID_MODELS
    print(
        f"projected wall time of the full paper-lgap grid on all {HELD_OUT} held-out scenes "
        f"(measured here: {per_task:.2f} s per certify task on 1 CPU, Ray's overhead "
        f"{overhead_per_task * 1000:.1f} CPU-ms per task, from {PROBE_TASKS} empty tasks):"
    )
    for cpus in (8, 32, 128):
        t = math.ceil(GRID_MODELS / cpus) * train_task + (work + grid_tasks * overhead_per_task) / min(
            cpus, grid_tasks
        )
        print(f"  {cpus:4d} CPUs: {t / 60:7.1f} min")
    print(
        f"  assumptions: the grid's serial costs are those of its {GRID_SCENES}-scene run (docs/results.md: "
        f"training {GRID_TRAIN_S / 60:.0f} min for {GRID_MODELS} models, attacks {GRID_ATTACK_S / 60:.0f} min, "
        f"evaluation {GRID_EVAL_S / 60:.0f} min, 1 torch thread); attacks and evaluation scale linearly "
        f"with the scenes (x {scale:.2f}) and split into {grid_tasks} tasks of 8 scenes per (model, attacked "
        f"setting, d_max) ({GRID_ATTACK_KEYS} keys) that run in parallel, each with the per-task Ray overhead "
        f"measured here; the {GRID_MODELS} trainings are tasks of their own that run first "
        f"({train_task:.0f} s each); data loading, the driver's writes and stragglers are ignored; the "
        "cluster's CPUs are as fast as this machine's."
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
