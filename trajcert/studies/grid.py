"""The seed study's experiment grid as one reproducible, resumable run (issue 4, item 5).

Grid: smoothing {none, pos, ctrl} x sigma x applied {eval, train & eval} x denoiser x d_max, for
each base model (CVAE, MultiModal), under two attack protocols:

* ``transfer`` (the study's protocol): the control-action attack
  (:class:`attacks.ControlActionAttack`) is computed on the *unsmoothed* base model (trained
  without noise) and the perturbed pasts are fed to every smoothed model;
* ``adaptive``: the attack is computed on each smoothed model itself,
  ``ControlActionAttack(SmoothedPredictor(model, noise, n=...), d_max, eot_draws=...)``, with
  its step sizes ``lr_a`` and ``lr_kappa`` (``attack.options`` or the attack's defaults)
  multiplied by ``adaptive.step_scale`` (default 1: the study's steps, which barely move a
  smoothed model).

The ``grid.denoiser`` axis (default ``["none"]``) lists denoiser specs (``smoothing.denoiser_from_spec``:
``projection:1``, ``kalman:cv``, ``savgol:7:2``, a learned denoiser's folder) applied inside every smoothed
setting, ``SmoothedPredictor(model, noise, n, denoiser=...)`` (denoised smoothing, DESIGN 4.1; a
"train & eval" row trains through the same noise and denoiser), so denoised and non-denoised rows sit
side by side in the tables and share their evaluation draws (common random numbers). Without a
denoiser the rows, keys, files and the run's fingerprint are those of before the axis existed.

Own data and models: ``data.name`` may be a file or folder (:func:`trajectories.datasets.load_path`,
with ``data.loading``: ``format``, ``dt``, ``past``, ``future``, ``columns``, ...), split by group;
``models.names`` may hold, besides registered predictor names (trained here), a checkpoint folder or
``MODULE:FACTORY`` (imports and runs that module: an explicit opt-in), used as the base model as it
is (no training, so no "train & eval" rows). A model whose horizon differs from the data's future
length is refused.

``d_max = 0`` is the clean input (no attack is run). Each cell reports, on the (attacked) test
scenes, the ADE of the evaluated predictor (mean over the K = ``eval.k`` samples and the observed
future steps, then over scenes — the seed paper's metric), minADE_6 (best of the first 6 samples)
and FDE (mean over samples), plus the attack's own achieved ADE on the model it attacked, the
per-step displacement of the perturbation and the number of infeasible perturbations.

Protocol per base model: the base model is trained once ("eval" rows and the transfer attacks
use it), and one noisy-trained model per (smoothing, sigma) for the "train & eval" rows
(one fresh noise draw per batch). Everything expensive is cached under ``OUT``:

* ``OUT/models/<model>-<tag>/``: checkpoints (``save_checkpoint``/``load_checkpoint``);
* ``OUT/attacks/<model>/<attacked>/d<d_max>/<start>.npz``: perturbed target pasts per chunk of
  scenes (``allow_pickle=False``);
* ``OUT/results.jsonl``: one sealed JSON line per cell (:class:`trajcert.store.JsonlRun`),
  appended and fsynced as computed; a resumed run skips cells already there;
* ``OUT/results.csv`` and ``OUT/table_{transfer,adaptive}.{md,tex}``: the rows and the two
  tables, rewritten atomically after every cell;
* ``OUT/config.toml``: the exact resolved config (a resumed run must match it);
* ``OUT/log.txt``: one timestamped line per stage (training, attacks, cells);
* ``OUT/manifest.jsonl``: the run's fingerprint (the config and the data's hash) and every file
  the run wrote (:class:`trajcert.store.RunDir`); ``--resume`` continues only the same run, and
  ``--force`` deletes only the listed files.

Every random stream is a ``torch.Generator`` seeded with ``trajcert.seeds.derive_seed(config seed, cell identity)``
(not from the order of computation), so an interrupted and resumed run gives the same numbers as
an uninterrupted one. Evaluation uses common random numbers: all cells of one table row (one
model and setting; every d_max, both protocols) share one evaluation seed, so for each scene the
same smoothing noise and base-model samples are drawn on the clean and on the attacked past.
"""

from __future__ import annotations

import csv
import inspect
import io
import math
import os
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from trajcert import config
from trajcert.config import Bool, ConfigError, Float, FreeTable, Int, List, OneOf, Str, Table
from trajcert.seeds import derive_seed, generator
from trajcert.store import RunDir, encode, scenes_hash
from trajcert.studies.inputs import LOADING_KEYS as _LOADING_KEYS
from trajcert.studies.inputs import data_name_ok

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "RESULT_FIELDS",
    "CellResult",
    "SCHEMA",
    "Cell",
    "Experiment",
    "ExperimentError",
    "Setting",
    "cells",
    "dump_toml",
    "load_config",
    "read_results",
    "results_csv",
    "render_table",
    "resolve_config",
    "run_experiment",
    "settings",
]


class ExperimentError(ConfigError):
    """A bad config, a config that does not match the one in OUT, or an unusable OUT folder."""


# ---------------------------------------------------------------------------- config schema
SMOOTHINGS = ("none", "pos", "ctrl")
APPLIED = ("eval", "train_eval")
PROTOCOLS = ("transfer", "adaptive")
AGGREGATES = ("index_mean", "pool", "mean", "median", "trimmed")


#: keys of ``data.loading`` (the options of :func:`trajectories.datasets.load_path`)
LOADING_KEYS = _LOADING_KEYS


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
    unknown = sorted(set(out["data"]["loading"]) - set(LOADING_KEYS))
    if unknown:
        raise ExperimentError(
            f"unknown config key 'data.loading.{unknown[0]}'; expected one of {list(LOADING_KEYS)}"
        )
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


