"""The variance proxy's figures (re-exported by :mod:`trajcert.report.figures`): u against the
error, clean and attacked, and its ROC for telling attacked from clean inputs."""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from trajcert.report.figure_base import ATTACK_COLOR, OTHER_COLOR, TUBE_COLOR, _new_axes, _np

__all__ = ["plot_variance_roc", "plot_variance_vs_error", "roc_curve"]


def _scores(x: Any, name: str) -> np.ndarray:
    a = _np(x, name).reshape(-1)
    if a.size == 0:
        raise ValueError(f"plots: {name}: expected at least one score")
    return a


def plot_variance_vs_error(
    u: Any,
    err: Any,
    *,
    attacked_u: Any = None,
    attacked_err: Any = None,
    ax: Axes | None = None,
    title: str | None = "variance proxy versus error",
) -> Figure:
    """Scatter of the variance proxy u [B] (DESIGN 7) against the error err [B] (e.g. ADE, metres).

    Clean points, and attacked points when ``attacked_u``/``attacked_err`` are given. Each set's
    Spearman rank correlation is in its legend entry. An axis is logarithmic when all its finite
    values are positive and span more than a factor of 20.
    """
    sets = [("clean", _scores(u, "u"), _scores(err, "err"), "tab:blue", "o")]
    if (attacked_u is None) != (attacked_err is None):
        raise ValueError("plots.plot_variance_vs_error: give both attacked_u and attacked_err, or neither")
    if attacked_u is not None:
        sets.append(
            (
                "attacked",
                _scores(attacked_u, "attacked_u"),
                _scores(attacked_err, "attacked_err"),
                ATTACK_COLOR,
                "x",
            )
        )
    from scipy.stats import spearmanr

    fig, ax = _new_axes(ax)
    all_u, all_e = [], []
    for name, uu, ee, colour, marker in sets:
        if uu.shape != ee.shape:
            raise ValueError(
                f"plots.plot_variance_vs_error: {name}: u {uu.shape} and err {ee.shape} must have "
                "one value per scene each"
            )
        ok = np.isfinite(uu) & np.isfinite(ee)
        label = f"{name} (n={int(ok.sum())}"
        if ok.sum() >= 3 and np.ptp(uu[ok]) > 0 and np.ptp(ee[ok]) > 0:
            label += f", Spearman {spearmanr(uu[ok], ee[ok]).statistic:.2f}"
        label += ")"
        ax.scatter(uu[ok], ee[ok], s=14, marker=marker, color=colour, alpha=0.7, label=label)
        all_u.append(uu[ok])
        all_e.append(ee[ok])
    for values, setter in ((np.concatenate(all_u), ax.set_xscale), (np.concatenate(all_e), ax.set_yscale)):
        if values.size and (values > 0).all() and values.max() / values.min() > 20:
            setter("log")
    ax.set_xlabel("variance proxy u [m^2]")
    ax.set_ylabel("error [m]")
    if title:
        ax.set_title(title)
    ax.legend(fontsize=8, loc="best")
    ax.grid(True, alpha=0.3)
    return fig


def roc_curve(scores_negative: Any, scores_positive: Any) -> tuple[np.ndarray, np.ndarray, float]:
    """ROC of "score >= threshold means positive": (fpr, tpr, auroc) with fpr, tpr from (0,0) to (1,1).

    Thresholds run over the distinct scores from high to low, so tied scores form one diagonal
    step and the trapezoidal area equals the Mann-Whitney AUROC with ties counted 1/2,
    P(s+ > s-) + P(s+ = s-) / 2. NaN scores raise ``ValueError``.
    """
    neg, pos = _scores(scores_negative, "scores_negative"), _scores(scores_positive, "scores_positive")
    if np.isnan(neg).any() or np.isnan(pos).any():
        raise ValueError("plots.roc_curve: scores contain NaN; drop those scenes first")
    thresholds = np.unique(np.concatenate([neg, pos]))[::-1]  # high -> low
    # counts of scores >= each threshold (sorted search on the ascending arrays)
    tp = pos.size - np.searchsorted(np.sort(pos), thresholds, side="left")
    fp = neg.size - np.searchsorted(np.sort(neg), thresholds, side="left")
    tpr = np.concatenate([[0.0], tp / pos.size])
    fpr = np.concatenate([[0.0], fp / neg.size])
    auroc = float(np.sum(np.diff(fpr) * (tpr[1:] + tpr[:-1]) / 2.0))
    return fpr, tpr, auroc


def plot_variance_roc(
    u_clean: Any,
    u_attacked: Any,
    *,
    ax: Axes | None = None,
    title: str | None = "variance proxy: attacked versus clean",
) -> Figure:
    """ROC of the variance proxy for detecting attacked inputs (attacked = positive, higher u = attacked).

    ``u_clean`` [B0] and ``u_attacked`` [B1] are the proxies on clean and attacked inputs; the AUROC
    in the legend is the area under this curve (:func:`roc_curve`), equal to the Mann-Whitney
    estimate U / (B0 B1).
    """
    fpr, tpr, auroc = roc_curve(u_clean, u_attacked)
    fig, ax = _new_axes(ax, figsize=(4.8, 4.8))
    ax.plot(fpr, tpr, "-", color=TUBE_COLOR, lw=2, label=f"variance proxy (AUROC {auroc:.3f})")
    ax.plot([0, 1], [0, 1], ":", color=OTHER_COLOR, lw=1, label="chance (AUROC 0.5)")
    ax.set_xlabel("false positive rate (clean flagged)")
    ax.set_ylabel("true positive rate (attacked flagged)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.01)
    ax.set_aspect("equal")
    if title:
        ax.set_title(title)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(True, alpha=0.3)
    return fig
