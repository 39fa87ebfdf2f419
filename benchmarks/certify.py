"""Benchmark of the percentile certificate: its cost over the base model's forward passes, and its memory.

Time: certifying one scene (the first test scene: L-GAP where the real data is present, synthetic
otherwise) with ``--n`` draws (default 10,000) by ``percentile_certificate`` (summary = mean of
``--k`` base samples per draw, the certificate's default k = 20; ``--radii``, ``--alpha``,
``--band``), against the *floor*: ``model.sample`` alone on the already-noised, already-expanded
batch of the n noisy copies, split into the same chunks the certificate uses (so the ratio is the
certificate's own overhead: noise, copies, summaries, order statistics, bounds). The model is the
trained L-GAP CVAE of ``--checkpoint`` (``runs/lgap-cvae``) where present, else an untrained
``CVAE()``. Both are timed under ``torch.no_grad()``, interleaved over ``--repeats`` rounds after a
warm-up; the ratio of the medians is printed (target: at most 1.3).

Memory: each configuration runs in a fresh subprocess that loads the model and the scene and warms
up (a tiny certificate), reads its resident set size, resets the kernel's high-water mark (writing
5 to ``/proc/self/clear_refs``, Linux), runs the certificate with ``--memory-n`` draws (default
100,000) and reports ``VmHWM - VmRSS``: the peak extra memory of the call (target: under 1 GiB).
Where the reset is unavailable it falls back to the growth of ``getrusage(RUSAGE_SELF).ru_maxrss``
over the baseline after imports and warm-up (which misses peaks below that baseline). tracemalloc is
not used: it does not see torch's CPU allocations.

Run: ``python benchmarks/certify.py`` (``--help`` for the options).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Run as a script, this file's folder comes first on sys.path and its name would shadow the
# `certify` package: put the repository root there instead.
if sys.path and Path(sys.path[0] or ".").resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(ROOT)
sys.path.append(str(Path(__file__).resolve().parent))  # after the packages: the shared set-up
from _common import load_model, status_kib, test_scenes  # noqa: E402

RATIO_TARGET = 1.3
MEMORY_TARGET_MIB = 1024.0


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
        help="test scene: auto = L-GAP where the real data is present, else synthetic",
    )
    p.add_argument("--n", type=int, default=10_000, help="draws of the timed certificate")
    p.add_argument("--k", type=int, default=20, help="base samples per draw (the summary is their mean)")
    p.add_argument("--sigma", type=float, default=0.25, help="position noise std in metres")
    p.add_argument("--radii", type=float, nargs="+", default=[0.0, 0.25, 0.5, 1.0], help="whitened radii")
    p.add_argument("--alpha", type=float, default=0.05, help="failure probability")
    p.add_argument("--band", choices=["binomial", "dkw"], default="binomial", help="percentile band")
    p.add_argument(
        "--chunk-size",
        type=int,
        default=None,
        help="noisy scenes per base call (default: the certificate's per-device default)",
    )
    p.add_argument("--repeats", type=int, default=3, help="timed rounds (median reported)")
    p.add_argument("--memory-n", type=int, default=100_000, help="draws of the memory measurement")
    p.add_argument("--skip-memory", action="store_true", help="only the timings")
    p.add_argument("--skip-timing", action="store_true", help="only the memory")
    p.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: torch's, one per core)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")
    p.add_argument("--memory-child", choices=["certificate", "floor"], default=None, help=argparse.SUPPRESS)
    return p.parse_args(argv)


def setup(args: argparse.Namespace):
    """(torch, model in eval mode, its description, one test scene, the data's description)."""
    import torch

    model, model_name = load_model(args.checkpoint, args.threads, args.seed)
    test, name = test_scenes(args.data)
    return torch, model, model_name, test[0], f"{name} test split, scene_id {int(test.scene_id[0])}"


def _blocks(n: int, B: int, chunk_size: int | None, device, k: int) -> list[list[tuple[int, int]]]:
    """The (start, stop) base-call slices of ``certify.certificate.sample_summaries`` for B * n
    copies, per block (one ``SmoothedPredictor.draws`` call, whose chunks run concurrently)."""
    from certify.certificate import draw_plan

    block, chunk = draw_plan(n, B, chunk_size, device, k)
    out = []
    done = 0
    while done < n:  # blocks of `block` draws per scene, each split into calls of `chunk` scenes
        m = min(block, n - done)
        out.append([(done * B + s, done * B + min(B * m, s + chunk)) for s in range(0, B * m, chunk)])
        done += m
    return out


def _chunks(n: int, B: int, chunk_size: int | None, device, k: int) -> list[tuple[int, int]]:
    """All base-call slices of :func:`_blocks`, in order."""
    return [ab for block in _blocks(n, B, chunk_size, device, k) for ab in block]


def timings(args: argparse.Namespace) -> dict:
    torch, model, model_name, scene, data_name = setup(args)
    from tqdm import tqdm

    from certify.percentile import percentile_certificate
    from smoothing import PositionNoise, default_workers
    from smoothing.smoothed import ordered_map

    noise = PositionNoise(args.sigma)
    n, K = args.n, args.k
    g = torch.Generator().manual_seed(args.seed)
    expanded = noise.draw(scene, n, g)  # the n noisy copies, already expanded
    blocks = [
        [expanded[a:b] for a, b in block] for block in _blocks(n, scene.B, args.chunk_size, scene.device, K)
    ]
    pieces = [p for block in blocks for p in block]
    workers = default_workers(scene.device)

    def certificate():
        return percentile_certificate(
            model,
            scene,
            noise,
            args.radii,
            n,
            args.alpha,
            k=K,
            band=args.band,
            seed=args.seed,
            chunk_size=args.chunk_size,
        )

    def floor():  # the certificate's base calls, block by block, `workers` chunks at a time
        def call(block, i):  # a generator per chunk, as the smoother gives each chunk
            return model.sample(block[i], K, generator=torch.Generator().manual_seed(i))

        return [list(ordered_map(partial(call, block), len(block), workers)) for block in blocks]

    fns = {"certificate": certificate, "floor": floor}
    runs: dict[str, list[float]] = {key: [] for key in fns}
    with torch.no_grad():
        percentile_certificate(
            model, scene, noise, args.radii, 200, args.alpha, k=K, band=args.band
        )  # warm-up
        floor()
        for _ in tqdm(range(args.repeats), desc="timing rounds", file=sys.stderr):
            for key, fn in fns.items():  # interleaved, so that load drift hits both alike
                t0 = time.perf_counter()
                fn()
                runs[key].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in runs.items()}
    return {
        "model": model_name,
        "data": data_name,
        "n": n,
        "K": K,
        "sigma": args.sigma,
        "radii": args.radii,
        "band": args.band,
        "alpha": args.alpha,
        "base_calls": len(pieces),
        "chunk_scenes": max(b - a for a, b in _chunks(n, scene.B, args.chunk_size, scene.device, args.k)),
        "threads": torch.get_num_threads(),
        "workers": workers,
        "repeats": args.repeats,
        "seconds": med,
        "all_seconds": runs,
        "ratio": med["certificate"] / med["floor"],
        "best_ratio": min(runs["certificate"]) / min(runs["floor"]),
        "ratio_target": RATIO_TARGET,
    }


