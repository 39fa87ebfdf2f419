"""The audit's findings, in the order a reader acts on them (the report, ``summary.json`` and the
terminal all open with them).

:func:`audit_findings` returns the sentences in this order (each from :mod:`trajcert.report.findings`
or :mod:`trajcert.report.headline`, stating the numbers it rests on):

1. the verdict: the recommended setting's gate (:mod:`trajcert.studies.audit_recommend`);
2. only where the learned model is worse than constant velocity on the audited data: that;
3. the headline: which setting to deploy and why (guarantee, worst attack, constant velocity, gate);
4. for the recommended setting, then for every other setting an explicit gate entry names: what was
   certified, the tightness, smoothing against none under the worst attack, the certified
   collision-free rate, the conformal coverage clean and under attack, the variance proxy, and what
   was not computed (:func:`setting_findings`);
5. for every other setting: why it is not recommended and its comparison with no smoothing;
6. the planner section's words (:mod:`trajcert.studies.audit_planner`: what the planner driving on
   the recommended setting's sets did, or why the section was skipped);
7. cautions (e.g. ``data.split = 'none'``).

Engineers adding a sentence: a sentence about one setting goes into :func:`setting_findings`
(after the closest existing one), a sentence about the run as a whole into :func:`audit_findings`
before the cautions.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from trajcert.report import findings as F
from trajcert.report import headline as H
from trajcert.studies import audit_guarantees as G
from trajcert.studies.audit_baseline import BaselineComparison
from trajcert.studies.audit_derive import (
    SettingDerived,
    check_sentence,
    finding_radius_index,
    primary_settings,
)
from trajcert.studies.audit_recommend import Recommendation
from trajcert.studies.audit_records import AuditData, GateRow
from trajcert.studies.audit_select import selection_sentence

__all__ = ["THREAT_CERTIFIED", "audit_findings", "describe_setting", "headline", "setting_findings"]

#: how a threat-set statement that certifies a set begins (:func:`certify.threat_statement.threat_statement`)
THREAT_CERTIFIED = "For every realistic perturbation"


def describe_setting(cfg: dict[str, Any], name: str, model_desc: str) -> str:
    """A setting in words: its noise, sigma and denoiser, and the model it smooths."""
    from trajcert.studies.audit_config import settings_of

    kind, sigma, spec = settings_of(cfg)[name]
    noise = {"pos": "position noise", "ctrl": "control noise"}.get(kind, kind)
    den = "no denoiser" if spec.strip().lower() == "none" else f"denoiser {spec}"
    return f"{noise} sigma = {sigma:g} m, {den}, {cfg['certificate']['method']} smoothing of the {model_desc}"


def _radius_m(data: AuditData, name: str, j: int) -> float | None:
    radii_m = data.settings[name].certificate.radii_m
    return None if radii_m is None else float(radii_m[j])


def headline(
    data: AuditData,
    derived: Mapping[str, SettingDerived],
    cfg: dict[str, Any],
    rec: Recommendation,
    baseline: Mapping[str, BaselineComparison],
    descriptions: Mapping[str, str],
    guarantee: str | None = None,
    choice: Any = None,
) -> str:
    """The headline sentence (:func:`trajcert.report.headline.headline_finding`) for ``rec.setting``.
    ``guarantee``: the recommended setting's threat-set statement where the audit has one;
    ``choice``: the :class:`trajcert.studies.audit_select.Selection` it was chosen by (None: chosen
    on the audited scenes)."""
    name = rec.setting
    s = data.settings[name]
    j = finding_radius_index(cfg)
    certified = np.where(s.certificate.abstain[:, j], math.inf, s.certified_ade[:, j])
    bound = float(np.median(certified)) if certified.size else math.nan
    share = float(np.mean(certified <= bound)) if math.isfinite(bound) else math.nan
    d_top = float(max(cfg["attack"]["d_max"]))
    c = derived[name].comparisons[d_top]
    cv = baseline[name]
    return H.headline_finding(
        setting=name,
        description=descriptions.get(name, name),
        guarantee=guarantee,
        radius=float(cfg["certificate"]["radii"][j]),
        radius_m=_radius_m(data, name, j),
        bound=bound,
        share=share,
        n_scenes=len(data.scene_ids),
        alpha=s.certificate.alpha,
        d_max=d_top,
        diff=c.diff,
        se=c.se,
        n_paired=c.n,
        cv_model=cv.mean_model,
        cv_baseline=cv.mean_cv,
        cv_diff=cv.diff,
        cv_se=cv.se,
        cv_n=cv.n,
        cv_groups=cv.groups,
        passes=rec.passes,
        failed=[r.name for r in rec.failed(name)],
        n_thresholds=len(rec.rows[name]),
        others=[n for n in data.settings if n != name],
        selection=None if choice is None else selection_sentence(choice),
    )


def audit_findings(
    data: AuditData,
    derived: Mapping[str, SettingDerived],
    cfg: dict[str, Any],
    gate: Sequence[GateRow],
    gate_entries: Sequence[Mapping[str, Any]],
    rec: Recommendation,
    baseline: Mapping[str, BaselineComparison],
    descriptions: Mapping[str, str],
    threats: Mapping[str, tuple[str, str]] | None = None,
    planner: str = "",
    choice: Any = None,
) -> list[str]:
    """The report's findings in the order of the module docstring. ``threats``: per setting the
    threat-set statement and the note on found attacks outside the sets
    (:func:`trajcert.studies.audit_threat.threat_statements`); the recommended setting's statement
    is the headline's guarantee, the others' open their setting's findings. ``planner``: the planner
    section's words (:mod:`trajcert.studies.audit_planner`; that it ran, or why not), before the
    cautions."""
    threats = threats or {}
    failed = [g.name for g in gate if not g.passed]
    out = [F.verdict_finding(not failed, failed, len(gate), setting=rec.setting)]
    base, mine = baseline["base"], baseline[rec.setting]
    if base.verdict == "worse" or mine.verdict == "worse":
        out.append(
            H.baseline_warning(
                model_ade=base.mean_model,
                cv_ade=base.mean_cv if base.verdict == "worse" else mine.mean_cv,
                diff=base.diff,
                se=base.se,
                n=base.n,
                groups=base.groups,
                base_worse=base.verdict == "worse",
                recommended=(
                    (rec.setting, mine.mean_model, mine.diff, mine.se, mine.n, mine.groups)
                    if mine.verdict == "worse"
                    else None
                ),
            )
        )
    # the threat-set statement is the headline's guarantee where it certifies a set (else the
    # whitened ball's bound leads, and the statement saying why no set is certified follows)
    own = threats.get(rec.setting, ("", ""))[0]
    guarantee = own if own.startswith(THREAT_CERTIFIED) else None
    out.append(headline(data, derived, cfg, rec, baseline, descriptions, guarantee, choice))
    named = [n for n in primary_settings(data, gate_entries) if n != rec.setting]
    for name in [rec.setting, *named]:
        statement, note = threats.get(name, ("", ""))
        out += [t for t in (statement if name != rec.setting or guarantee is None else "", note) if t]
        out += setting_findings(data, derived, cfg, name)
    d_top = float(max(cfg["attack"]["d_max"]))
    j = finding_radius_index(cfg)
    for name in data.settings:
        if name == rec.setting:
            continue
        out.append(
            H.not_recommended_finding(
                setting=name,
                bound=rec.bound[name],
                radius=float(cfg["certificate"]["radii"][j]),
                failed=[r.name for r in rec.failed(name)],
                n_thresholds=len(rec.rows[name]),
                recommended=rec.setting,
            )
        )
        if name not in named:
            out.append(comparison_sentence(derived[name].comparisons[d_top]))
            out += [t for t in threats.get(name, ("", "")) if t]
    if planner:
        out.append(planner)
    if cfg["data"]["split"] == "none":
        out.append(
            "Caution: data.split = 'none' evaluates on the training data; the conformal calibration "
            "scenes were seen in training, so the coverage statements do not hold."
        )
    return out


def setting_findings(
    data: AuditData, derived: Mapping[str, SettingDerived], cfg: dict[str, Any], name: str
) -> list[str]:
    """The findings about one setting: certified, tightness, smoothing against none, collision,
    conformal (clean, robust), variance proxy, and what was not computed."""
    j = finding_radius_index(cfg)
    radius = float(cfg["certificate"]["radii"][j])
    d_top = float(max(cfg["attack"]["d_max"]))
    s, d = data.settings[name], derived[name]
    cert = s.certificate
    out = [
        F.certified_finding(
            setting=name,
            method=cert.method,
            alpha=cert.alpha,
            radius=radius,
            radius_m=_radius_m(data, name, j),
            median_bound=float(np.median(s.certified_ade[:, j])),
            clean_ade=float(np.nanmean(s.clean_ade)),
            abstain_rate=float(cert.abstain[:, j].mean()),
            n_scenes=len(data.scene_ids),
        )
    ]
    st = d.strongest
    out.append(
        F.tightness_finding(
            setting=name,
            attack=st.label,
            median_ratio=st.median_ratio,
            median_empirical=st.median_empirical,
            median_certified=st.median_certified,
            n_covered=st.n_covered,
            n_scenes=st.n_scenes,
        )
    )
    out.append(check_sentence(name, s, cfg))
    out.append(comparison_sentence(d.comparisons[d_top], cfg["gate_options"]["min_scenes"]))
    if d.collision:
        rate = d.collision["rates"][radius]
        out.append(
            F.collision_finding(
                setting=name,
                radius=radius,
                radius_m=_radius_m(data, name, j),
                free_rate=rate["free"],
                free_ci=rate.get("free_ci", (math.nan, math.nan)),
                colliding_rate=rate["colliding"],
                n_scenes=rate["n"],
                r_ego=cfg["tubes"]["r_ego"],
                r_tar=cfg["tubes"]["r_tar"],
                alpha=cert.alpha,
                n_groups=data.n_groups(),
                footprints=d.collision.get("footprints"),
            )
        )
    if d.conformal is not None and d.calibration is not None:
        from certify.conformal import min_calibration_scenes

        c, se, n = d.conformal["clean"]
        needed = min_calibration_scenes(d.calibration.alpha)
        if n:
            out.append(
                F.conformal_finding(
                    setting=name,
                    alpha=d.calibration.alpha,
                    coverage=c,
                    se=se,
                    n_test=n,
                    n_calibration=d.calibration.m,
                    mean_radius=d.conformal["clean_mean_radius"],
                    calibration_from=d.conformal.get("calibration_from", "of other groups"),
                    needed=None if math.isfinite(d.calibration.tau) else needed,
                    n_groups=d.conformal.get("groups"),
                    unit=d.conformal.get("unit", "track"),
                )
            )
        out.append(
            F.robust_conformal_finding(
                setting=name,
                alpha=d.calibration.alpha,
                alpha_c=d.calibration.alpha_c,
                coverage=d.conformal["robust"],
                mean_radius=d.conformal["robust_mean_radius"],
                clean_mean_radius=d.conformal["clean_mean_radius"],
                needed=None if math.isfinite(d.calibration.tau_robust) else needed,
                n_calibration=d.calibration.m,
            )
        )
    if d.proxy is not None:
        a = d.proxy.auroc
        out.append(
            F.proxy_finding(
                setting=name,
                attack=f"adaptive:{d_top:g}",
                auroc=a.auroc,
                ci_low=a.ci_low,
                ci_high=a.ci_high,
                n_scenes=a.n_clean,
                n_draws=d.proxy.n_draws,
                level=a.level,
                word=a.word,
                pvalue=a.chance_pvalue,
                min_pvalue=a.chance_min_pvalue,
                n_groups=data.n_groups(),
            )
        )
    out += [f"Not computed ({name}): {note}." for note in d.notes]
    return out


def comparison_sentence(c: G.PairedComparison, min_scenes: int = 0) -> str:
    """Smoothing against no smoothing under the worst attack (:func:`trajcert.report.findings.smoothing_vs_none_finding`)."""
    return F.smoothing_vs_none_finding(
        setting=c.setting,
        d_max=c.d_max,
        attacks=list(c.attacks),
        mean_smoothed=c.mean_smoothed,
        mean_none=c.mean_none,
        diff=c.diff,
        se=c.se,
        n_scenes=c.n,
        n_groups=c.groups or None,
        min_scenes=min_scenes,
    )
