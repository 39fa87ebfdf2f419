"""The audit report's tables: the summary, ADE versus d_max, the certified bounds over the radius
grid and the inside-the-certificate rates (:func:`summaries`), and the rows of the ADE-versus-d_max
figure (:func:`ade_rows`)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from trajcert.studies.audit_config import settings_of
from trajcert.studies.audit_records import AttackRecord, AuditData

__all__ = ["ade_rows", "summaries"]


def _mean(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else math.nan


def _study_rows(data: AuditData, cfg: dict[str, Any]) -> list[dict[str, Any]]:
    rows = [
        {
            "setting": "none",
            "d_max": 0.0,
            "transfer ADE": _mean(data.base_clean),
            "adaptive ADE": _mean(data.base_clean),
        }
    ]
    for d, v in data.base_transfer.items():
        rows.append({"setting": "none", "d_max": d, "transfer ADE": _mean(v), "adaptive ADE": _mean(v)})
    for name, s in data.settings.items():
        rows.append(
            {
                "setting": name,
                "d_max": 0.0,
                "transfer ADE": _mean(s.clean_ade),
                "adaptive ADE": _mean(s.clean_ade),
            }
        )
        for d in cfg["attack"]["d_max"]:
            rows.append(
                {
                    "setting": name,
                    "d_max": float(d),
                    "transfer ADE": _mean(s.attack("transfer", d).ade),
                    "adaptive ADE": _mean(s.attack("adaptive", d).ade),
                }
            )
    return rows


def _check_row(name: str, a: AttackRecord) -> dict[str, Any]:
    c = a.check
    return {
        "setting": name,
        "attack": a.label,
        "median ||delta||_w": float(np.median(c.rho_adv)),
        "covered scenes": c.n_covered,
        "beyond the grid": c.n_beyond_grid,
        "inside rate": c.inside_rate(),
        "violations": c.violations,
        "detects past the edge (probability)": c.detectable_level,
        "detects past the edge (m)": c.detectable_m_median,
        "mean empirical ADE (m)": _mean(c.empirical_ade),
        "median certified ADE (m)": float(np.median(c.certified_ade[c.covered])) if c.n_covered else math.nan,
    }


def summaries(data: AuditData, cfg: dict[str, Any]) -> tuple[dict[str, Any], dict[str, list]]:
    radii = cfg["certificate"]["radii"]
    summary: dict[str, Any] = {
        "audited scenes": len(data.scene_ids),
        "base clean ADE (m)": _mean(data.base_clean),
        "attack feasibility violations": data.violations,
    }
    derived = cfg.get("derived")
    if derived is not None:  # the data-derived defaults (audit_defaults), with where they came from
        summary[f"attack a_max (m/s^2, {derived['a_max_source']})"] = derived["a_max"]
        for name, entry in derived["settings"].items():
            if "v_max" in entry:
                summary[f"bounded-mean v_max (m/s, training split), {name}"] = entry["v_max"]
            if "eps_y" in entry:
                eps = entry["eps_y"]
                summary[f"alpha-trimming eps_y (m, training split, first / last step), {name}"] = (
                    f"{eps[0]:.3g} / {eps[-1]:.3g}"
                )
    cert_rows, check_rows = [], []
    for name, s in data.settings.items():
        row: dict[str, Any] = {"setting": name}
        for j, r in enumerate(radii):
            row[f"rho={r:g}: median bound (m)"] = float(np.median(s.certified_ade[:, j]))
            row[f"rho={r:g}: abstain"] = float(s.certificate.abstain[:, j].mean())
        cert_rows.append(row)
        check_rows += [_check_row(name, a) for a in s.attacks.values()]
    tables = {
        "ADE (mean over samples) versus d_max": _study_rows(data, cfg),
        "Certified ADE bound over the radius grid": cert_rows,
        "Certified versus empirical (inside-the-certificate rate)": check_rows,
    }
    return summary, tables


def ade_rows(data: AuditData, cfg: dict[str, Any]) -> list[dict[str, Any]]:
    """Rows of :func:`trajcert.report.figures.plot_ade_vs_dmax`: ADE per setting, protocol and d_max."""
    rows = []
    for d, v in [(0.0, data.base_clean), *data.base_transfer.items()]:
        for protocol in ("transfer", "adaptive"):
            rows.append(
                {
                    "model": "base",
                    "protocol": protocol,
                    "smoothing": "none",
                    "sigma": None,
                    "applied": "eval",
                    "d_max": float(d),
                    "ade": _mean(v),
                }
            )
    for name, st in data.settings.items():
        kind, sigma, spec = settings_of(cfg)[name]
        if spec.strip().lower() != "none":  # a denoised setting: its own line
            kind = f"{kind}{name[name.index('+') :]}"
        for protocol in ("transfer", "adaptive"):
            rows.append(
                {
                    "model": "base",
                    "protocol": protocol,
                    "smoothing": kind,
                    "sigma": float(sigma),
                    "applied": "eval",
                    "d_max": 0.0,
                    "ade": _mean(st.clean_ade),
                }
            )
            for d in cfg["attack"]["d_max"]:
                rows.append(
                    {
                        "model": "base",
                        "protocol": protocol,
                        "smoothing": kind,
                        "sigma": float(sigma),
                        "applied": "eval",
                        "d_max": float(d),
                        "ade": _mean(st.attack(protocol, d).ade),
                    }
                )
    return rows
