"""Benchmark of denoised smoothing: a denoised certificate's time over the non-denoised one, and the
certificates' memory per draw.

Time: ``percentile_certificate`` on ``--scenes`` scenes (L-GAP held-out where the real data is
present, synthetic otherwise) with ``--n`` draws (default 10,000; ``summary="sample"``, k = 1, the
setting of the certified study) of the trained L-GAP CVAE (``--checkpoint``; an untrained
``CVAE()`` where absent, which costs the same), without a denoiser and with each of
``Projection(1)``, ``KalmanSmoother("cv")``, ``SavitzkyGolay(7, 2)`` and a ``LearnedDenoiser``
(hidden 64, 2 layers, trained for one epoch by ``train_denoiser``; its cost does not depend on its
weights). The configurations are timed interleaved over ``--repeats`` rounds after a warm-up, in
one process, and the ratio of each denoised median time to the non-denoised median is printed
(targets: <= 1.1 for the linear denoisers, <= 1.5 for the learned one), with the ratio of the
fastest rounds and, less exposed to other load on a shared machine, ``1 + t_D / t_plain``: the
denoiser's own time on the certificate's B * n noisy pasts in the smoother's chunks over the
fastest non-denoised certificate.

Memory (``--memory``): for each certificate method, a fresh subprocess certifies one scene of the
analytic ``ConstantVelocity`` model (T = 12) with ``--memory-n`` draws (default 10^6), resetting the
kernel's high-water mark first (``/proc/self/clear_refs``, Linux), and reports the peak extra
memory per summary value (``(VmHWM - VmRSS) / (n * T * 2)``) next to
``certify.certificate.BYTES_PER_DRAW_VALUE``, the figure the up-front memory check uses.

Run: ``python benchmarks/denoised.py`` (``--help`` for the options).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Run as a script, this file's folder comes first on sys.path and its name would shadow packages:
# put the repository root there instead.
if sys.path and Path(sys.path[0] or ".").resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(ROOT)
sys.path.append(str(Path(__file__).resolve().parent))  # after the packages: the shared set-up
from _common import load_model, status_kib, test_scenes  # noqa: E402

TARGETS = {"projection:1": 1.1, "kalman:cv": 1.1, "savgol:7:2": 1.1, "learned": 1.5}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--checkpoint", default=str(ROOT / "runs" / "lgap-cvae"), help="trained CVAE checkpoint")
    p.add_argument("--data", default="auto", help="auto (L-GAP where present), lgap or synthetic")
    p.add_argument("--scenes", type=int, default=2, help="scenes certified per call")
    p.add_argument("--n", type=int, default=10_000, help="draws per scene")
    p.add_argument("--sigma", type=float, default=0.25, help="position noise std in metres")
    p.add_argument("--repeats", type=int, default=3, help="timed rounds (median reported)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--memory", action="store_true", help="also measure the certificates' memory per draw")
    p.add_argument("--memory-n", type=int, default=1_000_000, help="draws of the memory measurement")
    p.add_argument("--memory-child", default=None, help=argparse.SUPPRESS)
    return p.parse_args(argv)


def timings(args: argparse.Namespace) -> dict[str, float]:
    import torch

    from certify import percentile_certificate
    from smoothing import PositionNoise, denoiser_from_spec, train_denoiser

    model, described = load_model(args.checkpoint, args.threads, args.seed)
    scenes, data = test_scenes(args.data)
    scenes = scenes[: args.scenes]
    noise = PositionNoise(args.sigma)
    learned = train_denoiser(model, scenes, noise, epochs=1, seed=args.seed)
    denoisers = {
        "none": None,
        **{s: denoiser_from_spec(s, noise) for s in ("projection:1", "kalman:cv", "savgol:7:2")},
        "learned": learned,
    }
    print(
        f"model: {described}; data: {data}, {scenes.B} scenes; n = {args.n}, summary = sample (k = 1), "
        f"threads = {torch.get_num_threads()}"
    )

    def run(d) -> float:
        t0 = time.perf_counter()
        percentile_certificate(
            model, scenes, noise, [0.0, 0.5, 1.0], args.n, 0.05, summary="sample", seed=args.seed, denoiser=d
        )
        return time.perf_counter() - t0

    with torch.no_grad():
        for d in denoisers.values():
            percentile_certificate(
                model, scenes, noise, [0.5], 200, 0.05, summary="sample", denoiser=d
            )  # warm-up
        times: dict[str, list[float]] = {name: [] for name in denoisers}
        for _ in range(args.repeats):
            for name, d in denoisers.items():
                times[name].append(run(d))
        own = {name: _denoiser_seconds(d, scenes, args) for name, d in denoisers.items() if d is not None}
    med = {name: statistics.median(t) for name, t in times.items()}
    best = {name: min(t) for name, t in times.items()}
    print(f"{'none':>14}: median {med['none']:.3f} s, fastest {best['none']:.3f} s")
    for name in own:
        ratio, fastest = med[name] / med["none"], best[name] / best["none"]
        alone = 1.0 + own[name] / best["none"]
        verdict = "ok" if ratio <= TARGETS[name] else "ABOVE TARGET"
        print(
            f"{name:>14}: median {med[name]:.3f} s, fastest {best[name]:.3f} s; ratio of medians {ratio:.3f}, "
            f"of fastest {fastest:.3f}, 1 + denoiser alone / fastest plain {alone:.4f} "
            f"(target <= {TARGETS[name]}) {verdict}"
        )
    return med


def _denoiser_seconds(denoiser, scenes, args: argparse.Namespace) -> float:
    """The denoiser's own time on the certificate's B * n noisy pasts, in the smoother's chunks
    (fastest of ``--repeats``): the work a denoised certificate adds."""
    import torch

    from smoothing import default_chunk_size

    rows = torch.randn(scenes.B * args.n, scenes.H, 2, generator=torch.Generator().manual_seed(0))
    rows = rows + scenes.target_past.repeat_interleave(args.n, dim=0)
    chunk = default_chunk_size("cpu", 1)
    out = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        for start in range(0, rows.shape[0], chunk):
            denoiser(rows[start : start + chunk], scenes.dt)
        out.append(time.perf_counter() - t0)
    return min(out)


def memory_child(args: argparse.Namespace) -> None:
    import torch

    from certify import alpha_trimming_certificate, bounded_mean_certificate, percentile_certificate
    from smoothing import PositionNoise
    from trajectories.predictors import ConstantVelocity
    from trajectories.scene import Scenes

    torch.set_num_threads(1)
    H, T = 12, 12
    t = torch.arange(H, dtype=torch.float32) * 0.1
    past = torch.stack([1.0 + 3.0 * t, -2.0 + 1.0 * t], dim=-1)[None, None]
    scene = Scenes(past=past, future=torch.zeros(1, 1, T, 2), dt=0.1, target=0)
    cv, noise, method = ConstantVelocity(), PositionNoise(args.sigma), args.memory_child

    def call(n: int) -> None:
        if method == "percentile":
            percentile_certificate(cv, scene, noise, [0.0, 0.5], n, 0.05, summary="sample")
        elif method == "bounded-mean":
            bounded_mean_certificate(cv, scene, noise, [0.0, 0.5], n, 0.05, summary="sample")
        else:
            alpha_trimming_certificate(
                cv, scene, noise, n0=100, n_tr=n, beta=0.05, eps_y=1.0, trim=0.1, n_deploy=100, P=0.9
            )

    call(1000)  # warm-up
    before = status_kib("VmRSS")
    Path("/proc/self/clear_refs").write_text("5")
    call(args.memory_n)
    peak = status_kib("VmHWM")
    print(json.dumps({"method": method, "bytes_per_value": (peak - before) * 1024 / (args.memory_n * T * 2)}))


def memory(args: argparse.Namespace) -> None:
    from certify.certificate import BYTES_PER_DRAW_VALUE

    for method in ("percentile", "bounded-mean", "alpha-trimming"):
        out = subprocess.run(
            [sys.executable, __file__, "--memory-child", method, "--memory-n", str(args.memory_n)],
            capture_output=True,
            text=True,
            check=True,
        )
        rec = json.loads(out.stdout.strip().splitlines()[-1])
        print(
            f"{method:>15}: {rec['bytes_per_value']:.1f} bytes per summary value at n = {args.memory_n} "
            f"(the memory check assumes {BYTES_PER_DRAW_VALUE[method]})"
        )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.memory_child:
        memory_child(args)
        return 0
    timings(args)
    if args.memory:
        memory(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
