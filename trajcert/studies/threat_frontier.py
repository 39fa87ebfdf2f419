"""The threat-set frontier: certified ADE bounds over the whole realistic threat set, against accuracy.

``trajcert study --config lgap-threat`` (``trajcert/configs/study/lgap-threat.toml``; ``dut-threat``
for the DUT vehicles). For every candidate ``[[setting]]`` (noise, sigma, denoiser, the model: the
base CVAE or one trained through the denoiser, optionally with a stability term) and every threat
budget ``threat.d_max`` (:class:`certify.threat.RealisticThreat`: every free observed point moved by
at most d_max, the first ``threat.fixed`` points kept), on the moving targets (speed >=
``data.min_speed`` at the prediction time):

1. **radius**: each scene's sound upper bound on the threat set's whitened radius
   (:func:`certify.threat_radius.threat_radius`, in the norm the smoothed function sees: the
   reduced norm for a linear denoiser);
2. **certificate**: one percentile certificate per setting whose radius grid holds every threat's
   radius (:func:`certify.threat_certificate.threat_grid` before sampling, so alpha is split over
   exactly those radii), read at each scene's radius (:func:`certify.threat_certificate.threat_view`):
   with probability >= 1 - alpha over the draws, for every perturbation in each threat set, the
   smoothed median lies in the boxes; per threat the median over scenes of the certified ADE / FDE
   bound, the share of scenes with a finite bound, and the clean ADE of the certified statistic
   (the certificate's ``center``) over the base CVAE's ADE (mean over ``base.k`` samples) on the
   same scenes (``ratio``); a setting's ``n`` (default ``certificate.n``) buys larger radii with more
   draws (``n_draws`` in its record); ``n = "auto"`` certifies with the sequential (anytime-valid)
   percentile certificate (:func:`certify.sequential_percentile_certificate`, looks 100, 200, 400, ...
   up to the setting's ``n_max``, stopping rule ``tolerance``): the same guarantee at each scene's
   stopping time, the draws each scene used in ``mean_draws`` / ``max_draws`` / ``stopped_by``; every
   record also gives its wall (``time_s``) and process CPU time (``cpu_s``); ``point = "mode"``
   certifies the model's most likely trajectory (:class:`ModeOf`) instead of its samples;
3. **selection on validation scenes only**: the same on the moving targets of validation groups
   carved from the training split (``data.val_fraction``; the base model and every trained model
   learn from the rest of the training split only). Per threat the chosen setting is the one with
   the smallest median bound on validation among those with ``ratio <= select.max_ratio`` (if none
   qualifies: the smallest bound, flagged); the test numbers of every setting are reported (the
   frontier), the chosen ones marked, and the choice never looks at the test scenes.

Files (run store, :class:`trajcert.store.RunDir`): ``frontier.jsonl`` (one record per setting and
split, resumable), ``models/<tag>/`` (models trained here), ``results.json``, ``table.md`` and the
figure ``frontier.png`` (median bound against the ratio, one panel per threat, validation and test).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trajcert import config
from trajcert.config import Draws, Float, Int, List, Str, Table, TableList
from trajcert.seeds import derive_seed, generator
from trajcert.studies.inputs import data_name_ok, denoiser_spec_ok
from trajectories.predictors.base import Predictor

__all__ = [
    "SCHEMA",
    "FrontierOutcome",
    "ModeOf",
    "load_frontier_config",
    "run_frontier_study",
    "select_settings",
]


_SETTING = Table(
    fields={
        "name": Str("", empty=True, doc="a label for the tables (default: built from the other keys)"),
        "noise": Str(
            "steps",
            choices=("pos", "steps"),
            doc="pos: PositionNoise(sigma); steps: StepPositionNoise(sigma, fixed = threat.fixed)",
        ),
        "sigma": Float(0.25, lo=0.0, lo_open=True),
        "denoiser": Str(
            "none", test=denoiser_spec_ok, what="a denoiser spec (none, projection:D, anchored:D:S,...)"
        ),
        "train_sigma": Float(0.0, lo=0.0, doc="0: the base CVAE; > 0: a CVAE trained through the denoiser"),
        "stability": Float(0.0, lo=0.0, doc="stability weight of the training through the denoiser"),
        "summary": Str("", choices=("", "sample", "mean"), empty=True, doc="'' = certificate.summary"),
        "n": Draws(
            0,
            lo=0,
            doc='draws per scene; 0 = certificate.n (a larger n where the radius needs it); "auto": '
            "sequential (anytime-valid) certificates, each scene drawing until its boxes settle or n_max",
        ),
        "n_max": Int(100_000, lo=1, doc='n = "auto": the most draws per scene'),
        "tolerance": Float(
            0.05, lo=0.0, hi=1.0, hi_open=True, doc='n = "auto": the stopping tolerance (SequentialPlan)'
        ),
        "k": Int(0, lo=0, doc="model samples averaged per draw (summary 'mean'); 0 = certificate.k"),
        "checkpoint": Str(
            "",
            empty=True,
            doc="a `trajcert train` checkpoint folder to certify instead (train_sigma must be 0)",
        ),
        "point": Str(
            "sample",
            choices=("sample", "mode"),
            doc="sample: the model's samples; mode: its most likely trajectory (CVAE.mode), a "
            "deterministic point prediction without the model's own spread",
        ),
    }
)

#: The frontier study's schema (:mod:`trajcert.config`); defaults: the L-GAP study.
SCHEMA = Table(
    fields={
        "study": Str("frontier", choices=("frontier",)),
        "name": Str("lgap-threat"),
        "seed": Int(0, lo=0),
        "data": Table(
            fields={
                "name": Str(
                    "lgap", test=data_name_ok, what="'lgap', 'eth:<scene>' or an existing file or folder"
                ),
                "target_types": List(
                    [], item=Str(), min_len=0, doc="loading option for track tables (e.g. ['veh'])"
                ),
                "min_speed": Float(0.5, lo=0.0, doc="m/s at the prediction time"),
                "val_fraction": Float(0.25, lo=0.0, hi=1.0, lo_open=True, hi_open=True),
                "val_seed": Int(1, lo=0),
                "max_val_scenes": Int(0, lo=0, doc="0: every moving validation scene"),
                "max_test_scenes": Int(0, lo=0, doc="0: every moving test scene"),
            }
        ),
        "base": Table(
            fields={
                "epochs": Int(40, lo=1, doc="epochs of the base CVAE and of the models trained here"),
                "checkpoint": Str(
                    "",
                    empty=True,
                    doc="a `trajcert train` checkpoint as the base CVAE instead of training one",
                ),
                "k": Int(20, lo=1, doc="samples of the base CVAE's own ADE"),
            }
        ),
        "certificate": Table(
            fields={
                "n": Int(2000, lo=1),
                "alpha": Float(0.05, lo=0.0, hi=1.0, lo_open=True, hi_open=True),
                "band": Str("binomial", choices=("binomial", "dkw")),
                "summary": Str("mean", choices=("sample", "mean")),
                "k": Int(20, lo=1),
            }
        ),
        "threat": Table(
            fields={
                "d_max": List([0.25, 0.5, 1.0], item=Float(lo=0.0, lo_open=True), increasing=True),
                "fixed": Int(2, lo=0),
            }
        ),
        "select": Table(fields={"max_ratio": Float(1.5, lo=0.0, lo_open=True)}),
        "setting": TableList(item=_SETTING, default=[dict(_SETTING.default_value)]),
    }
)


def load_frontier_config(
    source: str | Path | Mapping[str, Any], overrides: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """A frontier-study config (built-in name, ``.toml`` path or dict) merged onto the defaults, then
    ``overrides``; ConfigError naming the key."""
    cfg = config.load(SCHEMA, source, command="study", overrides=overrides)
    if cfg["certificate"]["summary"] == "sample" and cfg["certificate"]["k"] != 1:
        raise config.ConfigError("config key 'certificate.k': summary = 'sample' uses k = 1")
    for i, s in enumerate(cfg["setting"]):
        if (s["summary"] or cfg["certificate"]["summary"]) == "sample" and s["k"] > 1:
            raise config.ConfigError(f"config key 'setting[{i}].k': summary = 'sample' uses k = 1")
        if s["point"] == "mode" and (s["summary"] or cfg["certificate"]["summary"]) != "sample":
            raise config.ConfigError(
                f"config key 'setting[{i}].point': the mode is one trajectory, certify it with summary = 'sample'"
            )
        if s["checkpoint"] and (s["train_sigma"] or s["stability"]):
            raise config.ConfigError(
                f"config key 'setting[{i}].checkpoint': a checkpoint is certified as it is (train_sigma = stability = 0)"
            )
    names = [setting_name(s) for s in cfg["setting"]]
    if len(set(names)) != len(names):
        raise config.ConfigError(f"config key 'setting': expected distinct settings, got {names}")
    return cfg


def setting_name(s: Mapping[str, Any]) -> str:
    """The setting's label: its ``name`` or one built from noise, sigma, denoiser and training."""
    if s["name"]:
        return str(s["name"])
    trained = "base" if s["train_sigma"] == 0 else f"through@{s['train_sigma']:g}"
    if s["checkpoint"]:
        trained = Path(s["checkpoint"]).name
    if s["stability"]:
        trained += f"+stab{s['stability']:g}"
    summ = f" {s['summary']}" if s["summary"] else ""
    summ += f" k{s['k']}" if s["k"] else ""
    summ += " mode" if s["point"] == "mode" else ""
    draws = f" n{s['n']}" if s["n"] else ""
    if s["n"] == "auto":
        draws = f" n auto<={s['n_max']:g}" + (f" tol{s['tolerance']:g}" if s["tolerance"] != 0.05 else "")
    return f"{s['noise']}{s['sigma']:g} {s['denoiser']} {trained}{summ}{draws}"


