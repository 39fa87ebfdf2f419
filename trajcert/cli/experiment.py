"""``trajcert experiment``: the seed study's grid (smoothing x sigma x applied x d_max) as one command.

    trajcert experiment --config paper-lgap --out runs/paper-lgap
    trajcert experiment --config smoke --out /tmp/smoke          # < 1 min on synthetic data
    trajcert experiment --config paper-lgap --out runs/paper-lgap --resume   # after an interruption

An existing run in ``--out`` is continued only with ``--resume`` (same config and data) and
replaced only with ``--force``.

Your own data, models and denoisers (each overrides the config)::

    trajcert experiment --config smoke --out runs/mine --data tracks.csv --columns x=px,y=py --future 12 \
        --model runs/my-cvae mymodels:make --denoiser none projection:1 kalman:cv

``--data PATH`` sets ``data.name`` and ``data.loading``; ``--model`` sets ``models.names`` (registered
names are trained; a checkpoint folder or ``MODULE:FACTORY``, which imports and runs your module, is
used as it is); ``--denoiser`` sets the ``grid.denoiser`` axis (denoised and plain rows side by side).

See :mod:`trajcert.studies.grid` for the protocol and the files written to ``--out``.
"""

from __future__ import annotations

import argparse

HELP = "run the seed study's experiment grid (smoothing x sigma x applied x d_max)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from trajcert.cli.data_args import add_data_arguments
    from trajcert.cli.denoiser_args import DENOISER_HELP, parse_denoiser_spec
    from trajcert.cli.model_args import MODEL_HELP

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
        "--model",
        nargs="+",
        default=None,
        metavar="SPEC",
        help="override models.names: registered names (cvae, multimodal; trained here) or, used as "
        "they are, " + MODEL_HELP,
    )
    parser.add_argument(
        "--denoiser",
        nargs="+",
        type=parse_denoiser_spec,
        default=None,
        metavar="NAME[:ARGS]",
        help="override grid.denoiser (one row per denoiser in every smoothed setting): " + DENOISER_HELP,
    )
    add_data_arguments(parser)
    for action in parser._actions:
        if action.dest == "data":
            action.help = "override data.name: " + (action.help or "")
    parser.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="show tqdm progress bars (default on)",
    )
    from trajcert.backends.cli_args import add_backend_arguments

    add_backend_arguments(parser, "cells")


def _loading_given(args: argparse.Namespace) -> list:
    from trajcert.cli.data_args import loading_options

    return list(loading_options(args).values()) + ([args.format] if args.format != "auto" else [])


def run(args: argparse.Namespace) -> int:
    from trajcert.store import UsageError
    from trajcert.studies.grid import Experiment, load_config, resolve_config

    overrides = {}
    if args.split is not None:
        overrides["data.split"] = args.split
    if args.max_scenes is not None:
        overrides["data.max_test_scenes"] = args.max_scenes
    if args.device is not None:
        overrides["device"] = args.device
    if args.denoiser is not None:
        overrides["grid.denoiser"] = list(args.denoiser)
    if args.data is not None:
        from trajcert.cli.data_args import loading_options

        loading = loading_options(args)
        if args.format != "auto":
            loading["format"] = args.format
        overrides["data.name"] = args.data
        overrides["data.loading"] = loading
    elif any(v is not None for v in _loading_given(args)):
        raise UsageError("the loading options (--dt, --past, --columns, ...) need --data PATH")
    if args.resume and args.force:
        raise UsageError("--resume and --force: give one (continue the run in --out, or replace it)")
    config = load_config(args.config, overrides)  # ExperimentError (a ValueError): exit status 2
    if args.model is not None:  # models.names replaced; the constructor tables of the names kept
        models = config["models"]
        config["models"] = {"names": list(args.model), **{n: models[n] for n in args.model if n in models}}
        config = resolve_config(config)
    from trajcert.backends.cli_args import backend_from_args, per_task

    backend = backend_from_args(args)  # --backend ray without Ray: exit status 2
    with (
        backend,
        Experiment(
            config, args.out, resume=args.resume, force=args.force, progress=args.progress
        ) as experiment,
    ):
        stats = experiment.run(backend=backend, cells_per_task=per_task(args))
    print(" ".join(f"{k}={v}" for k, v in stats.items()))
    for protocol in config["grid"]["protocols"]:
        print(f"\n## {protocol}\n")
        print((experiment.out / f"table_{protocol}.md").read_text())
    return 0
