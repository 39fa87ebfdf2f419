"""Benchmarks of the anytime-valid (sequential) certificates (issue 22, DESIGN.md 6.9).

Four parts, each printing its numbers side by side from one run:

* ``bounds`` - the candidate time-uniform inequalities compared numerically, per certificate:
  quantiles (the level excess ``k / t - p+`` of the upper order statistic at each look: exact
  group-sequential boundaries, the union bound over looks, a beta-binomial mixture confidence
  sequence valid at every t, and the fixed-n boundary, which is *not* valid sequentially, for
  reference); bounded means (mean half-width of the betting confidence sequence against
  Hoeffding and empirical Bernstein at each look's share of alpha, Beta(2, 5) values); the
  alpha-trimming count (mean lower bound on p = 0.95 from Clopper-Pearson per look against the
  betting sequence on the indicators). Seconds; needs nothing.
* ``study`` - the 60-scene L-GAP subset of the denoised study, its best setting (the CVAE trained
  through ``projection:2`` at 0.05 m, certified at sigma = 0.25 m, percentile, binomial, alpha =
  0.05, single-sample draws): the fixed-n certificate at ``--n`` (2000) against sequential plans
  (``--tolerances`` x ``--n-max``), with the median certified ADE bound per radius, its ratio to
  fixed n, and the median / mean draws per scene; then the larger radii ``--large-radii`` where
  fixed n abstains, with ``--large-n-max`` and with the same total budget as fixed n (B x n
  draws); with every run the scenes whose box is finite, and at most ``--width``, per radius
  (one run stops by that width). Needs the checkpoints (``--base``, ``--model``; commands in docs/results.md).
  Minutes.
* ``threat`` - the moving-target threat sets: the held-out scenes whose target moves at >= 0.5 m/s,
  the denoised study's moving-target model (``--moving-model``, trained through ``projection:1``
  at sigma = 1 m), certified at sigma = 1 m through ``projection:1`` at each threat's radius
  ``certify.threat_radius`` (realistic disc sets of ``--d-max`` m, the first 2 steps fixed; the
  sound upper bound, projected norm): fixed n against sequential plans, as in ``study``.
* ``batches`` - time per draw of the smoother by rows per base-model call, and the sequential
  certificate's draws per second next to the fixed-n certificate's on the same scenes: the looks'
  batched calls stay at the chunked floor.
* ``audit`` - the default ``trajcert audit`` (or ``--audit-config``'s) and its fast variants
  (``AUDIT_VARIANTS``: ``[certificate] n = "auto"`` with ``n_max`` = ``--audit-n-max``, the
  sequential re-estimate check looking at n / 4 first; and with statistic-PGD's final iterates
  kept), one after the other in one process after a warm-up that trains and caches the model:
  each child's wall and CPU time, their ratios, the gate rows and values, and the findings
  compared (numbers masked).
* ``device`` - draws per second on the GPU over the CPU and the share of the time spent in the
  model's own forward passes; says so plainly and prints the CPU figures where torch sees no GPU.

Run: ``python benchmarks/sequential.py bounds`` (``--help`` for the options of each part).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if sys.path and Path(sys.path[0] or ".").resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(ROOT)
sys.path.append(str(Path(__file__).resolve().parent))  # after the packages: the shared set-up
from _common import load_model, test_scenes  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument(
        "part", choices=["bounds", "study", "oracle", "threat", "allocation", "batches", "device", "audit"]
    )
    p.add_argument("--base", default=str(ROOT / "runs" / "lgap-cvae"), help="the base CVAE (its data split)")
    p.add_argument(
        "--model",
        default=str(ROOT / "runs" / "lgap-denoised" / "models" / "cvae-pos0.05-projection2"),
        help="the model to certify (study: the best setting's)",
    )
    p.add_argument("--n", type=int, default=2000, help="fixed n (study)")
    p.add_argument("--n-small", type=int, default=400, help="a smaller fixed n for reference (study)")
    p.add_argument("--n-max", type=int, nargs="+", default=[2000, 4000], help="sequential n_max (study)")
    p.add_argument("--tolerances", type=float, nargs="+", default=[0.05, 0.1, 0.2], help="study")
    p.add_argument("--radii", type=float, nargs="+", default=[0.0, 0.5, 1.0, 2.0])
    p.add_argument("--large-radii", type=float, nargs="+", default=[0.0, 0.5, 1.0, 2.0, 2.75, 3.0])
    p.add_argument("--large-n-max", type=int, default=20000)
    p.add_argument("--width", type=float, default=1.0, help="target box size (m) of the same-budget run")
    p.add_argument(
        "--moving-model",
        default=str(ROOT / "runs" / "lgap-denoised" / "models" / "cvae-pos1-projection1"),
        help="threat: the denoised study's moving-target model (trained through projection:1 at 1 m)",
    )
    p.add_argument("--d-max", type=float, nargs="+", default=[0.25, 0.5, 1.0], help="threat: disc radii (m)")
    p.add_argument("--scenes", type=int, default=8, help="scenes (batches, device)")
    p.add_argument("--audit-n-max", type=int, default=500, help="audit: n_max of the fast paths")
    p.add_argument(
        "--audit-variants",
        nargs="+",
        default=list(AUDIT_VARIANTS),
        choices=list(AUDIT_VARIANTS),
        help="audit",
    )
    p.add_argument(
        "--audit-config", default=None, help="audit: a config every run starts from (default: none)"
    )
    p.add_argument("--audit-max-scenes", type=int, default=0, help="audit: --max-scenes (0: the config's)")
    p.add_argument(
        "--audit-baseline-tree",
        default=None,
        help="audit: a source tree (e.g. `git archive <commit>` unpacked) whose code runs the default config "
        "first as 'baseline' (PYTHONPATH): every run is compared with it, the default's files byte for byte",
    )
    p.add_argument(
        "--audit-as-readme",
        action="store_true",
        help="audit: every run as README command 1 runs on a fresh clone: its own empty model cache (the "
        "on-the-fly trainings are timed) and the environment's thread settings (no OMP_NUM_THREADS = 1); "
        "no warm-up",
    )
    p.add_argument("--work", default=None, help="audit: folder for the runs (default: a temporary one)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--seed", type=int, default=0, help="the draws' seed (study, threat, allocation: 0 = the study's)"
    )
    p.add_argument("--inputs", choices=["both", "study", "threat"], default="both", help="allocation")
    return p.parse_args(argv)


# ---------------------------------------------------------------------------------------------
def bounds(args: argparse.Namespace) -> None:
    import numpy as np
    from scipy import special, stats

    from certify.bounds import binomial_upper_index
    from certify.sequential_bounds import (
        LookSchedule,
        betting_bounds,
        sequential_upper_counts,
        union_clopper_pearson_lower,
        union_mean_halfwidths,
    )

    alpha, q, R = 0.05, 24, 4
    a = alpha / (2 * q * R)
    p = float(stats.norm.cdf(1.0))
    sched = LookSchedule.geometric(20000, 100, 2.0)
    exact = sequential_upper_counts(sched, p, a, "exact")
    union = sequential_upper_counts(sched, p, a, "union")

    def mixture(t: int, r: float) -> int:
        """Smallest count rejecting "P(draw below) <= p" by a one-sided beta-binomial mixture
        martingale (prior Beta(r p, r (1 - p)) restricted to (p, 1]) with Ville's inequality."""
        al, be = r * p, r * (1 - p)
        c = np.arange(0, t + 1, dtype=np.float64)
        with np.errstate(divide="ignore"):
            log_m = (
                special.betaln(c + al, t - c + be)
                + np.log(special.betaincc(c + al, t - c + be, p))
                - special.betaln(al, be)
                - np.log(special.betaincc(al, be, p))
                - c * np.log(p)
                - (t - c) * np.log1p(-p)
            )
        ok = (log_m >= math.log(1 / a)) & (c > t * p)
        return int(np.argmax(ok)) if ok.any() else t + 1

    rs = [5.0, 20.0, 50.0, 200.0]
    print(f"quantiles: level excess k/t - p+ of the upper bound, p+ = Phi(1), per-bound a = {a:.3g}")
    print(
        f"{'t':>6} {'exact':>8} {'union':>8} "
        + " ".join(f"{'mix r=' + str(int(r)):>9}" for r in rs)
        + "  fixed-n*"
    )
    for j, t in enumerate(sched.looks):
        mix = [mixture(t, r) / t - p for r in rs]
        fixed = int(binomial_upper_index(t, p, a)) / t - p
        print(
            f"{t:>6} {exact[j] / t - p:8.4f} {union[j] / t - p:8.4f} "
            + " ".join(f"{m:9.4f}" for m in mix)
            + f" {fixed:9.4f}"
        )
    print("  (* the fixed-n boundary is not valid under optional stopping; shown for the cost of validity)")

    rng = np.random.default_rng(args.seed)
    N, level = 200, alpha / q
    looks = LookSchedule.geometric(3200, 100, 2.0)
    x = rng.beta(2.0, 5.0, size=(N, looks.n_max))
    print(
        f"\nbounded means: mean half-width on Beta(2, 5) values in [0, 1] (sd 0.16), level {level:.3g} two-sided"
    )
    print(f"{'t':>6} {'betting':>9} {'bernstein':>10} {'hoeffding':>10}")
    for j, t in enumerate(looks.looks):
        lo, hi = betting_bounds(x[:, :t], level)
        eb = union_mean_halfwidths(t, j, looks, np.ones(N), level, x[:, :t].var(axis=1, ddof=1))
        ho = union_mean_halfwidths(t, j, looks, np.ones(N), level)
        print(f"{t:>6} {np.mean(hi - lo) / 2:9.4f} {float(np.mean(eb)):10.4f} {float(np.mean(ho)):10.4f}")

    beta = 0.05
    ind = rng.random((N, looks.n_max)) < 0.95
    print(f"\nalpha-trimming count: mean lower bound on p_A = 0.95 at beta = {beta}")
    print(f"{'t':>6} {'clopper-pearson':>16} {'betting':>9}")
    for j, t in enumerate(looks.looks):
        cp = union_clopper_pearson_lower(ind[:, :t].sum(axis=1), t, j, looks, beta)
        bet = betting_bounds(ind[:, :t].astype(float), 2 * beta)[0]
        print(f"{t:>6} {float(np.mean(cp)):16.4f} {float(np.mean(bet)):9.4f}")