def memory_child(args: argparse.Namespace) -> None:
    """One memory configuration in this process; prints one JSON line."""
    torch, model, _, scene, _ = setup(args)
    from certify.percentile import percentile_certificate
    from smoothing import PositionNoise

    noise = PositionNoise(args.sigma)
    n = args.memory_n
    with torch.no_grad():
        percentile_certificate(
            model, scene, noise, args.radii, 200, args.alpha, k=args.k, band=args.band
        )  # warm-up
        try:
            before, method = status_kib("VmRSS"), "VmHWM - VmRSS (clear_refs reset)"
            Path("/proc/self/clear_refs").write_text("5")
        except OSError:
            before, method = (
                resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                "ru_maxrss growth over baseline",
            )
        t0 = time.perf_counter()
        if args.memory_child == "certificate":
            percentile_certificate(
                model,
                scene,
                noise,
                args.radii,
                n,
                args.alpha,
                k=args.k,
                band=args.band,
                seed=args.seed,
                chunk_size=args.chunk_size,
            )
        else:  # the largest single base call of the certificate, for comparison
            a, b = max(
                _chunks(n, scene.B, args.chunk_size, scene.device, args.k), key=lambda ab: ab[1] - ab[0]
            )
            model.sample(noise.draw(scene, b - a, torch.Generator().manual_seed(0)), args.k)
        seconds = time.perf_counter() - t0
        peak = (
            status_kib("VmHWM")
            if method.startswith("VmHWM")
            else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        )
    print(
        json.dumps(
            {
                "config": args.memory_child,
                "n": n,
                "K": args.k,
                "peak_growth_mib": (peak - before) / 1024,
                "baseline_rss_mib": before / 1024,
                "method": method,
                "seconds": seconds,
            }
        )
    )