# ------------------------------------------------------------------------------------------ data
@dataclass
class _Data:
    train: Any  # the training part (validation groups removed)
    val: Any  # moving validation targets
    test: Any  # moving test targets


def _moving(scenes: Any, min_speed: float) -> Any:
    p = scenes.target_past
    return scenes[(p[:, -1] - p[:, -2]).norm(dim=-1) / scenes.dt >= float(min_speed)]


def _cap(scenes: Any, m: int, seed: int) -> Any:
    if m <= 0 or m >= scenes.B:
        return scenes
    idx = np.sort(np.random.default_rng(seed).choice(scenes.B, size=m, replace=False))
    return scenes[torch.as_tensor(idx)]


def _data(cfg: Mapping[str, Any]) -> _Data:
    from trajcert.studies.inputs import load_data_source
    from trajectories.datasets import train_val_split

    dc = cfg["data"]
    loading = {"target_types": list(dc["target_types"])} if dc["target_types"] else None
    train, test = load_data_source(dc["name"], seed=cfg["seed"], loading=loading)
    part, val = train_val_split(train, dc["val_fraction"], seed=dc["val_seed"])
    val = _cap(_moving(val, dc["min_speed"]), dc["max_val_scenes"], derive_seed(cfg["seed"], "val-subset"))
    test = _cap(
        _moving(test, dc["min_speed"]), dc["max_test_scenes"], derive_seed(cfg["seed"], "test-subset")
    )
    for name, sc in (("validation", val), ("test", test)):
        if sc.B == 0:
            raise ValueError(f"data {dc['name']}: no moving {name} target (speed >= {dc['min_speed']} m/s)")
    return _Data(part, val, test)


