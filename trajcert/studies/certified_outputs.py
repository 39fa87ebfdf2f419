"""The certified study's outputs: the tables of ``table.md`` (:func:`render_tables`), the rows of
``checks.csv`` (:func:`checks_csv`) and the figure (:func:`render_figure`: certified ADE curves with
the attacks, and the inside-the-certificate rates)."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from trajcert.studies.certified_config import LABELS, METHODS
from trajcert.studies.certified_records import CheckRecord

__all__ = ["checks_csv", "median_with_abstentions", "render_figure", "render_tables"]


def _fmt(x: float | None, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    if isinstance(x, float) and math.isinf(x):
        return "∞"
    return f"{x:.{digits}f}"


def median_with_abstentions(v: np.ndarray) -> float:
    return float(np.median(np.where(np.isfinite(v), v, np.inf)))


def _pm(se: Mapping[str, Sequence[float]] | None, method: str, j: int) -> str:
    v = None if se is None else se[method][j]
    return f" ± {v:.3f}" if v is not None and math.isfinite(v) else ""


def render_tables(
    cfg: Mapping[str, Any],
    certs: Mapping[str, Any],
    cert_ade: Mapping[str, np.ndarray],
    checks: list[CheckRecord],
    baseline: str | None = None,
    median_se: Mapping[str, Sequence[float]] | None = None,
) -> str:
    """The two Markdown tables of docs/results.md: median certified ADE per radius (abstentions in
    brackets; ``median_se[method][j]``, where given, its standard error after "±":
    :func:`trajcert.studies.study_units.median_se`), and every attack against every certificate;
    ``baseline`` (sentences: the scenes' independent units and stationary share,
    :func:`trajcert.studies.grid_tables.cv_baseline`) between them."""
    radii, sigma = cfg["certificate"]["radii"], cfg["noise"]["sigma"]
    lines = [
        "| rho | metres | "
        + " | ".join(f"{LABELS[m]}: median certified ADE (m) [abstain]" for m in METHODS)
        + " |",
        "|" + "---|" * (2 + len(METHODS)),
    ]
    for j, r in enumerate(radii):
        cells = [
            f"{_fmt(median_with_abstentions(cert_ade[m][:, j]))}{_pm(median_se, m, j)} "
            f"[{int(certs[m].abstain[:, j].sum())}/{cert_ade[m].shape[0]}]"
            for m in METHODS
        ]
        lines.append(f"| {r:g} | {r * sigma:.3g} | " + " | ".join(cells) + " |")
    if cfg["certificate"]["n"] == "auto":  # the sequential certificates: the draws each scene used
        used = {m: np.asarray(certs[m].per_scene["n"]) for m in METHODS}
        lines.append(
            "| draws per scene, median (mean) | | "
            + " | ".join(f"{np.median(used[m]):g} ({used[m].mean():.0f})" for m in METHODS)
            + " |"
        )
    rows = [
        "| attack | median rho_adv | method | covered (95% CI) | inside / covered (95% CI) | "
        "median empirical ADE (m) | median certified ADE, covered (m) |",
        "|" + "---|" * 7,
    ]
    for rec in checks:
        for m in METHODS:
            s = rec.checks[m].summary()
            lo, hi = s["covered_rate_ci"]
            ilo, ihi = s["inside_rate_ci"]
            inside = (
                f"{s['inside_rate']:.2f} ({ilo:.2f}–{ihi:.2f}) of {s['n_covered']}"
                if s["n_covered"]
                else "– (none covered)"
            )
            rows.append(
                f"| {rec.label} | {s['rho_adv_median']:.2f} | {LABELS[m]} | {s['covered_rate']:.2f} "
                f"({lo:.2f}–{hi:.2f}) | {inside} | {_fmt(s['empirical_ade_median'])} | "
                f"{_fmt(s['certified_ade_median_covered'])} |"
            )
    if median_se is not None:
        lines.append("")
        lines.append(
            "±: standard error of the median, a bootstrap over the scenes' independent units (tracks "
            "where the data name them); none where the median abstains in some resample."
        )
    between = f"\n{baseline}\n\n" if baseline else "\n"
    return "\n".join(lines) + "\n" + between + "\n".join(rows) + "\n"


def checks_csv(checks: list[CheckRecord]) -> str:
    rows = [{**rec, "method": m} for c in checks for m in METHODS for rec in c.checks[m].records()]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def _curve_and_upper(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Median and upper quartile over scenes [R] of certified ADEs [B, R] (+inf: abstention)."""
    v = np.where(np.isfinite(values), values, np.inf)
    return np.quantile(v, 0.5, axis=0, method="higher"), np.quantile(v, 0.75, axis=0, method="higher")