def memory(args: argparse.Namespace) -> list[dict]:
    out = []
    for config in ("floor", "certificate"):
        cmd = [
            sys.executable,
            str(Path(__file__).resolve()),
            "--memory-child",
            config,
            "--checkpoint",
            args.checkpoint,
            "--data",
            args.data,
            "--memory-n",
            str(args.memory_n),
            "--k",
            str(args.k),
            "--sigma",
            str(args.sigma),
            "--alpha",
            str(args.alpha),
            "--band",
            args.band,
            "--seed",
            str(args.seed),
            "--radii",
            *map(str, args.radii),
        ]
        if args.chunk_size is not None:
            cmd += ["--chunk-size", str(args.chunk_size)]
        if args.threads is not None:
            cmd += ["--threads", str(args.threads)]
        res = subprocess.run(cmd, capture_output=True, text=True, check=True)
        out.append(json.loads(res.stdout.strip().splitlines()[-1]))
    return out


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch starts its OpenMP threads
    if args.memory_child:
        memory_child(args)
        return 0
    report: dict = {}
    ok = True
    if not args.skip_timing:
        t = timings(args)
        report["timing"] = t
        print(
            f"{t['model']} on {t['data']}: percentile certificate, n={t['n']} draws x K={t['K']} samples, "
            f"{t['base_calls']} base calls of <= {t['chunk_scenes']} scenes, {t['workers']} at a time, "
            f"{t['threads']} torch thread(s)"
        )
        print(
            f"  certificate {t['seconds']['certificate']:.2f} s, base forward passes alone "
            f"{t['seconds']['floor']:.2f} s (medians of {t['repeats']})"
        )
        verdict = "OK" if t["ratio"] <= RATIO_TARGET else "ABOVE TARGET"
        print(
            f"  ratio certificate / forward passes = {t['ratio']:.3f} (medians; best-of-{t['repeats']} "
            f"ratio {t['best_ratio']:.3f}; target <= {RATIO_TARGET}) {verdict}"
        )
        ok &= t["ratio"] <= RATIO_TARGET
    if not args.skip_memory:
        mem = memory(args)
        report["memory"] = mem
        for m in mem:
            what = "certificate" if m["config"] == "certificate" else "largest single base call"
            print(
                f"  peak extra memory, {what} (n={m['n']}, K={m['K']}): {m['peak_growth_mib']:.0f} MiB "
                f"[{m['method']}; {m['seconds']:.1f} s]"
            )
        cert_peak = next(m["peak_growth_mib"] for m in mem if m["config"] == "certificate")
        verdict = "OK" if cert_peak < MEMORY_TARGET_MIB else "ABOVE TARGET"
        print(f"  certificate peak {cert_peak:.0f} MiB (target < {MEMORY_TARGET_MIB:.0f} MiB) {verdict}")
        ok &= cert_peak < MEMORY_TARGET_MIB
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