def _tag(s: Mapping[str, Any], fixed: int) -> str:
    den = s["denoiser"].replace(":", "").replace(",", "_")
    return f"cvae-{s['noise']}{s['train_sigma']:g}-f{fixed}-{den}-stab{s['stability']:g}"


def _train_model(
    cfg: Mapping[str, Any],
    d: _Data,
    run: Any,
    tag: str,
    noise: Any,
    log: Callable[[str], None],
    stability: float = 0.0,
) -> Any:
    """The CVAE trained on ``d.train`` (``noise`` None: the base), cached in ``OUT/models/<tag>/``."""
    from trajectories.training import build_model, load_checkpoint, save_checkpoint, train

    folder = run.path / "models" / tag
    if (folder / "model.pt").is_file() and f"models/{tag}/model.pt" in run.files:
        return load_checkpoint(folder)[0].eval()
    epochs = cfg["base"]["epochs"]
    net = build_model("cvae", seed=derive_seed(cfg["seed"], "init", tag) % (2**31), scenes=d.train)
    t0 = time.time()
    log(f"training {tag} ({epochs} epochs on {d.train.B} scenes)")
    train(
        net,
        d.train,
        epochs=epochs,
        lr_schedule="cosine",
        progress=False,
        noise=noise,
        stability=stability,
        seed=derive_seed(cfg["seed"], "train", tag) % (2**31),
    )
    save_checkpoint(
        net, folder, extra={"data": cfg["data"]["name"], "tag": tag, "train_s": round(time.time() - t0, 1)}
    )
    for f in sorted(folder.iterdir()):
        run.register(f.relative_to(run.path))
    return net.eval()


