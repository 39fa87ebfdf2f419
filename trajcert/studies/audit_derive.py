"""The audit's derived results, findings, tables and scene figures (issue 12, item 4).

:func:`derive` turns the per-chunk measurements (:class:`~trajcert.studies.audit_records.AuditData`
and the robust certificates kept in the chunk lines) into one :class:`SettingDerived` per smoothing
setting: the paired worst-of-attacks comparison with no smoothing per d_max, the strongest attack
against the certificate, the certified tubes and collision checks against the ego's recorded future,
the conformal coverage clean and under attack (calibrated on held-out scenes of other groups), and
the variance proxy evaluated on ``proxy.n_draws`` (>= 100) smoothing draws. Everything here is
seeded from the audit's seed (:func:`trajcert.seeds.derive_seed`), so a resumed audit derives the
same numbers. :func:`audit_findings` writes the findings in plain words
(:mod:`trajcert.report.findings`), :func:`derived_tables` the report's tables,
:func:`gate_metric` the gate metrics that rest on these results.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from certify.certificate import Certificate
from trajcert.report import findings as F
from trajcert.seeds import derive_seed
from trajcert.studies import audit_guarantees as G
from trajcert.studies.audit_config import draws_used, reestimate_draws, screen_draws
from trajcert.studies.audit_records import AuditData
from trajectories.scene import Scenes

__all__ = [
    "DERIVED_METRICS",
    "ROBUST_ATTACKS",
    "SettingDerived",
    "derive",
    "derived_tables",
    "check_sentence",
    "finding_radius_index",
    "gate_metric",
    "primary_settings",
    "robust_attack_labels",
    "worst_scene_figure",
]

#: gate metrics computed from the derived results (the others from the chunk records, audit.py)
DERIVED_METRICS = (
    "certified_ade_ratio",
    "worst_attack_excess",
    "conformal_coverage_shortfall",
    "robust_coverage_shortfall",
    "collision_free_rate",
)
#: attacks (at the largest d_max, and the PGD) under which the robust tube's coverage is measured
#: (statistic-pgd: where the certificate method has a certified statistic it can push)
ROBUST_ATTACKS = ("transfer", "adaptive", "pgd", "statistic-pgd")


def robust_attack_labels(d_top: float) -> list[tuple[str, float | None]]:
    """The ``(kind, d_max)`` of the attacks whose inputs may get a robust-tube certificate in each chunk."""
    return [(k, float(d_top) if k in ("transfer", "adaptive") else None) for k in ROBUST_ATTACKS]


@dataclass
class SettingDerived:
    """Derived results of one setting (see the module docstring); ``conformal`` / ``proxy`` are None
    where they could not be computed (``notes`` says why)."""

    name: str
    comparisons: dict[float, G.PairedComparison]
    strongest: G.StrongestAttack
    collision: dict[str, Any]
    calibration: G.ConformalCalibration | None
    conformal: dict[str, Any] | None
    proxy: Any | None
    notes: list[str]


def _robust_certificates(chunks: Sequence[Mapping[str, Any]], name: str) -> dict[str, Certificate]:
    """The percentile certificates at the attacked inputs kept in the chunk lines, per attack label."""
    labels = chunks[0]["settings"][name].get("robust", {})
    return {
        label: Certificate.from_records([r for c in chunks for r in c["settings"][name]["robust"][label]])
        for label in labels
    }


def derive(
    data: AuditData,
    chunks: Sequence[Mapping[str, Any]],
    cfg: dict[str, Any],
    models: Mapping[str, Any],
    audited: Scenes,
    calibration: Scenes | None,
    log: Callable[[str], None] = print,
    calibrations: Mapping[str, Any] | None = None,
) -> dict[str, SettingDerived]:
    """One :class:`SettingDerived` per setting (see the module docstring).

    ``audited``: the audited scenes in the order of ``data.scene_ids``; ``calibration``: held-out
    scenes of other groups (None: no conformal results); ``calibrations``: setting -> its
    :func:`conformal_calibration`, where it was computed already (alongside the chunks)."""
    from smoothing import SmoothedPredictor
    from trajcert.studies.audit_setup import conformal_settings, setting_noise_and_model

    ce, tubes = cfg["certificate"], cfg["tubes"]
    d_top = max(cfg["attack"]["d_max"])
    future = audited.target_future.double().cpu().numpy()
    ego = G.ego_future(audited) if audited.ego is not None else None
    footprints = (
        G.collision_footprints(audited, tubes["footprint"], tubes["target_heading"])
        if ego is not None
        else None
    )
    out: dict[str, SettingDerived] = {}
    for name, s in data.settings.items():
        noise, setting_model = setting_noise_and_model(cfg, name, models)  # behind its denoiser, if any
        notes: list[str] = []
        comparisons = {float(d): G.worst_attack_comparison(data, name, d) for d in cfg["attack"]["d_max"]}
        collision = (
            G.collision_summary(s.certificate, ego, tubes["r_ego"], tubes["r_tar"], footprints, audited.dt)
            if ego is not None
            else {}
        )
        if ego is None:
            notes.append("the scenes name no ego agent: no collision checks")
        cal = conformal = None
        if name not in conformal_settings(cfg):
            pass  # conformal regions only for the settings the gate names (audit.conformal_settings)
        elif calibration is None or calibration.B < 2:
            notes.append("too few held-out calibration scenes of other groups: no conformal regions")
        else:
            cal = (calibrations or {}).get(name) or conformal_calibration(cfg, models, calibration, name)
            robust = _robust_certificates(chunks, name)
            attacked = {
                label: (cert, s.attack(*_key(label)).check.radius_index) for label, cert in robust.items()
            }
            clean = s.certificate if ce["method"] == "percentile" else None
            calibration_from = G.calibration_description(audited, calibration)
            conformal = G.conformal_summary(
                cal,
                clean if clean is not None else robust[next(iter(robust))],
                future,
                attacked,
                G.coverage_groups(audited, data.groups, calibration_from),
            )
            conformal["calibration_from"] = calibration_from
            conformal["unit"] = "group" if calibration_from == "of other groups" else "track"
            if clean is None:
                conformal["clean"] = (math.nan, math.nan, 0)
                notes.append(
                    "the clean split-conformal region is centred on the smoothed median: it needs "
                    "certificate.method = 'percentile'"
                )
        proxy = None
        adv = s.attack("adaptive", d_top)
        if adv.past is not None and audited.B >= 3:
            smoothed = SmoothedPredictor(
                setting_model, noise, n=cfg["smoothing"]["n_eval"], aggregate="index_mean"
            )
            proxy = G.proxy_evaluation(
                smoothed,
                audited,
                adv.past,
                n_draws=cfg["proxy"]["n_draws"],
                k=cfg["smoothing"]["k"],
                seed=derive_seed(cfg["seed"], "proxy", name),
            )
        else:
            notes.append("fewer than 3 audited scenes: the variance proxy is not evaluated")
        out[name] = SettingDerived(
            name, comparisons, G.strongest_attack(s), collision, cal, conformal, proxy, notes
        )
    return out


def conformal_calibration(
    cfg: dict[str, Any], models: Mapping[str, Any], calibration: Scenes, name: str
) -> Any:
    """Setting ``name``'s split-conformal and robust-tube calibration on the ``calibration`` scenes
    (:func:`trajcert.studies.audit_guarantees.calibrate_conformal`; the audit's n, k, band, alpha and
    its own seed): it reads neither the audited scenes nor the chunks."""
    from trajcert.studies.audit_setup import setting_noise_and_model
    from trajcert.studies.certify_run import draws_setting

    ce = cfg["certificate"]
    noise, setting_model = setting_noise_and_model(cfg, name, models)
    return G.calibrate_conformal(
        setting_model,
        noise,
        calibration,
        alpha=cfg["conformal"]["alpha"],
        alpha_c=ce["alpha"],
        n=draws_setting(ce)[0],
        k=ce["k"],
        band=ce["band"],
        seed=derive_seed(cfg["seed"], "conformal", name),
        sequential=draws_setting(ce)[1],
    )


def _key(label: str) -> tuple[str, float | None]:
    kind, _, d = label.partition(":")
    return kind, (float(d) if d else None)


# ------------------------------------------------------------------------------------ gate metrics
def _shortfall(coverage: float, se: float, level: float) -> float:
    """How many standard errors a coverage lies below its stated level (negative: above)."""
    if not (math.isfinite(coverage) and math.isfinite(se)) or se <= 0:
        return math.nan
    return (level - coverage) / se


def gate_metric(
    data: AuditData, derived: Mapping[str, SettingDerived] | None, cfg: dict[str, Any], g: Mapping[str, Any]
) -> float:
    """The value of a gate entry whose metric is one of :data:`DERIVED_METRICS` (NaN where the
    derived result is missing):

    * ``certified_ade_ratio`` (setting, radius): median certified ADE bound over scenes at the radius
      divided by the mean clean ADE of the smoothed model;
    * ``worst_attack_excess`` (setting, d_max): the paired difference of worst-of-attacks ADE
      (smoothed - none, m) minus 2 standard errors (> 0: smoothing is worse with ~97.7% confidence);
    * ``conformal_coverage_shortfall`` (setting): (1 - alpha - clean coverage) / s.e.; NaN (never
      passes) where the region is infinite (fewer calibration scenes than
      :func:`certify.conformal.min_calibration_scenes`: its coverage is 100% by construction);
    * ``robust_coverage_shortfall`` (setting): the largest, over the attacks within the radius grid,
      of (1 - alpha - 2 alpha_c - coverage) / s.e. (s.e. binomial at the stated level); NaN where
      the robust tube's quantile is infinite;
    * ``collision_free_rate`` (setting, radius): the share of scenes certified collision-free.
    """
    metric, name = g["metric"], g["setting"]
    s = data.settings[name]
    radii = cfg["certificate"]["radii"]
    if metric == "certified_ade_ratio":
        clean = float(np.nanmean(s.clean_ade))
        bound = float(np.median(s.certified_ade[:, radii.index(g["radius"])]))
        return bound / clean if clean > 0 else math.nan
    if metric == "worst_attack_excess":
        return G.worst_attack_comparison(data, name, g["d_max"]).excess_low
    d = None if derived is None else derived.get(name)
    if metric == "collision_free_rate":
        if d is None or not d.collision:
            return math.nan
        return float(d.collision["rates"][float(g["radius"])]["free"])
    if d is None or d.conformal is None or d.calibration is None:
        return math.nan
    if metric == "conformal_coverage_shortfall":
        if not math.isfinite(d.calibration.tau):
            return math.nan
        c, se, _ = d.conformal["clean"]
        return _shortfall(c, se, 1 - d.calibration.alpha)
    if metric == "robust_coverage_shortfall":
        if not math.isfinite(d.calibration.tau_robust):
            return math.nan
        values = [
            _shortfall(c, se, d.calibration.level) for c, se, n in d.conformal["robust"].values() if n > 0
        ]
        values = [v for v in values if math.isfinite(v)]
        return max(values) if values else math.nan
    raise ValueError(f"gate: unknown derived metric {metric!r}")


# ------------------------------------------------------------------------------------ findings
def primary_settings(data: AuditData, gate_entries: Sequence[Mapping[str, Any]]) -> list[str]:
    """The settings the gate names (in order), or the first setting when it names none."""
    names = [g["setting"] for g in gate_entries if g.get("setting") in data.settings]
    return list(dict.fromkeys(names)) or [next(iter(data.settings))]


def finding_radius_index(cfg: dict[str, Any]) -> int:
    """The grid radius the findings speak of: the smallest grid radius >= ``attack.pgd_radius``."""
    radii = np.asarray(cfg["certificate"]["radii"], dtype=np.float64)
    return min(int(np.searchsorted(radii, cfg["attack"]["pgd_radius"] - 1e-12)), len(radii) - 1)


def check_sentence(name: str, s: Any, cfg: dict[str, Any]) -> str:
    """:func:`trajcert.report.findings.check_finding` over every attack of setting ``name``."""
    checks = [(a.label, a.check) for a in s.attacks.values()]
    rated = [(label, c.inside_rate()) for label, c in checks if c.n_covered]
    metres = np.concatenate([c.detectable_m[c.covered] for _, c in checks]) if checks else np.zeros(0)
    levels = [c.detectable_level for _, c in checks if not math.isnan(c.detectable_level)]
    return F.check_finding(
        setting=name,
        n_attacks=len(checks),
        n_covered=sum(c.n_covered for _, c in checks),
        n_pairs=sum(c.covered.size for _, c in checks),
        violations=sum(c.violations for _, c in checks),
        n_beyond=sum(c.n_beyond_grid for _, c in checks),
        lowest=min(rated, key=lambda r: r[1]) if rated else None,
        detectable_level=max(levels) if levels else math.nan,
        detectable_m=float(np.nanmedian(metres)) if metres.size and not np.isnan(metres).all() else math.nan,
        n_reestimate=reestimate_draws(cfg, draws_used(s.certificate)),
        screen_draws=screen_draws(cfg, draws_used(s.certificate)),
    )


def _radius_m(cert: Certificate, j: int) -> float | None:
    return None if cert.radii_m is None else float(cert.radii_m[j])


# ------------------------------------------------------------------------------------ tables
def derived_tables(
    derived: Mapping[str, SettingDerived], cfg: dict[str, Any], certificates: Mapping[str, Certificate]
) -> dict[str, list[dict[str, Any]]]:
    """The report's tables of the derived results (title -> rows)."""
    comparison, tubes, conformal, proxy = [], [], [], []
    for name, d in derived.items():
        for dm, c in d.comparisons.items():
            comparison.append(
                {
                    "setting": name,
                    "d_max (m)": dm,
                    "attacks (worst per scene)": ", ".join(c.attacks),
                    "mean worst ADE smoothed (m)": c.mean_smoothed,
                    "mean ADE no smoothing (m)": c.mean_none,
                    "paired difference (m)": c.diff,
                    "s.e. (m)": c.se,
                    "scenes": c.n,
                    "smoothing is": F.compare_verdict(c.diff, c.se),
                }
            )
        cert = certificates[name]
        for j, rho in enumerate(cert.radii):
            row: dict[str, Any] = {"setting": name, "rho": float(rho), "rho (m)": _radius_m(cert, j)}
            if d.collision:
                rate = d.collision["rates"][float(rho)]
                row.update(
                    {
                        "ABD median (m)": float(d.collision["abd_median"][j]),
                        "FBD median (m)": float(d.collision["fbd_median"][j]),
                        "certified collision-free": rate["free"],
                        "certified colliding": rate["colliding"],
                        "undecided": rate["undecided"],
                    }
                )
            tubes.append(row)
        if d.conformal is not None and d.calibration is not None:
            c, se, n = d.conformal["clean"]
            conformal.append(
                {
                    "setting": name,
                    "region": "split conformal (clean)",
                    "stated level": 1 - d.calibration.alpha,
                    "coverage": c,
                    "s.e.": se,
                    "scenes": n,
                    "calibration scenes": d.calibration.m,
                    "mean radius (m)": d.conformal["clean_mean_radius"],
                }
            )
            for label, (c, se, n) in d.conformal["robust"].items():
                conformal.append(
                    {
                        "setting": name,
                        "region": f"robust tube under {label}",
                        "stated level": d.calibration.level,
                        "coverage": c,
                        "s.e.": se,
                        "scenes": n,
                        "calibration scenes": d.calibration.m,
                        "mean radius (m)": d.conformal["robust_radius"][label],
                    }
                )
        if d.proxy is not None:
            a = d.proxy.auroc
            proxy.append(
                {
                    "setting": name,
                    "draws": d.proxy.n_draws,
                    "AUROC": a.auroc,
                    "CI low": a.ci_low,
                    "CI high": a.ci_high,
                    "permutation p": a.chance_pvalue,
                    "reading": a.word,
                    "Spearman(u, ADE) clean": float(d.proxy.spearman_clean.statistic),
                    "Wilcoxon p (u attacked vs clean)": d.proxy.u_test.pvalue,
                }
            )
    return {
        "Smoothing against no smoothing under the worst attack (paired over scenes)": comparison,
        "Certified tubes and collision checks against the ego's recorded future": tubes,
        "Conformal coverage of the true future, clean and under attack": conformal,
        f"Variance proxy from {cfg['proxy']['n_draws']} smoothing draws (adaptive attack at the largest d_max)": proxy,
    }


