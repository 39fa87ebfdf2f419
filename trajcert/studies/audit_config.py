"""Audit configuration: the built-in default (``trajcert/configs/audit/default.toml``) plus user overrides.

A user config (TOML) is merged key by key onto the default; ``[[gate]]`` entries replace the
default gate as a whole. Unknown sections or keys, wrong types and out-of-range values are a
``ValueError`` naming the key and what was expected.
"""

from __future__ import annotations

import copy
import sys
from importlib import resources
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["GATE_METRICS", "default_audit_config", "load_audit_config", "setting_name", "to_toml"]

GATE_METRICS = (
    "certified_ade_median",
    "abstention_rate",
    "attacked_ade_mean",
    "attacked_ade_max",
    "inside_rate",
    "auroc",
)


def setting_name(noise: str, sigma: float) -> str:
    """``"pos-0.25"``: the name of a smoothing setting."""
    return f"{noise}-{float(sigma):g}"


def default_audit_config() -> dict[str, Any]:
    text = resources.files("trajcert").joinpath("configs/audit/default.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)


def _merge(base: dict[str, Any], user: dict[str, Any], where: str = "") -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in user.items():
        path = f"{where}{key}"
        if key == "gate":
            out[key] = copy.deepcopy(value)
            continue
        if key not in base:
            raise ValueError(f"audit config: unknown key {path!r}; expected one of {sorted(base)}")
        if isinstance(base[key], dict):
            if not isinstance(value, dict):
                raise ValueError(f"audit config: {path!r} must be a table, got {type(value).__name__}")
            out[key] = _merge(base[key], value, f"{path}.")
        else:
            out[key] = value
    return out


def _expect(cfg: dict[str, Any], path: str, kind: type | tuple, check: Any = None, what: str = "") -> None:
    node: Any = cfg
    for part in path.split("."):
        node = node[part]
    ok = isinstance(node, kind) and not (isinstance(node, bool) and kind in (int, float, (int, float)))
    if ok and check is not None:
        ok = bool(check(node))
    if not ok:
        raise ValueError(f"audit config: {path!r} = {node!r}; expected {what or kind}")


def validate(cfg: dict[str, Any]) -> dict[str, Any]:
    """Check types and ranges; returns ``cfg``."""
    num = (int, float)
    _expect(cfg, "seed", int, lambda v: v >= 0, "an integer >= 0")
    _expect(cfg, "data.name", str, lambda v: v in ("synthetic", "lgap") or v.startswith("eth:"),
            "'synthetic', 'lgap' or 'eth:<scene>'")
    _expect(cfg, "data.n_synthetic", int, lambda v: v >= 32, "an integer >= 32")
    _expect(cfg, "data.split", str, lambda v: v in ("group", "none"), "'group' or 'none'")
    _expect(cfg, "data.max_scenes", int, lambda v: v >= 1, "an integer >= 1")
    _expect(cfg, "model.name", str, lambda v: v in ("cv", "cvae", "multimodal"), "'cv', 'cvae' or 'multimodal'")
    _expect(cfg, "model.epochs", int, lambda v: v >= 0, "an integer >= 0")
    _expect(cfg, "model.batch_size", int, lambda v: v >= 1, "an integer >= 1")
    _expect(cfg, "model.lr", num, lambda v: v > 0, "a number > 0")
    _expect(cfg, "model.cache_dir", str, None, "a path")
    _expect(cfg, "smoothing.noises", list, lambda v: len(v) > 0 and all(x in ("pos", "ctrl") for x in v),
            "a non-empty list of 'pos' / 'ctrl'")
    _expect(cfg, "smoothing.sigmas", list,
            lambda v: len(v) > 0 and all(isinstance(x, num) and x > 0 for x in v), "a non-empty list of sigmas > 0")
    _expect(cfg, "smoothing.n_eval", int, lambda v: v >= 1, "an integer >= 1")
    _expect(cfg, "smoothing.k", int, lambda v: v >= 1, "an integer >= 1")
    _expect(cfg, "attack.d_max", list,
            lambda v: len(v) > 0 and all(isinstance(x, num) and x > 0 for x in v), "a non-empty list of d_max > 0")
    _expect(cfg, "attack.iterations", int, lambda v: v >= 0, "an integer >= 0")
    _expect(cfg, "attack.k", int, lambda v: v >= 1, "an integer >= 1")
    _expect(cfg, "attack.eot_draws", int, lambda v: v >= 1, "an integer >= 1")
    _expect(cfg, "attack.adaptive_step_scale", (int, float), lambda v: v > 0, "a number > 0")
    _expect(cfg, "attack.pgd_radius", num, lambda v: v >= 0, "a whitened radius >= 0")
    _expect(cfg, "attack.pgd_steps", int, lambda v: v >= 0, "an integer >= 0")
    _expect(cfg, "certificate.method", str, lambda v: v in ("percentile", "bounded-mean", "alpha-trim"),
            "'percentile', 'bounded-mean' or 'alpha-trim'")
    _expect(cfg, "certificate.n", int, lambda v: v >= 1, "an integer >= 1")
    _expect(cfg, "certificate.n_check", int, lambda v: v >= 1, "an integer >= 1")
    _expect(cfg, "certificate.alpha", num, lambda v: 0 < v < 1, "a probability in (0, 1)")
    _expect(cfg, "certificate.band", str, lambda v: v in ("binomial", "dkw"), "'binomial' or 'dkw'")
    _expect(cfg, "certificate.radii", list,
            lambda v: len(v) > 0 and all(isinstance(x, num) and x >= 0 for x in v) and list(v) == sorted(set(v)),
            "an increasing list of whitened radii >= 0")
    _expect(cfg, "certificate.k", int, lambda v: v >= 1, "an integer >= 1")
    _expect(cfg, "report.worst_scenes", int, lambda v: v >= 0, "an integer >= 0")
    _expect(cfg, "report.chunk_scenes", int, lambda v: v >= 1, "an integer >= 1")
    gates = cfg.get("gate", [])
    if not isinstance(gates, list):
        raise ValueError("audit config: 'gate' must be an array of tables ([[gate]])")
    allowed = {"name", "metric", "setting", "radius", "d_max", "attack", "max", "min"}
    settings = {setting_name(n, s) for n in cfg["smoothing"]["noises"] for s in cfg["smoothing"]["sigmas"]}
    for i, g in enumerate(gates):
        where = f"gate[{i}]"
        if not isinstance(g, dict):
            raise ValueError(f"audit config: {where} must be a table")
        extra = set(g) - allowed
        if extra:
            raise ValueError(f"audit config: {where}: unknown key(s) {sorted(extra)}; expected {sorted(allowed)}")
        if g.get("metric") not in GATE_METRICS:
            raise ValueError(f"audit config: {where}.metric = {g.get('metric')!r}; expected one of {GATE_METRICS}")
        if ("max" in g) == ("min" in g):
            raise ValueError(f"audit config: {where}: give exactly one of 'max' or 'min'")
        bound = g.get("max", g.get("min"))
        if not isinstance(bound, num) or isinstance(bound, bool):
            raise ValueError(f"audit config: {where}: threshold must be a number, got {bound!r}")
        setting = g.get("setting")
        if setting is None or (setting not in settings and not (setting == "base" and g["metric"].startswith("attacked"))):
            raise ValueError(f"audit config: {where}.setting = {setting!r}; expected one of {sorted(settings)}"
                             + (" or 'base'" if g["metric"].startswith("attacked") else ""))
        if g["metric"] in ("certified_ade_median", "abstention_rate"):
            if g.get("radius") not in cfg["certificate"]["radii"]:
                raise ValueError(f"audit config: {where}.radius = {g.get('radius')!r}; expected one of "
                                 f"certificate.radii {cfg['certificate']['radii']}")
        if g["metric"] in ("attacked_ade_mean", "attacked_ade_max", "auroc"):
            if g.get("d_max") not in cfg["attack"]["d_max"]:
                raise ValueError(f"audit config: {where}.d_max = {g.get('d_max')!r}; expected one of "
                                 f"attack.d_max {cfg['attack']['d_max']}")
        if g["metric"].startswith("attacked") and g.get("attack") not in ("transfer", "adaptive"):
            raise ValueError(f"audit config: {where}.attack = {g.get('attack')!r}; expected 'transfer' or 'adaptive'")
        if g["metric"] == "inside_rate" and g.get("attack", "all") not in ("pgd", "transfer", "adaptive", "all"):
            raise ValueError(f"audit config: {where}.attack = {g.get('attack')!r}; expected pgd | transfer | "
                             "adaptive | all")
        g.setdefault("name", f"{g['metric']} ({setting})")
    return cfg


def load_audit_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The default audit config merged with a TOML file and then with ``overrides``; validated."""
    cfg = default_audit_config()
    if path is not None:
        p = Path(path)
        if not p.exists():
            raise ValueError(f"audit config: file {p} does not exist")
        try:
            user = tomllib.loads(p.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"audit config: {p} is not valid TOML: {err}") from None
        cfg = _merge(cfg, user)
    if overrides:
        cfg = _merge(cfg, overrides)
    return validate(cfg)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ValueError(f"to_toml: unsupported value {v!r}")


def to_toml(cfg: dict[str, Any]) -> str:
    """Serialise a resolved config (scalars, lists, one level of tables, [[gate]])."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in cfg.items() if not isinstance(v, (dict, list))
             or (isinstance(v, list) and k != "gate")]
    for k, v in cfg.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    for g in cfg.get("gate", []):
        lines += ["", "[[gate]]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in g.items()]
    return "\n".join(lines) + "\n"
