"""The audit report's figures: per setting the certified ADE curve, certified accuracy, the variance
proxy against the error and its ROC; the ADE-versus-d_max lines of every setting; and the worst
scenes, each drawn with its certified tube (:func:`report_figures`)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from certify.certificate import Certificate
from trajcert.seeds import generator
from trajcert.studies.audit_chunk import STATISTIC_PGD, smoothed_predictor
from trajcert.studies.audit_records import AuditData
from trajcert.studies.audit_setup import setting_noise_and_denoiser
from trajcert.studies.audit_tables import ade_rows
from trajcert.studies.certify_run import scene_seed
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = ["report_figures"]


def _worst_scenes(
    data: AuditData,
    cfg: dict[str, Any],
    test: Scenes,
    models: Mapping[str, Predictor],
    derived: dict[str, Any],
    figs: dict[str, Any],
) -> list[dict[str, Any]]:
    """Per setting, the scenes with the highest adaptive attacked ADE at the largest budget, each drawn
    with its certified tube, the ego's future, the attacked past and the smoothed prediction at the
    clean and at the attacked input (:func:`trajcert.studies.audit_derive.worst_scene_figure`)."""
    from trajcert.studies.audit_derive import finding_radius_index, worst_scene_figure
    from trajcert.studies.audit_guarantees import ego_future

    radii = np.asarray(cfg["certificate"]["radii"], dtype=np.float64)
    d_top = max(cfg["attack"]["d_max"])
    r_idx = finding_radius_index(cfg)
    assert test.scene_id is not None  # run_audit numbers the scenes
    pos = {int(i): j for j, i in enumerate(test.scene_id.tolist())}
    ego = ego_future(test) if test.ego is not None else None
    worst = []
    for name, s in data.settings.items():
        adv = s.attack("adaptive", d_top)
        assert adv.past is not None  # adaptive attacks keep their pasts
        order = np.argsort(-np.nan_to_num(adv.ade, nan=-np.inf), kind="stable")[
            : cfg["report"]["worst_scenes"]
        ]
        noise, denoiser = setting_noise_and_denoiser(cfg, name)
        smoothed = smoothed_predictor(models[name], noise, cfg["smoothing"]["n_eval"], denoiser)
        records = s.certificate.records()
        status = derived[name].collision.get("status")
        for j in order:
            sid = int(data.scene_ids[j])
            one = test[pos[sid]]
            attacked = one.with_target_past(torch.as_tensor(adv.past[j], dtype=one.past.dtype)[None])
            with torch.no_grad():
                g = generator(scene_seed(cfg["seed"], sid))
                clean_pred = smoothed.sample(one, cfg["smoothing"]["k"], generator=g)[0]
                attacked_pred = smoothed.sample(attacked, cfg["smoothing"]["k"], generator=g)[0]
            title = f"{name}: scene {sid}"
            fig = worst_scene_figure(
                one,
                Certificate.from_records([records[j]]),
                r_idx,
                attacked_past=adv.past[j],
                attacked_pred=attacked_pred,
                clean_pred=clean_pred,
                ego=None if ego is None else ego[j : j + 1],
                r_ego=cfg["tubes"]["r_ego"],
                status=None if status is None else status[j : j + 1],
                title=title,
            )
            worst.append(
                {
                    "title": title,
                    "figure": fig,
                    "details": {
                        "setting": name,
                        f"adaptive attacked ADE at d_max={d_top:g} (m)": float(adv.ade[j]),
                        "clean smoothed ADE (m)": float(s.clean_ade[j]),
                        "||delta||_w of the attack": float(adv.check.rho_adv[j]),
                        f"certified ADE bound at rho={radii[r_idx]:g} (m)": float(s.certified_ade[j, r_idx]),
                        f"collision status at rho={radii[r_idx]:g}": "not checked"
                        if status is None
                        else str(status[j, r_idx]),
                    },
                }
            )
            figs[f"scene_{name}_{sid}"] = fig
    return worst


def accuracy_tolerances(certified_ade: np.ndarray) -> tuple[float, ...]:
    """ADE tolerances (m) for the certified-accuracy figure that its curves can reach: the 25%, 50%
    and 90% quantiles of the finite bounds over every scene and radius, rounded to 2 significant
    digits (fixed tolerances of 0.5-2 m left the panel empty where every bound was larger)."""
    finite = certified_ade[np.isfinite(certified_ade)]
    if finite.size == 0:
        return (0.5, 1.0, 2.0)
    qs = np.quantile(finite, [0.25, 0.5, 0.9])
    out = sorted({float(f"{max(q, 1e-3):.2g}") for q in qs})
    return tuple(out)


def report_figures(
    data: AuditData,
    cfg: dict[str, Any],
    test: Scenes,
    models: Mapping[str, Predictor],
    derived: dict[str, Any],
) -> tuple[dict, dict, list]:
    """Every setting's figures (certified ADE curve, certified accuracy, variance proxy against the
    error and its ROC), the ADE-versus-d_max lines of all settings, and the worst scenes."""
    from trajcert.report import figures as plots

    radii = np.asarray(cfg["certificate"]["radii"], dtype=np.float64)
    figs: dict[str, Any] = {}
    caps: dict[str, str] = {}
    d_top = max(cfg["attack"]["d_max"])
    figs["ade_vs_dmax"] = plots.plot_ade_vs_dmax(ade_rows(data, cfg), split_by="protocol")
    caps["ade_vs_dmax"] = (
        "ADE under the control-action attack, transferred from the base model and adaptive, for "
        "every setting and without smoothing ('none')."
    )
    for name, s in data.settings.items():
        cert: Certificate = s.certificate
        shown = [a for a in s.attacks.values() if a.kind in ("adaptive", "pgd", STATISTIC_PGD)] + [
            s.attack("transfer", d_top)
        ]
        points = [
            {"whitened_norm": a.check.rho_adv, "ade": a.check.empirical_ade, "label": a.label} for a in shown
        ]
        figs[f"certified_ade_{name}"] = plots.plot_certified_ade_curve(
            radii,
            s.certified_ade,
            attack_points=points,
            radii_m=cert.radii_m,
            title=f"Certified ADE bound ({name})",
        )
        caps[f"certified_ade_{name}"] = (
            f"Certified ADE bound over the whitened radius ({name}; median and interquartile band over scenes) with "
            "the empirical ADE of each attack at its whitened norm. The axis is the radius grid's: attacks beyond "
            "it (no certificate covers them) are drawn at the right edge as '>' and counted in the legend."
        )
        figs[f"certified_accuracy_{name}"] = plots.plot_certified_accuracy(
            radii,
            s.certified_ade,
            tolerances=accuracy_tolerances(s.certified_ade),
            abstain=cert.abstain,
            radii_m=cert.radii_m,
        )
        caps[f"certified_accuracy_{name}"] = (
            f"Share of scenes whose certified ADE bound is below each tolerance ({name})."
        )
        adv = s.attack("adaptive", d_top)
        proxy = derived[name].proxy
        u_clean, u_adv = (s.clean_u, adv.u) if proxy is None else (proxy.u_clean, proxy.u_attacked)
        draws = cfg["smoothing"]["n_eval"] if proxy is None else proxy.n_draws
        figs[f"variance_vs_error_{name}"] = plots.plot_variance_vs_error(
            u_clean, s.clean_ade, attacked_u=u_adv, attacked_err=adv.ade
        )
        caps[f"variance_vs_error_{name}"] = (
            f"Variance proxy u(x) from {draws} draws against the smoothed ADE "
            f"({name}), clean and adaptive d_max={d_top:g}. The legend's Spearman correlates u with the "
            f"ADE drawn here (the smoothed predictor of {cfg['smoothing']['n_eval']} draws); the table's "
            f"'Spearman(u, ADE)' correlates it with the ADE of the mean of the proxy's own {draws} draws, "
            "so the two can differ."
        )
        figs[f"variance_roc_{name}"] = plots.plot_variance_roc(u_clean, u_adv)
        caps[f"variance_roc_{name}"] = (
            f"ROC of the variance proxy for telling attacked from clean inputs ({name})."
        )
    worst = _worst_scenes(data, cfg, test, models, derived, figs)
    return figs, caps, worst