def _check_checkpoint(path: str, key: str) -> None:
    if not (Path(path) / "model.pt").is_file():
        raise ValueError(
            f"config key '{key}': {path} holds no model.pt (train one with `trajcert train`, or run "
            "the study whose models/ folder it names first)"
        )


def _checkpoint(path: str, key: str) -> Any:
    from trajectories.training import load_checkpoint

    _check_checkpoint(path, key)
    return load_checkpoint(path)[0].eval()


def _noise(s: Mapping[str, Any], sigma: float, fixed: int) -> Any:
    from smoothing import PositionNoise, StepPositionNoise

    return StepPositionNoise(sigma, fixed=fixed) if s["noise"] == "steps" else PositionNoise(sigma)


def _model_for(
    cfg: Mapping[str, Any], d: _Data, run: Any, s: Mapping[str, Any], base: Any, log: Callable[[str], None]
) -> Any:
    from smoothing import DenoisedNoise, denoiser_from_spec

    if s["checkpoint"]:
        return _checkpoint(s["checkpoint"], "setting.checkpoint")
    if s["train_sigma"] == 0:
        return base
    fixed = cfg["threat"]["fixed"]
    noise = _noise(s, s["train_sigma"], fixed)
    den = denoiser_from_spec(s["denoiser"], noise)
    return _train_model(cfg, d, run, _tag(s, fixed), DenoisedNoise(noise, den), log, s["stability"])


class ModeOf(Predictor):
    """The predictor whose every sample is ``model.mode(scenes)`` (a CVAE's most likely latent's
    trajectory, ``[B, 1, T, 2]``), returned as ``[B, k, T, 2]``: a deterministic point prediction,
    so a certificate's draws carry the input noise only, not the model's own spread."""

    name = "mode"

    def __init__(self, model: Any) -> None:
        super().__init__()
        if not callable(getattr(model, "mode", None)):
            raise ValueError(f"setting point = 'mode': {type(model).__name__} has no mode(scenes)")
        self.model = model
        self.horizon = getattr(model, "horizon", None)

    def sample(self, scenes: Any, k: int, generator: torch.Generator | None = None) -> torch.Tensor:
        out: torch.Tensor = self.model.mode(scenes)
        return out.expand(-1, k, -1, -1)


