"""``trajcert study``: a configured study run through the run store.

    trajcert study --config lgap-certified --out runs/lgap-certified --figure docs/figures/lgap_certified_ade.png

``--config``: a built-in study (``trajcert/configs/study/<name>.toml``) or a TOML file; its ``study``
key names the kind of study (:data:`STUDIES`; default ``certified``), whose schema the file is merged
onto key by key. See :mod:`trajcert.studies.certified` for the certified study's stages and files.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import sys
from typing import Any

from trajcert.cli.argtypes import seed

HELP = "run a configured study (the certified L-GAP study: certificates against attacks)"

#: the config's ``study`` key -> (module, config loader, runner); a runner takes
#: ``(cfg, out, *, resume, force, progress, log)`` and returns an outcome with ``out_dir``
STUDIES: dict[str, tuple[str, str, str]] = {
    "certified": ("trajcert.studies.certified", "load_study_config", "run_certified_study"),
    "denoised": ("trajcert.studies.denoised", "load_denoised_config", "run_denoised_study"),
    "frontier": ("trajcert.studies.threat_frontier", "load_frontier_config", "run_frontier_study"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        required=True,
        metavar="NAME|FILE.toml",
        help="a built-in study (lgap-certified, ...) or a TOML file merged onto its defaults",
    )
    parser.add_argument(
        "--out", default=None, metavar="DIR", help="output folder (default runs/<config name>)"
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out (only with the same settings; missing: start fresh)",
    )
    parser.add_argument(
        "--force", action="store_true", help="replace the run in --out (only the files it wrote)"
    )
    parser.add_argument("--seed", type=seed(), default=None, help="override the config's seed")
    parser.add_argument(
        "--checkpoint", default=None, metavar="DIR", help="override model.checkpoint (the certified study)"
    )
    parser.add_argument(
        "--data",
        default=None,
        metavar="PATH|NAME",
        help="override data.name: a built-in name (lgap, synthetic, eth:<scene>) or the file or folder "
        "the checkpoints were trained on (trajcert train --data PATH); it is loaded with the loading "
        "options and split the checkpoint records, so the study runs on its held-out side",
    )
    parser.add_argument(
        "--figure",
        default=None,
        metavar="PATH.png",
        help="where the figure goes (default report.figure, relative to --out)",
    )
    from trajcert.cli.certify import add_threat_arguments

    add_threat_arguments(parser)  # the certified study's [threat] table (docs/threat.md)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars or log lines")
    from trajcert.backends.cli_args import add_backend_arguments

    add_backend_arguments(parser, "scenes")


def study_kind(source: str) -> str:
    """The ``study`` key of a study config (``certified`` when absent); ConfigError for an unknown kind."""
    from trajcert import config

    kind = config.read_toml(source, "study").get("study", "certified")
    if kind not in STUDIES:
        raise config.ConfigError(f"config key 'study': expected one of {sorted(STUDIES)}, got {kind!r}")
    return str(kind)


def run(args: argparse.Namespace) -> int:
    kind = study_kind(args.config)  # ConfigError (a ValueError): exit status 2
    module_name, load_name, run_name = STUDIES[kind]
    module = importlib.import_module(module_name)
    overrides: dict[str, Any] = {}
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.checkpoint is not None:
        overrides["model.checkpoint"] = args.checkpoint
    if args.data is not None:
        overrides["data.name"] = args.data
    if args.threat is not None:
        overrides["threat.d_max"] = sorted(set(args.threat))
        overrides["threat.fixed"] = args.threat_fixed
    cfg = getattr(module, load_name)(args.config, overrides)
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads: expected an integer >= 1, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)
    runner = getattr(module, run_name)
    kwargs: dict[str, Any] = {
        "resume": args.resume,
        "force": args.force,
        "progress": not args.quiet,
        "log": (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr)),
    }
    if args.backend is not None or args.address is not None or args.per_task is not None:
        if "backend" not in inspect.signature(runner).parameters:
            raise ValueError(
                f"--backend/--address/--scenes-per-task: the {kind} study runs in this process only"
            )
        from trajcert.backends.cli_args import backend_from_args, per_task

        kwargs["backend"] = backend_from_args(args)  # --backend ray without Ray: exit status 2
        kwargs["scenes_per_task"] = per_task(args)
    if args.figure is not None:
        if "figure" not in inspect.signature(runner).parameters:
            raise ValueError(f"--figure: the {kind} study sets its figure in the config (report.figure)")
        kwargs["figure"] = args.figure
    out = args.out if args.out is not None else f"runs/{cfg['name']}"
    try:
        outcome = runner(cfg, out, **kwargs)
    finally:
        if "backend" in kwargs:
            kwargs["backend"].close()  # a Ray started for the study is stopped after it
    computed = getattr(outcome, "computed", None)
    done = f" (computed: {', '.join(f'{k} {v}' for k, v in computed.items())})" if computed else ""
    seconds = getattr(outcome, "results", {}).get("timings", {}).get("total_s")
    figure = getattr(outcome, "figure", None)
    print(
        f"wrote {outcome.out_dir}"
        + (f" and {figure}" if figure else "")
        + (f" in {seconds} s" if seconds is not None else "")
        + done
    )
    return 0
