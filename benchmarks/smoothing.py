"""Benchmark of the smoothed predictor: one batched call versus the seed's per-draw loop.

For the CVAE (the trained L-GAP model of ``runs/lgap-cvae`` if present, else an untrained
``CVAE()``) on B test scenes (L-GAP where the real data is present, synthetic otherwise), n noise
draws and K samples per draw, three wall times (median over ``--repeats`` interleaved rounds,
under ``torch.no_grad()``):

* batched: ``SmoothedPredictor(cvae, noise, n).sample(scenes, K)`` — noise, chunked base calls
  on all B * n copies (``workers`` chunks at a time, in threads), aggregation;
* batched, one chunk at a time: the same with ``workers=1`` (so batched-sequential / batched is
  the gain of running chunks concurrently);
* loop: the seed's way, n separate base calls, one per noise draw, then the mean; where torch
  has more than one thread, also on a single thread (the wrapper's chunks run single-threaded,
  and one thread can be the faster setting of a sequential loop), and ``loop / batched`` uses
  the faster of the two;
* floor: one plain base call on the already-expanded B * n noisy batch;
* chunked floor: plain base calls on the expanded batch, split into the wrapper's chunks and run
  ``workers`` at a time as the wrapper runs them (so batched / chunked floor is the wrapper's own
  overhead: noise, copies, aggregation).

All of them get the same torch threads (``--threads``, default torch's: one per core): the loop
and the floor use them inside each call, the wrapper additionally runs chunks concurrently.
``OMP_WAIT_POLICY=PASSIVE`` is set (unless already set) before torch starts, as the ``trajcert``
command does: busy-waiting OpenMP threads would slow concurrent chunks down.

Peak memory of ``draws`` for ``--memory-n`` draws (default 1000) with chunking (default chunk
size) and without (one base call on all B * n scenes), for ``--memory-scenes`` scenes (default 32:
unchunked, B = 256 and n = 1000 is one CVAE call on 256000 scenes, about 18 GiB, more than a
small shared machine has; pass ``--memory-scenes 256`` where it fits). Each configuration runs in a fresh
subprocess, which loads the model and data and warms up; then it reads its resident set size
(``VmRSS`` of ``/proc/self/status``), resets the kernel's high-water mark (writing 5 to
``/proc/self/clear_refs``, Linux), runs ``draws`` and reports ``VmHWM - VmRSS``: the peak extra
memory of the call. Where the reset is not available it falls back to the growth of
``getrusage(RUSAGE_SELF).ru_maxrss``, which misses peaks below the setup's own high-water mark.
tracemalloc is not used because it does not see torch's CPU allocations. The output tensor
[B, n, K, T, 2] is part of both figures.

Run: ``python benchmarks/smoothing.py`` (``--help`` for the options).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Run as a script, this file's folder comes first on sys.path and its name would shadow the
# `smoothing` package: put the repository root there instead.
if sys.path and Path(sys.path[0] or ".").resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(ROOT)
sys.path.append(str(Path(__file__).resolve().parent))  # after the packages: the shared set-up
from _common import load_model, test_scenes  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument(
        "--checkpoint",
        default=str(ROOT / "runs" / "lgap-cvae"),
        help="trained CVAE checkpoint directory (an untrained CVAE() where absent)",
    )
    p.add_argument(
        "--data",
        default="auto",
        choices=["auto", "lgap", "synthetic"],
        help="test scenes: auto = L-GAP where the real data is present, else synthetic",
    )
    p.add_argument("--scenes", type=int, default=256, help="B, scenes per batch")
    p.add_argument("--n", type=int, default=20, help="noise draws per scene")
    p.add_argument("--k", type=int, default=6, help="samples per draw (K)")
    p.add_argument("--sigma", type=float, default=0.2, help="position noise std in metres")
    p.add_argument("--repeats", type=int, default=7, help="timed rounds (median reported)")
    p.add_argument(
        "--chunk-size", type=int, default=None, help="scenes per base call (default: the wrapper's)"
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="chunks at once (default: the wrapper's, smoothing.default_workers)",
    )
    p.add_argument("--memory-n", type=int, default=1000, help="draws per scene of the memory comparison")
    p.add_argument("--memory-scenes", type=int, default=32, help="B of the memory comparison")
    p.add_argument("--skip-memory", action="store_true", help="only the timings")
    p.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: torch's, one per core)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")
    p.add_argument("--memory-child", type=str, default=None, help=argparse.SUPPRESS)
    return p.parse_args(argv)


def setup(args: argparse.Namespace, B: int):
    """Seeded model (eval mode) and B test scenes."""
    import torch

    from trajectories.scene import Scenes

    model, model_name = load_model(args.checkpoint, args.threads, args.seed)
    test, name = test_scenes(args.data)

    reps = -(-B // test.B)
    scenes = Scenes.cat([test] * reps)[:B] if reps > 1 else test[:B]
    tiled = " tiled" if reps > 1 else ""
    return torch, model, model_name, scenes, f"{name} test ({test.B} scenes, first {B}{tiled})"


def wall_times(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def timings(args: argparse.Namespace) -> dict:
    torch, model, model_name, scenes, data_name = setup(args, args.scenes)
    from tqdm import tqdm

    from smoothing import PositionNoise, SmoothedPredictor
    from smoothing.smoothed import ordered_map

    n, K = args.n, args.k
    noise = PositionNoise(args.sigma)
    sp = SmoothedPredictor(model, noise, n=n, chunk_size=args.chunk_size, workers=args.workers)
    sequential = SmoothedPredictor(model, noise, n=n, chunk_size=args.chunk_size, workers=1)
    g = torch.Generator().manual_seed(args.seed)

    def batched():
        return sp.sample(scenes, K, generator=g)

    def batched_sequential():
        return sequential.sample(scenes, K, generator=g)

    def loop():  # the seed's way: one base call per noise draw
        outs = [model.sample(noise(scenes, g), K, generator=g) for _ in range(n)]
        return torch.stack(outs, dim=1).mean(dim=1)

    expanded = noise.draw(scenes, n, g)
    chunk, workers = sp.chunk_size_for(scenes.device, K), sp.workers_for(scenes.device)
    pieces = [expanded[start : start + chunk] for start in range(0, expanded.B, chunk)]

    def floor():
        return model.sample(expanded, K, generator=g)

    def piece(i: int):  # one chunk, with its own generator as the wrapper gives it
        return model.sample(pieces[i], K, generator=torch.Generator().manual_seed(i))

    def chunked_floor():  # the wrapper's chunks, run as the wrapper runs them
        return torch.cat(list(ordered_map(piece, len(pieces), workers)))

    threads = torch.get_num_threads()

    def loop_one_thread():
        torch.set_num_threads(1)
        try:
            return loop()
        finally:
            torch.set_num_threads(threads)

    fns = {
        "batched": batched,
        "batched_sequential": batched_sequential,
        "loop": loop,
        "floor": floor,
        "chunked_floor": chunked_floor,
    }
    if threads > 1:
        fns["loop_1_thread"] = loop_one_thread
    runs: dict[str, list[float]] = {key: [] for key in fns}
    with torch.no_grad():
        for fn in fns.values():  # warm-up
            fn()
        for _ in tqdm(range(args.repeats), desc="timing rounds", file=sys.stderr):
            for key, fn in fns.items():  # interleaved, so that load drift hits all alike
                runs[key] += wall_times(fn, 1)
    med = {k: statistics.median(v) for k, v in runs.items()}
    best = {k: min(v) for k, v in runs.items()}
    loop_med = min(med["loop"], med.get("loop_1_thread", math.inf))
    loop_best = min(best["loop"], best.get("loop_1_thread", math.inf))
    return {
        "model": model_name,
        "data": data_name,
        "B": scenes.B,
        "n": n,
        "K": K,
        "sigma": args.sigma,
        "chunk_size": chunk,
        "workers": workers,
        "threads": threads,
        "repeats": args.repeats,
        "seconds": med,
        "best_seconds": best,
        "all_seconds": runs,
        "best_batched_over_floor": best["batched"] / best["floor"],
        "best_batched_over_chunked_floor": best["batched"] / best["chunked_floor"],
        "best_loop_over_batched": loop_best / best["batched"],
        "best_sequential_over_batched": best["batched_sequential"] / best["batched"],
        "batched_over_floor": med["batched"] / med["floor"],
        "batched_over_chunked_floor": med["batched"] / med["chunked_floor"],
        "loop_over_batched": loop_med / med["batched"],
        "sequential_over_batched": med["batched_sequential"] / med["batched"],
    }


def memory_child(args: argparse.Namespace) -> None:
    """One memory configuration in this process; prints one JSON line."""
    B = args.memory_scenes
    torch, model, _, scenes, _ = setup(args, B)
    from smoothing import PositionNoise, SmoothedPredictor

    chunk = None if args.memory_child == "default" else int(args.memory_child)
    sp = SmoothedPredictor(
        model, PositionNoise(args.sigma), n=args.memory_n, chunk_size=chunk, workers=args.workers
    )
    g = torch.Generator().manual_seed(args.seed)
    with torch.no_grad():
        sp.draws(scenes[:2], n=2, k=args.k, generator=g)  # warm-up: libraries, allocator
        before, method = _rss_kib(), "VmHWM - VmRSS (clear_refs reset)"
        try:
            Path("/proc/self/clear_refs").write_text("5")
        except OSError:
            before, method = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "ru_maxrss growth"
        t0 = time.perf_counter()
        out = sp.draws(scenes, k=args.k, generator=g)
        seconds = time.perf_counter() - t0
        peak = (
            _hwm_kib() if method.startswith("VmHWM") else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        )
    print(
        json.dumps(
            {
                "chunk_size": sp.chunk_size_for(scenes.device, args.k),
                "B": B,
                "n": args.memory_n,
                "workers": sp.workers_for(scenes.device),
                "peak_growth_mib": (peak - before) / 1024,
                "method": method,
                "output_mib": out.numel() * out.element_size() / 2**20,
                "seconds": seconds,
            }
        )
    )


def _status_kib(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise OSError(f"{key} not in /proc/self/status")


def _rss_kib() -> int:
    try:
        return _status_kib("VmRSS")
    except OSError:
        return 0


def _hwm_kib() -> int:
    return _status_kib("VmHWM")


def memory(args: argparse.Namespace) -> list[dict]:
    """Chunked and unchunked at B = --memory-scenes, then chunked at B = --scenes."""
    configs = [(args.memory_scenes, "default"), (args.memory_scenes, str(args.memory_scenes * args.memory_n))]
    if args.scenes != args.memory_scenes:
        configs.append((args.scenes, "default"))
    results = []
    for B, chunk in configs:
        cmd = [
            sys.executable,
            __file__,
            "--memory-child",
            chunk,
            "--checkpoint",
            args.checkpoint,
            "--data",
            args.data,
            "--scenes",
            str(args.scenes),
            "--k",
            str(args.k),
            "--sigma",
            str(args.sigma),
            "--memory-n",
            str(args.memory_n),
            "--seed",
            str(args.seed),
            "--memory-scenes",
            str(B),
        ]
        cmd += [] if args.threads is None else ["--threads", str(args.threads)]
        cmd += [] if args.workers is None else ["--workers", str(args.workers)]
        proc = subprocess.run(cmd, check=False, capture_output=True, text=True, env=os.environ)
        if proc.returncode != 0:
            raise RuntimeError(f"memory run (chunk {chunk}) failed:\n{proc.stderr[-2000:]}")
        results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    return results


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch starts its OpenMP threads
    if args.threads is not None:
        os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    if args.memory_child is not None:
        memory_child(args)
        return 0
    t = timings(args)
    s, b = t["seconds"], t["best_seconds"]
    print(f"smoothing benchmark: {t['model']}, {t['data']}")
    print(
        f"B = {t['B']} scenes, n = {t['n']} draws, K = {t['K']} samples, "
        f"position noise sigma = {t['sigma']} m, chunk_size = {t['chunk_size']}, workers = {t['workers']}, "
        f"{t['threads']} torch thread(s), median of {t['repeats']} rounds, no_grad"
    )
    calls = f"calls of <= {t['chunk_size']}"
    rows = [
        ("batched", f"batched wrapper (B*n = {t['B'] * t['n']} scenes, {calls}, {t['workers']} at a time)"),
        ("batched_sequential", "batched wrapper, one call at a time (workers = 1)"),
        ("loop", f"per-draw loop (n = {t['n']} base calls of B = {t['B']} scenes)"),
        ("loop_1_thread", "per-draw loop on 1 torch thread"),
        ("floor", "floor (one base call on the expanded batch)"),
        ("chunked_floor", f"chunked floor (the wrapper's {calls} on the expanded batch)"),
    ]
    print(f"  {'':<72} {'median':>9}    {'min':>9}")
    for key, label in rows:
        if key not in s:
            continue
        print(f"  {label:<72} {s[key] * 1e3:9.1f} ms {b[key] * 1e3:9.1f} ms")
    for kind, prefix in (("medians", ""), ("minima: least disturbed by other load", "best_")):
        print(
            f"  batched / floor = {t[prefix + 'batched_over_floor']:.3f} (target <= 1.25)   "
            f"batched / chunked floor = {t[prefix + 'batched_over_chunked_floor']:.3f}   "
            f"loop (faster setting) / batched = {t[prefix + 'loop_over_batched']:.3f} (target > 1)   "
            f"one at a time / batched = {t[prefix + 'sequential_over_batched']:.3f}   [{kind}]"
        )
    result = {"timing": t}
    if not args.skip_memory:
        mem = memory(args)
        result["memory"] = mem
        print(
            f"peak memory of draws(), n = {args.memory_n} draws, K = {args.k} "
            f"(fresh subprocess each, {mem[0]['method']}):"
        )
        for m in mem:
            label = "unchunked" if m["chunk_size"] >= m["B"] * m["n"] else "chunked"
            print(
                f"  B = {m['B']:>4}, {label:<9} (chunk_size = {m['chunk_size']:>7}, "
                f"workers = {m['workers']}): "
                f"{m['peak_growth_mib']:8.0f} MiB, of which output {m['output_mib']:6.0f} MiB "
                f"({m['seconds']:.1f} s)"
            )
        ratio = mem[1]["peak_growth_mib"] / max(mem[0]["peak_growth_mib"], 1e-9)
        print(f"  unchunked / chunked at B = {mem[0]['B']}: {ratio:.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