# ------------------------------------------------------------------------------------ scene figure
def worst_scene_figure(
    scene: Scenes,
    certificate: Certificate,
    radius_index: int,
    *,
    attacked_past: np.ndarray,
    attacked_pred: Any,
    clean_pred: Any,
    ego: np.ndarray | None,
    r_ego: float,
    status: np.ndarray | None,
    title: str,
) -> Any:
    """One worst scene: the certified tube at ``radius_index`` (:func:`trajcert.report.tubes.plot_tube`)
    with the ego's future and footprint, the attacked past, and the smoothed prediction's samples at
    the clean (``clean_pred`` [K, T, 2]) and at the attacked input (``attacked_pred`` [K, T, 2])."""
    from trajcert.report.figures import ATTACK_COLOR, SMOOTH_COLOR
    from trajcert.report.tubes import plot_tube, scene_legend

    fig = plot_tube(
        scene,
        0,
        certificate,
        radius_indices=[radius_index],
        ego_future=ego,
        r_ego=r_ego,
        status=status,
        attacked_past=torch.as_tensor(attacked_past)[None],
        title=title,
    )
    ax = fig.axes[0]
    for pred, color, label in (
        (clean_pred, SMOOTH_COLOR, "smoothed prediction (clean input)"),
        (attacked_pred, ATTACK_COLOR, "smoothed prediction (attacked input)"),
    ):
        p = torch.as_tensor(pred).detach().double().cpu().numpy()
        for i, sample in enumerate(p):
            ax.plot(
                sample[:, 0],
                sample[:, 1],
                "-",
                color=color,
                lw=1.0,
                alpha=0.8,
                label=label if i == 0 else None,
            )
    scene_legend(ax)
    return fig