# ---------------------------------------------------------------------------------------------
def _study_inputs(args: argparse.Namespace):
    import torch

    from smoothing import denoiser_from_spec, noise_from_name
    from trajcert.seeds import derive_seed
    from trajcert.studies.certified import held_out_subset
    from trajcert.studies.inputs import checkpoint_split
    from trajectories.training import load_checkpoint

    torch.set_num_threads(args.threads)
    _, spec = load_checkpoint(args.base)
    _, test = checkpoint_split("lgap", spec.get("extra", {}), str(args.base))
    scenes = held_out_subset(test, 15, derive_seed(0, "subset"))
    model = load_checkpoint(args.model)[0].eval()
    noise = noise_from_name("pos", 0.25)
    den, seed = denoiser_from_spec("projection:2", noise), derive_seed(args.seed, "tradeoff", 11)
    return model, scenes, noise, den, seed


def study(args: argparse.Namespace) -> None:
    import numpy as np
    import torch

    from certify.percentile import percentile_certificate
    from certify.sequential import SequentialPlan
    from certify.sequential_certificates import sequential_percentile_certificate

    model, scenes, noise, den, seed = _study_inputs(args)
    y = scenes.target_future
    kw = {"summary": "sample", "k": 1, "seed": seed, "denoiser": den}
    print(
        f"L-GAP, {scenes.B} held-out scenes; {Path(args.model).name} through projection:2, position noise 0.25 m, "
        f"percentile, alpha 0.05, threads {torch.get_num_threads()}"
    )

    def report(label: str, cert, ref=None, t=0.0) -> None:
        med = np.median(cert.certified_ade(y), axis=0)
        n = cert.per_scene.get("n", np.full(cert.B, cert.n))
        size = np.sqrt((((cert.upper - cert.lower) / 2) ** 2).sum(axis=-1)).mean(axis=-1)  # [B, R]
        ratio = "" if ref is None else " ratio " + " ".join(f"{v:.3f}" for v in med / ref)
        print(
            f"{label:44s} median ADE bound "
            + " ".join(f"{v:.3f}" for v in med)
            + ratio
            + f"  draws median {np.median(n):.0f} mean {np.mean(n):.0f} total {np.sum(n):.0f}"
            + "  finite: "
            + " ".join(str(int(v)) for v in np.isfinite(size).sum(axis=0))
            + f"  box <= {args.width:g} m: "
            + " ".join(str(int(v)) for v in (size <= args.width).sum(axis=0))
            + f"  {t:.0f} s",
            flush=True,
        )

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for radii in (args.radii, args.large_radii):
            print(f"radii {radii}")
            t0 = time.time()
            fixed = percentile_certificate(
                model, scenes, noise, radii, n=args.n, alpha=0.05, band="binomial", **kw
            )
            ref = np.median(fixed.certified_ade(y), axis=0)
            report(f"fixed n={args.n}", fixed, None, time.time() - t0)
            if radii is args.radii:
                t0 = time.time()
                small = percentile_certificate(
                    model, scenes, noise, radii, n=args.n_small, alpha=0.05, band="binomial", **kw
                )
                report(f"fixed n={args.n_small}", small, ref, time.time() - t0)
                plans = [
                    SequentialPlan(n_max=m, tolerance=tol) for m in args.n_max for tol in args.tolerances
                ]
                plans.append(
                    SequentialPlan(n_max=args.n_max[0], tolerance=args.tolerances[0], width=args.width)
                )
            else:
                plans = [
                    SequentialPlan(n_max=args.large_n_max, tolerance=args.tolerances[0]),
                    SequentialPlan(
                        n_max=args.large_n_max, tolerance=args.tolerances[0], budget=scenes.B * args.n
                    ),
                ]
            for plan in plans:
                t0 = time.time()
                cert = sequential_percentile_certificate(model, scenes, noise, radii, 0.05, plan, **kw)
                label = f"sequential n_max={plan.n_max} tol={plan.tolerance:g}"
                label += "" if plan.width is None else f" width={plan.width:g}"
                label += "" if plan.budget is None else f" budget={plan.budget}"
                report(label, cert, ref, time.time() - t0)


