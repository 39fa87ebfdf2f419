"""``--model``: one way for every command to name the model it uses.

A model is given as one of

* a checkpoint directory written by ``trajcert train --out DIR`` (``model.pt`` + ``config.json``,
  read with ``torch.load(weights_only=True)``: no code runs);
* a built-in model that needs no training: ``cv`` (constant velocity);
* ``MODULE:FACTORY`` (e.g. ``mymodels:make_predictor``): **imports the Python module MODULE and
  calls FACTORY, i.e. runs that code with your permissions** -- an explicit opt-in for your own
  predictor, never triggered by a data or checkpoint file. MODULE is found on the Python path (the
  current directory included). FACTORY returns a :class:`trajectories.predictors.Predictor`, a
  ``torch.nn.Module`` or function mapping target pasts ``[B, H, 2]`` to futures ``[B, T, 2]`` or
  ``[B, K, T, 2]`` (with a ``horizon`` attribute, or as a tuple ``(fn, horizon)``), adapted by
  :func:`trajectories.predictors.from_callable`. A factory with a ``horizon`` parameter is given
  the data's number of future steps; ``weights`` (``--weights DIR``) loads a state dict saved by
  ``trajcert train --model MODULE:FACTORY`` into what it returns.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import os
import re
import sys
from pathlib import Path
from typing import Any

__all__ = [
    "MODEL_HELP",
    "add_model_argument",
    "factory_source",
    "import_factory",
    "load_factory",
    "load_model",
    "parse_factory",
]

MODEL_HELP = (
    "the model: a checkpoint directory (from trajcert train --out DIR), a built-in model that needs no "
    "training (cv), or MODULE:FACTORY -- this IMPORTS YOUR PYTHON MODULE and RUNS ITS CODE (an explicit "
    "opt-in: use only code you trust); FACTORY() returns a Predictor, a torch.nn.Module or a function "
    "mapping target pasts [B, H, 2] to futures [B, T, 2] or [B, K, T, 2] (with .horizon, or as (fn, horizon))"
)

_FACTORY = re.compile(r"^([A-Za-z_][\w]*(?:\.[A-Za-z_][\w]*)*):([A-Za-z_][\w]*(?:\.[A-Za-z_][\w]*)*)$")


def parse_factory(spec: str) -> tuple[str, str] | None:
    """``(module, attribute)`` where ``spec`` reads ``MODULE:FACTORY`` (dotted names), else None."""
    match = _FACTORY.match(spec)
    return (match.group(1), match.group(2)) if match else None


def add_model_argument(
    parser: argparse.ArgumentParser,
    *,
    required: bool = True,
    default: str | None = None,
    weights: bool = True,
) -> None:
    """Add ``--model SPEC`` (:data:`MODEL_HELP`) and, with ``weights``, ``--weights DIR`` to ``parser``."""
    parser.add_argument(
        "--model", required=required and default is None, default=default, metavar="SPEC", help=MODEL_HELP
    )
    if weights:
        parser.add_argument(
            "--weights",
            type=Path,
            default=None,
            metavar="DIR",
            help="with --model MODULE:FACTORY: the trained weights (DIR/model.pt) that "
            "trajcert train --model MODULE:FACTORY saved",
        )


def import_factory(spec: str) -> tuple[Any, Any]:
    """``(module, factory)`` of ``MODULE:FACTORY``: imports MODULE (runs the user's code) and finds
    FACTORY in it. The current directory is put on ``sys.path`` if it is not there. ValueError
    for a malformed spec, a module that cannot be imported, or a missing or non-callable factory."""
    parsed = parse_factory(spec)
    if parsed is None:
        raise ValueError(
            f"--model {spec!r}: expected MODULE:FACTORY with dotted Python names, e.g. mymodels:make"
        )
    module_name, attribute = parsed
    cwd = os.getcwd()
    if cwd not in sys.path and "" not in sys.path:
        sys.path.insert(0, cwd)
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(
            f"--model {spec}: cannot import module {module_name!r} ({err}); it must be on the "
            f"Python path or in the current directory"
        ) from None
    factory: Any = module
    for part in attribute.split("."):
        if not hasattr(factory, part):
            raise ValueError(f"--model {spec}: module {module_name!r} has no attribute {attribute!r}")
        factory = getattr(factory, part)
    if not callable(factory):
        raise ValueError(
            f"--model {spec}: {attribute!r} is a {type(factory).__name__}, not a callable factory"
        )
    return module, factory


def factory_source(spec: str, made: Any = None) -> dict[str, str]:
    """The source identity of a ``MODULE:FACTORY`` model for a run fingerprint:
    :func:`trajcert.store.code_hash` of MODULE, of the modules defining FACTORY and what it
    returned (``made``; a function, a module or an instance). A changed constant in any of these
    files changes it; modules they import are not followed."""
    from trajcert.store import code_hash

    module, factory = import_factory(spec)
    return code_hash(module, factory, made)


def load_factory(spec: str, *, horizon: int | None = None, config: dict[str, Any] | None = None) -> Any:
    """Import ``MODULE`` of ``MODULE:FACTORY`` and return ``FACTORY(**config)`` (runs the user's code).

    ``horizon`` is passed as a keyword where the factory has a ``horizon`` parameter (and
    ``config`` does not name one). The current directory is put on ``sys.path`` if it is not
    there. Raises ValueError for a malformed spec, a module that cannot be imported, a missing or
    non-callable factory, or a factory that rejects ``config``.
    """
    _, factory = import_factory(spec)
    kwargs = dict(config or {})
    try:
        signature: inspect.Signature | None = inspect.signature(factory)
    except (TypeError, ValueError):
        signature = None
    if (
        horizon is not None
        and signature is not None
        and "horizon" in signature.parameters
        and "horizon" not in kwargs
    ):
        kwargs["horizon"] = int(horizon)
    if signature is not None:
        try:
            signature.bind(**kwargs)
        except TypeError as err:
            given = f"with {sorted(kwargs)}" if kwargs else "without arguments"
            raise ValueError(f"--model {spec}: the factory cannot be called {given}: {err}") from None
    return factory(**kwargs)


def _load_weights(model: Any, weights: str | os.PathLike, spec: str) -> None:
    import torch

    path = Path(weights)
    file = path / "model.pt" if path.is_dir() else path
    if not file.is_file():
        raise ValueError(f"--weights {weights}: no model.pt there")
    try:
        state = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for a damaged file
        raise ValueError(f"--weights {file}: corrupt model file: {type(err).__name__}: {err}") from None
    if not isinstance(state, dict):
        raise ValueError(f"--weights {file}: holds {type(state).__name__}, not a state dict")
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise ValueError(f"--weights {file} does not match the model of --model {spec}: {err}") from None


def _load_builtin(spec: str) -> Any:
    from trajectories.predictors import build

    model = build(spec)
    if model.trainable:
        raise ValueError(
            f"--model {spec}: an untrained {spec!r} cannot be used; train it (trajcert train "
            f"--model {spec} --out DIR) and pass --model DIR"
        )
    return model


def load_model(
    spec: str,
    *,
    scenes: Any = None,
    horizon: int | None = None,
    weights: str | os.PathLike | None = None,
    config: dict[str, Any] | None = None,
) -> tuple[Any, dict[str, Any]]:
    """The predictor named by ``spec`` (see the module docstring), in eval mode, and a description.

    ``scenes``: the data the model is used on; its horizon is passed to a factory that asks for
    one and checked (:func:`trajectories.predictors.check_horizon`: a model whose horizon differs
    from ``scenes.T`` is refused). ``horizon`` overrides the data's for the factory. ``weights``:
    a state dict (directory with ``model.pt``, or the file) for a ``MODULE:FACTORY`` model.
    ``config``: keyword arguments of the factory.

    Returns ``(model, {"kind": "checkpoint" | "builtin" | "factory", "spec": spec, ...})``
    (a checkpoint adds its ``config.json``). Raises ValueError with the reason for anything else.
    """
    from trajectories.predictors import REGISTRY, as_predictor, check_horizon

    if horizon is None and scenes is not None:
        horizon = int(scenes.T)
    if weights is not None and parse_factory(spec) is None:
        raise ValueError(f"--weights is for --model MODULE:FACTORY models, not {spec!r}")
    path = Path(spec)
    if path.is_dir():
        from trajectories.training import load_checkpoint

        factory = _checkpoint_factory(path)
        if factory is not None:
            raise ValueError(
                f"--model {spec}: these are weights of your own model {factory}; load them with "
                f"--model {factory} --weights {spec} (which imports and runs that module)"
            )
        model, info = load_checkpoint(path)
        description: dict[str, Any] = {"kind": "checkpoint", "spec": spec, "checkpoint": info}
    elif spec in REGISTRY:
        model, description = _load_builtin(spec), {"kind": "builtin", "spec": spec}
    elif parse_factory(spec) is not None and not path.exists():
        if horizon is None and weights is not None:
            horizon = _checkpoint_horizon(Path(weights))
        made = load_factory(spec, horizon=horizon, config=config)
        model = as_predictor(made, horizon=None if getattr(made, "horizon", None) else horizon, name=spec)
        if weights is not None:
            _load_weights(model, weights, spec)
        description = {"kind": "factory", "spec": spec, "weights": None if weights is None else str(weights)}
    else:
        raise ValueError(
            f"--model {spec!r}: not a checkpoint directory, a built-in model (cv) or MODULE:FACTORY"
        )
    if scenes is not None:
        check_horizon(model, scenes, f"--model {spec}")
    model.eval()
    return model, description


def _checkpoint_horizon(weights: Path) -> int | None:
    """The horizon that the ``config.json`` beside saved weights records, if any."""
    import json

    directory = weights if weights.is_dir() else weights.parent
    try:
        horizon = json.loads((directory / "config.json").read_text())["config"]["horizon"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return horizon if isinstance(horizon, int) and not isinstance(horizon, bool) else None


def _checkpoint_factory(directory: Path) -> str | None:
    """The ``MODULE:FACTORY`` a ``trajcert train`` checkpoint of a user's model records, if any."""
    import json

    try:
        spec = json.loads((directory / "config.json").read_text())
    except (OSError, ValueError):
        return None  # load_checkpoint reports the problem
    extra = spec.get("extra") if isinstance(spec, dict) else None
    factory = extra.get("factory") if isinstance(extra, dict) else None
    return factory if isinstance(factory, str) else None