def _base_ade(model: Any, scenes: Any, k: int, seed: int) -> float:
    from trajectories.metrics import ade

    with torch.no_grad():
        return float(ade(model.sample(scenes, k, generator=generator(seed)), scenes.target_future).mean())


def _finite_median(x: np.ndarray) -> float:
    """Median over scenes (an abstention counts as +inf, so the median is inf if most abstain)."""
    return float(np.median(x)) if x.size else math.nan


def evaluate_setting(
    model: Any, scenes: Any, s: Mapping[str, Any], cfg: Mapping[str, Any], seed: int
) -> dict[str, Any]:
    """Threat radii, one percentile certificate over their grid, and per threat the certified bounds
    (module docstring, stage 1-2) for setting ``s`` on ``scenes``."""
    from certify import SequentialPlan, percentile_certificate, sequential_percentile_certificate
    from certify.threat import RealisticThreat
    from certify.threat_certificate import threat_grid, threat_view
    from certify.threat_radius import threat_radius
    from certify.tubes import box_sizes
    from smoothing import denoiser_from_spec
    from trajectories.metrics import ade

    cc, tc = cfg["certificate"], cfg["threat"]
    model = ModeOf(model) if s["point"] == "mode" else model
    noise = _noise(s, s["sigma"], tc["fixed"])
    den = denoiser_from_spec(s["denoiser"], noise)
    summary = s["summary"] or cc["summary"]
    k = 1 if summary == "sample" else s["k"] or cc["k"]
    n = s["n"] or cc["n"]
    t0, cpu0 = time.time(), time.process_time()
    radii = [
        threat_radius(RealisticThreat(dm, fixed=tc["fixed"]), noise, scenes, denoiser=den)
        for dm in tc["d_max"]
    ]
    grid = threat_grid([], radii)
    common = {"alpha": cc["alpha"], "summary": summary, "k": k, "seed": seed, "denoiser": den}
    if n == "auto":  # anytime-valid: each scene draws until its boxes settle (docs/sequential.md)
        plan = SequentialPlan(n_max=s["n_max"], tolerance=s["tolerance"])
        cert = sequential_percentile_certificate(model, scenes, noise, grid, plan=plan, **common)
        used = np.asarray(cert.per_scene["n"], dtype=np.float64)
        stopped = [str(v) for v in cert.per_scene["stopped_by"]]
    else:
        cert = percentile_certificate(model, scenes, noise, grid, n=n, band=cc["band"], **common)
        used, stopped = np.full(scenes.B, float(n)), []
    view = threat_view(cert, radii)
    bound = view.certified_ade(scenes.target_future)  # [B, J]
    fde = view.certified_fde(scenes.target_future)
    abd, fbd = box_sizes(view)
    centre = torch.as_tensor(cert.center, dtype=scenes.target_future.dtype)[:, None]
    centre_ade = ade(centre, scenes.target_future).double().numpy()
    return {
        "scenes": int(scenes.B),
        "noise_config": noise.config(),
        "summary": summary,
        "k": k,
        "n_draws": n,
        "grid": [float(r) for r in grid],
        "radius_upper": [float(np.median(r.upper)) for r in radii],
        "radius_lower": [float(np.median(r.lower)) for r in radii],
        "radius_method": [r.method for r in radii],
        "median_bound": [_finite_median(bound[:, j]) for j in range(len(radii))],
        "median_fde_bound": [_finite_median(fde[:, j]) for j in range(len(radii))],
        "finite_share": [float(np.isfinite(bound[:, j]).mean()) for j in range(len(radii))],
        "median_abd": [_finite_median(abd[:, j]) for j in range(len(radii))],
        "median_fbd": [_finite_median(fbd[:, j]) for j in range(len(radii))],
        "bound": [[float(v) for v in bound[:, j]] for j in range(len(radii))],
        "centre_ade": float(centre_ade.mean()),
        "mean_draws": float(used.mean()),
        "max_draws": int(used.max()),
        "stopped_by": {why: stopped.count(why) for why in sorted(set(stopped))},
        "time_s": round(time.time() - t0, 1),
        "cpu_s": round(time.process_time() - cpu0, 1),
    }


