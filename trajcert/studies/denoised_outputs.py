"""The denoised-smoothing study's outputs: the tables of ``table.md`` (:func:`tables`) and the sweep
figure per noise model (:func:`sweep_figure`)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["sweep_figure", "tables"]


def _fmt(x: float, digits: int = 2) -> str:
    return "inf" if not math.isfinite(x) else f"{x:.{digits}f}"


def _pm(se: float | None) -> str:
    return f" ± {se:.3f}" if se is not None and math.isfinite(se) else ""


def tables(
    cfg: Mapping[str, Any],
    n_scenes: int,
    rows: list[dict[str, Any]],
    moving: list[dict[str, Any]],
    sweep: list[dict[str, Any]],
    tight: list[dict[str, Any]],
    baseline: str | None = None,
) -> str:
    """The study's tables in Markdown (``table.md``); ``baseline``: the constant-velocity sentence
    on the same scenes (:func:`trajcert.studies.grid_tables.cv_baseline`) under the first table."""
    cc = cfg["certificate"]
    radii = cc["radii"]
    head = " | ".join(f"bound rho={r:g}" for r in radii)
    auto = cc["n"] == "auto"  # the sequential certificates: a column with the draws per scene
    how = (
        f"n = auto (sequential: binomial order statistics at every look, n_max = {cc.get('n_max', 10000)}), "
        f"alpha = {cc['alpha']}"
        if auto
        else f"n = {cc['n']}, alpha = {cc['alpha']}, {cc['band']} band"
    )
    lines = [
        f"Trade-off: median certified ADE bound (m) over {n_scenes} held-out scenes "
        f"against the clean ADE of the certified statistic (percentile, {how}, summary = {cc['summary']}).",
        "",
        f"| model | noise | sigma | denoiser | trained through at | {head} | clean ADE | x base |"
        + (" draws median (mean) |" if auto else ""),
        "|---|---|---:|---|---:|" + "---:|" * len(radii) + "---:|---:|" + ("---:|" if auto else ""),
    ]
    for r in rows:
        tr = "-" if r["train_sigma"] == 0 else f"{r['train_sigma']:g}"
        lines.append(
            f"| {r['model']} | {r['noise']} | {r['sigma']:g} | {r['denoiser']} | {tr} | "
            + " | ".join(_fmt(b) for b in r["median_bound"])
            + f" | {r['centre_ade']:.3f}{_pm(r.get('centre_ade_se'))} | {r['ratio']:.2f} |"
            + (f" {r['draws_median']:g} ({r['draws_mean']:.0f}) |" if auto else "")
        )
    if any(r.get("centre_ade_se") is not None for r in rows):
        lines += [
            "",
            "±: standard error of the mean clean ADE, cluster-robust over the scenes' independent units.",
        ]
    if baseline:
        lines += ["", baseline]
    if moving:
        m0 = moving[0]
        lines += [
            "",
            f"Moving targets ({m0['scenes']} held-out scenes, target speed >= {cfg['moving']['min_speed']} "
            f"m/s): control-action attacks transferred from the unsmoothed base {m0['model']}, against its "
            f"{m0['noise']} smoothing at sigma = {m0['sigma']:g} with {m0['denoiser']} (model trained through "
            f"it at sigma {m0['train_sigma']:g}; percentile, n = {cfg['certificate']['n']}).",
            "",
            "| d_max | base ADE clean -> attacked | covered | median whitened norm | max | median projected norm | "
            "median bound at the attack's radius (covered) |",
            "|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for m in moving:
            effect = (
                f"{m['base_clean_ade']:.3f} -> {m['base_attacked_ade']:.3f}"
                if "base_attacked_ade" in m
                else "-"
            )
            lines.append(
                f"| {m['d_max']:g} | {effect} | {m['covered']}/{m['scenes']} ({m['covered_rate']:.0%}) | "
                f"{m['median_norm']:.2f} | {m['max_norm']:.2f} | {_fmt(m['median_projected_norm'])} | "
                f"{_fmt(m['median_bound_covered'])} |"
            )
    if tight:
        lines += [
            "",
            "Certificate-aimed attack (StatisticPGD on the smoothed median), corrected check:",
            "",
            "| setting | rho | rho (m) | covered | violations | tightness ratio median | max |",
            "|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for t in tight:
            lines.append(
                f"| {t['index']} | {t['rho']:g} | {t['rho_m']:.3g} | {t['covered']} | {t['violations']} | "
                f"{_fmt(t['ratio_median'])} | {_fmt(t['ratio_max'])} |"
            )
    if sweep:
        sr = sweep[0]["radii"]
        lines += [
            "",
            f"Sigma sweep ({cfg['sweep']['model']}, n = {cfg['sweep']['n']}): median certified ADE bound "
            f"(m) per whitened radius; certified accuracy = share of scenes with bound <= "
            f"{cfg['sweep']['tolerance']:g} m.",
            "",
            "| noise | sigma | denoiser | "
            + " | ".join(f"rho={r:g}" for r in sr)
            + " | certified accuracy | clean ADE |",
            "|---|---:|---|" + "---:|" * len(sr) + "---|---:|",
        ]
        for s in sweep:
            acc = " / ".join(f"{a:.2f}" for a in s["certified_accuracy"])
            lines.append(
                f"| {s['noise']} | {s['sigma']:g} | {s['denoiser']} | "
                + " | ".join(_fmt(b) for b in s["median_bound"])
                + f" | {acc} | {s['centre_ade']:.3f} |"
            )
    return "\n".join(lines) + "\n"


def sweep_figure(sweep: list[dict[str, Any]], tolerance: float) -> Any:
    """Figure: per noise model, the median certified ADE bound and the certified accuracy over the
    radius in metres, one curve per (sigma, denoiser), the envelope over sigma per denoiser dashed."""
    from matplotlib.figure import Figure

    noises = sorted({s["noise"] for s in sweep})
    fig = Figure(figsize=(11, 4.2 * len(noises)))
    axes = fig.subplots(len(noises), 2, squeeze=False)
    for row, kind in enumerate(noises):
        ax_b, ax_a = axes[row]
        sel = [s for s in sweep if s["noise"] == kind]
        for spec in sorted({s["denoiser"] for s in sel}):
            curves = [s for s in sel if s["denoiser"] == spec]
            grid = np.unique(np.concatenate([np.asarray(s["radii_m"]) for s in curves]))
            env_b, env_a = np.full(grid.shape, np.inf), np.zeros(grid.shape)
            for s in curves:
                x, b, a = (
                    np.asarray(s["radii_m"]),
                    np.asarray(s["median_bound"]),
                    np.asarray(s["certified_accuracy"]),
                )
                line = ax_b.plot(
                    x,
                    np.where(np.isfinite(b), b, np.nan),
                    marker="o",
                    ms=3,
                    label=f"{spec}, sigma {s['sigma']:g}",
                )[0]
                ax_a.plot(
                    x, a, marker="o", ms=3, color=line.get_color(), label=f"{spec}, sigma {s['sigma']:g}"
                )
                for j, g in enumerate(grid):  # the curves are step-wise constant between grid radii
                    usable = x >= g - 1e-12
                    if usable.any():
                        i = int(np.argmax(usable))
                        env_b[j] = min(env_b[j], b[i])
                        env_a[j] = max(env_a[j], a[i])
            ax_b.plot(
                grid,
                np.where(np.isfinite(env_b), env_b, np.nan),
                ls="--",
                color="k",
                lw=1,
                label=f"{spec}: envelope over sigma",
            )
            ax_a.plot(grid, env_a, ls="--", color="k", lw=1, label=f"{spec}: envelope over sigma")
        unit = "m" if kind == "pos" else "m, position-equivalent"
        ax_b.set(
            xlabel=f"radius rho * sigma ({unit})",
            ylabel="median certified ADE bound (m)",
            title=f"{kind} noise: certified ADE bound",
            yscale="log",
        )
        ax_a.set(
            xlabel=f"radius rho * sigma ({unit})",
            ylabel=f"share with bound <= {tolerance:g} m",
            title=f"{kind} noise: certified accuracy",
            ylim=(-0.02, 1.02),
        )
        ax_b.legend(fontsize=7)
        ax_a.legend(fontsize=7)
    fig.tight_layout()
    return fig