def _best_median(small: Any, large: Any, m: int) -> tuple[float, float]:
    """The smallest median of ``v_i`` (``small[i]`` for at least ``m`` scenes, ``large[i]`` for the
    rest) over every such choice: (a lower bound, the median of an allocation that attains the
    smallest upper middle value). np.median of an even count averages the two middle values, each
    bounded below by the smallest value it can take on its own."""
    import numpy as np

    B = small.size

    def count(c: float) -> tuple[int, np.ndarray]:
        a, both_big = small <= c, (small > c) & (large > c)
        only_large = (large <= c) & ~a
        given = int(a.sum() + both_big.sum())  # these go to the small-n side at no loss
        lose = max(0, m - given)
        chosen = a | both_big
        chosen[np.flatnonzero(only_large)[:lose]] = True
        return int(a.sum() + only_large.sum() - lose), chosen

    values = np.unique(np.concatenate([small, large]))
    lo_k, hi_k = (B - 1) // 2 + 1, B // 2 + 1  # 1-indexed middle order statistics
    best = {k: next(float(c) for c in values if count(c)[0] >= k) for k in {lo_k, hi_k}}
    chosen = count(best[hi_k])[1]
    return (best[lo_k] + best[hi_k]) / 2, float(np.median(np.where(chosen, small, large)))