def select_settings(
    val_rows: list[dict[str, Any]], d_max: list[float], max_ratio: float
) -> list[dict[str, Any]]:
    """Per threat, the validation choice (module docstring, stage 3): ``{"d_max", "index", "name",
    "meets_ratio"}``; ``index`` None where every setting abstains on most validation scenes."""
    out = []
    for j, dm in enumerate(d_max):
        finite = [
            (r["median_bound"][j], r["index"], r["name"], r["ratio"])
            for r in val_rows
            if math.isfinite(r["median_bound"][j])
        ]
        ok = [f for f in finite if f[3] <= max_ratio]
        pick = min(ok or finite, default=None)
        out.append(
            {
                "d_max": dm,
                "index": None if pick is None else pick[1],
                "name": None if pick is None else pick[2],
                "meets_ratio": bool(ok),
            }
        )
    return out


def _fmt(x: float) -> str:
    return "abstains" if not math.isfinite(x) else f"{x:.2f}"


def _draws(r: Mapping[str, Any]) -> str:
    """A row's draws per scene: the fixed n, or the sequential mean (and the most any scene drew)."""
    if "mean_draws" not in r:  # a record written before draws were recorded
        return str(r["n_draws"])
    if r["n_draws"] != "auto":
        return f"{r['n_draws']}"
    return f"{r['mean_draws']:.0f} (max {r['max_draws']})"


def _cpu(r: Mapping[str, Any]) -> str:
    return f"{r['cpu_s']:.0f}" if "cpu_s" in r else "-"


def tables(
    cfg: Mapping[str, Any],
    rows: dict[str, list[dict[str, Any]]],
    chosen: list[dict[str, Any]],
    n: dict[str, int],
    units: Mapping[str, str] | None = None,
    median_se: Mapping[str, list[list[float]]] | None = None,
) -> str:
    """``table.md``: per split the frontier (every setting), the chosen settings marked with *;
    ``units[split]``: the sentence on its scenes' independent units and stationary share
    (:meth:`trajcert.studies.study_units.StudyUnits.sentence`) under the split's heading;
    ``median_se[split][row][j]``: the median bound's standard error after "±"
    (:func:`trajcert.studies.study_units.median_se`), where given and finite."""
    cc, dm = cfg["certificate"], cfg["threat"]["d_max"]
    head = " | ".join(f"d={d:g}: bound (finite) | radius" for d in dm)
    marks = {(c["index"], j) for j, c in enumerate(chosen) if c["index"] is not None}
    lines = [
        f"Threat-set frontier on {cfg['data']['name']}: moving targets (>= {cfg['data']['min_speed']:g} m/s), "
        f"realistic threat sets (every free point moved by <= d_max m, the first {cfg['threat']['fixed']} kept); "
        f"percentile certificate, n = {cc['n']} unless a setting names its own (n auto: sequential, "
        f"anytime-valid binomial order statistics, docs/sequential.md), alpha = {cc['alpha']}, {cc['band']} band. "
        "Median certified ADE "
        "bound (m) over the whole set, share of scenes with a finite bound, the set's whitened radius "
        "(median upper bound); clean ADE of the certified statistic and its ratio to the base CVAE's. "
        f"* = chosen on validation (ratio <= {cfg['select']['max_ratio']:g} if any setting has it)."
        + (
            " ±: standard error of the median bound, a bootstrap over the scenes' independent units "
            "(tracks where the data name them)."
            if median_se
            else ""
        ),
    ]
    for split in ("val", "test"):
        lines += [
            "",
            f"{'Validation' if split == 'val' else 'Test'} ({n[split]} scenes; base CVAE ADE "
            f"{rows[split][0]['base_ade']:.3f} m):"
            if rows[split]
            else f"{split}: no rows",
            *(["", units[split]] if units and split in units else []),
            "",
            f"| setting | {head} | clean ADE | x base | draws per scene (mean) | CPU s |",
            "|---|" + "---:|---:|" * len(dm) + "---:|---:|---:|---:|",
        ]
        for i, r in enumerate(rows[split]):
            cells = []
            for j in range(len(dm)):
                star = "*" if (r["index"], j) in marks else ""
                se = median_se[split][i][j] if median_se and split in median_se else math.nan
                pm = f" ± {se:.2f}" if math.isfinite(se) else ""
                cells.append(
                    f"{star}{_fmt(r['median_bound'][j])}{pm} ({r['finite_share'][j]:.0%}) | "
                    f"{r['radius_upper'][j]:.3g}"
                )
            lines.append(
                f"| {r['name']} | "
                + " | ".join(cells)
                + f" | {r['centre_ade']:.3f} | {r['ratio']:.2f} | {_draws(r)} | {_cpu(r)} |"
            )
    return "\n".join(lines) + "\n"