# ---------------------------------------------------------------------------- the grid
@dataclass(frozen=True)
class Setting:
    """One table row: a smoothing (``none``/``pos``/``ctrl``), its sigma and where it is applied."""

    smoothing: str
    sigma: float | None = None
    applied: str | None = None
    #: denoiser spec inside the smoothing (``"none"``: plain smoothing)
    denoiser: str = "none"

    @property
    def noise_tag(self) -> str:
        """The tag without the denoiser: ``none``, ``pos-0.5-eval``, ... (shared evaluation draws)."""
        if self.smoothing == "none":
            return "none"
        return f"{self.smoothing}-{self.sigma:g}-{self.applied}"

    @property
    def denoised(self) -> bool:
        return self.smoothing != "none" and self.denoiser != "none"

    @property
    def tag(self) -> str:
        """Short identifier used in cache paths: ``none``, ``pos-0.5-eval``, ``pos-0.5-eval+projection1``."""
        from trajcert.studies.inputs import denoiser_tag

        return f"{self.noise_tag}+{denoiser_tag(self.denoiser)}" if self.denoised else self.noise_tag

    @property
    def train_tag(self) -> str:
        """Which trained model the row uses: ``base`` or ``<smoothing>-<sigma>`` (noisy-trained), with
        ``+<denoiser>`` when trained through a denoiser."""
        if self.smoothing == "none" or self.applied == "eval":
            return "base"
        from trajcert.studies.inputs import denoiser_tag

        tag = f"{self.smoothing}-{self.sigma:g}"
        return f"{tag}+{denoiser_tag(self.denoiser)}" if self.denoised else tag

    def labels(self) -> tuple[str, str, str]:
        """(smoothing, sigma, applied) as printed in the tables."""
        if self.smoothing == "none":
            return ("none", "–", "–")
        name = {"pos": "position", "ctrl": "control"}[self.smoothing]
        return (name, f"{self.sigma:g}", {"eval": "eval", "train_eval": "train & eval"}[self.applied])


@dataclass(frozen=True)
class Cell:
    """One result: a protocol, a base model, a row setting and an attack budget d_max (m)."""

    protocol: str
    model: str
    setting: Setting
    d_max: float

    @property
    def key(self) -> tuple[str, str, str, str, str, str]:
        s = self.setting
        key = (
            self.protocol,
            self.model,
            s.smoothing,
            _fmt_opt(s.sigma),
            s.applied or "",
            repr(float(self.d_max)),
        )
        return (*key, s.denoiser) if s.denoised else key  # type: ignore[return-value]

    @property
    def attacked_tag(self) -> str:
        """The predictor the attack is computed on: ``base`` (transfer, or no smoothing) or the row's."""
        if self.protocol == "transfer" or self.setting.smoothing == "none":
            return "base"
        return self.setting.tag


def _fmt_opt(x: float | None) -> str:
    return "" if x is None else repr(float(x))


def settings(config: dict) -> list[Setting]:
    """The table rows in the study's order: none, then pos/ctrl x sigma x applied x denoiser."""
    grid = config["grid"]
    rows: list[Setting] = []
    for smoothing in grid["smoothing"]:
        if smoothing == "none":
            rows.append(Setting("none"))
            continue
        for sigma in grid["sigma"]:
            for applied in grid["applied"]:
                for denoiser in grid.get("denoiser", ["none"]):
                    rows.append(Setting(smoothing, float(sigma), applied, denoiser))
    return rows


def cells(config: dict) -> list[Cell]:
    """Every cell, in computation order: model, protocol, row, d_max."""
    return [
        Cell(protocol, model, setting, float(d))
        for model in config["models"]["names"]
        for protocol in config["grid"]["protocols"]
        for setting in settings(config)
        for d in config["grid"]["d_max"]
    ]


# ---------------------------------------------------------------------------- results file
@dataclass(frozen=True)
class CellResult:
    """One cell's result (one record of ``results.jsonl``, one row of ``results.csv``).

    The cell (protocol, model, smoothing, sigma (None without smoothing), applied ("" without),
    d_max in m); the means over the evaluated scenes of the ADE, minADE_6 and FDE (m); the attack's
    own achieved ADE on the model it attacked (None at d_max = 0), the per-step displacement of the
    perturbation (mean and max over scenes, m) and the counts of scenes whose perturbation was
    repaired (``n_violated``), reset (``n_reset``) or is infeasible (``n_infeasible``); the number of
    scenes, the K samples per scene and the cell's wall time (s).
    """

    protocol: str
    model: str
    smoothing: str
    sigma: float | None
    applied: str
    d_max: float
    ade: float
    min_ade_6: float
    fde: float
    attack_ade: float | None
    max_displacement_mean: float
    max_displacement_max: float
    n_violated: int
    n_reset: int
    n_infeasible: int
    n_scenes: int
    eval_k: int
    seconds: float
    denoiser: str = "none"

    def as_row(self) -> dict[str, Any]:
        """The record as a dict with the keys :data:`RESULT_FIELDS` (in that order), and ``denoiser``
        last for a denoised row (absent otherwise: the rows of runs without a denoiser are unchanged)."""
        row = asdict(self)
        if row["denoiser"] == "none":
            del row["denoiser"]
        return row

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> CellResult:
        """A row read back from ``results.jsonl`` or :func:`read_results` (extra keys refused)."""
        return cls(**row)


#: the fields of a result row, in file order (:class:`CellResult`); a run with a denoiser axis adds
#: the column ``denoiser`` (:data:`DENOISED_FIELDS`)
RESULT_FIELDS = [f.name for f in fields(CellResult) if f.name != "denoiser"]
DENOISED_FIELDS = [*RESULT_FIELDS, "denoiser"]
_FLOAT_FIELDS = {
    "sigma",
    "d_max",
    "ade",
    "min_ade_6",
    "fde",
    "attack_ade",
    "max_displacement_mean",
    "max_displacement_max",
    "seconds",
}
_INT_FIELDS = {"n_violated", "n_reset", "n_infeasible", "n_scenes", "eval_k"}


def _row_key(row: dict) -> tuple[str, ...]:
    sigma = "" if row["sigma"] in ("", None) else repr(float(row["sigma"]))
    key = (
        row["protocol"],
        row["model"],
        row["smoothing"],
        sigma,
        row["applied"] or "",
        repr(float(row["d_max"])),
    )
    denoiser = row.get("denoiser") or "none"
    return (*key, denoiser) if denoiser != "none" and row["smoothing"] != "none" else key


