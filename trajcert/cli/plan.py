"""``trajcert plan``: a real planner drives on the certified sets (closed loop, CommonRoad).

The ego replans every few steps with ``commonroad-reactive-planner`` around the target's set: the
base model's prediction (clean, and under the control-action attack transferred from the base
model or adaptive on the smoothed one), the certified tube at the attack's threat set, the robust
conformal tube and the target's reachable set; the real target replays its recorded track. Per
closed loop: ego-caused collision, progress, time to goal, minimum distance, TTC*, planning steps
without a feasible plan (emergency-brake fallback). See :mod:`trajcert.planner.study`.

Needs the ``planner`` extra (``pip install -e ".[planner]"``, in its own virtual environment:
see README). Examples::

    trajcert plan --smoke --out runs/plan-smoke                       # one synthetic episode, seconds
    trajcert plan --smoke --conflict --out runs/plan-smoke-conflict   # one braking lead, seconds
    OMP_NUM_THREADS=1 trajcert plan --conflict --d-max 0.25 0.5 1 --out runs/plan-conflict
    OMP_NUM_THREADS=1 trajcert plan --out runs/plan --lgap 20 --dut 10 --commonroad
"""

from __future__ import annotations

import argparse
from dataclasses import replace

from trajcert.store import UsageError

HELP = "drive a CommonRoad reactive planner on certified sets in closed loop (needs the planner extra)"