def frontier_figure(cfg: Mapping[str, Any], rows: dict[str, list[dict[str, Any]]]) -> Any:
    """Median certified ADE bound against the ratio, one panel per threat, validation and test."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dm = cfg["threat"]["d_max"]
    fig, axes = plt.subplots(1, len(dm), figsize=(4.2 * len(dm), 3.6), squeeze=False)
    for j, d in enumerate(dm):
        ax = axes[0, j]
        for split, marker in (("val", "o"), ("test", "s")):
            xs = [r["ratio"] for r in rows[split] if math.isfinite(r["median_bound"][j])]
            ys = [r["median_bound"][j] for r in rows[split] if math.isfinite(r["median_bound"][j])]
            ax.scatter(xs, ys, marker=marker, label=split, alpha=0.8)
        ax.axvline(cfg["select"]["max_ratio"], color="grey", lw=0.8, ls="--")
        ax.set_title(f"d_max = {d:g} m")
        ax.set_xlabel("clean ADE of the certified statistic / base CVAE")
        ax.set_ylabel("median certified ADE bound (m)")
        ax.legend()
    fig.tight_layout()
    return fig


@dataclass
class FrontierOutcome:
    """What :func:`run_frontier_study` wrote and computed."""

    out_dir: Path
    results: dict[str, Any]


def run_frontier_study(
    cfg: Mapping[str, Any],
    out: str | Path,
    *,
    resume: bool = False,
    force: bool = False,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> FrontierOutcome:
    """Run the frontier study of ``cfg`` (:func:`load_frontier_config`) into folder ``out``."""
    from trajcert.store import RunDir, dumps, file_hash, scenes_hash

    t0 = time.time()
    keys = [("base.checkpoint", cfg["base"]["checkpoint"])]
    keys += [(f"setting[{i}].checkpoint", s["checkpoint"]) for i, s in enumerate(cfg["setting"])]
    for key, path in keys:
        if path:
            _check_checkpoint(path, key)  # before the data are loaded
    d = _data(cfg)
    fp = {
        "study": dict(cfg),
        "train": scenes_hash(d.train),
        "val": scenes_hash(d.val),
        "test": scenes_hash(d.test),
    }
    ckpts = sorted({c for c in [cfg["base"]["checkpoint"], *(s["checkpoint"] for s in cfg["setting"])] if c})
    if ckpts:
        fp["checkpoints"] = {c: file_hash(c) for c in ckpts}
    from trajcert.studies.study_units import study_units

    units = {split: study_units(sc) for split, sc in (("val", d.val), ("test", d.test))}
    for split, u in units.items():
        log(f"{split}: {u.sentence()}")
    with RunDir(
        out, fp, kind="study-frontier", resume=resume, force=force, outputs=["results.json", "table.md"]
    ) as run:
        if cfg["base"]["checkpoint"]:
            base = _checkpoint(cfg["base"]["checkpoint"], "base.checkpoint")
        else:
            base = _train_model(cfg, d, run, "cvae-base", None, log)
        base_ade = {
            split: _base_ade(base, sc, cfg["base"]["k"], derive_seed(cfg["seed"], "base-ade", split))
            for split, sc in (("val", d.val), ("test", d.test))
        }
        jl = run.jsonl("frontier.jsonl", kind="study-frontier")
        done = {(r["index"], r["split"]): r for r in jl.records}
        rows: dict[str, list[dict[str, Any]]] = {"val": [], "test": []}
        for i, s in enumerate(cfg["setting"]):
            model = None
            for split, sc in (("val", d.val), ("test", d.test)):
                if (i, split) not in done:
                    model = model if model is not None else _model_for(cfg, d, run, s, base, log)
                    rec = {
                        "index": i,
                        "split": split,
                        **dict(s),
                        "name": setting_name(s),
                        **evaluate_setting(model, sc, s, cfg, derive_seed(cfg["seed"], "certify", split, i)),
                        "base_ade": base_ade[split],
                    }
                    rec["ratio"] = rec["centre_ade"] / rec["base_ade"]
                    jl.append(rec)
                    done[(i, split)] = rec
                    log(
                        f"{split} {rec['name']}: median bound {[round(b, 2) for b in rec['median_bound']]} m "
                        f"(finite {[round(f, 2) for f in rec['finite_share']]}), clean ADE {rec['centre_ade']:.3f} "
                        f"({rec['ratio']:.2f} x base), {rec['time_s']} s"
                    )
                rows[split].append(done[(i, split)])
        chosen = select_settings(rows["val"], cfg["threat"]["d_max"], cfg["select"]["max_ratio"])
        summary = [
            {
                **c,
                "test": None
                if c["index"] is None
                else {
                    "median_bound": rows["test"][c["index"]]["median_bound"][j],
                    "finite_share": rows["test"][c["index"]]["finite_share"][j],
                    "ratio": rows["test"][c["index"]]["ratio"],
                },
            }
            for j, c in enumerate(chosen)
        ]
        from trajcert.studies.study_units import finite_or_none, median_se

        se = {  # the median bounds' standard errors over the scenes' independent units
            split: [
                [
                    median_se(
                        np.asarray(r["bound"][j], dtype=np.float64),
                        sc,
                        seed=derive_seed(cfg["seed"], "median-se", split, r["index"], j),
                    )
                    for j in range(len(cfg["threat"]["d_max"]))
                ]
                for r in rows[split]
            ]
            for split, sc in (("val", d.val), ("test", d.test))
        }
        fig = frontier_figure(cfg, rows)
        with run.staged("frontier.png") as tmp:
            fig.savefig(tmp, dpi=120, format="png")
        results = {
            "config": dict(cfg),
            "scenes": {"val": int(d.val.B), "test": int(d.test.B), "train": int(d.train.B)},
            "base_ade": base_ade,
            "chosen": summary,
            "rows": {
                k: [{kk: vv for kk, vv in r.items() if kk != "bound"} for r in v] for k, v in rows.items()
            },
            "units": {split: u.summary() for split, u in units.items()},
            "median_bound_se": {split: finite_or_none(v) for split, v in se.items()},
            "timings": {"total_s": round(time.time() - t0, 1)},
        }
        run.write_text(
            "results.json", json.dumps(json.loads(dumps(results)), indent=1, sort_keys=True) + "\n"
        )
        sentences = {split: u.sentence() for split, u in units.items()}
        run.write_text(
            "table.md",
            tables(cfg, rows, chosen, {"val": int(d.val.B), "test": int(d.test.B)}, sentences, se),
        )
    return FrontierOutcome(Path(out), results)
