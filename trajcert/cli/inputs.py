"""The model and the data of a per-scene command (``certify``, ``attack``), with their identities.

:func:`add_input_arguments` adds ``--model SPEC`` (a checkpoint directory, a built-in model, or
``MODULE:FACTORY``, which imports and runs the user's module: :mod:`trajcert.cli.model_args`),
``--weights``, ``--data PATH`` with the loading options (:mod:`trajcert.cli.data_args`),
``--split-seed``, ``--split test|train`` (the side that is used) and ``--max-scenes``.
:func:`load_inputs` reads them: the held-out split of a checkpoint is the one it was trained
with (the data set, split and seed in its ``config.json``) unless ``--data`` / ``--split-seed``
say otherwise; a model whose horizon differs from the data's future length is refused
(:func:`trajectories.predictors.check_horizon`, exit status 2), never truncated. The returned
:class:`Inputs` carry the model's and the data's parts of the run's fingerprint.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trajcert.cli.argtypes import integer, seed
from trajcert.cli.data_args import add_data_arguments, data_error, loading_options, scenes_from_args
from trajcert.cli.model_args import add_model_argument, load_model, parse_factory
from trajcert.studies.inputs import is_builtin_data, model_identity

__all__ = ["Inputs", "add_input_arguments", "load_inputs", "model_identity"]


def add_input_arguments(parser: argparse.ArgumentParser, *, what: str = "use") -> None:
    """``--model``, ``--weights``, ``--data`` (+ loading options), ``--split-seed``, ``--split``, ``--max-scenes``."""
    g = parser.add_argument_group("model and data")
    add_model_argument(g)  # type: ignore[arg-type]  # an argument group takes add_argument like a parser
    g.add_argument(
        "--split-seed",
        type=seed(),
        default=None,
        help="seed of the held-out split (and of the synthetic data); default: the checkpoint's "
        "training seed, else 0",
    )
    g.add_argument(
        "--split",
        default="test",
        choices=["test", "train"],
        help=f"which side of the held-out split to {what} (default %(default)s)",
    )
    g.add_argument(
        "--max-scenes",
        type=integer(1, "--max-scenes"),
        default=None,
        help=f"{what} only the first N scenes of the split",
    )
    add_data_arguments(parser)
    for action in parser._actions:  # the data option's default: the checkpoint's data
        if action.dest == "data":
            action.help = (action.help or "") + " (default: the checkpoint's data set, else synthetic)"


@dataclass
class Inputs:
    """What :func:`load_inputs` read.

    ``model``: the predictor in eval mode; ``scenes``: the chosen side of the split (``--split``),
    cut to ``--max-scenes``; ``train``: the training side (for defaults derived from the data);
    ``identity``: ``{"model": ..., "data": ...}`` for the run's fingerprint (a ``MODULE:FACTORY``
    model's includes ``source``, the hashes of its source files: :func:`model_identity`); ``data``: the data's
    name or path; ``split_seed`` and ``split_kind`` (``"group"`` or ``"none"``); ``n_total``: scenes
    of the side before ``--max-scenes``.
    """

    model: Any
    scenes: Any
    train: Any
    identity: dict[str, Any]
    data: str
    split_seed: int
    split_kind: str
    n_total: int


def _checkpoint_extra(spec: str) -> dict[str, Any]:
    """The ``extra`` a ``trajcert train`` checkpoint records (data, split, seed), or {}."""
    path = Path(spec)
    if not path.is_dir():
        return {}
    try:
        config = json.loads((path / "config.json").read_text())
    except (OSError, ValueError):
        return {}  # load_model names the problem
    extra = config.get("extra") if isinstance(config, dict) else None
    return extra if isinstance(extra, dict) else {}


def _same_data_path(data: str, extra: dict[str, Any]) -> bool:
    """Whether ``data`` is the file or folder a ``trajcert train`` checkpoint records (``data_path``)."""
    recorded = extra.get("data_path")
    return isinstance(recorded, str) and Path(data).exists() and Path(data).resolve() == Path(recorded)


def _checkpoint_loading(
    ns: argparse.Namespace, args: argparse.Namespace, extra: dict[str, Any], command: str
) -> None:
    """On the checkpoint's own data: no loading option given -> the checkpoint's (``extra["loading"]``,
    so that the held-out split is the one it was trained with); options that differ -> a note."""
    recorded = dict(extra.get("loading") or {})
    given = {k: v for k, v in sorted(loading_options(args).items())}
    if getattr(args, "format", "auto") != "auto":
        given["format"] = args.format
    if not given:
        for key, value in recorded.items():
            setattr(ns, key, value)
    elif given != recorded:
        print(
            f"trajcert {command}: note: the model was trained on {extra['data']!r} loaded with {recorded}, "
            f"{command} loads it with {given}",
            file=sys.stderr,
        )


def _check_model_spec(spec: str) -> None:
    from trajectories.predictors import REGISTRY
    from trajectories.training import MODEL_FILE

    path = Path(spec)
    if spec in REGISTRY or parse_factory(spec) is not None or path.exists():
        return
    raise ValueError(
        f"--model {spec}: missing checkpoint file {path / MODEL_FILE} (expected a checkpoint directory, a "
        "built-in model such as cv, or MODULE:FACTORY)"
    )


def load_inputs(args: argparse.Namespace, command: str) -> Inputs:
    """The model and the scenes of ``args`` (see the module docstring); ValueError (exit 2) for a bad
    model, data or horizon, each naming the option."""
    from trajcert.store import UsageError, scenes_hash

    spec = str(args.model)
    _check_model_spec(spec)
    extra = _checkpoint_extra(spec)
    data = args.data or extra.get("data") or "synthetic"
    if not args.data and isinstance(extra.get("data_path"), str) and not Path(data).exists():
        data = extra["data_path"]  # a relative path recorded from another working directory
    same_path = _same_data_path(data, extra)
    if args.data and extra.get("data") and args.data != extra["data"] and not same_path:
        print(
            f"trajcert {command}: note: the model was trained on {extra['data']!r}, {command} runs on {args.data!r}",
            file=sys.stderr,
        )
    split_seed = args.split_seed if args.split_seed is not None else int(extra.get("seed", 0))
    split_kind = extra.get("split", "group") if data == extra.get("data") or same_path else "group"
    ns = copy.copy(args)
    ns.data, ns.split = data, split_kind
    if same_path:
        _checkpoint_loading(ns, args, extra, command)
    try:
        train, test = scenes_from_args(ns, seed=split_seed)
    except (ValueError, FileNotFoundError) as err:
        raise UsageError(data_error(data, err)) from None
    scenes = test if args.split == "test" else train
    try:
        model, _ = load_model(spec, scenes=scenes, weights=getattr(args, "weights", None))
    except ValueError as err:
        text = str(err)
        raise UsageError(text if text.startswith("--model") else f"--model {spec}: {text}") from None
    data_id: dict[str, Any] = {
        "name": data,
        "split": split_kind,
        "split_seed": split_seed,
        "side": args.split,
        "scenes_sha256": scenes_hash(scenes),
    }
    if not is_builtin_data(data):
        data_id["format"] = scenes.meta.get("format") if isinstance(scenes.meta, dict) else None
        data_id["loading"] = {k: v for k, v in sorted(loading_options(ns).items())}
    identity = {"model": model_identity(spec, model, getattr(args, "weights", None)), "data": data_id}
    n_total = int(scenes.B)
    if getattr(args, "max_scenes", None) is not None:
        scenes = scenes[: args.max_scenes]
    return Inputs(model, scenes, train, identity, data, split_seed, split_kind, n_total)