__all__ = ["HELP", "add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", required=True, help="output folder (episodes.jsonl, summary.json, summary.md)"
    )
    parser.add_argument(
        "--smoke",
        action="store_true",
        help="one synthetic gap-acceptance episode, few draws (seconds; no data needed)",
    )
    parser.add_argument(
        "--lgap", type=int, default=20, help="L-GAP episodes (accepted gaps, tightest first; default 20)"
    )
    parser.add_argument(
        "--dut", type=int, default=10, help="DUT vehicle-pair episodes (closest pairs first; default 10)"
    )
    parser.add_argument(
        "--commonroad",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the CommonRoad files' planning problems (default on)",
    )
    parser.add_argument(
        "--d-max",
        type=float,
        nargs="+",
        default=[0.25, 0.5],
        help="attack budgets in metres per step (default 0.25 0.5)",
    )
    parser.add_argument(
        "--attacks",
        nargs="+",
        choices=["transfer", "adaptive"],
        default=[],
        help="run every attacked variant under each of these attacks (default: each variant under the attack "
        "aimed at it: transfer for the plain prediction, adaptive for the certified and robust sets)",
    )
    parser.add_argument(
        "--sigma", type=float, default=1.0, help="position noise of the smoothed model, metres (default 1)"
    )
    parser.add_argument(
        "--denoiser",
        default="projection:1",
        help="denoiser of the smoothed model (default projection:1; none)",
    )
    parser.add_argument(
        "--n", type=int, default=2000, help="certificate draws per planning step (default 2000)"
    )
    parser.add_argument(
        "--tube",
        choices=["percentile", "linear"],
        default="percentile",
        help="the certified variant's box: the percentile certificate (default) or, for the linear "
        "constant-velocity model through a linear denoiser, the exact per-step range of the smoothed "
        "median over the threat set (trajcert.planner.linear_tube)",
    )
    parser.add_argument(
        "--horizon", type=int, default=30, help="planned and predicted steps (default 30 = 3 s at 0.1 s)"
    )
    parser.add_argument("--replan", type=int, default=3, help="steps between plans (default 3)")
    parser.add_argument(
        "--critical",
        action="store_true",
        help="shift each recorded ego along its path so that it would meet the target (interactive episodes)",
    )
    parser.add_argument(
        "--conflict",
        action="store_true",
        help="episodes in which the prediction matters: lead-vehicle episodes (the ego follows a recorded road "
        "user on its path) and crossing conflicts, kept where the planner told the truth keeps clear and the "
        "blind planner collides or comes within --near metres; each variant faces its aimed attack with both "
        "objectives (ADE and hide-braking)",
    )
    parser.add_argument(
        "--near",
        type=float,
        default=1.0,
        help="--conflict: the blind planner's distance that counts (default 1 m)",
    )
    parser.add_argument(
        "--candidates",
        type=int,
        nargs=6,
        metavar=("DUT_LEAD", "CR_LEAD", "LGAP_LEAD", "LGAP_CROSS", "DUT_CROSS", "HIGHWAY"),
        default=None,
        help="--conflict: candidates per source (default 25 10 30 20 10 10)",
    )
    parser.add_argument(
        "--cr-crossing",
        type=int,
        default=0,
        metavar="N",
        help="--conflict: also N crossing candidates from pairs of the CommonRoad files' obstacles "
        "(default 0)",
    )
    parser.add_argument(
        "--merge",
        nargs="+",
        default=None,
        metavar="RUN",
        help="only summarise these --conflict runs together (e.g. run side by side per source) into --out "
        "(summary.json, summary.md); no closed loop runs",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--data-root",
        default=None,
        help="folder with lgap/, dut/, commonroad/ (default $TRAJCERT_DATA or ../shared/data)",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument(
        "--resume", action="store_true", help="continue the run in --out (same settings only)"
    )
    parser.add_argument("--force", action="store_true", help="replace the run in --out")
    parser.add_argument(
        "--reuse",
        nargs="+",
        default=[],
        metavar="RUN",
        help="copy from these finished runs the cells that do not depend on the smoothing settings "
        "(--sigma, --denoiser, --n: oracle, blind, plain, reach) instead of running them again; "
        "refused unless the runs match every other setting",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    try:
        from trajcert.planner import require_commonroad

        require_commonroad("trajcert plan")
    except ImportError as err:
        raise UsageError(str(err)) from None
    import torch

    from trajcert.planner.screen import ConflictSettings
    from trajcert.planner.study import StudyConfig, run_study, smoke_config, smoke_conflict_config
    from trajcert.planner.summary import summary_markdown

    if args.merge:
        import json
        from pathlib import Path

        from trajcert.planner.summary import merge_runs

        try:
            merged = merge_runs(args.merge, near=args.near if args.conflict else None)
        except (OSError, ValueError) as err:
            raise UsageError(f"trajcert plan --merge: {err}") from None
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.json").write_text(json.dumps(merged, indent=2, default=str) + "\n")
        (out / "summary.md").write_text(summary_markdown(merged))
        print(summary_markdown(merged))
        return 0
    if args.threads < 1:
        raise UsageError(f"trajcert plan: --threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    conflict = None
    if args.conflict:
        if not (args.near >= 0):
            raise UsageError(f"trajcert plan: --near must be >= 0 metres, got {args.near}")
        conflict = ConflictSettings(near=args.near)
        if args.candidates is not None:
            if any(c < 0 for c in args.candidates):
                raise UsageError(f"trajcert plan: --candidates must be >= 0, got {args.candidates}")
            keys = (
                "dut_lead",
                "commonroad_lead",
                "lgap_lead",
                "lgap_crossing",
                "dut_crossing",
                "highway_lead",
            )
            conflict = replace(conflict, **dict(zip(keys, args.candidates, strict=True)))
        if args.cr_crossing < 0:
            raise UsageError(f"trajcert plan: --cr-crossing must be >= 0, got {args.cr_crossing}")
        conflict = replace(conflict, commonroad_crossing=args.cr_crossing)
    if args.smoke:
        cfg = replace(smoke_conflict_config() if args.conflict else smoke_config(), seed=args.seed)
        cfg = replace(cfg, sets=replace(cfg.sets, sigma=args.sigma, denoiser=args.denoiser, tube=args.tube))
    else:
        for name in ("lgap", "dut"):
            if getattr(args, name) < 0:
                raise UsageError(f"trajcert plan: --{name} must be >= 0")
        if any(not (d > 0) for d in args.d_max):
            raise UsageError(f"trajcert plan: --d-max must be positive metres, got {args.d_max}")
        base = StudyConfig()
        cfg = StudyConfig(
            lgap=args.lgap,
            dut=args.dut,
            commonroad=args.commonroad,
            critical=args.critical,
            d_max=tuple(float(d) for d in args.d_max),
            attacks=tuple(args.attacks),
            sets=replace(
                base.sets,
                sigma=args.sigma,
                denoiser=args.denoiser,
                n=args.n,
                future=args.horizon,
                tube=args.tube,
            ),
            loop=replace(base.loop, horizon=args.horizon, replan=args.replan),
            seed=args.seed,
            data_root=args.data_root,
            conflict=conflict,
        )
    summary = run_study(
        cfg, args.out, resume=args.resume, force=args.force, progress=not args.no_progress, reuse=args.reuse
    )
    print(summary_markdown(summary))
    print(
        f"trajcert plan: wrote {args.out}/episodes.jsonl, summary.json, summary.md ({summary['wall_seconds_this_run']} s)"
    )
    return 0
