"""The experiment grid's config: its schema (:data:`SCHEMA`), reading and validating a config
(:func:`load_config`, :func:`resolve_config`) and writing it back (:func:`dump_toml`).

The grid itself is described in :mod:`trajcert.studies.grid`.
"""

from __future__ import annotations

import inspect
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from trajcert import config
from trajcert.config import Bool, ConfigError, Float, FreeTable, Int, List, OneOf, Str, Table
from trajcert.studies.inputs import data_name_ok, unknown_loading_key

__all__ = [
    "AGGREGATES",
    "APPLIED",
    "PROTOCOLS",
    "SCHEMA",
    "SMOOTHINGS",
    "ExperimentError",
    "dump_toml",
    "fingerprint_config",
    "is_pretrained",
    "load_config",
    "resolve_config",
]


class ExperimentError(ConfigError):
    """A bad config, a config that does not match the one in OUT, or an unusable OUT folder."""


# ---------------------------------------------------------------------------- config schema
SMOOTHINGS = ("none", "pos", "ctrl")
APPLIED = ("eval", "train_eval")
PROTOCOLS = ("transfer", "adaptive")
AGGREGATES = ("index_mean", "pool", "mean", "median", "trimmed")


def _count(default: int, lo: int = 0) -> Int:
    return Int(default, lo=lo)


def _positive(default: float) -> Float:
    return Float(default, lo=0.0, lo_open=True)


#: The experiment's config schema (:mod:`trajcert.config`). Tables of free keyword arguments
#: (``models.<name>``, ``attack.options``) are checked against the constructors by :func:`resolve_config`.
SCHEMA = Table(
    fields={
        "name": Str("experiment"),
        "seed": _count(0),
        "device": Str("cpu", what="a torch device string such as 'cpu' or 'cuda'"),
        "data": Table(
            fields={
                "name": Str(
                    "synthetic",
                    test=data_name_ok,
                    what="'synthetic', 'lgap', 'eth:<scene>' or a data file or folder",
                ),
                "loading": FreeTable(
                    doc="a data file or folder: load_path options (format, dt, past, future, columns, ...)"
                ),
                "split": Str("group", choices=("group", "none")),
                "split_seed": _count(0),  # default_data's seed: which 4 of the 16 subjects are held out
                "n_synthetic": _count(1024, 1),
                "max_train_scenes": _count(0),
                "max_test_scenes": _count(0),
                "subset_seed": _count(0),
            }
        ),
        "models": Table(
            fields={"names": List(["cvae", "multimodal"], item=Str(what="a registered predictor name"))},
            extra=FreeTable(),
            extra_doc="or a [models.<name>] table of constructor arguments",
        ),
        "training": Table(
            fields={
                "epochs": _count(20),
                "epochs_by_model": FreeTable(
                    doc="model name -> epochs (an integer >= 0) overriding 'epochs'"
                ),
                "batch_size": _count(64, 1),
                "lr": _positive(1e-3),
                "seed": _count(0),
            }
        ),
        "grid": Table(
            fields={
                "protocols": List(list(PROTOCOLS), item=Str(choices=PROTOCOLS)),
                "smoothing": List(list(SMOOTHINGS), item=Str(choices=SMOOTHINGS)),
                "sigma": List([0.25, 0.5, 1.0], item=_positive(0.5), doc="metres"),
                "applied": List(list(APPLIED), item=Str(choices=APPLIED)),
                "d_max": List([0.0, 0.25, 0.5, 1.0], item=Float(lo=0.0), doc="metres"),
                "denoiser": List(
                    ["none"],
                    item=Str(what="a denoiser spec: none, projection:1, kalman:cv, savgol:7:2 or a path"),
                    doc="denoisers inside every smoothed setting",
                ),
            }
        ),
        "smoothing": Table(
            fields={
                "n": _count(20, 1),
                "aggregate": Str("index_mean", choices=AGGREGATES),
                "trim": Float(0.1, lo=0.0, hi=0.5, hi_open=True),
                "ctrl_order": OneOf(2, values=(1, 2, "unicycle")),
                "noise_initial_state": Bool(True),
                "chunk_size": _count(0),
            }
        ),
        "attack": Table(
            fields={
                "iterations": _count(100, 1),
                "k": _count(20, 1),
                "batch_size": _count(64, 1),
                "options": FreeTable(doc="extra ControlActionAttack keyword arguments"),
            }
        ),
        "adaptive": Table(
            fields={
                "n": _count(20, 1),
                "eot_draws": _count(20, 1),
                "k": _count(4, 1),
                "step_scale": _positive(1.0),
            }
        ),
        "eval": Table(
            fields={
                "k": _count(20, 6),
                "batch_size": _count(128, 1),
                "seed": _count(0),
            }
        ),
    }
)


def load_config(source: str | os.PathLike | dict, overrides: dict[str, Any] | None = None) -> dict:
    """Read, validate and complete a config.

    ``source``: a built-in config name (``"paper-lgap"``, ``"smoke"``; shipped in
    ``trajcert/configs/experiment/``), a path to a ``.toml`` file, or an already parsed dict,
    merged key by key onto :data:`SCHEMA`'s defaults. ``overrides`` maps dotted keys
    (``"data.split"``) to values applied before validation. Returns the resolved config (every key
    present) as nested dicts; raises :class:`ExperimentError` naming the key.
    """
    try:
        raw = config.merge(
            SCHEMA,
            config.defaults(SCHEMA),
            source if isinstance(source, dict) else config.read_toml(source, "experiment"),
        )
        if overrides:
            raw = config.merge(SCHEMA, raw, config.nest(overrides))
    except ConfigError as exc:
        raise ExperimentError(str(exc)) from None
    return resolve_config(raw)


