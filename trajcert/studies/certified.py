"""Certified robustness on L-GAP: certified ADE curves of three certificates against real attacks.

On held-out L-GAP subjects (``default_data("lgap")`` test split, the split the CVAE was trained
with), with the trained CVAE and position noise ``PositionNoise(sigma)``:

1. per scene, three certificates from fresh draws (per-scene seeds, ``trajcert.studies.certify_run``):
   percentile (median) smoothing, bounded mean (output range ``p_0 +- v_max t dt`` with ``v_max``
   above the fastest target speed of the *training* split) and alpha-trimming (accepted box of
   half-widths ``eps_y[t]`` calibrated on *training* scenes: the ``--eps-quantile`` quantile of the
   per-step deviation of single draws from their median);
2. attacks on the target's past: the control-action attack on the base CVAE (*transfer*) and on
   ``SmoothedPredictor(cvae, noise, n)`` with EOT (*adaptive*) for each ``--d-max``, and the
   whitened-L2 PGD on the smoothed predictor at the radii ``--pgd-radii`` (EOT);
3. for every attack and certificate, :func:`certify.empirical.compare_attack`: the attack's
   whitened norm, whether a certified box covers it, whether the re-estimated smoothed output at the
   attacked input lies inside, and its empirical ADE against the certified ADE bound.

Writes, under ``--out`` (default ``runs/lgap-certified``): the certificates as JSON lines (one per
method, resumable), the attacks' perturbed pasts (``attacks.npz``), ``results.json`` (settings,
certified ADE per radius, summaries with Clopper-Pearson intervals), ``checks.csv`` (one row per
scene, attack and method), ``table.md`` (the tables of docs/results.md) and the figure
(``--figure``, default ``docs/figures/lgap_certified_ade.png``). Stages already on disk are
reused with ``--resume``. Every draw is seeded from ``--seed``.

Run: ``python trajcert/studies/certified.py`` (``--help`` for the options).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
if sys.path and Path(sys.path[0] or ".").resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(ROOT)

METHODS = ("percentile", "bounded-mean", "alpha-trim")
LABELS = {"percentile": "percentile (median)", "bounded-mean": "bounded mean", "alpha-trim": "alpha-trimming"}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--checkpoint", default=str(ROOT / "runs" / "lgap-cvae"), help="trained L-GAP CVAE")
    p.add_argument("--out", default=str(ROOT / "runs" / "lgap-certified"), help="results directory")
    p.add_argument("--figure", default=str(ROOT / "docs" / "figures" / "lgap_certified_ade.png"))
    p.add_argument(
        "--scenes-per-subject",
        type=int,
        default=15,
        help="test scenes per held-out subject (a seeded random subset; 0 = all)",
    )
    p.add_argument("--sigma", type=float, default=0.25, help="position noise std (m)")
    p.add_argument("--n", type=int, default=2000, help="certification draws per scene (alpha-trim: n_tr)")
    p.add_argument("--alpha", type=float, default=0.05, help="failure probability (alpha-trim: beta)")
    p.add_argument(
        "--radii",
        type=float,
        nargs="+",
        default=[0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 2.5],
        help="whitened radii of the certificates",
    )
    p.add_argument("--k", type=int, default=1, help="base samples per draw averaged into one summary")
    p.add_argument(
        "--v-max",
        type=float,
        default=None,
        help="bounded mean: speed (m/s) of the output range (default: the training split's "
        "fastest target speed, rounded up to 1 m/s)",
    )
    p.add_argument("--trim", type=float, default=0.1, help="alpha-trim: share trimmed per tail")
    p.add_argument("--P", type=float, default=0.9, help="alpha-trim: required in-box probability")
    p.add_argument("--n-deploy", type=int, default=100, help="alpha-trim: draws of the deployment smoother")
    p.add_argument("--n0", type=int, default=200, help="alpha-trim: selection draws (box centre)")
    p.add_argument(
        "--eps-quantile",
        type=float,
        default=0.995,
        help="alpha-trim: quantile of the training deviations that sets eps_y[t]",
    )
    p.add_argument("--calibration-scenes", type=int, default=32, help="training scenes calibrating eps_y")
    p.add_argument(
        "--n-reestimate", type=int, default=6000, help="fresh draws re-estimating attacked outputs"
    )
    p.add_argument(
        "--d-max", type=float, nargs="+", default=[0.25, 0.5, 1.0], help="control-action d_max (m)"
    )
    p.add_argument("--transfer-iterations", type=int, default=100)
    p.add_argument("--transfer-k", type=int, default=20, help="samples per step of the transfer attack")
    p.add_argument("--adaptive-iterations", type=int, default=100)
    p.add_argument("--adaptive-k", type=int, default=20, help="samples per draw of the adaptive attacks")
    p.add_argument(
        "--eot-draws", type=int, default=8, help="smoothing draws per step of the adaptive attacks"
    )
    p.add_argument("--smoothed-n", type=int, default=20, help="n of the attacked SmoothedPredictor")
    p.add_argument(
        "--pgd-radii",
        type=float,
        nargs="+",
        default=[0.5, 1.0, 2.0],
        help="whitened radii of the PGD attacks (run just inside each, so a grid radius covers them)",
    )
    p.add_argument("--pgd-steps", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--resume", action="store_true", help="reuse the stages already in --out")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


# ------------------------------------------------------------------------------------------ data
def held_out_subset(test: Any, per_subject: int, seed: int) -> Any:
    """``per_subject`` scenes of each held-out subject (seeded), in scene-id order."""
    import torch

    if per_subject <= 0:
        return test
    g = torch.Generator().manual_seed(seed)
    keep = []
    for subject in torch.unique(test.group_id).tolist():
        rows = (test.group_id == subject).nonzero().flatten()
        keep.append(rows[torch.randperm(rows.numel(), generator=g)[:per_subject]])
    rows = torch.cat(keep)
    rows = rows[torch.argsort(test.scene_id[rows])]
    return test[rows]


def calibrate_eps_y(
    model: Any, train: Any, noise: Any, args: argparse.Namespace
) -> tuple[list[float], float]:
    """eps_y[t] from training scenes, and the share of training draws inside that box (all t, both axes)."""
    import torch

    from certify.certificate import sample_summaries

    g = torch.Generator().manual_seed(args.seed + 101)
    rows = torch.randperm(train.B, generator=g)[: args.calibration_scenes]
    z = sample_summaries(model, train[rows], noise, 400, k=1, summary="sample", generator=g)  # [B, 400, T, 2]
    med = z.median(dim=1, keepdim=True).values
    dev = (z - med).abs()  # [B, 400, T, 2]
    eps = torch.quantile(
        dev.amax(-1).transpose(0, 2).reshape(z.shape[2], -1).double(), args.eps_quantile, dim=1
    )
    inside = (dev <= eps.to(dev.dtype)[None, None, :, None]).flatten(2).all(-1).double().mean()
    return [float(v) for v in eps], float(inside)


def training_speed(train: Any) -> float:
    import torch

    p = torch.cat([train.target_past, train.target_future], dim=1)
    v = (p[:, 1:] - p[:, :-1]).norm(dim=-1) / train.dt
    return float(v[torch.isfinite(v)].max())


# ------------------------------------------------------------------------------------------ stages
def certificates(model, scenes, noise, args, opts, out: Path, progress: bool) -> dict[str, Any]:
    from certify import read_jsonl
    from trajcert.studies.certify_run import certify_to_jsonl

    certs = {}
    for method in METHODS:
        path = out / f"certificates_{method}.jsonl"
        for _ in certify_to_jsonl(
            method,
            model,
            scenes,
            noise,
            path,
            radii=args.radii,
            n=args.n,
            alpha=args.alpha,
            seed=args.seed,
            options=opts[method],
            resume=args.resume,
            progress=progress,
        ):
            pass
        certs[method] = read_jsonl(path)
    return certs


def run_attacks(model, scenes, noise, args, out: Path, progress: bool) -> dict[str, Any]:
    """Perturbed target pasts [B, H, 2] per attack label (cached in attacks.npz), and timings."""
    import numpy as np
    import torch

    from attacks import ControlActionAttack, WhitenedL2PGD
    from smoothing import SmoothedPredictor

    path = out / "attacks.npz"
    saved: dict[str, np.ndarray] = {}
    if args.resume and path.exists():
        with np.load(path, allow_pickle=False) as f:
            saved = {k: f[k] for k in f.files}
    smoothed = SmoothedPredictor(model, noise, n=args.smoothed_n)
    plan = []
    for d in args.d_max:
        plan.append(
            (
                f"transfer d_max={d:g}",
                lambda d=d: ControlActionAttack(
                    model,
                    d,
                    iterations=args.transfer_iterations,
                    k=args.transfer_k,
                    seed=args.seed + 11,
                    progress=progress,
                ).run(scenes),
            )
        )
        plan.append(
            (
                f"adaptive d_max={d:g}",
                lambda d=d: ControlActionAttack(
                    smoothed,
                    d,
                    iterations=args.adaptive_iterations,
                    k=args.adaptive_k,
                    eot_draws=args.eot_draws,
                    seed=args.seed + 12,
                    progress=progress,
                ).run(scenes),
            )
        )
    for r in args.pgd_radii:
        plan.append(
            (
                f"PGD rho={r:g}",
                lambda r=r: WhitenedL2PGD(
                    smoothed,
                    noise,
                    r * (1 - 1e-4),
                    steps=args.pgd_steps,
                    eot_draws=args.eot_draws,
                    k=args.adaptive_k,
                    seed=args.seed + 13,
                ).run(scenes),
            )
        )
    pasts: dict[str, torch.Tensor] = {}
    info: dict[str, Any] = {}
    for label, attack in plan:
        if label in saved:
            pasts[label] = torch.as_tensor(saved[label])
            continue
        t0 = time.perf_counter()
        res = attack()
        info[label] = {
            "seconds": round(time.perf_counter() - t0, 1),
            "max_displacement_median": float(res.max_displacement.median()),
            "max_displacement_max": float(res.max_displacement.max()),
            "attacked_model_ade_median": float(res.ade.median()),  # the attacked predictor's own ADE
            "feasibility_final_violations": int(res.feasibility.final_violations.sum()),
        }
        pasts[label] = res.scenes.target_past.detach().clone()
        saved[label] = pasts[label].numpy()
        np.savez(path, **saved)  # written after every attack
        print(f"  {label}: {info[label]['seconds']} s", file=sys.stderr)
    return {"pasts": pasts, "info": info}


_CHECK_ARRAYS = ("rho_adv", "radius_index", "covered", "inside", "empirical_ade", "certified_ade")
_CHECK_SCALARS = ("alpha", "expected_inside_rate", "n_reestimate")


def compare_all(
    model, scenes, noise, certs, pasts, args, out: Path, progress: bool
) -> dict[str, dict[str, Any]]:
    """EmpiricalCheck per (attack, method); percentile and bounded mean share one set of fresh draws.

    The checks are saved to ``checks.npz`` after every attack and reused with ``--resume``.
    """
    import numpy as np
    import torch
    from tqdm.auto import tqdm

    from certify.certificate import sample_summaries
    from certify.empirical import EmpiricalCheck, compare_attack

    path = out / "checks.npz"
    saved: dict[str, np.ndarray] = {}
    if args.resume and path.exists():
        with np.load(path, allow_pickle=False) as f:
            saved = {k: f[k] for k in f.files}
    checks: dict[str, dict[str, Any]] = {}
    labels = ["clean (no attack)", *pasts]
    for i, label in enumerate(tqdm(labels, desc="re-estimating", disable=not progress)):
        if all(f"{label}|{m}|rho_adv" in saved for m in METHODS):
            checks[label] = {
                m: EmpiricalCheck(
                    label=label,
                    scene_id=certs[m].scene_id,
                    **{k: saved[f"{label}|{m}|{k}"] for k in _CHECK_ARRAYS},
                    **{k: saved[f"{label}|{m}|{k}"].item() for k in _CHECK_SCALARS},
                )
                for m in METHODS
            }
            continue
        past = scenes.target_past if label.startswith("clean") else pasts[label]
        attacked = scenes.with_target_past(past.to(scenes.past.dtype))
        g = torch.Generator().manual_seed(args.seed + 1000 + i)
        pc = certs["percentile"]
        z = sample_summaries(
            model,
            attacked,
            noise,
            args.n_reestimate,
            k=int(pc.params["k"]),
            summary=pc.params["summary"],
            generator=g,
        )
        checks[label] = {}
        for method in METHODS:
            shared = z if method != "alpha-trim" else None
            c = compare_attack(
                certs[method],
                model,
                noise,
                scenes,
                past,
                label=label,
                summaries=shared,
                seed=args.seed + 2000 + i,
            )
            checks[label][method] = c
            for k in (*_CHECK_ARRAYS, *_CHECK_SCALARS):
                saved[f"{label}|{method}|{k}"] = np.asarray(getattr(c, k))
        np.savez(path, **saved)
    return checks


# ------------------------------------------------------------------------------------------ outputs
def _fmt(x: float, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    if isinstance(x, float) and math.isinf(x):
        return "∞"
    return f"{x:.{digits}f}"


def tables(certs, cert_ade, checks, args) -> str:
    import numpy as np

    lines = [
        "| rho | metres | "
        + " | ".join(f"{LABELS[m]}: median certified ADE (m) [abstain]" for m in METHODS)
        + " |",
        "|" + "---|" * (2 + len(METHODS)),
    ]
    for j, r in enumerate(args.radii):
        cells = []
        for m in METHODS:
            v = cert_ade[m][:, j]
            med = float(np.median(np.where(np.isfinite(v), v, np.inf)))
            cells.append(f"{_fmt(med)} [{int(certs[m].abstain[:, j].sum())}/{len(v)}]")
        lines.append(f"| {r:g} | {r * args.sigma:.3g} | " + " | ".join(cells) + " |")
    out = "\n".join(lines) + "\n\n"
    head = (
        "| attack | median rho_adv | method | covered (95% CI) | inside / covered (95% CI) | "
        "median empirical ADE (m) | median certified ADE, covered (m) |"
    )
    rows = [head, "|" + "---|" * 7]
    for label, per in checks.items():
        for m in METHODS:
            s = per[m].summary()
            lo, hi = s["covered_rate_ci"]
            ilo, ihi = s["inside_rate_ci"]
            inside = (
                f"{s['inside_rate']:.2f} ({ilo:.2f}–{ihi:.2f}) of {s['n_covered']}"
                if s["n_covered"]
                else "– (none covered)"
            )
            rows.append(
                f"| {label} | {s['rho_adv_median']:.2f} | {LABELS[m]} | {s['covered_rate']:.2f} "
                f"({lo:.2f}–{hi:.2f}) | {inside} | {_fmt(s['empirical_ade_median'])} | "
                f"{_fmt(s['certified_ade_median_covered'])} |"
            )
    return out + "\n".join(rows) + "\n"


def _curve_and_upper(values):
    """Median and upper quartile over scenes [R] of certified ADEs [B, R] (+inf: abstention)."""
    import numpy as np

    v = np.where(np.isfinite(values), values, np.inf)
    return np.quantile(v, 0.5, axis=0, method="higher"), np.quantile(v, 0.75, axis=0, method="higher")


def figure(certs, cert_ade, checks, args, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from trajcert.report.figures import plot_certified_ade_curve

    fig, axes = plt.subplots(2, 2, figsize=(12, 9))
    xmax = max(args.radii) * 1.6
    attack_labels = [k for k in checks if not k.startswith("clean")]
    kinds = ("transfer", "adaptive", "PGD")
    for ax, m in zip(axes.flat, METHODS):
        pts = []
        for kind in kinds:  # one scatter per kind of attack (all its d_max / radii together)
            sel = [checks[label][m] for label in attack_labels if label.startswith(kind)]
            if sel:
                names = ", ".join(label.split(" ", 1)[1] for label in attack_labels if label.startswith(kind))
                pts.append(
                    {
                        "whitened_norm": np.concatenate([c.rho_adv for c in sel]),
                        "ade": np.concatenate([c.empirical_ade for c in sel]),
                        "label": f"{kind} ({names})",
                    }
                )
        plot_certified_ade_curve(
            certs[m].radii, cert_ade[m], attack_points=pts, radii_m=certs[m].radii_m, ax=ax, title=None
        )
        beyond = sum(int((checks[label][m].rho_adv > xmax).sum()) for label in attack_labels)
        total = sum(checks[label][m].B for label in attack_labels)
        with np.errstate(invalid="ignore"):  # quantiles over +inf (abstentions) stay +inf
            curve, upper = _curve_and_upper(cert_ade[m])
        shown = np.concatenate([curve[np.isfinite(curve)], upper[np.isfinite(upper)]])
        top = max([float(shown.max()) if shown.size else 1.0] + [float(np.nanmax(p["ade"])) for p in pts])
        ax.set_xlim(0, xmax)
        ax.set_ylim(0, 1.1 * top)
        ax.set_title(
            f"{LABELS[m]} ({beyond} of {total} attack points lie beyond rho = {xmax:g})", fontsize=10
        )
        ax.legend(fontsize=7, loc="center right" if m == "alpha-trim" else "upper left")
    ax = axes.flat[3]
    y = np.arange(len(attack_labels))
    for i, m in enumerate(METHODS):
        rates, err_lo, err_hi, cov = [], [], [], []
        for label in attack_labels:
            s = checks[label][m].summary()
            r = s["inside_rate"] if s["n_covered"] else np.nan
            rates.append(r)
            err_lo.append(r - s["inside_rate_ci"][0] if s["n_covered"] else 0)
            err_hi.append(s["inside_rate_ci"][1] - r if s["n_covered"] else 0)
            cov.append(s["covered_rate"])
        off = (i - 1) * 0.25
        ax.errorbar(
            rates, y + off, xerr=[err_lo, err_hi], fmt="o", ms=4, capsize=2, label=f"{LABELS[m]}: inside"
        )
        ax.scatter(
            cov,
            y + off,
            marker="s",
            s=18,
            facecolors="none",
            edgecolors=f"C{i}",
            label=f"{LABELS[m]}: covered share",
        )
    ax.axvline(1 - args.alpha, color="grey", ls="--", lw=1, label=f"1 - alpha = {1 - args.alpha:g}")
    ax.set_yticks(y)
    ax.set_yticklabels(attack_labels, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlim(-0.02, 1.02)
    ax.set_xlabel("share of scenes (inside: of the covered; 95% Clopper-Pearson)")
    ax.set_title("inside-the-certificate rate and covered share per attack", fontsize=10)
    ax.legend(fontsize=6, loc="lower left")
    ax.grid(True, alpha=0.3)
    fig.suptitle(
        f"L-GAP held-out subjects, CVAE, PositionNoise(sigma={args.sigma:g} m), n={args.n}, "
        f"alpha={args.alpha:g}: certified ADE bound (median, IQR) and attacks",
        fontsize=11,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import numpy as np
    import torch

    from smoothing import PositionNoise
    from trajectories.datasets import default_data
    from trajectories.training import load_checkpoint

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    progress = not args.no_progress
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    digest = hashlib.sha256((Path(args.checkpoint) / "model.pt").read_bytes()).hexdigest()
    stamp = out / "model.sha256"
    if args.resume and stamp.exists() and stamp.read_text().strip() != digest:
        raise SystemExit(
            f"{args.checkpoint}/model.pt changed since the stages in {out} were computed "
            f"(sha256 {stamp.read_text().strip()[:12]}... -> {digest[:12]}...); rerun without --resume"
        )
    stamp.write_text(digest + "\n")
    model, spec = load_checkpoint(args.checkpoint)
    extra = spec.get("extra", {})
    if extra.get("data") != "lgap":
        raise SystemExit(f"{args.checkpoint}: expected a model trained on lgap, got {extra.get('data')!r}")
    train, test = default_data("lgap", seed=int(extra.get("seed", 0)), split=extra.get("split", "group"))
    scenes = held_out_subset(test, args.scenes_per_subject, args.seed)
    noise = PositionNoise(args.sigma)
    v_max = args.v_max if args.v_max is not None else float(math.ceil(training_speed(train)))
    eps_y, eps_inside = calibrate_eps_y(model, train, noise, args)
    opts = {
        "percentile": {"band": "binomial", "k": args.k, "summary": "mean"},
        "bounded-mean": {"confidence": "hoeffding", "v_max": v_max, "k": args.k, "summary": "mean"},
        "alpha-trim": {
            "trim": args.trim,
            "P": args.P,
            "n_deploy": args.n_deploy,
            "n0": args.n0,
            "eps_y": [[e, e] for e in eps_y],
            "k": 1,
            "summary": "sample",
        },
    }
    print(
        f"{scenes.B} held-out scenes (subjects {sorted(set(scenes.group_id.tolist()))}); v_max={v_max} m/s; "
        f"eps_y={np.round(eps_y, 2).tolist()} (training in-box share {eps_inside:.4f})",
        file=sys.stderr,
    )
    timings = {}
    t0 = time.perf_counter()
    certs = certificates(model, scenes, noise, args, opts, out, progress)
    timings["certificates_s"] = round(time.perf_counter() - t0, 1)
    t0 = time.perf_counter()
    attacks = run_attacks(model, scenes, noise, args, out, progress)
    timings["attacks_s"] = round(time.perf_counter() - t0, 1)
    t0 = time.perf_counter()
    checks = compare_all(model, scenes, noise, certs, attacks["pasts"], args, out, progress)
    timings["reestimates_s"] = round(time.perf_counter() - t0, 1)
    truth = scenes.target_future.double().numpy()
    cert_ade = {m: certs[m].certified_ade(truth) for m in METHODS}

    rows = []
    for per in checks.values():
        for m in METHODS:
            for rec in per[m].records():
                rows.append({**rec, "method": m})
    with open(out / "checks.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)

    def med(v):
        return float(np.median(np.where(np.isfinite(v), v, np.inf)))

    results = {
        "command": "python trajcert/studies/certified.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "settings": {k: v for k, v in vars(args).items()},
        "model": {"checkpoint": args.checkpoint, "model_pt_sha256": digest, **spec},
        "scenes": {
            "n": scenes.B,
            "scene_ids": scenes.scene_id.tolist(),
            "subjects": sorted(set(scenes.group_id.tolist())),
            "test_split_scenes": test.B,
        },
        "v_max": v_max,
        "eps_y": eps_y,
        "eps_y_training_inside_share": eps_inside,
        "certified_ade_median": {
            m: [med(cert_ade[m][:, j]) for j in range(len(args.radii))] for m in METHODS
        },
        "abstain": {m: certs[m].abstain.sum(axis=0).tolist() for m in METHODS},
        "alpha_trim_radius_median": float(np.median(certs["alpha-trim"].per_scene["radius"])),
        "n_needed_max": {
            m: float(np.nanmax(np.where(certs[m].abstain, certs[m].n_needed, np.nan)))
            if certs[m].abstain.any()
            else None
            for m in METHODS
        },
        "checks": {label: {m: per[m].summary() for m in METHODS} for label, per in checks.items()},
        "attacks": attacks["info"],
        "timings": {**timings, "total_s": round(time.perf_counter() - start, 1)},
    }
    (out / "results.json").write_text(json.dumps(results, indent=2, default=float) + "\n")
    (out / "table.md").write_text(tables(certs, cert_ade, checks, args))
    figure(certs, cert_ade, checks, args, Path(args.figure))
    print(
        f"wrote {out}/results.json, checks.csv, table.md and {args.figure} "
        f"in {results['timings']['total_s']} s",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