def oracle(args: argparse.Namespace) -> None:
    """Can ANY stopping rule with a median of ``--n-small`` draws per scene keep the median certified
    ADE bound within 5% of fixed ``--n``? An idealised rule that knows every scene's fixed-n bound at
    both sizes, pays no price for looking more than once (a time-uniform bound is wider than a
    fixed-n one at the same n) and may give the small n to any ceil((B + 1) / 2) scenes: its best
    median bound over the fixed-``--n`` median. A ratio above 1.05 here rules out every real rule
    under the premise that a scene's bound from at most n_small draws is no tighter than its fixed
    n_small bound (and from more draws no tighter than the fixed n one)."""
    import numpy as np

    from certify.percentile import percentile_certificate

    model, scenes, noise, den, seed = _study_inputs(args)
    y = scenes.target_future
    kw = {"summary": "sample", "k": 1, "denoiser": den, "band": "binomial", "alpha": 0.05}
    m = scenes.B // 2 + 1  # np.median of the per-scene n is <= n_small
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        large = percentile_certificate(model, scenes, noise, args.radii, n=args.n, seed=seed, **kw)
        b_large = large.certified_ade(y)  # [B, R]
        ref = np.median(b_large, axis=0)
        print(f"{scenes.B} scenes, radii {args.radii}; fixed n={args.n} median ADE bound {np.round(ref, 3)}")
        for rep in range(3):
            small = percentile_certificate(
                model, scenes, noise, args.radii, n=args.n_small, seed=seed + 1 + rep, **kw
            )
            b_small = small.certified_ade(y)
            row = []
            for r in range(len(args.radii)):
                lo, got = _best_median(b_small[:, r], b_large[:, r], m)
                close = int((b_small[:, r] <= 1.05 * b_large[:, r]).sum())
                row.append(
                    f"rho {args.radii[r]:g}: fixed {args.n_small} {np.median(b_small[:, r]) / ref[r]:.3f}, "
                    f"best rule >= {lo / ref[r]:.3f} (attained {got / ref[r]:.3f}), scenes whose own "
                    f"bound is within 5% at {args.n_small}: {close} of {scenes.B}"
                )
            print(f"seed {seed + 1 + rep}: " + "; ".join(row), flush=True)


def _threat_inputs(args: argparse.Namespace):
    """The moving-target threat sets: (model, scenes, noise, denoiser, sorted threat radii, seed)."""
    import numpy as np
    import torch

    from certify import RealisticThreat
    from certify.threat_radius import threat_radius
    from smoothing import denoiser_from_spec, noise_from_name
    from trajcert.seeds import derive_seed
    from trajcert.studies.denoised import moving_mask
    from trajcert.studies.inputs import checkpoint_split
    from trajectories.training import load_checkpoint

    torch.set_num_threads(args.threads)
    _, spec = load_checkpoint(args.base)
    _, test = checkpoint_split("lgap", spec.get("extra", {}), str(args.base))
    scenes = test[moving_mask(test, 0.5)]
    model = load_checkpoint(args.moving_model)[0].eval()
    noise = noise_from_name("pos", 1.0)
    den = denoiser_from_spec("projection:1", noise)
    rho = []
    for d in args.d_max:
        r = threat_radius(RealisticThreat(d), noise, scenes, denoiser=den)
        rho.append(float(np.max(r.upper)))
        print(
            f"d_max {d:g} m: threat radius ({r.method}, {r.norm} norm) upper {np.max(r.upper):.4f} "
            f"lower {np.min(r.lower):.4f} over {scenes.B} scenes"
        )
    return model, scenes, noise, den, sorted(set(rho)), derive_seed(args.seed, "moving")