def _curve_panel(
    ax: Any,
    method: str,
    certs: Mapping[str, Any],
    cert_ade: Mapping[str, np.ndarray],
    checks: list[CheckRecord],
    xmax: float,
) -> None:
    from trajcert.report.figures import plot_certified_ade_curve

    attacked = [c for c in checks if not c.label.startswith("clean")]
    pts: list[dict[str, Any]] = []
    for kind in ("transfer", "adaptive", "PGD"):  # one scatter per kind of attack (all its budgets together)
        sel = [c for c in attacked if c.label.startswith(kind)]
        if sel:
            names = ", ".join(c.label.split(" ", 1)[1] for c in sel)
            pts.append(
                {
                    "whitened_norm": np.concatenate([c.checks[method].rho_adv for c in sel]),
                    "ade": np.concatenate([c.checks[method].empirical_ade for c in sel]),
                    "label": f"{kind} ({names})",
                }
            )
    cert = certs[method]
    plot_certified_ade_curve(
        cert.radii, cert_ade[method], attack_points=pts, radii_m=cert.radii_m, ax=ax, title=None
    )
    beyond = sum(int((c.checks[method].rho_adv > xmax).sum()) for c in attacked)
    total = sum(c.checks[method].B for c in attacked)
    with np.errstate(invalid="ignore"):  # quantiles over +inf (abstentions) stay +inf
        curve, upper = _curve_and_upper(cert_ade[method])
    shown = np.concatenate([curve[np.isfinite(curve)], upper[np.isfinite(upper)]])
    top = max([float(shown.max()) if shown.size else 1.0] + [float(np.nanmax(p["ade"])) for p in pts])
    ax.set_xlim(0, xmax)
    ax.set_ylim(0, 1.1 * top)
    ax.set_title(
        f"{LABELS[method]} ({beyond} of {total} attack points lie beyond rho = {xmax:g})", fontsize=10
    )
    ax.legend(fontsize=7, loc="center right" if method == "alpha-trim" else "upper left")


def _inside_panel(ax: Any, checks: list[CheckRecord], alpha: float) -> None:
    attacked = [c for c in checks if not c.label.startswith("clean")]
    y = np.arange(len(attacked))
    for i, m in enumerate(METHODS):
        rates, err_lo, err_hi, cov = [], [], [], []
        for c in attacked:
            s = c.checks[m].summary()
            r = s["inside_rate"] if s["n_covered"] else np.nan
            rates.append(r)
            err_lo.append(r - s["inside_rate_ci"][0] if s["n_covered"] else 0)
            err_hi.append(s["inside_rate_ci"][1] - r if s["n_covered"] else 0)
            cov.append(s["covered_rate"])
        off = (i - 1) * 0.25
        ax.errorbar(
            rates, y + off, xerr=[err_lo, err_hi], fmt="o", ms=4, capsize=2, label=f"{LABELS[m]}: inside"
        )
        ax.scatter(
            cov,
            y + off,
            marker="s",
            s=18,
            facecolors="none",
            edgecolors=f"C{i}",
            label=f"{LABELS[m]}: covered share",
        )
    ax.axvline(1 - alpha, color="grey", ls="--", lw=1, label=f"1 - alpha = {1 - alpha:g}")
    ax.set_yticks(y)
    ax.set_yticklabels([c.label for c in attacked], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlim(-0.02, 1.02)
    ax.set_xlabel("share of scenes (inside: of the covered; 95% Clopper-Pearson)")
    ax.set_title("inside-the-certificate rate and covered share per attack", fontsize=10)
    ax.legend(fontsize=6, loc="lower left")
    ax.grid(True, alpha=0.3)


def render_figure(
    cfg: Mapping[str, Any],
    certs: Mapping[str, Any],
    cert_ade: Mapping[str, np.ndarray],
    checks: list[CheckRecord],
    data_desc: str,
    path: Path,
) -> None:
    """The study's figure: per method the certified ADE curve with the attack points, and the inside
    rates of every attack; saved to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(12, 9))
    xmax = max(cfg["certificate"]["radii"]) * 1.6
    for ax, m in zip(axes.flat, METHODS):
        _curve_panel(ax, m, certs, cert_ade, checks, xmax)
    _inside_panel(axes.flat[3], checks, cfg["certificate"]["alpha"])
    ce = cfg["certificate"]
    fig.suptitle(
        f"{data_desc}, {cfg['noise']['kind']} noise sigma={cfg['noise']['sigma']:g} m, n={ce['n']}, "
        f"alpha={ce['alpha']:g}: certified ADE bound (median, IQR) and attacks",
        fontsize=11,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
