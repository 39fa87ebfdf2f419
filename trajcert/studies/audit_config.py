"""Audit configuration: a declared schema (:mod:`trajcert.config`) whose defaults are the built-in
``trajcert/configs/audit/default.toml``, plus user overrides.

A user config (TOML) is merged key by key onto the defaults. The deployment gate is the default
gate ``[[default_gate]]`` (documented in the default config and in docs/audit.md) plus the user's
``[[gate]]`` entries, which *add* to it; ``[gate_options] replace = true`` drops the defaults so that
only the user's entries count (:func:`gate_entries`; an example: examples/gate.toml). TOML cannot
hold a key ``gate.replace`` next to the array ``[[gate]]``, hence the separate table. Unknown sections or keys, wrong types and out-of-range values are a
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
from trajcert.config import (
    OPTIONAL,
    Bool,
    ConfigError,
    Draws,
    Float,
    FreeTable,
    Int,
    List,
    OneOf,
    Str,
    Table,
    TableList,
)
from trajcert.studies.inputs import data_name_ok

__all__ = [
    "GATE_METRICS",
    "METRIC_TEXT",
    "GATE_SCALES",
    "METRIC_UNIT",
    "RECOMMENDED",
    "SE_METRICS",
    "SCHEMA",
    "default_audit_config",
    "fingerprint_config",
    "gate_entries",
    "load_audit_config",
    "setting_name",
    "settings_of",
    "to_toml",
    "validate",
]

#: the gate entries' setting that stands for the setting the audit recommends (the default gate's):
#: the audit evaluates such an entry for every smoothing setting and gates the recommended one
#: (:mod:`trajcert.studies.audit_recommend`)
RECOMMENDED = "recommended"

GATE_METRICS = (
    "certified_ade_median",
    "certified_ade_ratio",
    "abstention_rate",
    "attacked_ade_mean",
    "attacked_ade_max",
    "worst_attack_excess",
    "inside_rate",
    "conformal_coverage_shortfall",
    "robust_coverage_shortfall",
    "collision_free_rate",
    "auroc",
)
#: what each gate metric measures, in words (the gate rows' descriptions)
METRIC_TEXT = {
    "certified_ade_median": "median over scenes of the certified ADE bound (m) at the radius",
    "certified_ade_ratio": "median certified ADE bound at the radius divided by the smoothed model's mean clean ADE",
    "abstention_rate": "share of scenes without a finite certificate at the radius",
    "attacked_ade_mean": "mean ADE (m) under the attack",
    "attacked_ade_max": "largest ADE (m) of any scene under the attack",
    "worst_attack_excess": "paired difference of the per-scene worst-attack ADE, smoothed minus no smoothing (m), "
    "minus 2 standard errors: above 0 means smoothing is worse with ~97.7% confidence",
    "inside_rate": "share of covered attacks whose re-estimated output stays inside the certified box",
    "conformal_coverage_shortfall": "how many standard errors the clean split-conformal coverage lies below "
    "1 - alpha (negative: above)",
    "robust_coverage_shortfall": "largest over the attacks within the radius grid of how many standard errors the "
    "robust tube's coverage lies below 1 - alpha - 2 alpha_c",
    "collision_free_rate": "share of scenes certified collision-free against the ego's recorded future at the radius",
    "auroc": "AUROC of the variance proxy for telling adaptively attacked from clean inputs",
}
#: the unit of each gate metric's value and threshold, as the gate rows print it ("share": a percentage)
METRIC_UNIT = {
    "certified_ade_median": "m",
    "certified_ade_ratio": "x clean ADE",
    "abstention_rate": "share",
    "attacked_ade_mean": "m",
    "attacked_ade_max": "m",
    "worst_attack_excess": "m",
    "inside_rate": "share",
    "conformal_coverage_shortfall": "s.e.",
    "robust_coverage_shortfall": "s.e.",
    "collision_free_rate": "share",
    "auroc": "AUROC",
}
#: metrics that rest on a standard error over the scenes: with fewer scenes the s.e. grows and the
#: threshold gets easier to meet, so a PASS needs at least ``gate_options.min_scenes`` scenes
SE_METRICS = ("worst_attack_excess", "conformal_coverage_shortfall", "robust_coverage_shortfall")
#: the audited data's length scales a metre threshold may be relative to (``[[gate]] relative_to``:
#: the threshold is max / min x the scale; :func:`trajcert.studies.audit_baseline.data_scales`)
GATE_SCALES = {
    "cv_ade": "the audited scenes' constant-velocity mean clean ADE",
    "displacement": "the audited targets' median future displacement",
}
_NEEDS_RADIUS = ("certified_ade_median", "certified_ade_ratio", "abstention_rate", "collision_free_rate")
_NEEDS_D_MAX = ("attacked_ade_mean", "attacked_ade_max", "worst_attack_excess", "auroc")
CERTIFICATE_METHODS = ("percentile", "bounded-mean", "alpha-trim")


def setting_name(noise: str, sigma: float, denoiser: str | None = None) -> str:
    """``"pos-0.25"``: the name of a smoothing setting; with a denoiser spec (not ``none``)
    ``"pos-0.25+projection1"`` (:func:`trajcert.studies.inputs.denoiser_tag`)."""
    name = f"{noise}-{float(sigma):g}"
    if denoiser is None or denoiser.strip().lower() == "none":
        return name
    from trajcert.studies.inputs import denoiser_tag

    return f"{name}+{denoiser_tag(denoiser)}"


def draws_used(cert: Any) -> int:
    """A certificate's n, or with ``n = "auto"`` the most draws a scene of it used
    (``per_scene["n"]``)."""
    import numpy as np

    used = cert.per_scene.get("n")
    return int(cert.n) if used is None else int(np.max(used))


def reestimate_draws(cfg: dict[str, Any], used: int | None = None) -> int:
    """The re-estimation draws per attacked input: ``certificate.n_check``, or (0) 10 times the
    certificate's n (``certify.empirical.REESTIMATE_FACTOR``), of which the first n screen
    (:func:`certify.empirical.compare_attack`). With ``n = "auto"`` the certificate's n is ``used``
    (the most draws a certificate of the chunk used), else ``n_max``."""
    from certify.empirical import REESTIMATE_FACTOR

    ce = cfg["certificate"]
    if ce["n_check"]:
        return int(ce["n_check"])
    n = ce["n"]
    if n == "auto":
        from trajcert.studies.certify_run import AUTO_N_MAX

        n = (ce.get("n_max") or AUTO_N_MAX) if used is None else used
    return int(REESTIMATE_FACTOR * int(n))


def screen_draws(cfg: dict[str, Any], used: int | None = None) -> int:
    """The re-estimate's first stage (:func:`certify.empirical.compare_attack`): the certificate's n
    (``n_max`` with ``n = "auto"``), or with ``sequential_check`` its first look, ``check_first``
    (default an eighth of :func:`reestimate_draws` ``(cfg, used)``)."""
    ce = cfg["certificate"]
    if ce.get("sequential_check"):
        return int(ce.get("check_first", 0)) or max(1, reestimate_draws(cfg, used) // 8)
    from trajcert.studies.certify_run import draws_setting

    return draws_setting(ce)[0]


def settings_of(cfg: dict[str, Any]) -> dict[str, tuple[str, float, str]]:
    """Every smoothing setting of a resolved config: name -> (noise, sigma, denoiser spec), in the
    order noise x sigma x denoiser (``smoothing.denoisers``, default ``["none"]``)."""
    sm = cfg["smoothing"]
    return {
        setting_name(n, s, d): (n, float(s), d)
        for n in sm["noises"]
        for s in sm["sigmas"]
        for d in sm.get("denoisers", ["none"])
    }


def fingerprint_config(cfg: dict[str, Any]) -> dict[str, Any]:
    """The config as it enters a run's fingerprint and ``config.toml``: the keys added for own data and
    denoisers are left out while they hold their defaults (``smoothing.denoisers = ["none"]``, an empty
    ``data.loading``) and ``model.train_through`` where no setting uses it, so the fingerprints and
    files of audits without them are unchanged; ``[run]`` (the worker count) never enters them."""
    out = {**cfg, "smoothing": dict(cfg["smoothing"]), "data": dict(cfg["data"])}
    out.pop("derived", None)  # the run's derived defaults (audit_defaults): reported in summary.json
    out.pop("run", None)  # where the work runs (worker count): never changes a result
    if out["smoothing"].get("denoisers") == ["none"]:
        del out["smoothing"]["denoisers"]
    if not out["data"].get("loading"):
        out["data"].pop("loading", None)
    if out.get("planner") == config.defaults(SCHEMA)["planner"]:  # audits from before the section
        out.pop("planner")
    if "model" in out and not _trains_through(cfg):  # unused: no denoiser, or a model not trained
        out["model"] = {k: v for k, v in cfg["model"].items() if k != "train_through"}
    return out


def _trains_through(cfg: dict[str, Any]) -> bool:
    m = cfg.get("model", {})
    denoisers = cfg.get("smoothing", {}).get("denoisers", ["none"])
    return (
        m.get("name") != "cv"
        and m.get("train_through", 0) > 0
        and any(d.strip().lower() != "none" for d in denoisers)
    )


def _positive(default: float, doc: str = "") -> Float:
    return Float(default, lo=0.0, lo_open=True, doc=doc)


_GATE = Table(
    fields={
        "name": Str(),
        "metric": Str(choices=GATE_METRICS),
        "setting": Str(
            what="a setting '<noise>-<sigma>[+<denoiser>]' of the run, 'recommended' (the setting the "
            "audit recommends) or 'base' for attacked_* metrics"
        ),
        "radius": Float(lo=0.0),
        "d_max": Float(lo=0.0, lo_open=True),
        "attack": Str(choices=("pgd", "statistic-pgd", "transfer", "adaptive", "all")),
        "max": Float(),
        "min": Float(),
        "relative_to": Str(choices=tuple(GATE_SCALES)),
    }
)

#: The default deployment gate (each threshold's meaning: docs/audit.md and the default config).
_DEFAULT_GATE = [
    {
        "name": "certified ADE bound at rho = 0.5 (0.125 m) over the clean ADE",
        "metric": "certified_ade_ratio",
        "setting": RECOMMENDED,
        "radius": 0.5,
        "max": 2.0,
    },
    {
        "name": "abstention rate at rho = 0.5 (0.125 m)",
        "metric": "abstention_rate",
        "setting": RECOMMENDED,
        "radius": 0.5,
        "max": 0.1,
    },
    {
        "name": "worst-attack ADE excess of smoothing over no smoothing at d_max = 1 m, paired, minus 2 s.e.",
        "metric": "worst_attack_excess",
        "setting": RECOMMENDED,
        "d_max": 1.0,
        "max": 0.0,
    },
    {
        "name": "inside-the-certificate rate under PGD at the certified radius",
        "metric": "inside_rate",
        "setting": RECOMMENDED,
        "attack": "pgd",
        "min": 0.9,
    },
    {
        "name": "clean conformal coverage shortfall below 1 - alpha",
        "metric": "conformal_coverage_shortfall",
        "setting": RECOMMENDED,
        "max": 3.0,
    },
    {
        "name": "robust conformal coverage shortfall below 1 - alpha - 2 alpha_c under attack",
        "metric": "robust_coverage_shortfall",
        "setting": RECOMMENDED,
        "max": 3.0,
    },
    {
        "name": "certified collision-free rate at rho = 0.5 (0.125 m)",
        "metric": "collision_free_rate",
        "setting": RECOMMENDED,
        "radius": 0.5,
        "min": 0.8,
    },
]

#: The audit's config schema; its defaults are ``trajcert/configs/audit/default.toml`` (a test checks).
SCHEMA = Table(
    fields={
        "seed": Int(0, lo=0),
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
                "n_synthetic": Int(600, lo=32),
                "split": Str("group", choices=("group", "none")),
                "max_scenes": Int(24, lo=1),
            }
        ),
        "model": Table(
            fields={
                "name": Str("cvae", choices=("cv", "cvae", "multimodal")),
                "epochs": Int(8, lo=0),
                "batch_size": Int(64, lo=1),
                "lr": _positive(0.002),
                "cache_dir": Str(".trajcert-cache", what="a path"),
                "train_through": Float(
                    0.25,
                    lo=0.0,
                    doc="metres: a model trained on the fly for each setting with a denoiser, through "
                    "its noise kind at this sigma and its denoiser (docs/results.md: at the smoothing's own "
                    "sigma the noisy-trained denoised row with the tightest certified bounds); "
                    "0: every setting smooths the one model (ignored with --model)",
                ),
            }
        ),
        "smoothing": Table(
            fields={
                "noises": List(["pos"], item=Str(choices=("pos", "ctrl"))),
                "sigmas": List([0.25], item=_positive(0.25, "metres")),
                "denoisers": List(
                    ["none", "projection:2"],
                    item=Str(what="a denoiser spec: none, projection:1, kalman:cv, savgol:7:2 or a path"),
                    doc="denoisers inside every noise and sigma (setting '<noise>-<sigma>+<denoiser>')",
                ),
                "n_eval": Int(20, lo=1),
                "k": Int(4, lo=1),
            }
        ),
        "attack": Table(
            fields={
                "d_max": List([0.25, 0.5, 1.0], item=_positive(0.5, "metres")),
                # 0 is accepted so that a run can show the machinery, but the gate then fails (see audit.py)
                "iterations": Int(30, lo=0),
                "k": Int(4, lo=1),
                "eot_draws": Int(4, lo=1),
                "adaptive_step_scale": _positive(10.0),
                "pgd_radius": Float(0.5, lo=0.0, doc="whitened radius"),
                "pgd_steps": Int(10, lo=0),
                "a_max": Float(
                    lo=0.0,
                    lo_open=True,
                    doc="m/s^2, the control-action attack's acceleration limit (default: from the "
                    "training split's smoothed accelerations)",
                ),
                "statistic_pgd_steps": Int(
                    10, lo=0, doc="certificate-aimed attack (attacks.StatisticPGD) steps; 0: not run"
                ),
                "statistic_pgd_draws": Int(32, lo=1, doc="smoothing draws per statistic-PGD step (EOT)"),
                "statistic_pgd_select_draws": Int(
                    256, lo=1, doc="draws re-estimating the statistic that select the kept iterate"
                ),
                "statistic_pgd_select_every": Int(
                    0,
                    lo=0,
                    doc="the kept iterate is selected among every s-th statistic-PGD iterate and the "
                    "last; 0: the last only (attacks.pgd.pgd score_every; not measurably weaker, 2.3-2.4x less "
                    "attack time: docs/results.md, 'The default audit's run time')",
                ),
            }
        ),
        "certificate": Table(
            fields={
                "method": Str("percentile", choices=CERTIFICATE_METHODS),
                "n": Draws(500, lo=1, doc='draws per scene, or "auto" (sequential, anytime-valid)'),
                "n_max": Int(lo=1, doc='n = "auto": the most draws per scene (default 10000)'),
                "tolerance": Float(
                    lo=0.0, hi=1.0, hi_open=True, doc='n = "auto": the stopping tolerance (default 0.05)'
                ),
                "width": Float(
                    lo=0.0, lo_open=True, doc='n = "auto": a target box size in metres (default: none)'
                ),
                "sequential_check": Bool(
                    doc="(default false) "
                    "re-estimate each attacked input in looks of n_check/8, n_check/4, ... with time-uniform "
                    "intervals, stopping at the first look that decides it (certify.sequential_check)",
                ),
                "robust_from_check": Bool(
                    doc="(default false) percentile, fixed n: the robust tube's boxes at each attacked input "
                    "are certified on the first n re-estimation draws the check made there, not on n "
                    "draws of their own (the same guarantee: trajcert.studies.audit_chunk._robust_records)",
                ),
                "check_first": Int(
                    lo=1,
                    doc="sequential_check: draws of the first look (default n_check / 8; the looks double "
                    "up to n_check)",
                ),
                "n_check": Int(
                    0,
                    lo=0,
                    doc="re-estimation draws per attacked input (0: 10 times the certificate's n, the first n "
                    'screening; with n = "auto" 10 times the most draws a certificate of the chunk used)',
                ),
                "alpha": Float(0.05, lo=0.0, hi=1.0, lo_open=True, hi_open=True),
                "band": Str("dkw", choices=("binomial", "dkw")),
                "radii": List(
                    [0.0, 0.25, 0.5, 0.75, 1.0], item=Float(lo=0.0, doc="whitened radius"), increasing=True
                ),
                "k": Int(4, lo=1),
                "v_max": Float(
                    lo=0.0,
                    lo_open=True,
                    doc="m/s, the bounded mean's output box p_0 +- v_max t dt (default: from the "
                    "training split and the setting's noisy draws)",
                ),
                "eps_y": Float(
                    lo=0.0,
                    lo_open=True,
                    doc="m, alpha-trimming's accepted box half-width (default: calibrated per step on "
                    "the training split's noisy draws)",
                ),
            }
        ),
        "report": Table(
            fields={
                "worst_scenes": Int(3, lo=0),
                "chunk_scenes": Int(6, lo=1),
            }
        ),
        "tubes": Table(
            fields={
                "footprint": Str(
                    "auto",
                    choices=("auto", "disc", "type"),
                    doc="collision footprints: rectangles of each road user's length x width (the "
                    "table's size columns, else its type's) where the data name types or sizes "
                    "(auto) or always (type), else discs of r_ego, r_tar (disc)",
                ),
                "target_heading": Str(
                    "path",
                    choices=("path", "any"),
                    doc="rectangles: the target's turned to the heading of its certified centre path "
                    "(an assumption: the certificate bounds a position, not an orientation) or "
                    "certified for every heading (its circumscribed disc)",
                ),
                "r_ego": Float(1.0, lo=0.0, doc="metres, the ego's disc footprint (tubes.footprint disc)"),
                "r_tar": Float(1.0, lo=0.0, doc="metres, the target's disc footprint (tubes.footprint disc)"),
            }
        ),
        "conformal": Table(
            fields={
                "alpha": Float(0.1, lo=0.0, hi=1.0, lo_open=True, hi_open=True),
                "calibration_scenes": Int(48, lo=2),
                "split": Str(
                    "scene",
                    choices=("group", "scene"),
                    doc="calibration scenes: a random half of the held-out tracks (all windows of a "
                    "track on one side; exchangeable with the audited ones), or other held-out groups "
                    "than the audited ones (coverage s.e. clustered by group)",
                ),
            }
        ),
        "proxy": Table(
            fields={
                "n_draws": Int(100, lo=100),
            }
        ),
        # how the work is spread over this machine's cores: never enters the fingerprint (the
        # results are the same, byte for byte, whatever the worker count)
        "run": Table(
            fields={
                "workers": Draws(
                    "auto",
                    lo=1,
                    doc='worker processes computing the chunks and trainings at 1 torch thread each; "auto": '
                    "one per available core (trajcert.backends.ProcessBackend); --workers overrides it",
                ),
            }
        ),
        # a CommonRoad reactive planner driving on the recommended setting's sets (docs/audit.md,
        # trajcert.studies.audit_planner); needs the planner extra
        "planner": Table(
            fields={
                "enabled": OneOf(
                    "auto",
                    values=("auto", True, False),
                    doc='"auto": where the planner extra is installed; true: required; false: off',
                ),
                "episodes": Str(
                    "conflict",
                    choices=("conflict", "replay"),
                    doc="the ego follows each audited target, kept where it must react (conflict), "
                    "or the recorded ego replans along its recorded path (replay)",
                ),
                "max_scenes": Int(6, lo=1, doc="audited scenes turned into candidate episodes"),
                "n": Int(500, lo=50, doc="certificate draws per planning step"),
                "d_max": List(
                    [],
                    item=_positive(0.5, "metres"),
                    increasing=True,
                    min_len=0,
                    doc="attack budgets (empty: attack.d_max)",
                ),
                "near": Float(1.0, lo=0.0, doc="metres: a blind ego this close must react (conflict)"),
            }
        ),
        # realistic threat sets (docs/threat.md): the certificate read at each set's whitened radius
        "threat": Table(
            fields={
                "enabled": Bool(
                    True, doc="certify every realistic threat set (one more certificate per scene)"
                ),
                "d_max": List(
                    [],
                    item=_positive(0.5, "metres"),
                    increasing=True,
                    min_len=0,
                    doc="budgets: every observed point moved by at most d_max (empty: attack.d_max)",
                ),
                "fixed": Int(2, lo=0, doc="observed points the threat leaves unmoved"),
            }
        ),
        "gate_options": Table(
            fields={
                "replace": Bool(False),
                "min_scenes": Int(
                    20,
                    lo=0,
                    doc="fewest scenes for a PASS of a threshold that rests on a standard error over "
                    "scenes (worst_attack_excess, the coverage shortfalls): with fewer it gets easier",
                ),
                "selection_scenes": Int(
                    6,
                    lo=0,
                    doc="held-out scenes, neither audited nor calibrated on, the recommended setting is "
                    "chosen on (certificates and the attacks at the largest d_max; 0: chosen on the "
                    "audited scenes, whose numbers then carry the selection)",
                ),
            }
        ),
        "default_gate": TableList(item=_GATE, default=_DEFAULT_GATE, min_len=0),
        "gate": TableList(item=_GATE, default=OPTIONAL),
    }
)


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
    if (
        metric in ("conformal_coverage_shortfall", "robust_coverage_shortfall")
        and cfg["conformal"]["alpha"] + 2 * cfg["certificate"]["alpha"] >= 1
    ):
        raise _fail(
            f"{where}.metric", "the robust tube's level 1 - conformal.alpha - 2 certificate.alpha must be > 0"
        )
    setting = g.get("setting")
    known = setting in settings or setting == RECOMMENDED
    if setting is None or (not known and not (setting == "base" and attacked)):
        raise _fail(
            f"{where}.setting",
            f"{setting!r}; expected one of {sorted(settings)}, {RECOMMENDED!r}"
            + (" or 'base'" if attacked else ""),
        )
    radii = cfg["certificate"]["radii"]
    if metric in _NEEDS_RADIUS and g.get("radius") not in radii:
        raise _fail(f"{where}.radius", f"{g.get('radius')!r}; expected one of certificate.radii {radii}")
    d_max = cfg["attack"]["d_max"]
    if metric in _NEEDS_D_MAX and g.get("d_max") not in d_max:
        raise _fail(f"{where}.d_max", f"{g.get('d_max')!r}; expected one of attack.d_max {d_max}")
    if attacked and g.get("attack") not in ("transfer", "adaptive"):
        raise _fail(f"{where}.attack", f"{g.get('attack')!r}; expected 'transfer' or 'adaptive'")
    if "relative_to" in g and METRIC_UNIT[metric] != "m":
        raise _fail(
            f"{where}.relative_to",
            f"{metric} is measured in {METRIC_UNIT[metric]!r}, not metres; relative_to fits only "
            f"{[m for m, u in METRIC_UNIT.items() if u == 'm']}",
        )
    g.setdefault("name", f"{metric} ({setting})")


def validate(cfg: dict[str, Any]) -> dict[str, Any]:
    """Check a (merged) audit config against :data:`SCHEMA` and across keys; returns the resolved
    config (every key present, gate entries named)."""
    out = config.validate(SCHEMA, cfg)
    from trajcert.studies.inputs import check_denoiser_spec, denoiser_tag

    denoisers = out["smoothing"]["denoisers"]
    for i, spec in enumerate(denoisers):
        check_denoiser_spec(spec, f"config key 'smoothing.denoisers[{i}]'")
    if len({denoiser_tag(d) for d in denoisers}) != len(denoisers):
        raise _fail("smoothing.denoisers", f"a denoiser is listed twice ({denoisers})")
    from trajcert.studies.inputs import unknown_loading_key

    unknown = unknown_loading_key(out["data"]["loading"])
    if unknown:
        raise ConfigError(unknown)
    settings = set(settings_of(out))
    replace = out["gate_options"]["replace"]
    for key in ("gate",) if replace else ("default_gate", "gate"):
        for i, g in enumerate(out.get(key, [])):
            try:
                _check_gate_entry(g, f"{key}[{i}]", out, settings)
            except ConfigError as err:
                if (
                    key == "default_gate"
                ):  # the run's settings or grid do not have what the default gate names
                    raise ConfigError(
                        f"{err} (the default gate; give your own [[gate]] entries with "
                        "[gate_options] replace = true, or [[default_gate]] entries)"
                    ) from None
                raise
    if out["planner"]["enabled"] is True:
        from trajcert.planner import PLANNER_PACKAGES, extra_installed

        if not extra_installed():
            raise _fail(
                "planner.enabled",
                f"true needs the planner extra ({', '.join(PLANNER_PACKAGES)}; pip install -e '.[planner]'); "
                'use "auto" to skip the planner section where it is not installed',
            )
    if not gate_entries(out):
        raise _fail("gate", "no threshold: gate_options.replace = true needs at least one [[gate]] entry")
    return out


def gate_entries(cfg: dict[str, Any]) -> list[dict[str, Any]]:
    """The deployment gate of a resolved config: ``default_gate`` (unless ``gate_options.replace``)
    followed by the user's ``gate`` entries."""
    user = list(cfg.get("gate", []))
    return user if cfg["gate_options"]["replace"] else [*cfg["default_gate"], *user]


def load_audit_config(
    path: str | Path | None = None, overrides: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The defaults merged with a TOML file (or built-in name) and then with ``overrides`` (nested or
    dotted keys); validated. Raises ConfigError (a ValueError) naming the key."""
    raw = config.merge(
        SCHEMA, config.defaults(SCHEMA), {} if path is None else config.read_toml(path, "audit")
    )
    if overrides:
        raw = config.merge(SCHEMA, raw, config.nest(overrides))
    return validate(raw)


def to_toml(cfg: dict[str, Any]) -> str:
    """Serialise a resolved config (tables and the ``[[gate]]`` array); reads back equal."""
    return config.dump_toml(cfg)