def read_results(path: str | os.PathLike) -> list[dict]:
    """Rows of ``results.csv`` with numbers parsed (``sigma`` None for no smoothing); [] when absent.

    The file is written atomically from ``results.jsonl`` after every cell, so it is always
    complete: a malformed line is an :class:`ExperimentError` naming the file and the line.
    """
    path = Path(path)
    if not path.exists():
        return []
    lines = path.read_text().splitlines(keepends=True)
    names = {",".join(RESULT_FIELDS): RESULT_FIELDS, ",".join(DENOISED_FIELDS): DENOISED_FIELDS}
    if not lines or lines[0].strip() not in names:
        raise ExperimentError(
            f"{path}: unexpected header; expected {','.join(RESULT_FIELDS)} (and ',denoiser')"
        )
    header = names[lines[0].strip()]
    rows = []
    for number, line in enumerate(lines[1:], start=2):
        values = next(csv.reader([line]), [])
        if not line.endswith("\n") or len(values) != len(header):
            raise ExperimentError(
                f"{path}, line {number}: expected {len(header)} fields and a newline; "
                "the file was changed (rerun the experiment with --resume to rewrite it)"
            )
        row: dict[str, Any] = dict(zip(header, values))
        if row.get("denoiser") == "none":
            del row["denoiser"]
        try:
            for k in _FLOAT_FIELDS:
                row[k] = None if row[k] == "" else float(row[k])
            for k in _INT_FIELDS:
                row[k] = int(row[k])
        except ValueError as err:
            raise ExperimentError(f"{path}, line {number}: {err}") from None
        rows.append(row)
    return rows


def results_csv(rows: list[dict]) -> str:
    """The text of ``results.csv``: the header and one line per row (the column ``denoiser`` only
    when a row has one)."""
    header = DENOISED_FIELDS if any(r.get("denoiser", "none") != "none" for r in rows) else RESULT_FIELDS
    return ",".join(header) + "\n" + "".join(_format_csv_row(r, header) for r in rows)


def _format_csv_row(row: dict, header: list[str]) -> str:
    buf = io.StringIO()
    values = []
    for k in header:
        v = row.get(k, "none") if k == "denoiser" else row[k]
        values.append("" if v is None else (repr(float(v)) if k in _FLOAT_FIELDS else str(v)))
    csv.writer(buf, lineterminator="\n").writerow(values)
    return buf.getvalue()


# ---------------------------------------------------------------------------- tables
def _model_label(name: str) -> str:
    from trajectories.predictors import REGISTRY

    cls = REGISTRY.get(name)
    return cls.__name__ if cls is not None else name


def render_table(
    rows: list[dict], config: dict, protocol: str, fmt: str = "md", n_scenes: int | None = None
) -> str:
    """The study-shaped table of ``protocol`` from result rows, as Markdown (``md``) or LaTeX (``tex``).

    Rows: smoothing / sigma / applied; columns: d_max per model; entries: ADE in metres (mean
    over samples); the lowest value of each column in bold (ties: all of them). Missing cells: "–".
    """
    if fmt not in ("md", "tex"):
        raise ValueError(f"render_table: fmt must be 'md' or 'tex', got {fmt!r}")
    models = config["models"]["names"]
    d_maxes = [float(d) for d in config["grid"]["d_max"]]
    rows_by_key = {_row_key(r): r for r in rows if r["protocol"] == protocol}
    table_rows = settings(config)
    values: dict[tuple[int, int], float] = {}
    columns = [(m, d) for m in models for d in d_maxes]
    for i, s in enumerate(table_rows):
        for j, (m, d) in enumerate(columns):
            r = rows_by_key.get(Cell(protocol, m, s, d).key)
            if r is not None and r["ade"] is not None and math.isfinite(r["ade"]):
                values[i, j] = r["ade"]
    best = {}
    for j in range(len(columns)):
        col = [values[i, j] for i in range(len(table_rows)) if (i, j) in values]
        if col:
            best[j] = min(col)

    def cell(i: int, j: int) -> str:
        if (i, j) not in values:
            return "–" if fmt == "md" else "--"
        text = f"{values[i, j]:.3f}"
        if values[i, j] == best[j]:
            return f"**{text}**" if fmt == "md" else f"\\textbf{{{text}}}"
        return text

    k = config["eval"]["k"]
    what = (
        "attacks computed on the unsmoothed base model and transferred to every model (the study's protocol)"
        if protocol == "transfer"
        else "attacks computed on each evaluated (smoothed) model itself: adaptive, EOT"
    )
    data = config["data"]
    split = "held-out groups (subjects)" if data["split"] == "group" else "the training data (no split)"
    scenes = f"{n_scenes} scenes" if n_scenes is not None else "scenes"
    caption = (
        f"{config['name']}: ADE in m (mean over K={k} samples and future steps, then over {scenes} "
        f"of {data['name']} {split}) under the control-action attack with budget d_max (m); "
        f"{what}. d_max = 0 is the clean ADE. Smoothing with n={config['smoothing']['n']} draws "
        f"({config['smoothing']['aggregate']}). Bold: lowest per column."
    )
    denoised = any(s.denoised for s in table_rows)  # a denoiser column only where the grid has one

    def labels(s: Setting) -> list[str]:
        return [*s.labels(), (s.denoiser if s.denoised else "–")] if denoised else list(s.labels())

    n_labels = 4 if denoised else 3
    if fmt == "md":
        head = (
            ["smoothing", "σ (m)", "applied"]
            + (["denoiser"] if denoised else [])
            + [f"{_model_label(m)} d={d:g}" for m, d in columns]
        )
        lines = [
            f"_{caption}_",
            "",
            "| " + " | ".join(head) + " |",
            "|" + "|".join([":--"] * n_labels + ["--:"] * len(columns)) + "|",
        ]
        for i, s in enumerate(table_rows):
            lines.append("| " + " | ".join(labels(s) + [cell(i, j) for j in range(len(columns))]) + " |")
        return "\n".join(lines) + "\n"
    spec = "l" * n_labels + "|" + "|".join("r" * len(d_maxes) for _ in models)
    lines = [
        "% generated by trajcert experiment (needs \\usepackage{booktabs})",
        "\\begin{table}[t]",
        "\\centering",
        f"\\caption{{{_tex_escape(caption)}}}",
        f"\\label{{tab:{protocol}}}",
        f"\\begin{{tabular}}{{{spec}}}",
        "\\toprule",
        " & " * n_labels
        + " & ".join(f"\\multicolumn{{{len(d_maxes)}}}{{c}}{{{_model_label(m)}}}" for m in models)
        + " \\\\",
        "smoothing & $\\sigma$ (m) & applied & "
        + ("denoiser & " if denoised else "")
        + " & ".join(f"{d:g}" for _, d in columns)
        + " \\\\",
        "\\midrule",
    ]
    for i, s in enumerate(table_rows):
        texts = [_tex_escape(x.replace("–", "--")) for x in labels(s)]
        lines.append(" & ".join(texts + [cell(i, j) for j in range(len(columns))]) + " \\\\")
    lines += ["\\bottomrule", "\\end{tabular}", "\\end{table}"]
    return "\n".join(lines) + "\n"


