"""The denoised-smoothing study's config: its schema (:data:`SCHEMA`) and reading a config with its
cross-checks (:func:`load_denoised_config`). The study: :mod:`trajcert.studies.denoised`."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from trajcert import config
from trajcert.config import Bool, Draws, Float, Int, List, Str, Table, TableList
from trajcert.studies.inputs import data_name_ok, denoiser_spec_ok

__all__ = ["SCHEMA", "load_denoised_config"]


def _positive(default: float | None = None) -> Float:
    return Float(default, lo=0.0, lo_open=True) if default is not None else Float(lo=0.0, lo_open=True)


def _radii(default: list[float], lo_open: bool = False) -> List:
    return List(default, item=Float(lo=0.0, lo_open=lo_open), increasing=True)


_SETTING = Table(
    fields={
        "model": Str("cvae", what="a name from [[model]]"),
        "noise": Str("pos", choices=("pos", "ctrl")),
        "sigma": _positive(0.25),
        "denoiser": Str(
            "none",
            test=denoiser_spec_ok,
            what="a denoiser spec: none, projection:D, kalman:cv|ca[:Q], savgol:W:O",
        ),
        "train_sigma": Float(
            0.0, lo=0.0, doc="0: the base checkpoint; > 0: a model trained through the denoiser"
        ),
        "tightness": Bool(False),
    }
)

_MODEL = Table(
    fields={
        "name": Str(),
        "checkpoint": Str(what="a checkpoint folder"),
        "epochs": Int(100, lo=1, doc="epochs of the models trained through a denoiser"),
    }
)

#: The denoised study's schema (:mod:`trajcert.config`); defaults: the L-GAP study.
SCHEMA = Table(
    fields={
        "study": Str("denoised", choices=("denoised",)),
        "name": Str("lgap-denoised"),
        "seed": Int(0, lo=0),
        "data": Table(
            fields={
                "name": Str(
                    "lgap",
                    test=data_name_ok,
                    what="'synthetic', 'lgap', 'eth:<scene>' or an existing file or folder (the checkpoints' data)",
                ),
                "n_synthetic": Int(1024, lo=32),
                "scenes_per_subject": Int(15, lo=0),
            }
        ),
        "model": TableList(
            item=_MODEL, default=[{"name": "cvae", "checkpoint": "runs/lgap-cvae", "epochs": 100}]
        ),
        "certificate": Table(
            fields={
                "n": Draws(2000, lo=1, doc='draws per scene, or "auto" (sequential)'),
                "n_max": Int(lo=1, doc='n = "auto": the most draws per scene (default 10000)'),
                "tolerance": Float(
                    lo=0.0, hi=1.0, hi_open=True, doc='n = "auto": the stopping tolerance (default 0.05)'
                ),
                "width": Float(
                    lo=0.0, lo_open=True, doc='n = "auto": a target box size in metres (default: none)'
                ),
                "allocation": Str(
                    choices=("scene", "median", "threshold"),
                    doc='n = "auto": (default "scene") "median": a scene also stops once its further draws '
                    'cannot change the median certified ADE bound over the setting\'s scenes; "threshold": '
                    "nor which side of allocation_threshold it lies on (certify.sequential_allocation)",
                ),
                "allocation_threshold": Float(
                    lo=0.0, doc='allocation = "threshold": the bound in metres (required there)'
                ),
                "alpha": Float(0.05, lo=0.0, hi=1.0, lo_open=True, hi_open=True),
                "radii": _radii([0.0, 0.5, 1.0, 2.0]),
                "band": Str("binomial", choices=("binomial", "dkw")),
                "summary": Str("sample", choices=("sample", "mean")),
                "k": Int(1, lo=1),
                "base_k": Int(20, lo=1, doc="samples of the base model's own ADE"),
            }
        ),
        "setting": TableList(item=_SETTING, default=[dict(_SETTING.default_value)]),
        "moving": Table(
            fields={
                "enabled": Bool(True),
                "model": Str("cvae"),
                "noise": Str("pos", choices=("pos", "ctrl")),
                "denoiser": Str("projection:1", test=denoiser_spec_ok, what="a denoiser spec"),
                "sigma": _positive(1.0),
                "train_sigma": Float(0.0, lo=0.0),
                "min_speed": Float(0.5, lo=0.0),
                "d_max": _radii([0.25, 0.5, 1.0], lo_open=True),
                "radii": _radii([0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 3.5]),
                "iterations": Int(100, lo=1),
                "k": Int(20, lo=1),
            }
        ),
        "sweep": Table(
            fields={
                "enabled": Bool(True),
                "model": Str("cvae"),
                "noises": List(["pos", "ctrl"], item=Str(choices=("pos", "ctrl"))),
                "sigmas": _radii([0.1, 0.25, 0.5, 1.0], lo_open=True),
                "denoisers": List(
                    ["none", "projection:2"], item=Str(test=denoiser_spec_ok, what="a denoiser spec")
                ),
                "radii": _radii([0.0, 0.25, 0.5, 1.0, 1.5, 2.0]),
                "n": Int(1000, lo=1),
                "tolerance": _positive(1.0),
            }
        ),
        "tightness": Table(
            fields={
                "radii": _radii([0.5, 1.0], lo_open=True),
                "steps": Int(20, lo=1),
                "eot_draws": Int(32, lo=1),
                "select_draws": Int(128, lo=1),
                "targets": Int(3, lo=1),
            }
        ),
        "report": Table(fields={"figure": Str("sweep.png", what="a .png path (relative to --out)")}),
    }
)


def load_denoised_config(
    source: str | Path | Mapping[str, Any], overrides: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """A denoised-study config (built-in name, ``.toml`` path or dict) merged onto the defaults, then
    ``overrides``; ConfigError naming the key. Cross-checks model names and grid radii."""
    cfg = config.load(SCHEMA, source, command="study", overrides=overrides)
    names = [m["name"] for m in cfg["model"]]
    if len(set(names)) != len(names):
        raise config.ConfigError(f"config key 'model': expected distinct model names, got {names}")
    for i, s in enumerate(cfg["setting"]):
        if s["model"] not in names:
            raise config.ConfigError(f"config key 'setting[{i}].model': {s['model']!r} is not one of {names}")
    if cfg["sweep"]["enabled"] and cfg["sweep"]["model"] not in names:
        raise config.ConfigError(f"config key 'sweep.model': {cfg['sweep']['model']!r} is not one of {names}")
    if cfg["moving"]["enabled"] and cfg["moving"]["model"] not in names:
        raise config.ConfigError(
            f"config key 'moving.model': {cfg['moving']['model']!r} is not one of {names}"
        )
    for r in cfg["tightness"]["radii"]:
        if r not in cfg["certificate"]["radii"]:
            raise config.ConfigError(
                f"config key 'tightness.radii': {r} is not a radius of certificate.radii"
            )
    if cfg["certificate"]["summary"] == "sample" and cfg["certificate"]["k"] != 1:
        raise config.ConfigError("config key 'certificate.k': summary = 'sample' uses k = 1")
    _check_allocation(cfg["certificate"])
    return cfg


def _check_allocation(ce: Mapping[str, Any]) -> None:
    """``allocation`` needs ``n = "auto"``; ``"threshold"`` needs ``allocation_threshold`` (and only it)."""
    alloc = ce.get("allocation", "scene")
    if alloc != "scene" and ce["n"] != "auto":
        raise config.ConfigError(
            f"config key 'certificate.allocation': {alloc!r} needs certificate.n = \"auto\" (sequential draws)"
        )
    if (alloc == "threshold") != ("allocation_threshold" in ce):
        raise config.ConfigError(
            "config key 'certificate.allocation_threshold': expected a bound in metres exactly when "
            f'allocation = "threshold" (allocation is {alloc!r})'
        )