def resolve_config(raw: dict) -> dict:
    """Validate ``raw`` against :data:`SCHEMA` and fill in defaults; unknown keys are errors.

    Beyond the schema: every model name is registered and its ``[models.<name>]`` table holds
    constructor arguments, ``attack.options`` are ControlActionAttack arguments not set by the
    experiment itself, and ``training.epochs_by_model`` names models of ``models.names``.
    """
    from trajectories.predictors import REGISTRY

    try:
        out = config.validate(SCHEMA, raw)
    except ConfigError as exc:
        raise ExperimentError(str(exc)) from None
    names = out["models"]["names"]
    extra = sorted(set(out["models"]) - {"names"} - set(names))
    if extra:
        raise ExperimentError(
            f"unknown config key 'models.{extra[0]}'; expected one of ['names'] or a "
            f"[models.<name>] table for a name in models.names {names}"
        )
    for name in names:
        if name not in REGISTRY:
            if is_pretrained(name):
                if out["models"].get(name):
                    raise ExperimentError(
                        f"config key 'models.{name}': a checkpoint or MODULE:FACTORY model takes no "
                        "constructor arguments here"
                    )
                if "train_eval" in out["grid"]["applied"]:
                    raise ExperimentError(
                        f"config key 'grid.applied': 'train_eval' trains each model with noise, but "
                        f"{name!r} is a checkpoint or MODULE:FACTORY model used as it is; use "
                        'applied = ["eval"]'
                    )
                continue
            raise ExperimentError(
                f"config key 'models.names': unknown predictor {name!r}; "
                f"expected one of {sorted(REGISTRY)}, a checkpoint folder or MODULE:FACTORY"
            )
        out["models"][name] = kwargs = out["models"].get(name, {})
        _check_kwargs(REGISTRY[name].__init__, kwargs, f"models.{name}", set())
    from trajcert.studies.inputs import check_denoiser_spec, denoiser_tag

    for i, spec in enumerate(out["grid"]["denoiser"]):
        check_denoiser_spec(spec, f"config key 'grid.denoiser[{i}]'")
    tags = [denoiser_tag(spec) for spec in out["grid"]["denoiser"]]
    if len(set(tags)) != len(tags):
        raise ExperimentError(
            f"config key 'grid.denoiser': a denoiser is listed twice ({out['grid']['denoiser']})"
        )
    unknown = unknown_loading_key(out["data"]["loading"])
    if unknown:
        raise ExperimentError(unknown)
    from attacks import ControlActionAttack

    _check_kwargs(
        ControlActionAttack.__init__,
        out["attack"]["options"],
        "attack.options",
        {"predictor", "d_max", "iterations", "k", "eot_draws", "seed"},
    )
    for name, epochs in out["training"]["epochs_by_model"].items():
        key = f"training.epochs_by_model.{name}"
        if name not in names:
            raise ExperimentError(f"config key {key!r}: {name!r} is not in models.names {names}")
        try:
            _count(0).check(epochs, key)
        except ConfigError as exc:
            raise ExperimentError(str(exc)) from None
    return out


def is_pretrained(name: str) -> bool:
    """A ``models.names`` entry used as it is: a checkpoint folder or ``MODULE:FACTORY``."""
    from trajcert.cli.model_args import parse_factory

    return Path(name).is_dir() or parse_factory(name) is not None


def fingerprint_config(cfg: dict) -> dict:
    """The config as it enters the run's fingerprint and ``config.toml``: keys added after a run was
    made are left out while they hold their defaults (``grid.denoiser = ["none"]``, an empty
    ``data.loading``), so runs without a denoiser or a data path keep their fingerprints."""
    out = {**cfg, "grid": dict(cfg["grid"]), "data": dict(cfg["data"])}
    if out["grid"].get("denoiser") == ["none"]:
        del out["grid"]["denoiser"]
    if not out["data"].get("loading"):
        out["data"].pop("loading", None)
    return out


def _check_kwargs(fn: Callable, kwargs: dict, key: str, reserved: set[str]) -> None:
    """Keyword arguments of a config table must be parameters of ``fn`` (and not set elsewhere)."""
    params = set(inspect.signature(fn).parameters) - {"self"}
    for name in kwargs:
        if name in reserved:
            raise ExperimentError(
                f"config key '{key}.{name}': set by the experiment itself "
                f"(use the [attack]/[adaptive] keys), not in {key}"
            )
        if name not in params:
            raise ExperimentError(
                f"unknown config key '{key}.{name}'; expected one of {sorted(params - reserved)}"
            )


def dump_toml(cfg: dict) -> str:
    """Serialise a resolved config as TOML (:func:`trajcert.config.dump_toml`; reads back equal)."""
    try:
        return config.dump_toml(cfg)
    except ConfigError as exc:
        raise ExperimentError(str(exc)) from None
