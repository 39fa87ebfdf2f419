"""``trajcert study``: a configured study run through the run store.

    trajcert study --config lgap-certified --out runs/lgap-certified --figure docs/figures/lgap_certified_ade.png

``--config``: a built-in study (``trajcert/configs/study/``: lgap-certified) or a TOML file merged
key by key onto the study's defaults. See :mod:`trajcert.studies.certified` for the stages and the
files written to ``--out``.
"""

from __future__ import annotations

import argparse
import sys

HELP = "run a configured study (the certified L-GAP study: certificates against attacks)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, metavar="NAME|FILE.toml",
                        help="a built-in study (lgap-certified) or a TOML file merged onto its defaults")
    parser.add_argument("--out", default=None, metavar="DIR", help="output folder (default runs/<config name>)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out (only with the same settings; missing: start fresh)")
    parser.add_argument("--force", action="store_true", help="replace the run in --out (only the files it wrote)")
    parser.add_argument("--seed", type=int, default=None, help="override the config's seed")
    parser.add_argument("--checkpoint", default=None, metavar="DIR", help="override model.checkpoint")
    parser.add_argument("--figure", default=None, metavar="PATH.png",
                        help="where the figure goes (default report.figure, relative to --out)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars or log lines")


def run(args: argparse.Namespace) -> int:
    from trajcert.studies.certified import run_certified_study, study_from_name

    overrides: dict = {}
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.checkpoint is not None:
        overrides["model.checkpoint"] = args.checkpoint
    cfg = study_from_name(args.config, overrides)  # ConfigError (a ValueError): exit status 2
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads: expected an integer >= 1, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)
    out = args.out if args.out is not None else f"runs/{cfg['name']}"
    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    outcome = run_certified_study(cfg, out, resume=args.resume, force=args.force, figure=args.figure,
                                  progress=not args.quiet, log=log)
    done = ", ".join(f"{k} {v}" for k, v in outcome.computed.items())
    print(f"wrote {outcome.out_dir}/results.json, checks.csv, table.md and {outcome.figure} "
          f"in {outcome.results['timings']['total_s']} s (computed: {done})")
    return 0