def threat(args: argparse.Namespace) -> None:
    import numpy as np

    from certify.percentile import percentile_certificate
    from certify.sequential import SequentialPlan
    from certify.sequential_certificates import sequential_percentile_certificate

    model, scenes, noise, den, radii, seed = _threat_inputs(args)
    y = scenes.target_future
    kw = {"summary": "sample", "k": 1, "seed": seed, "denoiser": den}
    print(
        f"{Path(args.moving_model).name}, sigma 1 m through projection:1, radii {np.round(radii, 4).tolist()}"
    )

    def report(label: str, cert, ref=None, t=0.0) -> None:
        med = np.median(cert.certified_ade(y), axis=0)
        n = cert.per_scene.get("n", np.full(cert.B, cert.n))
        ratio = "" if ref is None else " ratio " + " ".join(f"{v:.3f}" for v in med / ref)
        print(
            f"{label:40s} median ADE bound at the threat radii "
            + " ".join(f"{v:.3f}" for v in med)
            + ratio
            + f"  draws median {np.median(n):.0f} mean {np.mean(n):.0f}"
            + "  finite: "
            + " ".join(str(int(v)) for v in (~cert.abstain).sum(axis=0))
            + f"  {t:.0f} s",
            flush=True,
        )

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # all threats on one grid (alpha split over them), then each threat on its own
        for grid in [radii] + [[r] for r in radii]:
            print(f"grid {np.round(grid, 4).tolist()}")
            t0 = time.time()
            fixed = percentile_certificate(
                model, scenes, noise, grid, n=args.n, alpha=0.05, band="binomial", **kw
            )
            ref = np.median(fixed.certified_ade(y), axis=0)
            report(f"fixed n={args.n}", fixed, None, time.time() - t0)
            small = percentile_certificate(
                model, scenes, noise, grid, n=args.n_small, alpha=0.05, band="binomial", **kw
            )
            report(f"fixed n={args.n_small}", small, ref)
            plans = [SequentialPlan(n_max=m, tolerance=tol) for m in args.n_max for tol in args.tolerances]
            if len(grid) > 1:  # the radius where fixed n abstains: once, on the grid of all threats
                plans.append(SequentialPlan(n_max=args.large_n_max, tolerance=args.tolerances[0]))
            elif max(grid) > 2.5:
                plans = []
            for plan in plans:
                t0 = time.time()
                cert = sequential_percentile_certificate(model, scenes, noise, grid, 0.05, plan, **kw)
                report(f"sequential n_max={plan.n_max} tol={plan.tolerance:g}", cert, ref, time.time() - t0)


def allocation(args: argparse.Namespace) -> None:
    """The cross-scene allocation (``SequentialPlan(allocation="median")``) against fixed n and the
    per-scene rule, on the study's 60 scenes (``--radii``) and on the threat sets (all threats on
    one grid, then each threat on its own): median certified ADE bound per radius, its ratio to
    fixed ``--n``, draws per scene (median, mean), in one run; then ``allocation="threshold"`` at
    1.05x and 0.95x fixed n's median (the audit gate's question: is the median at most that?)."""
    import numpy as np

    from certify.percentile import percentile_certificate
    from certify.sequential import SequentialPlan
    from certify.sequential_certificates import sequential_percentile_certificate

    def side_by_side(
        title: str, model: Any, scenes: Any, noise: Any, den: Any, seed: int, grid: list
    ) -> None:
        y = scenes.target_future
        kw = {"summary": "sample", "k": 1, "seed": seed, "denoiser": den}
        print(f"\n{title}: {scenes.B} scenes, radii {np.round(grid, 4).tolist()}", flush=True)

        def run(label: str, how: Any, ref: Any = None, thr: Any = None) -> Any:
            t0 = time.time()
            if isinstance(how, int):
                cert = percentile_certificate(
                    model, scenes, noise, grid, n=how, alpha=0.05, band="binomial", **kw
                )
            else:
                cert = sequential_percentile_certificate(model, scenes, noise, grid, 0.05, how, **kw)
            med = np.median(cert.certified_ade(y), axis=0)
            ref = med if ref is None else ref
            n = cert.per_scene.get("n", np.full(cert.B, cert.n))
            with np.errstate(invalid="ignore", divide="ignore"):
                ratio = " ".join(f"{v:.3f}" for v in med / ref)
            side = (
                "" if thr is None else "; median <= threshold: " + " ".join(str(bool(v)) for v in med <= thr)
            )
            print(
                f"  {label:32s} median ADE bound {' '.join(f'{v:.3f}' for v in med)}  ratio {ratio}  "
                f"draws median {np.median(n):.0f} mean {np.mean(n):.0f} (x{np.mean(n) / args.n:.3f} of "
                f"fixed)  {time.time() - t0:.0f} s{side}",
                flush=True,
            )
            return med

        ref = run(f"fixed n={args.n}", args.n)
        run(f"fixed n={args.n_small}", args.n_small, ref)
        tol0 = args.tolerances[0]
        run(
            f"scene n_max={args.n_max[0]} tol={tol0:g}",
            SequentialPlan(n_max=args.n_max[0], tolerance=tol0),
            ref,
        )
        for m in args.n_max:
            for tol in args.tolerances:
                plan = SequentialPlan(n_max=m, tolerance=tol, allocation="median")
                run(f"median n_max={m} tol={tol:g}", plan, ref)
        if not np.isfinite(ref).all():
            return
        for m in args.n_max:
            for f in (1.05, 0.95):
                thr = tuple(float(v) for v in f * ref)
                plan = SequentialPlan(n_max=m, tolerance=tol0, allocation="threshold", threshold=thr)
                run(f"threshold {f:g}x fixed, n_max={m}", plan, ref, np.asarray(thr))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if args.inputs != "threat":
            model, scenes, noise, den, seed = _study_inputs(args)
            title = "L-GAP denoised study, best setting (projection:2, sigma 0.25 m)"
            side_by_side(title, model, scenes, noise, den, seed, args.radii)
        if args.inputs == "study":
            return
        model, scenes, noise, den, radii, seed = _threat_inputs(args)
        for grid in [radii] + [[r] for r in radii if r < 2.5]:
            side_by_side(
                "moving-target threat sets (sigma 1 m, projection:1)", model, scenes, noise, den, seed, grid
            )


