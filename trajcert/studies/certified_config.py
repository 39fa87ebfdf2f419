"""The certified study's config: its schema (:data:`SCHEMA`), the certificate methods it compares
(:data:`METHODS`) and reading a config (:func:`load_study_config`). The study: :mod:`trajcert.studies.certified`."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from trajcert import config
from trajcert.config import Draws, Float, Int, List, Str, Table
from trajcert.studies.inputs import data_name_ok

__all__ = ["LABELS", "METHODS", "SCHEMA", "fingerprint_settings", "load_study_config"]

METHODS = ("percentile", "bounded-mean", "alpha-trim")
LABELS = {"percentile": "percentile (median)", "bounded-mean": "bounded mean", "alpha-trim": "alpha-trimming"}


def _positive(default: float) -> Float:
    return Float(default, lo=0.0, lo_open=True)


def _probability(default: float) -> Float:
    return Float(default, lo=0.0, hi=1.0, lo_open=True, hi_open=True)


def _radii(default: list[float], lo_open: bool = False) -> List:
    return List(default, item=Float(lo=0.0, lo_open=lo_open), increasing=True)


#: The certified study's config schema (:mod:`trajcert.config`); defaults: the L-GAP study.
SCHEMA = Table(
    fields={
        "study": Str("certified", choices=("certified",)),
        "name": Str("lgap-certified"),
        "seed": Int(0, lo=0),
        "model": Table(fields={"checkpoint": Str("runs/lgap-cvae", what="a checkpoint folder")}),
        "data": Table(
            fields={
                "name": Str(
                    "lgap",
                    test=data_name_ok,
                    what="'synthetic', 'lgap', 'eth:<scene>' or an existing file or folder (the checkpoint's data)",
                ),
                "n_synthetic": Int(1024, lo=32),
                "scenes_per_subject": Int(15, lo=0),
            }
        ),
        "noise": Table(fields={"kind": Str("pos", choices=("pos", "ctrl")), "sigma": _positive(0.25)}),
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
                "alpha": _probability(0.05),
                "radii": _radii([0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 2.5]),
                "k": Int(1, lo=1),
                "band": Str("binomial", choices=("binomial", "dkw")),
            }
        ),
        "bounded_mean": Table(
            fields={
                "v_max": Float(0.0, lo=0.0),
                "speed_quantile": Float(1.0, lo=0.0, hi=1.0, lo_open=True),
                "confidence": Str(
                    "hoeffding",
                    choices=("hoeffding", "bernstein", "betting"),
                    doc='betting (a confidence sequence) needs certificate.n = "auto"',
                ),
            }
        ),
        "alpha_trim": Table(
            fields={
                "trim": Float(0.1, lo=0.0, hi=0.5, hi_open=True),
                "P": _probability(0.9),
                "n_deploy": Int(100, lo=1),
                "n0": Int(200, lo=1),
                "eps_quantile": Float(0.995, lo=0.0, hi=1.0, lo_open=True),
                "calibration_scenes": Int(32, lo=1),
                "calibration_draws": Int(400, lo=2),
            }
        ),
        "check": Table(fields={"n_reestimate": Int(6000, lo=1)}),
        "attack": Table(
            fields={
                "d_max": _radii([0.25, 0.5, 1.0], lo_open=True),
                "region": Str("polyline", choices=("polyline", "displacement")),
                "transfer_iterations": Int(100, lo=1),
                "transfer_k": Int(20, lo=1),
                "adaptive_iterations": Int(100, lo=1),
                "adaptive_k": Int(20, lo=1),
                "eot_draws": Int(8, lo=1),
                "smoothed_n": Int(20, lo=1),
                "pgd_radii": _radii([0.5, 1.0, 2.0], lo_open=True),
                "pgd_steps": Int(40, lo=1),
            }
        ),
        "report": Table(fields={"figure": Str("lgap_certified_ade.png", what="a .png path")}),
        # realistic threat sets (docs/threat.md): every observed point moved by at most d_max metres, the
        # first `fixed` unmoved; empty: none (trajcert study --threat 0.25,0.5)
        "threat": Table(
            fields={
                "d_max": List([], item=Float(lo=0.0, lo_open=True), increasing=True, min_len=0),
                "fixed": Int(2, lo=0),
            }
        ),
    }
)


def load_study_config(
    source: str | Path | Mapping[str, Any], overrides: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """A study config: a built-in name (``trajcert/configs/study/``), a ``.toml`` path or a dict,
    merged key by key onto the defaults, then ``overrides`` (dotted keys); ConfigError naming the key."""
    return config.load(SCHEMA, source, command="study", overrides=overrides)


def fingerprint_settings(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The settings that change a result: all but the run's name, the checkpoint's path (its hash is
    in the fingerprint instead) and where the figure goes."""
    out = {k: v for k, v in cfg.items() if k not in ("name", "report")}
    out["model"] = {k: v for k, v in cfg["model"].items() if k != "checkpoint"}
    if not cfg.get("threat", {}).get("d_max"):
        out.pop("threat", None)  # without threat sets the fingerprint is that of before they existed
    return out
