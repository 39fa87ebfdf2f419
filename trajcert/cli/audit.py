"""``trajcert audit``: the deployment audit with a gate (exit status 1 when a threshold fails).

Exit status: 0 every gate threshold passed, 1 the gate failed, 2 bad usage or input (a bad config
key, an existing audit in --out without --resume or --force, --resume with another config, model
or data), 3 internal error, 130 Ctrl-C (finished chunks are kept; rerun with --resume).
"""

from __future__ import annotations

import argparse
import sys

HELP = "audit a model before deployment: attacks, certificates, gate verdicts, HTML report"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        default=None,
        help="TOML file merged onto the built-in default (trajcert/configs/audit/default.toml)",
    )
    parser.add_argument("--data", default=None, help="synthetic | lgap | eth:<scene> (overrides the config)")
    parser.add_argument("--model", default=None, help="checkpoint directory; default: train and cache a CVAE")
    parser.add_argument("--out", default="audit-report", help="output folder (default audit-report/)")
    parser.add_argument("--max-scenes", type=int, default=None, help="audit the first N held-out scenes")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the audit in --out (refused when it was started with another config, "
        "model or data; an empty --out starts fresh)",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="replace the audit in --out (deletes only the files that audit wrote)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from trajcert.store import UsageError
    from trajcert.studies.audit import run_audit
    from trajcert.studies.audit_config import load_audit_config

    overrides: dict = {}
    if args.data is not None:
        overrides.setdefault("data", {})["name"] = args.data
    if args.max_scenes is not None:
        overrides.setdefault("data", {})["max_scenes"] = args.max_scenes
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.resume and args.force:
        raise UsageError("--resume and --force: give one (continue the audit in --out, or replace it)")
    cfg = load_audit_config(args.config, overrides)  # ValueError naming the key: exit status 2
    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    # Ctrl-C: exit status 130 (trajcert.cli.main); finished chunks stay in OUT/work for --resume
    outcome = run_audit(
        cfg,
        args.out,
        model_dir=args.model,
        resume=args.resume,
        force=args.force,
        progress=not args.quiet,
        log=log,
    )
    from trajcert.report.findings import gate_row_text

    for g in outcome.gate:
        verdict = "PASS" if g["passed"] else "FAIL"
        print(f"[{verdict}] {g['name']}: {gate_row_text(g['value'], g['comparison'], g['threshold'], g['passed'])}")
    print(
        f"report: {outcome.out_dir / 'report.html'} (gate {'PASS' if outcome.passed else 'FAIL'}; "
        f"{outcome.computed_chunks} chunk(s) computed, {outcome.resumed_chunks} resumed)"
    )
    return outcome.exit_code
