"""Audit configuration: a declared schema (:mod:`trajcert.config`) whose defaults are the built-in
``trajcert/configs/audit/default.toml``, plus user overrides.

A user config (TOML) is merged key by key onto the defaults; ``[[gate]]`` entries replace the
default gate as a whole. Unknown sections or keys, wrong types and out-of-range values are a
:class:`~trajcert.config.ConfigError` (a ValueError) naming the dotted key and what was expected.
Checked here at config time rather than mid-run: finite radii, sigmas and PGD radius; a non-empty
gate with finite thresholds; gate entries that refer to settings, radii and budgets of the run;
``certificate.method = "alpha-trim"`` with ``k > 1`` (its draws then summarise k base samples by
their mean, ``summary = "mean"``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from trajcert import config
from trajcert.config import ConfigError, Float, Int, List, Str, Table, TableList

__all__ = [
    "GATE_METRICS",
    "SCHEMA",
    "default_audit_config",
    "load_audit_config",
    "setting_name",
    "to_toml",
    "validate",
]

GATE_METRICS = (
    "certified_ade_median",
    "abstention_rate",
    "attacked_ade_mean",
    "attacked_ade_max",
    "inside_rate",
    "auroc",
)
CERTIFICATE_METHODS = ("percentile", "bounded-mean", "alpha-trim")


def setting_name(noise: str, sigma: float) -> str:
    """``"pos-0.25"``: the name of a smoothing setting."""
    return f"{noise}-{float(sigma):g}"


def _data_name(v: str) -> bool:
    return v in ("synthetic", "lgap") or (v.startswith("eth:") and len(v) > 4)


def _positive(default: float, doc: str = "") -> Float:
    return Float(default, lo=0.0, lo_open=True, doc=doc)


_GATE = Table(fields={
    "name": Str(),
    "metric": Str(choices=GATE_METRICS),
    "setting": Str(what="a setting '<noise>-<sigma>' of the run (or 'base' for attacked_* metrics)"),
    "radius": Float(lo=0.0),
    "d_max": Float(lo=0.0, lo_open=True),
    "attack": Str(choices=("pgd", "transfer", "adaptive", "all")),
    "max": Float(),
    "min": Float(),
})

_DEFAULT_GATE = [
    {"name": "certified ADE bound at rho = 0.5 (median)", "metric": "certified_ade_median", "setting": "pos-0.25",
     "radius": 0.5, "max": 6.0},
    {"name": "abstention rate at rho = 0.5", "metric": "abstention_rate", "setting": "pos-0.25", "radius": 0.5,
     "max": 0.1},
    {"name": "worst adaptive attacked ADE at d_max = 1 m", "metric": "attacked_ade_max", "setting": "pos-0.25",
     "attack": "adaptive", "d_max": 1.0, "max": 15.0},
    {"name": "inside-the-certificate rate (PGD at the certified radius)", "metric": "inside_rate",
     "setting": "pos-0.25", "attack": "pgd", "min": 0.9},
]

#: The audit's config schema; its defaults are ``trajcert/configs/audit/default.toml`` (a test checks).
SCHEMA = Table(fields={
    "seed": Int(0, lo=0),
    "data": Table(fields={
        "name": Str("synthetic", test=_data_name, what="'synthetic', 'lgap' or 'eth:<scene>'"),
        "n_synthetic": Int(600, lo=32),
        "split": Str("group", choices=("group", "none")),
        "max_scenes": Int(24, lo=1),
    }),
    "model": Table(fields={
        "name": Str("cvae", choices=("cv", "cvae", "multimodal")),
        "epochs": Int(8, lo=0),
        "batch_size": Int(64, lo=1),
        "lr": _positive(0.002),
        "cache_dir": Str(".trajcert-cache", what="a path"),
    }),
    "smoothing": Table(fields={
        "noises": List(["pos", "ctrl"], item=Str(choices=("pos", "ctrl"))),
        "sigmas": List([0.25, 0.5], item=_positive(0.25, "metres")),
        "n_eval": Int(20, lo=1),
        "k": Int(4, lo=1),
    }),
    "attack": Table(fields={
        "d_max": List([0.25, 0.5, 1.0], item=_positive(0.5, "metres")),
        # 0 is accepted so that a run can show the machinery, but the gate then fails (see audit.py)
        "iterations": Int(30, lo=0),
        "k": Int(4, lo=1),
        "eot_draws": Int(4, lo=1),
        "adaptive_step_scale": _positive(10.0),
        "pgd_radius": Float(0.5, lo=0.0, doc="whitened radius"),
        "pgd_steps": Int(10, lo=0),
    }),
    "certificate": Table(fields={
        "method": Str("percentile", choices=CERTIFICATE_METHODS),
        "n": Int(500, lo=1),
        "n_check": Int(200, lo=1),
        "alpha": Float(0.05, lo=0.0, hi=1.0, lo_open=True, hi_open=True),
        "band": Str("dkw", choices=("binomial", "dkw")),
        "radii": List([0.0, 0.25, 0.5, 0.75, 1.0], item=Float(lo=0.0, doc="whitened radius"), increasing=True),
        "k": Int(4, lo=1),
    }),
    "report": Table(fields={
        "worst_scenes": Int(3, lo=0),
        "chunk_scenes": Int(6, lo=1),
    }),
    "gate": TableList(item=_GATE, default=_DEFAULT_GATE),
})


def default_audit_config() -> dict[str, Any]:
    """The built-in default (``trajcert/configs/audit/default.toml``), resolved."""
    return config.load(SCHEMA, "default", command="audit")


def _fail(where: str, message: str) -> ConfigError:
    return ConfigError(f"config key {where!r}: {message}")


def _check_gate_entry(g: dict[str, Any], where: str, cfg: dict[str, Any], settings: set[str]) -> None:
    metric = g.get("metric")
    if metric is None:
        raise _fail(f"{where}.metric", f"missing; expected one of {list(GATE_METRICS)}")
    if ("max" in g) == ("min" in g):
        raise _fail(where, "give exactly one of 'max' or 'min'")
    attacked = metric.startswith("attacked")
    setting = g.get("setting")
    if setting is None or (setting not in settings and not (setting == "base" and attacked)):
        raise _fail(f"{where}.setting", f"{setting!r}; expected one of {sorted(settings)}"
                    + (" or 'base'" if attacked else ""))
    radii = cfg["certificate"]["radii"]
    if metric in ("certified_ade_median", "abstention_rate") and g.get("radius") not in radii:
        raise _fail(f"{where}.radius", f"{g.get('radius')!r}; expected one of certificate.radii {radii}")
    d_max = cfg["attack"]["d_max"]
    if metric in ("attacked_ade_mean", "attacked_ade_max", "auroc") and g.get("d_max") not in d_max:
        raise _fail(f"{where}.d_max", f"{g.get('d_max')!r}; expected one of attack.d_max {d_max}")
    if attacked and g.get("attack") not in ("transfer", "adaptive"):
        raise _fail(f"{where}.attack", f"{g.get('attack')!r}; expected 'transfer' or 'adaptive'")
    g.setdefault("name", f"{metric} ({setting})")


def validate(cfg: dict[str, Any]) -> dict[str, Any]:
    """Check a (merged) audit config against :data:`SCHEMA` and across keys; returns the resolved
    config (every key present, gate entries named)."""
    out = config.validate(SCHEMA, cfg)
    settings = {setting_name(n, s) for n in out["smoothing"]["noises"] for s in out["smoothing"]["sigmas"]}
    for i, g in enumerate(out["gate"]):
        _check_gate_entry(g, f"gate[{i}]", out, settings)
    return out


def load_audit_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The defaults merged with a TOML file (or built-in name) and then with ``overrides`` (nested or
    dotted keys); validated. Raises ConfigError (a ValueError) naming the key."""
    raw = config.merge(SCHEMA, config.defaults(SCHEMA),
                       {} if path is None else config.read_toml(path, "audit"))
    if overrides:
        raw = config.merge(SCHEMA, raw, config.nest(overrides))
    return validate(raw)


def to_toml(cfg: dict[str, Any]) -> str:
    """Serialise a resolved config (tables and the ``[[gate]]`` array); reads back equal."""
    return config.dump_toml(cfg)
