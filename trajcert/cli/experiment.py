"""``trajcert experiment``: the seed study's grid (smoothing x sigma x applied x d_max) as one command.

    trajcert experiment --config paper-lgap --out runs/paper-lgap
    trajcert experiment --config smoke --out /tmp/smoke          # < 1 min on synthetic data
    trajcert experiment --config paper-lgap --out runs/paper-lgap --resume   # after an interruption

An existing run in ``--out`` is continued only with ``--resume`` (same config and data) and
replaced only with ``--force``.

See :mod:`trajcert.studies.grid` for the protocol and the files written to ``--out``.
"""

from __future__ import annotations

import argparse

HELP = "run the seed study's experiment grid (smoothing x sigma x applied x d_max)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        required=True,
        metavar="NAME|FILE.toml",
        help="a built-in config (paper-lgap, smoke) or a TOML file",
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (results, tables, caches)")
    parser.add_argument(
        "--split",
        choices=("group", "none"),
        default=None,
        help="override data.split: held-out groups (subjects), or 'none' = evaluate on the "
        "training data like the seed study",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in DIR: skip cells already in DIR/results.jsonl and reuse cached "
        "models and attacks (refused when DIR holds a run with another config or data; an "
        "empty DIR starts fresh)",
    )
    parser.add_argument(
        "--force", action="store_true", help="replace the run in DIR (deletes only the files that run wrote)"
    )
    parser.add_argument(
        "--max-scenes",
        type=int,
        default=None,
        metavar="N",
        help="override data.max_test_scenes (a seeded random subset of N evaluation scenes; 0 = all)",
    )
    parser.add_argument("--device", default=None, help="override the config's torch device (cpu, cuda)")
    parser.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="show tqdm progress bars (default on)",
    )


def run(args: argparse.Namespace) -> int:
    from trajcert.store import UsageError
    from trajcert.studies.grid import Experiment, load_config

    overrides = {}
    if args.split is not None:
        overrides["data.split"] = args.split
    if args.max_scenes is not None:
        overrides["data.max_test_scenes"] = args.max_scenes
    if args.device is not None:
        overrides["device"] = args.device
    if args.resume and args.force:
        raise UsageError("--resume and --force: give one (continue the run in --out, or replace it)")
    config = load_config(args.config, overrides)  # ExperimentError (a ValueError): exit status 2
    with Experiment(
        config, args.out, resume=args.resume, force=args.force, progress=args.progress
    ) as experiment:
        stats = experiment.run()
    print(" ".join(f"{k}={v}" for k, v in stats.items()))
    for protocol in config["grid"]["protocols"]:
        print(f"\n## {protocol}\n")
        print((experiment.out / f"table_{protocol}.md").read_text())
    return 0