def _tex_escape(s: str) -> str:
    for a, b in (("&", "\\&"), ("%", "\\%"), ("_", "\\_"), ("#", "\\#"), ("σ", "$\\sigma$")):
        s = s.replace(a, b)
    return s


# ---------------------------------------------------------------------------- the runner
#: files an experiment writes at the top of OUT; a folder holding any of them without a manifest is
#: refused unless --force
EXPERIMENT_OUTPUTS = (
    "results.jsonl",
    "results.csv",
    "config.toml",
    "log.txt",
    "table_transfer.md",
    "table_adaptive.md",
    "table_transfer.tex",
    "table_adaptive.tex",
)


class Experiment:
    """The grid runner. ``Experiment(config, out).run()`` computes every missing cell.

    ``config``: a resolved config (:func:`load_config`). ``out``: the output folder (created), a
    :class:`trajcert.store.RunDir` whose fingerprint is the config and the data's hash.
    ``resume`` (default): continue the run in ``out`` when it has the same fingerprint
    (:class:`trajcert.store.RunMismatchError` naming the keys otherwise; an empty ``out`` starts
    fresh); ``resume=False``: refuse a folder holding a run unless ``force``, which deletes the
    files that run wrote (and nothing else). ``progress``: tqdm bars per stage. The folder is
    locked until :meth:`close` (``with Experiment(...) as ex``).
    """

    def __init__(
        self,
        config: dict,
        out: str | os.PathLike,
        *,
        resume: bool = True,
        force: bool = False,
        progress: bool = True,
    ) -> None:
        self.config = resolve_config(config)
        self.out = Path(out)
        self.progress = progress
        self.device = torch.device(self.config["device"])
        self.stats = {
            "trained": 0,
            "models_loaded": 0,
            "attack_chunks_computed": 0,
            "attack_chunks_loaded": 0,
            "cells_computed": 0,
            "cells_skipped": 0,
        }
        self._models: dict[tuple[str, str], Any] = {}
        self._attacks: dict[tuple[str, str, float], dict[str, np.ndarray]] = {}
        self._data: tuple[Any, Any] | None = None
        self._a_max: float | None = None
        self._prepare(resume, force)

    # ------------------------------------------------------------------ output folder
    def _prepare(self, resume: bool, force: bool) -> None:
        cfg_path = self.out / "config.toml"
        if resume and not force and cfg_path.is_file():  # the clearest message: the config's own keys
            try:
                previous = resolve_config(tomllib.loads(cfg_path.read_text()))
            except (tomllib.TOMLDecodeError, ExperimentError) as exc:
                raise ExperimentError(
                    f"{cfg_path} is not a valid experiment config ({exc}); "
                    "use --force to replace the run, or another --out"
                ) from None
            diff = config.diff(previous, self.config)
            if diff:
                raise ExperimentError(
                    f"{self.out} holds a run with a different config (first differences: "
                    f"{'; '.join(diff[:5])}); use --force to replace it, or another --out"
                )
        train, test, self._all = _load_data(self.config)
        self._data = (train, test)
        fp: dict[str, Any] = {
            "command": "experiment",
            "config": fingerprint_config(self.config),
            "data": {"train_sha256": scenes_hash(train), "test_sha256": scenes_hash(test)},
        }
        pretrained = {
            name: self.model(name, "base")
            for name in self.config["models"]["names"]
            if name not in _registry()
        }
        if pretrained:  # checkpoint folders and users' factories: identified by their files and parameters
            from trajcert.studies.inputs import model_identity

            fp["models"] = {name: model_identity(name, m) for name, m in pretrained.items()}
        self.run_dir = RunDir(
            self.out, fp, kind="experiment", resume=resume, force=force, outputs=EXPERIMENT_OUTPUTS
        )
        try:
            self.run_dir.write_text("config.toml", dump_toml(fingerprint_config(self.config)))
            self.results = self.run_dir.jsonl("results.jsonl", kind="experiment-results")
        except BaseException:
            self.run_dir.abort()
            raise
        self.results_path = self.out / "results.csv"
        self.rows = [dict(r) for r in self.results.records]
        self.log(
            f"data {self.config['data']['name']} split={self.config['data']['split']}: "
            f"{train.B} training scenes, {test.B} evaluation scenes"
        )

    def close(self) -> None:
        """Close the results file and release the folder's lock."""
        if getattr(self, "run_dir", None) is not None:
            self.results.close()
            self.run_dir.close()
            self.run_dir = None

    def __enter__(self) -> Experiment:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def log(self, message: str) -> None:
        self.run_dir.append_text("log.txt", f"{time.strftime('%Y-%m-%d %H:%M:%S')} {message}\n")

    def _bar(self, iterable: Iterable, **kwargs: Any) -> Iterable:
        from tqdm.auto import tqdm

        return tqdm(iterable, disable=not self.progress, leave=False, **kwargs)

    # ------------------------------------------------------------------ data
    @property
    def data(self) -> tuple[Any, Any]:
        """(train, test) Scenes: the test scenes are the (subset of) scenes every cell evaluates."""
        if self._data is None:  # loaded by _prepare (the data's hash is part of the fingerprint)
            train, test, self._all = _load_data(self.config)
            self._data = (train, test)
        return self._data

    @property
    def a_max(self) -> float:
        """The attack's acceleration limit (m/s^2) unless ``attack.options.a_max`` sets one: from the
        whole data set before splitting and subsetting (:func:`attacks.control_action.a_max_from_data`),
        so that it does not depend on the chunking or on the subset of evaluated scenes."""
        if self._a_max is None:
            from attacks.control_action import a_max_from_data

            _ = self.data  # loads self._all
            self._a_max = a_max_from_data(self._all)
            self.log(f"attack a_max from the data: {self._a_max:.4f} m/s^2")
        return self._a_max

    # ------------------------------------------------------------------ models
    def _noise(self, smoothing: str, sigma: float) -> Any:
        import smoothing as sm

        if smoothing == "pos":
            return sm.PositionNoise(sigma)
        if smoothing == "ctrl":
            return sm.ControlNoise(
                sigma,
                order=self.config["smoothing"]["ctrl_order"],
                noise_initial_state=self.config["smoothing"]["noise_initial_state"],
            )
        raise ValueError(f"no noise for smoothing {smoothing!r}")

    def _pretrained(self, name: str) -> Any:
        """A checkpoint folder or ``MODULE:FACTORY`` model as it is (horizon checked against the data)."""
        from trajcert.cli.model_args import load_model

        _, test = self.data
        try:
            model, _ = load_model(name, scenes=test)
        except ValueError as err:
            text = str(err)
            raise ExperimentError(
                text if text.startswith("--model") else f"models.names {name!r}: {text}"
            ) from None
        return model

    def model(self, name: str, train_tag: str) -> Any:
        """The trained base model ``name``: ``train_tag`` ``base`` or ``<pos|ctrl>-<sigma>`` (noisy),
        ``+<denoiser>`` when trained through a denoiser; a checkpoint or ``MODULE:FACTORY`` model is
        loaded as it is."""
        key = (name, train_tag)
        if key in self._models:
            return self._models[key]
        if name not in _registry():
            model = self._pretrained(name).to(self.device).eval()
            for p in model.parameters():
                p.requires_grad_(False)
            self._models[key] = model
            return model
        from trajectories import training

        directory = self.out / "models" / f"{name}-{train_tag}"
        if (directory / "DONE").exists():
            model, _ = training.load_checkpoint(directory)
            self.stats["models_loaded"] += 1
        else:
            tcfg = self.config["training"]
            noise = None
            train, _ = self.data
            if train_tag != "base":
                smoothing, sigma = train_tag.split("+", 1)[0].split("-", 1)
                noise = self._noise(smoothing, float(sigma))
                denoiser = self._denoiser_of_tag(train_tag, noise)
                if denoiser is not None:  # trained through the same noise and denoiser as it is evaluated
                    from smoothing import DenoisedNoise

                    noise = DenoisedNoise(noise, denoiser)
            seed = derive_seed(tcfg["seed"], "train", name)  # same init and batches for every noise
            model = training.build_model(name, seed=seed, scenes=train, **self.config["models"][name])
            start = time.perf_counter()
            epochs = tcfg["epochs_by_model"].get(name, tcfg["epochs"])
            history = training.train(
                model,
                train.to(self.device) if self.device.type != "cpu" else train,
                None,
                epochs=epochs,
                batch_size=tcfg["batch_size"],
                lr=tcfg["lr"],
                noise=noise,
                seed=seed,
                progress=self.progress,
            )
            seconds = time.perf_counter() - start
            rel = directory.relative_to(self.out)
            (directory / "DONE").unlink(missing_ok=True)
            for name_ in (training.MODEL_FILE, training.CONFIG_FILE):
                self.run_dir.register(rel / name_)
            training.save_checkpoint(
                model,
                directory,
                extra={"train_tag": train_tag, "seconds": seconds, "history": encode(history)},
            )
            self.run_dir.write_text(str(rel / "DONE"), f"{seconds:.3f}\n")
            self.stats["trained"] += 1
            self.log(f"trained {name}-{train_tag} in {seconds:.1f} s")
        model = model.to(self.device).eval()
        for p in model.parameters():
            p.requires_grad_(False)
        self._models[key] = model
        return model

    def _denoiser_of_tag(self, train_tag: str, noise: Any) -> Any:
        """The denoiser (bound to ``noise``) of a train tag ``<smoothing>-<sigma>+<denoiser tag>``, or None."""
        if "+" not in train_tag:
            return None
        from smoothing import denoiser_from_spec
        from trajcert.studies.inputs import denoiser_tag

        wanted = train_tag.split("+", 1)[1]
        spec = next(d for d in self.config["grid"]["denoiser"] if denoiser_tag(d) == wanted)
        return denoiser_from_spec(spec, noise)

    def predictor(self, name: str, setting: Setting, n: int | None = None) -> Any:
        """The evaluated predictor of a row: the base model, or it smoothed with ``n`` draws (through
        the row's denoiser, if any)."""
        model = self.model(name, setting.train_tag)
        if setting.smoothing == "none":
            return model
        from smoothing import SmoothedPredictor, denoiser_from_spec

        scfg = self.config["smoothing"]
        noise = self._noise(setting.smoothing, setting.sigma)
        denoiser = denoiser_from_spec(setting.denoiser, noise) if setting.denoised else None
        return SmoothedPredictor(
            model,
            noise,
            n=n or scfg["n"],
            aggregate=scfg["aggregate"],
            trim=scfg["trim"],
            chunk_size=scfg["chunk_size"] or None,
            denoiser=denoiser,
        )

    # ------------------------------------------------------------------ attacks
    def attack(self, name: str, attacked: Setting, d_max: float) -> dict[str, np.ndarray]:
        """Perturbed target pasts [B, H, 2] and per-scene attack diagnostics, cached per chunk.

        ``attacked``: the row whose predictor is attacked (``Setting("none")`` = the base model).
        """
        key = (name, attacked.tag, float(d_max))
        if key in self._attacks:
            return self._attacks[key]
        _, test = self.data
        acfg = self.config["attack"]
        directory = (
            self.out
            / "attacks"
            / name
            / ("base" if attacked.smoothing == "none" else attacked.tag)
            / f"d{d_max:g}"
        )
        directory.mkdir(parents=True, exist_ok=True)
        bs = acfg["batch_size"]
        starts = list(range(0, test.B, bs))
        chunks: list[dict[str, np.ndarray]] = []
        computed = 0
        start_time = time.perf_counter()
        predictor = None
        for start in self._bar(starts, desc=f"attack {name} on {attacked.tag} d={d_max:g}", unit="chunk"):
            path = directory / f"{start:06d}.npz"
            stop = min(start + bs, test.B)
            if path.exists():
                with np.load(path, allow_pickle=False) as z:
                    chunk = {k: z[k] for k in z.files}
                if chunk["target_past"].shape[0] == stop - start:
                    chunks.append(chunk)
                    self.stats["attack_chunks_loaded"] += 1
                    continue
            if predictor is None:
                predictor = self.attacked_predictor(name, attacked)
            chunk = self.attack_chunk(name, attacked, d_max, start, predictor)
            with self.run_dir.staged(str(path.relative_to(self.out))) as tmp:
                np.savez(tmp, **chunk)
            chunks.append(chunk)
            computed += 1
            self.stats["attack_chunks_computed"] += 1
        merged = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
        if computed:
            self.log(
                f"attack {name} on {attacked.tag} d_max={d_max:g}: {computed} chunk(s) of <= {bs} scenes "
                f"in {time.perf_counter() - start_time:.1f} s"
            )
        self._attacks[key] = merged
        return merged

    def attacked_predictor(self, name: str, attacked: Setting) -> Any:
        """What an attack on row ``attacked`` differentiates: the base model, or the smoothed one."""
        if attacked.smoothing == "none":
            return self.model(name, "base")
        return self.predictor(name, attacked, n=self.config["adaptive"]["n"])

    def attack_chunk(
        self, name: str, attacked: Setting, d_max: float, start: int, predictor: Any = None
    ) -> dict[str, np.ndarray]:
        """The attack's arrays for the chunk of test scenes starting at ``start`` (``attack.batch_size``
        scenes), seeded from the run's seed and (model, attacked row, d_max, start) only, so that it is
        the same whoever computes it (this process or a backend's worker)."""
        from attacks import ControlActionAttack
        from attacks.control_action import STUDY_LR_A, STUDY_LR_KAPPA

        _, test = self.data
        acfg = self.config["attack"]
        stop = min(start + acfg["batch_size"], test.B)
        if predictor is None:
            predictor = self.attacked_predictor(name, attacked)
        options = dict(acfg["options"])
        options.update(iterations=acfg["iterations"], k=acfg["k"])
        if attacked.smoothing != "none":
            adaptive = self.config["adaptive"]
            options.update(eot_draws=adaptive["eot_draws"], k=adaptive["k"])
            steps = {"lr_a": STUDY_LR_A, "lr_kappa": STUDY_LR_KAPPA}  # the attack's defaults
            for lr, default in steps.items():  # adaptive.step_scale: larger steps on a smoothed model
                options[lr] = options.get(lr, default) * adaptive["step_scale"]
        if "a_max" not in options:
            options["a_max"] = self.a_max
        seed = derive_seed(self.config["seed"], "attack", name, attacked.tag, float(d_max), start)
        attack = ControlActionAttack(predictor, d_max, seed=seed, **options)
        result = attack.run(test[start:stop].to(self.device))
        return {
            "target_past": result.scenes.target_past.detach().cpu().numpy(),
            "attack_ade": result.ade.detach().cpu().numpy(),
            "max_displacement": result.max_displacement.detach().cpu().numpy(),
            **_feasibility_flags(result.feasibility, stop - start),
        }

    # ------------------------------------------------------------------ one cell
    def attacked_scenes(self, cell: Cell) -> tuple[Any, dict[str, np.ndarray] | None]:
        """The evaluation scenes of a cell (attacked for d_max > 0) and the attack's cached arrays."""
        _, test = self.data
        if cell.d_max == 0:
            return test, None
        attacked = cell.setting if cell.attacked_tag != "base" else Setting("none")
        att = self.attack(cell.model, attacked, cell.d_max)
        return test.with_target_past(torch.as_tensor(att["target_past"], dtype=test.past.dtype)), att

    def scene_metrics(self, cell: Cell) -> dict[str, Tensor]:
        """Per-scene metrics of one cell, each [B]: ``ade`` (mean over the eval.k samples), ``min_ade_6``
        (best of the first 6 samples) and ``fde`` (mean over samples), against the clean future.

        Common random numbers: every cell of a row (both protocols, every d_max) uses the same
        evaluation seed, so each scene gets the same smoothing noise and base samples on the clean
        and on the attacked past; differences between cells reflect the attack, not Monte Carlo noise
        (and the clean cells of both tables coincide).
        """
        from trajectories import metrics

        scenes, _ = self.attacked_scenes(cell)
        ecfg = self.config["eval"]
        predictor = self.predictor(cell.model, cell.setting)
        # the denoised rows share the draws of their plain row (noise_tag): paired side by side
        gen = generator(derive_seed(ecfg["seed"], "eval", cell.model, cell.setting.noise_tag))
        out: dict[str, list[Tensor]] = {"ade": [], "min_ade_6": [], "fde": []}
        with torch.no_grad():
            for s in range(0, scenes.B, ecfg["batch_size"]):
                batch = scenes[s : s + ecfg["batch_size"]].to(self.device)
                pred = predictor.sample(batch, ecfg["k"], generator=gen)
                truth = batch.target_future
                out["ade"].append(metrics.ade(pred, truth).cpu())
                out["min_ade_6"].append(metrics.min_ade(pred[:, :6], truth).cpu())
                out["fde"].append(metrics.fde(pred, truth).cpu())
        return {k: torch.cat(v) for k, v in out.items()}

    def evaluate(self, cell: Cell) -> CellResult:
        """Compute one cell's :class:`CellResult`: means over scenes of :meth:`scene_metrics` plus the
        attack's diagnostics."""
        start = time.perf_counter()
        row: dict[str, Any] = {
            "protocol": cell.protocol,
            "model": cell.model,
            "smoothing": cell.setting.smoothing,
            "sigma": cell.setting.sigma,
            "applied": cell.setting.applied or "",
            "d_max": cell.d_max,
        }
        if cell.setting.denoised:
            row["denoiser"] = cell.setting.denoiser
        scenes, att = self.attacked_scenes(cell)
        if att is not None:
            row.update(
                attack_ade=float(np.nanmean(att["attack_ade"])),
                max_displacement_mean=float(np.mean(att["max_displacement"])),
                max_displacement_max=float(np.max(att["max_displacement"])),
                n_violated=int(np.sum(att["violated"])),
                n_reset=int(np.sum(att["reset"])),
                n_infeasible=int(np.sum(att["infeasible"])),
            )
        else:
            row.update(
                attack_ade=None,
                max_displacement_mean=0.0,
                max_displacement_max=0.0,
                n_violated=0,
                n_reset=0,
                n_infeasible=0,
            )
        m = self.scene_metrics(cell)
        row.update(
            ade=_nanmean([m["ade"]]),
            min_ade_6=_nanmean([m["min_ade_6"]]),
            fde=_nanmean([m["fde"]]),
            n_scenes=scenes.B,
            eval_k=self.config["eval"]["k"],
            seconds=time.perf_counter() - start,
        )
        return CellResult.from_row(row)

    # ------------------------------------------------------------------ the loop
    def run(
        self, max_cells: int | None = None, backend: Any = None, cells_per_task: int = 1
    ) -> dict[str, int]:
        """Compute every cell not yet in ``results.jsonl``; returns counters of what was done.

        ``max_cells``: stop after computing that many new cells (a deliberate interruption,
        used by the tests; the run is resumable like a killed one). ``backend``
        (:mod:`trajcert.backends`; None or serial: this process) computes the missing attack chunks
        and then the cells as tasks (``cells_per_task`` cells each): :meth:`run_tasks`.
        """
        done = {_row_key(r) for r in self.rows}
        todo = [c for c in cells(self.config) if c.key not in done]
        self.stats["cells_skipped"] = len(cells(self.config)) - len(todo)
        self.write_tables()
        if backend is not None and getattr(backend, "name", "serial") != "serial":
            return self.run_tasks(
                todo[:max_cells] if max_cells is not None else todo, backend, cells_per_task
            )
        bar = self._bar(todo, desc="cells", unit="cell")
        for cell in bar:
            if max_cells is not None and self.stats["cells_computed"] >= max_cells:
                break
            row = self.evaluate(cell)
            self.results.append(row.as_row())
            self.rows.append(dict(self.results.records[-1]))  # as read back on resume
            self.stats["cells_computed"] += 1
            self.log(
                f"cell {cell.protocol} {cell.model} {cell.setting.tag} d_max={cell.d_max:g}: "
                f"ADE {row.ade:.4f} ({row.seconds:.1f} s)"
            )
            self.write_tables()
        self.log("stats " + " ".join(f"{k}={v}" for k, v in self.stats.items()))
        return dict(self.stats)

    def run_tasks(self, todo: list[Cell], backend: Any, cells_per_task: int = 1) -> dict[str, int]:
        """Compute the cells ``todo`` on ``backend`` (this process stays the only writer of the folder).

        1. The models the cells need are trained (or loaded) here, as in the serial run.
        2. The missing attack chunks are tasks (one chunk each; the seeds of :meth:`attack_chunk`);
           each is saved here as it comes back.
        3. The cells are tasks of ``cells_per_task`` cells (the evaluation seeds of
           :meth:`scene_metrics`); each row is appended as it comes back, and ``results.jsonl`` is put
           in the grid's cell order at the end, so the rows are those of the serial run (but for the
           measured ``seconds``). The models and the attacks reach the workers through the backend's
           shared object (Ray: the object store), never through files.
        A failed task is reported (naming its cells or chunks) after the others are written.
        """
        from trajcert.backends import TaskFailure, raise_failures, split_tasks
        from trajcert.backends.tasks import GridShared, grid_attack_task, grid_cell_task

        _, test = self.data
        bs = self.config["attack"]["batch_size"]
        attacks: dict[tuple[str, Setting, float], None] = {}
        for cell in todo:
            self.model(cell.model, cell.setting.train_tag)
            if cell.d_max > 0:
                attacked = cell.setting if cell.attacked_tag != "base" else Setting("none")
                self.model(cell.model, attacked.train_tag if attacked.smoothing != "none" else "base")
                attacks[(cell.model, attacked, float(cell.d_max))] = None
        a_max = self.a_max if attacks and "a_max" not in self.config["attack"]["options"] else None
        jobs = []
        for name, attacked, d_max in attacks:
            directory = (
                self.out
                / "attacks"
                / name
                / ("base" if attacked.smoothing == "none" else attacked.tag)
                / f"d{d_max:g}"
            )
            for start in range(0, test.B, bs):
                path = directory / f"{start:06d}.npz"
                if path.exists():
                    with np.load(path, allow_pickle=False) as z:
                        if z["target_past"].shape[0] == min(start + bs, test.B) - start:
                            continue
                jobs.append((name, attacked, d_max, start, path))
        failures: list[TaskFailure] = []
        shared = GridShared(self.config, dict(self._models), test, a_max, {})
        tasks = split_tasks([job[:4] for job in jobs], 1)
        for task_id, result in backend.map_tasks(
            grid_attack_task, tasks, shared=shared, progress=self.progress, desc="attack chunks"
        ):
            if isinstance(result, TaskFailure):
                failures.append(result)
                continue
            path = jobs[int(task_id)][4]  # type: ignore[call-overload]
            path.parent.mkdir(parents=True, exist_ok=True)
            with self.run_dir.staged(str(path.relative_to(self.out))) as tmp:
                np.savez(tmp, **result[0])
            self.stats["attack_chunks_computed"] += 1
        raise_failures(failures, f"experiment {self.out}: attack chunks")
        if jobs:
            self.log(
                f"attacks: {len(jobs)} chunk(s) of <= {bs} scenes on {getattr(backend, 'name', backend)}"
            )
        merged = {key: self.attack(*key) for key in attacks}  # loaded from the files just written
        shared = GridShared(
            self.config,
            dict(self._models),
            test,
            a_max,
            {(n, s.tag, d): v for (n, s, d), v in merged.items()},
        )
        order = [c.key for c in cells(self.config)]
        for _, result in backend.map_tasks(
            grid_cell_task,
            split_tasks(todo, cells_per_task),
            shared=shared,
            progress=self.progress,
            desc="cells",
        ):
            if isinstance(result, TaskFailure):
                failures.append(result)
                continue
            for row in result:
                self.results.append(row)
                self.rows.append(dict(self.results.records[-1]))  # as read back on resume
                self.stats["cells_computed"] += 1
                self.log(
                    f"cell {row['protocol']} {row['model']} d_max={row['d_max']:g}: ADE {row['ade']:.4f} "
                    f"({row['seconds']:.1f} s, on {getattr(backend, 'name', backend)})"
                )
                self.write_tables()  # kept up to date as in the serial loop
        self.results.reorder(_row_key, order)
        self.rows = [dict(r) for r in self.results.records]
        self.write_tables()
        raise_failures(failures, f"experiment {self.out}: cells")
        self.log("stats " + " ".join(f"{k}={v}" for k, v in self.stats.items()))
        return dict(self.stats)

    def write_tables(self) -> None:
        """(Re)write ``results.csv`` and ``table_{protocol}.{md,tex}`` (atomically) from the rows so far."""
        n = self._data[1].B if self._data is not None else (self.rows[0]["n_scenes"] if self.rows else None)
        self.run_dir.write_text("results.csv", results_csv(self.rows))
        for protocol in self.config["grid"]["protocols"]:
            for fmt in ("md", "tex"):
                self.run_dir.write_text(
                    f"table_{protocol}.{fmt}", render_table(self.rows, self.config, protocol, fmt, n_scenes=n)
                )