# ---------------------------------------------------------------------------------------------
def batches(args: argparse.Namespace) -> None:
    import numpy as np
    import torch

    from certify.certificate import DrawSpec
    from certify.percentile import percentile_certificate
    from certify.sequential import SequentialPlan
    from certify.sequential_certificates import sequential_percentile_certificate
    from smoothing import PositionNoise

    model, described = load_model(args.model, args.threads, args.seed)
    scenes, data = test_scenes("auto")
    scenes = scenes[: args.scenes]
    noise = PositionNoise(0.25)
    print(f"model: {described}; data: {data}, {scenes.B} scenes; threads {torch.get_num_threads()}")
    print("time per draw by draws per scene and call (B scenes x m draws rows):")
    for m in (4, 16, 64, 256, 1024):
        spec = DrawSpec(noise, m, 1, "sample")
        spec.draw(model, scenes, torch.Generator().manual_seed(0))
        t0 = time.perf_counter()
        reps = max(1, 4096 // (m * scenes.B))
        for _ in range(reps):
            spec.draw(model, scenes, torch.Generator().manual_seed(0))
        dt = (time.perf_counter() - t0) / (reps * m * scenes.B)
        print(f"  m = {m:5d} ({m * scenes.B:6d} rows): {dt * 1e6:8.1f} us per draw")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        fixed = percentile_certificate(model, scenes, noise, [0.5, 1.0], 2000, 0.05, summary="sample")
        t_fixed = time.perf_counter() - t0
        t0 = time.perf_counter()
        cert = sequential_percentile_certificate(
            model, scenes, noise, [0.5, 1.0], 0.05, SequentialPlan(n_max=4000), summary="sample"
        )
        t_seq = time.perf_counter() - t0
    n_seq = int(np.sum(cert.per_scene["n"]))
    print(
        f"fixed n=2000: {fixed.B * 2000 / t_fixed:.0f} draws/s; sequential (n_max 4000, {n_seq} draws): "
        f"{n_seq / t_seq:.0f} draws/s; ratio sequential / fixed {n_seq / t_seq / (fixed.B * 2000 / t_fixed):.2f}"
    )


# ---------------------------------------------------------------------------------------------
def device(args: argparse.Namespace) -> None:
    import torch

    from certify.sequential import SequentialPlan
    from certify.sequential_certificates import sequential_percentile_certificate
    from smoothing import PositionNoise
    from trajectories.predictors.base import Predictor

    class Timed(Predictor):
        """The model with its forward passes timed (synchronising the GPU around each)."""

        name = "timed"

        def __init__(self, inner, dev) -> None:
            super().__init__()
            self.inner, self.dev, self.seconds = inner, dev, 0.0

        def horizon_for(self, scenes):  # type: ignore[override]
            return self.inner.horizon_for(scenes)

        def sample(self, scenes, k, generator=None):  # type: ignore[override]
            if self.dev.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            out = self.inner.sample(scenes, k, generator=generator)
            if self.dev.type == "cuda":
                torch.cuda.synchronize()
            self.seconds += time.perf_counter() - t0
            return out

    model, described = load_model(args.model, args.threads, args.seed)
    scenes, data = test_scenes("auto")
    scenes = scenes[: args.scenes]
    plan = SequentialPlan(n_max=4000, tolerance=0.0)
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    if len(devices) == 1:
        print("no GPU: torch sees no CUDA device on this machine; CPU figures only")
    rates = {}
    for dev in devices:
        timed = Timed(model.to(dev), dev)
        sc = scenes.to(dev)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sequential_percentile_certificate(
                timed, sc, PositionNoise(0.25), [0.5], 0.05, SequentialPlan(n_max=200)
            )
            timed.seconds = 0.0
            t0 = time.perf_counter()
            cert = sequential_percentile_certificate(timed, sc, PositionNoise(0.25), [0.5], 0.05, plan)
            total = time.perf_counter() - t0
        draws = int(cert.per_scene["n"].sum())
        rates[dev.type] = draws / total
        print(
            f"{dev.type}: {draws / total:.0f} draws/s ({draws} draws of {described}, {data}, {sc.B} scenes, k = 20); "
            f"model forward passes {100 * timed.seconds / total:.0f}% of the time"
        )
    if "cuda" in rates:
        print(f"draws per second GPU / CPU: {rates['cuda'] / rates['cpu']:.1f}")
    model.to("cpu")


AUDIT_VARIANTS = {
    # the default in this process only (no worker processes): what the workers bring
    "workers1": "[run]\nworkers = 1\n",
    # the certificate-aimed attack's kept iterate chosen among every iterate (the default before
    # select_every = 0 became it)
    "select1": "[attack]\nstatistic_pgd_select_every = 1\n",
    # the certificate-aimed attack's kept iterate chosen among its final iterates only (fixed n)
    "select0": "[attack]\nstatistic_pgd_select_every = 0\n",
    # ... and the re-estimate check in looks of n / 4, n / 2, ... up to 10 n (fixed-n certificates)
    "check+select0": "[attack]\nstatistic_pgd_select_every = 0\n[certificate]\nsequential_check = true\n"
    "check_first = {first}\n",
    # ... and the robust tube's boxes on the checks' first-stage draws (fixed n)
    "robust+select0": "[attack]\nstatistic_pgd_select_every = 0\n[certificate]\nrobust_from_check = true\n",
    # the sequential certificates (n_max = the default's n) and the anytime-valid re-estimate: looks
    # of n / 4, n / 2, ... up to the same 10 x n draws as the default's two-stage check (n, then 10 n)
    "auto": '[certificate]\nn = "auto"\nn_max = {n}\nsequential_check = true\ncheck_first = {first}\n',
    # ... and the certificate-aimed attack's kept iterate chosen among its final iterates only
    "auto+select0": '[certificate]\nn = "auto"\nn_max = {n}\nsequential_check = true\ncheck_first = {first}\n'
    "[attack]\nstatistic_pgd_select_every = 0\n",
}


#: The warm-up audit: the runs' [data] and [model], little else.
WARMUP = (
    '[smoothing]\nnoises = ["pos"]\nsigmas = [0.25]\nn_eval = 2\n'
    "[attack]\nd_max = [1.0]\niterations = 1\npgd_steps = 1\nstatistic_pgd_steps = 0\n"
    "[certificate]\nn = 50\nn_check = 50\n[proxy]\nn_draws = 100\n"
)


def audit(args: argparse.Namespace) -> None:
    import json
    import os
    import resource
    import shutil
    import subprocess
    import tempfile

    work = Path(args.work or tempfile.mkdtemp(prefix="audit-bench-")).resolve()  # the children run in it
    work.mkdir(parents=True, exist_ok=True)
    base_cfg = Path(args.audit_config).read_text() if args.audit_config else ""
    configs = {"default": work / "default.toml"}
    configs["default"].write_text(base_cfg)
    for name in args.audit_variants:
        configs[name] = work / f"{name}.toml"
        configs[name].write_text(
            _merge_toml(
                base_cfg, AUDIT_VARIANTS[name].format(n=args.audit_n_max, first=max(1, args.audit_n_max // 4))
            )
        )
    env = dict(os.environ)
    if not args.audit_as_readme:
        env["OMP_NUM_THREADS"] = os.environ.get("OMP_NUM_THREADS", "1")
    extra = ["--max-scenes", str(args.audit_max_scenes)] if args.audit_max_scenes else []
    tree = Path(args.audit_baseline_tree).resolve() if args.audit_baseline_tree else None
    if tree is not None:
        configs = {"baseline": work / "baseline.toml", **configs}
        configs["baseline"].write_text(base_cfg)
    if args.audit_as_readme:  # each run trains its own models, as on a fresh clone
        for name, config in configs.items():
            cache = work / f"cache-{name}"
            shutil.rmtree(cache, ignore_errors=True)
            config.write_text(_merge_toml(config.read_text(), f'[model]\ncache_dir = "{cache}"\n'))

    def audit_run(name: str, config: Path, *more: str) -> tuple[int, float, float]:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        cmd = [sys.executable, "-m", "trajcert", "audit", "--out", str(work / name), "--quiet", "--force"]
        cmd += ["--config", str(config), *more]
        child = {**env, "PYTHONPATH": str(tree)} if name == "baseline" and tree is not None else env
        done = subprocess.run(cmd, cwd=work, env=child, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        if done.returncode not in (0, 1):
            print(done.stderr[-2000:], flush=True)
        return done.returncode, wall, cpu

    # the model cache is keyed by [data] (max_scenes included) and [model]: the warm-up keeps both and
    # makes everything else small, so that no measured run trains the model
    warm = work / "warmup.toml"
    warm.write_text(_merge_toml(base_cfg, WARMUP))
    if args.audit_as_readme:
        print(f"work folder {work}; every run trains its own models (no warm-up)", flush=True)
    else:
        print(f"work folder {work}; warm-up (trains and caches the default model) ...", flush=True)
        audit_run("warmup", warm, *extra)
    runs = {}
    for name, config in configs.items():
        code, wall, cpu = audit_run(name, config, *extra)
        summary_path = work / name / "summary.json"
        runs[name] = (
            code,
            wall,
            cpu,
            json.loads(summary_path.read_text()) if summary_path.exists() else None,
        )
        print(
            f"{name}: exit {code}, {wall:.0f} s wall, {cpu:.0f} s CPU ({os.getloadavg()[0]:.1f} load)",
            flush=True,
        )

    ref = "baseline" if tree is not None else "default"
    if tree is not None:  # the same config on both trees: the same bytes expected
        for f in ("summary.json", "certificates.jsonl", "report.html", "work/chunks.jsonl"):
            a, b = work / "baseline" / f, work / "default" / f
            same = a.exists() and b.exists() and a.read_bytes() == b.read_bytes()
            print(f"default against the baseline tree: {f} {'identical' if same else 'DIFFERENT'}")
    for name in [n for n in configs if n != ref]:
        _compare_audits(ref, runs[ref], name, runs[name])


def _compare_audits(ref: str, r0: tuple, name: str, r1: tuple) -> None:
    """Print run ``name`` (exit code, wall, CPU, summary) against run ``ref``: the time ratios, the
    verdict, the gate rows and values, and the findings (numbers masked, then as written)."""
    import re

    def gate_rows(summary: dict) -> list[tuple[str, bool]]:
        return [(g.get("name", str(i)), bool(g.get("passed"))) for i, g in enumerate(summary["gate"])]

    mask = re.compile(r"[-+]?\d+(\.\d+)?(e[-+]?\d+)?")
    c0, w0, u0, s0 = r0
    c1, w1, u1, s1 = r1
    print(
        f"\n== {name} against the {ref}: time {w0 / w1:.2f}x wall, {u0 / u1:.2f}x CPU; "
        f"verdict (exit status {c0} / {c1}) {'same' if c0 == c1 else 'DIFFERENT'}"
    )
    if s0 is None or s1 is None:
        return
    g0, g1 = gate_rows(s0), gate_rows(s1)
    print("gate rows:", "same" if g0 == g1 else f"DIFFERENT: {[a for a, b in zip(g0, g1) if a != b]}")
    for a, b in zip(s0["gate"], s1["gate"]):
        print(f"  {a['name'][:70]:70s} {a['value']:.4g} / {b['value']:.4g}")
    f0 = [mask.sub("#", f) for f in s0["findings"]]
    f1 = [mask.sub("#", f) for f in s1["findings"]]
    same = f0 == f1
    print(f"findings: {len(f0)} vs {len(f1)}; with numbers masked " + ("the same" if same else "different:"))
    for a, b in zip(f0, f1):
        if a != b:
            print(f"  {ref}: {a[:300]}\n  {name}: {b[:300]}")
    for a, b in zip(s0["findings"], s1["findings"]):
        if a != b:
            print(f"  numbers: {a[:240]}\n       vs: {b[:240]}")


def _merge_toml(base: str, extra: str) -> str:
    """``extra``'s tables merged into the TOML text ``base`` (keys of ``extra`` win)."""
    import tomllib

    from trajcert import config

    merged = tomllib.loads(base)
    for table, values in tomllib.loads(extra).items():
        merged.setdefault(table, {}).update(values)
    return config.dump_toml(merged)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    parts = {
        "bounds": bounds,
        "study": study,
        "oracle": oracle,
        "threat": threat,
        "allocation": allocation,
        "batches": batches,
        "device": device,
        "audit": audit,
    }
    parts[args.part](args)


if __name__ == "__main__":
    main()
