"""``trajcert audit``: the deployment audit with a gate (exit status 1 when a threshold fails).

Exit status: 0 every gate threshold passed, 1 the gate failed, 2 bad usage or input (a bad config
key, an existing audit in --out without --resume or --force, --resume with another config, model
or data), 3 internal error, 130 Ctrl-C (finished chunks are kept; rerun with --resume).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Iterator
from typing import TYPE_CHECKING

from trajcert.cli.argtypes import seed

if TYPE_CHECKING:
    from trajcert.studies.audit import AuditOutcome

HELP = "audit a model before deployment: attacks, certificates, gate verdicts, HTML report"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        default=None,
        help="TOML file merged onto the built-in default (trajcert/configs/audit/default.toml)",
    )
    from trajcert.cli.data_args import add_data_arguments
    from trajcert.cli.denoiser_args import DENOISER_HELP, parse_denoiser_spec
    from trajcert.cli.model_args import MODEL_HELP

    add_data_arguments(parser)
    for action in parser._actions:
        if action.dest == "data":
            action.help = "override data.name: " + (action.help or "")
    parser.add_argument(
        "--model",
        default=None,
        metavar="SPEC",
        help="default: train the config's [model] on the fly and cache it; else " + MODEL_HELP,
    )
    parser.add_argument(
        "--denoiser",
        nargs="+",
        type=parse_denoiser_spec,
        default=None,
        metavar="NAME[:ARGS]",
        help="override smoothing.denoisers (one setting '<noise>-<sigma>+<denoiser>' per denoiser; "
        "give none too to keep the plain settings the default gate names): " + DENOISER_HELP,
    )
    parser.add_argument("--out", default="audit-report", help="output folder (default audit-report/)")
    parser.add_argument(
        "--max-scenes",
        type=int,
        default=None,
        help="audit N held-out scenes (spread over their groups and tracks)",
    )
    parser.add_argument("--seed", type=seed(), default=None)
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
    from trajcert.backends.cli_args import add_backend_arguments, add_workers_argument

    add_backend_arguments(parser, "chunks")
    for action in parser._actions:
        if action.dest == "backend":
            action.help = (action.help or "").replace("(default serial)", "(default processes)")
    add_workers_argument(parser, "the config's run.workers: auto")


@contextlib.contextmanager
def _as_data_errors(data: str | None) -> Iterator[None]:
    """Errors about ``--data`` given on the command line name ``--data``, not the config key it set."""
    try:
        yield
    except (ValueError, FileNotFoundError) as err:
        if data is None or not str(err).startswith("config key 'data.name'"):
            raise
        from trajcert.cli.data_args import data_error

        raise type(err)(data_error(data, err)) from None


def run(args: argparse.Namespace) -> int:
    from trajcert.store import UsageError
    from trajcert.studies.audit import run_audit
    from trajcert.studies.audit_config import load_audit_config

    overrides: dict = {}
    from trajcert.cli.data_args import loading_options

    loading = loading_options(args)
    if args.format != "auto":
        loading["format"] = args.format
    if args.data is not None:
        overrides.setdefault("data", {})["name"] = args.data
        overrides["data"]["loading"] = loading
    elif loading:
        raise UsageError("the loading options (--dt, --past, --columns, ...) need --data PATH")
    if args.denoiser is not None:
        overrides.setdefault("smoothing", {})["denoisers"] = list(args.denoiser)
    if args.max_scenes is not None:
        overrides.setdefault("data", {})["max_scenes"] = args.max_scenes
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.resume and args.force:
        raise UsageError("--resume and --force: give one (continue the audit in --out, or replace it)")
    cfg = load_audit_config(args.config, overrides)  # ValueError naming the key: exit status 2
    from trajcert.backends.cli_args import backend_from_args, per_task

    # default: local worker processes (run.workers, --workers); --backend ray without Ray: exit status 2
    backend = backend_from_args(args, {"workers": cfg["run"]["workers"]}, default="processes")
    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    # Ctrl-C: exit status 130 (trajcert.cli.main); finished chunks stay in OUT/work for --resume
    with backend, _as_data_errors(args.data):  # a Ray started for the audit is stopped after it
        outcome = run_audit(
            cfg,
            args.out,
            model_dir=args.model,
            resume=args.resume,
            force=args.force,
            progress=not args.quiet,
            log=log,
            backend=backend,
            chunks_per_task=per_task(args),
        )
    print_outcome(outcome)
    return outcome.exit_code


def print_outcome(outcome: AuditOutcome) -> None:
    """The terminal's account of an audit, verdict first: the findings up to the headline (the
    verdict, the constant-velocity warning where there is one, which setting to deploy and why),
    then one line per gate threshold (its name, the measured value and the threshold with their
    units) and where the report is."""
    from trajcert.report.findings import gate_row_text
    from trajcert.report.headline import RECOMMEND_PREFIX

    for sentence in outcome.findings:
        print(sentence)
        if sentence.startswith(RECOMMEND_PREFIX):
            break
    print(f"Deployment gate ({len(outcome.gate)} thresholds):")
    for g in outcome.gate:
        verdict = "PASS" if g["passed"] else "FAIL"
        text = gate_row_text(g["value"], g["comparison"], g["threshold"], g["passed"], g["unit"])
        print(f"  [{verdict}] {g['name']}: {text}")
    print(
        f"report: {outcome.out_dir / 'report.html'} ({outcome.computed_chunks} chunk(s) computed, "
        f"{outcome.resumed_chunks} resumed)"
    )