def _nanmean(parts: list[Tensor]) -> float:
    x = torch.cat(parts).double()
    return float(x[torch.isfinite(x)].mean()) if torch.isfinite(x).any() else float("nan")


def _feasibility_flags(feasibility: Any, b: int) -> dict[str, np.ndarray]:
    """Per-scene flags [b] from an attack's :class:`attacks.result.Feasibility` report.

    ``violated``: the optimised perturbation broke a constraint and was repaired; ``reset``: it was
    reset to zero; ``infeasible``: the *returned* perturbation breaks a constraint.
    """
    out = {}
    for name, attr in (("violated", "violated"), ("reset", "resets"), ("infeasible", "final_violations")):
        flags = torch.as_tensor(getattr(feasibility, attr)).bool().cpu().numpy().reshape(-1)
        if flags.shape[0] != b:
            raise ValueError(f"attack feasibility.{attr}: expected {b} per-scene flags, got {flags.shape[0]}")
        out[name] = flags
    return out


def _load_data(config: dict) -> tuple[Any, Any, Any]:
    """(train, test, all) Scenes per ``config['data']``.

    ``split = "group"``: :func:`trajectories.datasets.default_data`'s held-out groups (L-GAP:
    subjects); ``"none"``: train and evaluate on all scenes (the seed study's choice). Then the
    seeded subsets of ``max_train_scenes`` / ``max_test_scenes`` (0 = all). ``all``: every scene
    before splitting and subsetting (for data-derived attack limits).
    """
    from trajcert.studies.inputs import load_data_source
    from trajectories.scene import Scenes

    d = config["data"]
    try:
        train, test = load_data_source(
            d["name"],
            seed=d["split_seed"],
            split=d["split"],
            loading=d.get("loading"),
            n_synthetic=d["n_synthetic"],
        )
    except (ValueError, FileNotFoundError) as err:
        raise ExperimentError(f"config key 'data.name' {d['name']!r}: {err}") from None
    everything = train if d["split"] == "none" else Scenes.cat([train, test])
    train = _subset(train, d["max_train_scenes"], derive_seed(d["subset_seed"], "train"))
    test = _subset(test, d["max_test_scenes"], derive_seed(d["subset_seed"], "test"))
    return train, test, everything


def _registry() -> dict[str, Any]:
    from trajectories.predictors import REGISTRY

    return REGISTRY


def _subset(scenes: Any, m: int, seed: int) -> Any:
    """A seeded random subset of ``m`` scenes in their original order (all if m = 0 or m >= B)."""
    if m == 0 or m >= scenes.B:
        return scenes
    idx = torch.randperm(scenes.B, generator=generator(seed))[:m].sort().values
    return scenes[idx]


def run_experiment(
    config: str | os.PathLike | dict,
    out: str | os.PathLike,
    *,
    resume: bool = True,
    force: bool = False,
    progress: bool = True,
    overrides: dict[str, Any] | None = None,
    max_cells: int | None = None,
    backend: Any = None,
    cells_per_task: int = 1,
) -> dict[str, int]:
    """Load ``config`` (name, file or dict; dotted ``overrides``) and run the grid into ``out`` (on
    ``backend``, :meth:`Experiment.run`)."""
    cfg = load_config(config, overrides)
    with Experiment(cfg, out, resume=resume, force=force, progress=progress) as experiment:
        return experiment.run(max_cells=max_cells, backend=backend, cells_per_task=cells_per_task)
