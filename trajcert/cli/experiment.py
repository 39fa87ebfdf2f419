"""``trajcert experiment``: the seed study's grid (smoothing x sigma x applied x d_max) as one command.

    trajcert experiment --config paper-lgap --out runs/paper-lgap
    trajcert experiment --config smoke --out /tmp/smoke          # < 1 min on synthetic data

See :mod:`trajcert.studies.grid` for the protocol and the files written to ``--out``.
"""

from __future__ import annotations

import argparse
import sys

HELP = "run the seed study's experiment grid (smoothing x sigma x applied x d_max)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, metavar="NAME|FILE.toml",
                        help="a built-in config (paper-lgap, smoke) or a TOML file")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (results, tables, caches)")
    parser.add_argument("--split", choices=("group", "none"), default=None,
                        help="override data.split: held-out groups (subjects), or 'none' = evaluate on the "
                             "training data like the seed study")
    parser.add_argument("--resume", action=argparse.BooleanOptionalAction, default=True,
                        help="skip cells already in DIR/results.csv and reuse cached models and attacks "
                             "(default); --no-resume deletes this command's files in DIR first")
    parser.add_argument("--max-scenes", type=int, default=None, metavar="N",
                        help="override data.max_test_scenes (a seeded random subset of N evaluation scenes; "
                             "0 = all)")
    parser.add_argument("--device", default=None, help="override the config's torch device (cpu, cuda)")
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                        help="show tqdm progress bars (default on)")


def run(args: argparse.Namespace) -> int:
    from trajcert.studies.grid import Experiment, ExperimentError, load_config

    overrides = {}
    if args.split is not None:
        overrides["data.split"] = args.split
    if args.max_scenes is not None:
        overrides["data.max_test_scenes"] = args.max_scenes
    if args.device is not None:
        overrides["device"] = args.device
    try:
        config = load_config(args.config, overrides)
        experiment = Experiment(config, args.out, resume=args.resume, progress=args.progress)
    except ExperimentError as exc:
        print(f"trajcert experiment: error: {exc}", file=sys.stderr)
        return 2
    stats = experiment.run()
    print(" ".join(f"{k}={v}" for k, v in stats.items()))
    for protocol in config["grid"]["protocols"]:
        print(f"\n## {protocol}\n")
        print((experiment.out / f"table_{protocol}.md").read_text())
    return 0
