"""Figures of the audit (issue 6, item 3): scene views, certified curves, study lines, variance proxy.

Every function returns a :class:`matplotlib.figure.Figure` (or draws on a given ``ax`` and returns
its figure). Figures are created with ``matplotlib.figure.Figure`` and an Agg canvas, never through
``pyplot``: nothing is registered globally, nothing is shown, and no backend is switched, so the
functions are safe in scripts, tests and notebooks alike (in a notebook, ``display(fig)`` shows
one). Inputs may be torch tensors or numpy arrays; lengths are in metres, radii are whitened
(DESIGN.md section 5) unless a name ends in ``_m``.

Functions
---------
plot_scene                 one scene: pasts, ground truth, predictions, attacked past, certified tube
plot_certified_ade_curve   certified ADE bound over the radius (median, IQR band) + attack points
plot_certified_accuracy    share of scenes certified below ADE tolerances over the radius
plot_ade_vs_dmax           the study's ADE-versus-d_max lines, one per smoothing setting
plot_variance_vs_error     variance proxy u against the error, clean and attacked
plot_variance_roc          ROC of u for telling attacked from clean inputs, with its AUROC
roc_curve                  the ROC points and AUROC behind ``plot_variance_roc`` (numpy)
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from trajcert.report.figure_base import (
    ATTACK_COLOR,
    BASE_COLOR,
    OTHER_COLOR,
    SMOOTH_COLOR,
    TARGET_COLOR,
    TRUTH_COLOR,
    TUBE_COLOR,
    _new_axes,
    _np,
    _shape,
)
from trajcert.report.proxy_figures import plot_variance_roc, plot_variance_vs_error, roc_curve
from trajectories.scene import Scenes

__all__ = [
    "ATTACK_COLOR",
    "BASE_COLOR",
    "OTHER_COLOR",
    "SMOOTH_COLOR",
    "TARGET_COLOR",
    "TRUTH_COLOR",
    "TUBE_COLOR",
    "plot_ade_vs_dmax",
    "plot_certified_accuracy",
    "plot_certified_ade_curve",
    "plot_scene",
    "plot_variance_roc",
    "plot_variance_vs_error",
    "roc_curve",
]

# ---------------------------------------------------------------------------------- helpers
#: the certified curve's x-axis runs to this times the largest grid radius
CURVE_MARGIN = 1.15


def _radii_and_values(radii: Any, values: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    r = _shape(_np(radii, "radii"), "radii", "[R]", 1)
    v = _np(values, name)
    if v.ndim == 1:
        v = v[None]
    if v.ndim != 2 or v.shape[1] != r.shape[0]:
        raise ValueError(
            f"plots: {name}: expected shape [B, R={r.shape[0]}] (one column per radius), got {tuple(v.shape)}"
        )
    if not np.isfinite(r).all() or (r < 0).any() or (np.diff(r) <= 0).any():
        raise ValueError(
            f"plots: radii: expected increasing, finite, non-negative whitened radii, got {r.tolist()}"
        )
    return r, v


def _metres_axis(ax: Axes, radii: np.ndarray, radii_m: Any) -> None:
    """A secondary x axis in metres on top, for noise models where metres = rho * scale."""
    rm = _np(radii_m, "radii_m")
    if rm.shape != radii.shape:
        raise ValueError(
            f"plots: radii_m: expected shape [R={radii.shape[0]}] like radii, got {tuple(rm.shape)}"
        )
    nz = radii > 0
    if not nz.any():
        return
    scale = rm[nz] / radii[nz]
    if not np.allclose(scale, scale[0], rtol=1e-4) or not np.allclose(rm[~nz], 0.0):
        raise ValueError(
            "plots: radii_m: expected metres proportional to the whitened radii "
            f"(radii_m = sigma * radii), got radii={radii.tolist()} radii_m={rm.tolist()}"
        )
    s = float(scale[0])

    def metres(x: Any) -> Any:
        return x * s

    def whitened(m: Any) -> Any:
        return m / s

    sec = ax.secondary_xaxis("top", functions=(metres, whitened))
    sec.set_xlabel("radius [m]")


def _quantiles_with_inf(values: np.ndarray, qs: Sequence[float]) -> np.ndarray:
    """Column-wise quantiles [len(qs), R] of [B, R] values where +inf means unbounded.

    NaNs are ignored; +inf is ordered above every finite value, so a quantile that falls on an
    unbounded scene is +inf (numpy's interpolation would turn inf - inf into NaN).
    """
    finite = np.isfinite(values)
    big = np.nanmax(np.where(finite, np.abs(values), 0.0)) if finite.any() else 0.0
    big = 10.0 * big + 1e6
    stand_in = np.where(np.isposinf(values), big, values)
    out = np.full((len(qs), values.shape[1]), np.nan)
    for j in range(values.shape[1]):
        col = stand_in[:, j]
        col = col[~np.isnan(col)]
        if col.size:
            out[:, j] = np.quantile(col, qs)
    out[out > big / 2] = np.inf
    return out


# ---------------------------------------------------------------------------------- scene view
def _per_scene(x: Any, name: str, index: int, B: int, shapes: str, base_ndim: int) -> np.ndarray:
    """Accept ``x`` with the batch dimension ([B, ...]) or without (the one scene)."""
    a = _np(x, name)
    if a.ndim == base_ndim + 1:
        if a.shape[0] != B:
            raise ValueError(f"plots: {name}: expected {shapes}, got {tuple(a.shape)} (B={B} scenes)")
        a = a[index]
    return a


def _box(certificate: Any, index: int, radius_index: int, T: int) -> tuple[np.ndarray, np.ndarray, bool, str]:
    """(lower [T, 2], upper [T, 2], abstained, label) from a Certificate or a (lower, upper) pair."""
    if isinstance(certificate, tuple):
        lo, hi = (_np(c, "certificate") for c in certificate)
        abstained, label = False, "certified tube"
        if lo.ndim == 4:  # [B, R, T, 2]
            lo, hi = lo[index, radius_index], hi[index, radius_index]
    else:
        lo = _np(certificate.lower, "certificate.lower")
        hi = _np(certificate.upper, "certificate.upper")
        _shape(lo, "certificate.lower", "[B, R, T, 2]", 4, 2)
        if not 0 <= index < lo.shape[0]:
            raise ValueError(f"plots: certificate: scene index {index} out of range for B={lo.shape[0]}")
        if not -lo.shape[1] <= radius_index < lo.shape[1]:
            raise ValueError(f"plots: radius_index {radius_index} out of range for R={lo.shape[1]} radii")
        lo, hi = lo[index, radius_index], hi[index, radius_index]
        abstain = getattr(certificate, "abstain", None)
        abstained = (
            bool(_np(abstain, "certificate.abstain")[index, radius_index]) if abstain is not None else False
        )
        rho = float(_np(certificate.radii, "certificate.radii")[radius_index])
        label = f"certified tube (rho={rho:.3g}"
        radii_m = getattr(certificate, "radii_m", None)
        if radii_m is not None:
            label += f", {float(_np(radii_m, 'certificate.radii_m')[radius_index]):.3g} m"
        label += ")"
    if lo.shape != (T, 2) or hi.shape != (T, 2):
        raise ValueError(
            f"plots: certificate: expected boxes [T={T}, 2] for the scene, got {lo.shape} and {hi.shape}"
        )
    return lo, hi, abstained, label


def _draw_others(ax: Axes, past: np.ndarray, future: np.ndarray, tgt: int, names: Sequence[str]) -> None:
    """Every agent but the target: past solid, future dotted, grey, named at its last position."""
    for a in range(past.shape[0]):
        if a == tgt:
            continue
        # every agent carries the label: the legend keeps one visible entry (_legend_of_visible)
        ax.plot(
            past[a, :, 0], past[a, :, 1], "-", color=OTHER_COLOR, lw=1.5, label="other agents (past / future)"
        )
        ax.plot(future[a, :, 0], future[a, :, 1], ":", color=OTHER_COLOR, lw=1.0)
        if np.isfinite(past[a, -1]).all():
            ax.annotate(names[a], past[a, -1], fontsize=8, color=OTHER_COLOR)


def _draw_tube(ax: Axes, certificate: Any, index: int, radius_index: int, T: int) -> list[np.ndarray]:
    """The certified boxes of one scene (one Rectangle per finite step), or the abstention as text;
    returns the box corners for the view's extent ([] when it abstains)."""
    lo, hi, abstained, tube_label = _box(certificate, index, radius_index, T)
    if abstained:
        ax.text(
            0.02,
            0.02,
            f"abstained: {tube_label.replace('certified tube ', '')}",
            transform=ax.transAxes,
            color=TUBE_COLOR,
            fontsize=8,
        )
        return []
    labelled = False
    for t in range(T):
        if not (np.isfinite(lo[t]).all() and np.isfinite(hi[t]).all()):
            continue
        ax.add_patch(
            Rectangle(
                tuple(lo[t]),
                hi[t, 0] - lo[t, 0],
                hi[t, 1] - lo[t, 1],
                facecolor=TUBE_COLOR,
                edgecolor=TUBE_COLOR,
                alpha=0.18,
                lw=0.8,
                label=None if labelled else tube_label,
            )
        )
        labelled = True
    return [lo, hi]


def _draw_prediction(
    ax: Axes, pred: Any, name: str, color: str, label: str, index: int, B: int, T: int
) -> np.ndarray:
    """K thin lines of one scene's predicted samples ([K, T, 2], [T, 2] or [B, K, T, 2]); returns
    the points [K * T, 2] for the view's extent."""
    p = _per_scene(pred, name, index, B, "[K, T, 2], [T, 2] or [B, K, T, 2]", 3)
    if p.ndim == 2:
        p = p[None]
    if p.ndim != 3 or p.shape[1:] != (T, 2):
        raise ValueError(
            f"plots.plot_scene: {name}: expected shape [K, T={T}, 2] or [T={T}, 2], got {tuple(p.shape)}"
        )
    alpha = 1.0 if p.shape[0] == 1 else max(0.25, 1.0 / math.sqrt(p.shape[0]))
    for k in range(p.shape[0]):
        ax.plot(
            p[k, :, 0], p[k, :, 1], "-", color=color, lw=1.2, alpha=alpha, label=label if k == 0 else None
        )
    return p.reshape(-1, 2)


def _draw_attacked(ax: Axes, attacked_past: Any, index: int, B: int, H: int) -> np.ndarray:
    """The attacked target past of one scene ([H, 2], [B, H, 2] or an AttackResult); returns it."""
    if hasattr(attacked_past, "scenes") and isinstance(attacked_past.scenes, Scenes):
        attacked_past = attacked_past.scenes.target_past
    ap = _per_scene(attacked_past, "attacked_past", index, B, "[H, 2] or [B, H, 2]", 2)
    if ap.shape != (H, 2):
        raise ValueError(f"plots.plot_scene: attacked_past: expected shape [H={H}, 2], got {tuple(ap.shape)}")
    ax.plot(ap[:, 0], ap[:, 1], "x--", color=ATTACK_COLOR, lw=1.2, ms=5, zorder=5, label="attacked past")
    return ap


def plot_scene(
    scenes: Scenes,
    index: int,
    *,
    base_pred: Any = None,
    smoothed_pred: Any = None,
    attacked_past: Any = None,
    certificate: Any = None,
    radius_index: int = 0,
    ax: Axes | None = None,
    title: str | None = None,
    focus: str = "target",
) -> Figure:
    """One scene in metres: every agent's past, the target's truth, predictions, attack and tube.

    Parameters
    ----------
    scenes : Scenes
        The batch; scene ``index`` is drawn (its target highlighted, other agents in grey).
    base_pred, smoothed_pred : tensor [K, T, 2] or [T, 2] (or [B, K, T, 2]), optional
        The base and the smoothed predictor's samples for the scene (K thin lines each).
    attacked_past : tensor [H, 2] (or [B, H, 2]), or an ``attacks.AttackResult``, optional
        The attacked target past; from a result, ``result.scenes.target_past[index]`` is used.
    certificate : ``certify.certificate.Certificate`` or a pair (lower, upper) of [T, 2], optional
        The certified tube: one ``Rectangle`` per future step with corners lower[t] and upper[t]
        (from ``certificate.lower/upper[index, radius_index]``). Steps with a non-finite bound draw
        no box, and an abstention at that radius is written on the axes instead of the tube.
    focus : "target" (default) or "all"
        "target" fits the view to the target's past, future, predictions, attack and tube (other
        agents are clipped at the border); "all" shows every agent in full.
    """
    if focus not in ("target", "all"):
        raise ValueError(f"plots.plot_scene: focus: expected 'target' or 'all', got {focus!r}")
    if not isinstance(scenes, Scenes):
        raise ValueError(
            f"plots.plot_scene: scenes: expected a trajectories.Scenes, got {type(scenes).__name__}"
        )
    B = scenes.B
    if not -B <= index < B:
        raise ValueError(f"plots.plot_scene: index {index} out of range for B={B} scenes")
    index %= B
    s = scenes[index]
    past = _np(s.past[0], "scenes.past")  # [A, H, 2]
    future = _np(s.future[0], "scenes.future")  # [A, T, 2]
    tgt = int(s.target_index[0])
    names = s.agent_names or tuple(f"agent {a}" for a in range(s.A))
    H, T = s.H, s.T

    fig, ax = _new_axes(ax)
    _draw_others(ax, past, future, tgt, names)
    extent = [past[tgt], future[tgt]]
    if certificate is not None:
        extent += _draw_tube(ax, certificate, index, radius_index, T)
    tp = past[tgt]
    ax.plot(
        tp[:, 0],
        tp[:, 1],
        "o-",
        color=TARGET_COLOR,
        lw=2.5,
        ms=4,
        zorder=4,
        label=f"target past ({names[tgt]})",
    )
    truth = future[tgt]
    ax.plot(truth[:, 0], truth[:, 1], "--", color=TRUTH_COLOR, lw=2.0, zorder=4, label="ground truth future")
    for pred, name, color, label in (
        (base_pred, "base_pred", BASE_COLOR, "base prediction"),
        (smoothed_pred, "smoothed_pred", SMOOTH_COLOR, "smoothed prediction"),
    ):
        if pred is not None:
            extent.append(_draw_prediction(ax, pred, name, color, label, index, B, T))
    if attacked_past is not None:
        extent.append(_draw_attacked(ax, attacked_past, index, B, H))

    ax.set_aspect("equal", adjustable="datalim")
    pts = np.concatenate([e.reshape(-1, 2) for e in extent])
    pts = pts[np.isfinite(pts).all(axis=1)]
    if focus == "target" and len(pts):
        low, high = pts.min(axis=0), pts.max(axis=0)
        margin = np.maximum(0.15 * (high - low).max(), 1.0)
        ax.ignore_existing_data_limits = True  # other agents may lie outside the view
        ax.update_datalim(np.stack([low - margin, high + margin]))
    ax.autoscale_view()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if title is None:
        sid = int(s.scene_id[0]) if s.scene_id is not None else index
        title = f"scene {sid}"
    ax.set_title(title)
    _legend_of_visible(ax)
    ax.grid(True, alpha=0.3)
    return fig


def _legend_of_visible(ax: Axes) -> None:
    """A legend of the lines with at least one point inside the view (the view fits the target, so
    other agents can lie outside it: their entry would name nothing the reader sees)."""
    ax.apply_aspect()  # the limits an equal aspect gives at drawing time (wider than the data's)
    (x0, x1), (y0, y1) = sorted(ax.get_xlim()), sorted(ax.get_ylim())
    keep: list[tuple[Any, str]] = []
    for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
        if any(label == k for _, k in keep):
            continue
        if hasattr(handle, "get_xydata"):
            xy = np.asarray(handle.get_xydata(), dtype=np.float64).reshape(-1, 2)
            inside = (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
            if not inside.any():
                continue
        keep.append((handle, label))
    if keep:
        ax.legend(*zip(*keep, strict=True), fontsize=8, loc="best")


# ---------------------------------------------------------------------------------- certified curves
def _attack_sets(attack_points: Any) -> list[tuple[str, np.ndarray, np.ndarray]]:
    if isinstance(attack_points, Mapping) or (hasattr(attack_points, "ndim") and attack_points.ndim == 2):
        attack_points = [attack_points]
    out = []
    for i, pts in enumerate(attack_points):
        if isinstance(pts, Mapping):
            missing = [k for k in ("whitened_norm", "ade") if k not in pts]
            if missing:
                raise ValueError(
                    f"plots: attack_points[{i}]: missing key(s) {missing}; expected a dict with "
                    "'whitened_norm' [B], 'ade' [B] and optionally 'label'"
                )
            rho, ade = _np(pts["whitened_norm"], "whitened_norm"), _np(pts["ade"], "ade")
            label = str(pts.get("label", f"attack {i}"))
        else:
            arr = _np(pts, f"attack_points[{i}]")
            if arr.ndim != 2 or arr.shape[1] != 2:
                raise ValueError(
                    f"plots: attack_points[{i}]: expected a dict or an array [B, 2] of "
                    f"(whitened norm, ADE) rows, got shape {tuple(arr.shape)}"
                )
            rho, ade, label = arr[:, 0], arr[:, 1], f"attack {i}"
        rho, ade = rho.reshape(-1), ade.reshape(-1)
        if rho.shape != ade.shape:
            raise ValueError(
                f"plots: attack_points[{i}] ({label}): whitened_norm {rho.shape} and ade "
                f"{ade.shape} must have one value per scene each"
            )
        out.append((label, rho, ade))
    return out


def plot_certified_ade_curve(
    radii: Any,
    certified_ade: Any,
    *,
    attack_points: Any = None,
    radii_m: Any = None,
    ax: Axes | None = None,
    title: str | None = "certified ADE bound versus radius",
) -> Figure:
    """Certified ADE bound over the whitened radius: median over scenes, interquartile band, attacks.

    Parameters
    ----------
    radii : [R] whitened radii rho of the certificate grid.
    certified_ade : [B, R] certified ADE bound per scene and radius (``Certificate.certified_ade``,
        DESIGN 6.4); +inf (abstention / unbounded box) is ordered above every finite bound, so the
        median or quartile is unbounded (and not drawn) where it falls on such a scene.
    attack_points : optional, a dict or a list of dicts ``{"whitened_norm": [B], "ade": [B],
        "label": str}`` (e.g. transfer and adaptive attacks: each scene's ||delta||_w and the
        empirical ADE there), or arrays [B, 2] of (whitened norm, ADE). One scatter per set; points
        with a non-finite norm (a noise-free coordinate moved) cannot be placed and are counted in
        the label.
    radii_m : [R], optional, the radii in metres (position noise: sigma * rho) for a top axis.

    The curve and the band are steps drawn to the left of each grid radius: on (rho_{j-1}, rho_j]
    they show the bound certified at rho_j, which holds for every radius up to rho_j, so no point
    of the drawing claims more than a certificate states. Radii where the median is unbounded
    are shaded grey.
    """
    r, v = _radii_and_values(radii, certified_ade, "certified_ade")
    sets = _attack_sets(attack_points) if attack_points is not None else []
    # the legend sits under the axes, one line per entry: the figure grows with it, so that the
    # plot keeps >= ~3 inches of height however many attacks are listed
    fig, ax = _new_axes(ax, figsize=(6.4, 4.0 + 0.22 * (3 + len(sets))))
    q25, q50, q75 = _quantiles_with_inf(v, (0.25, 0.5, 0.75))

    def drawable(x):
        return np.where(np.isfinite(x), x, np.nan)

    # steps drawn "pre": on (rho_j-1, rho_j] the curve shows the bound certified at rho_j, which
    # covers every radius up to rho_j (straight lines would claim values nothing certifies)
    ax.fill_between(
        r,
        drawable(q25),
        drawable(q75),
        step="pre",
        color=TUBE_COLOR,
        alpha=0.25,
        lw=0,
        label="interquartile range over scenes",
    )
    ax.plot(
        r,
        drawable(q50),
        "o-",
        drawstyle="steps-pre",
        color=TUBE_COLOR,
        lw=2,
        ms=3,
        label=f"median certified ADE (B={v.shape[0]})",
    )
    unbounded = np.flatnonzero(~np.isfinite(q50))
    for n_drawn, j in enumerate(unbounded):
        ax.axvspan(
            r[j - 1] if j > 0 else r[j],
            r[j],
            color=OTHER_COLOR,
            alpha=0.15,
            lw=0,
            label=None if n_drawn else "median unbounded (abstentions)",
        )
    # the x-axis is the certificate's: attacks far beyond the grid would squeeze the curve into a
    # sliver, so they are drawn at the right edge (marker ">") and counted in their label
    x_max = CURVE_MARGIN * float(r.max()) if r.size and r.max() > 0 else 1.0
    if sets:
        markers = ["x", "+", "^", "s", "v", "D"]
        colors = [ATTACK_COLOR, "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray"]
        for i, (label, rho, ade) in enumerate(sets):
            ok = np.isfinite(rho) & np.isfinite(ade)
            far = ok & (rho > x_max)
            notes = []
            if (~ok).any():
                notes.append(f"{int((~ok).sum())} with infinite norm not shown")
            if far.any():
                notes.append(f"{int(far.sum())} beyond rho = {x_max:.3g} drawn at the edge (>)")
            if notes:
                label = f"{label} ({'; '.join(notes)})"
            color = colors[i % len(colors)]
            near = ok & ~far
            ax.scatter(
                rho[near],
                ade[near],
                marker=markers[i % len(markers)],
                color=color,
                s=22,
                label=label,
                zorder=3,
            )
            if far.any():
                ax.scatter(
                    np.full(int(far.sum()), x_max),
                    ade[far],
                    marker=">",
                    color=color,
                    s=22,
                    zorder=3,
                    clip_on=False,
                )
    if radii_m is not None:
        _metres_axis(ax, r, radii_m)
    ax.set_xlabel("whitened radius rho")
    ax.set_ylabel("ADE [m]")
    ax.set_xlim(0, x_max)
    ax.set_ylim(bottom=0)
    if title:
        ax.set_title(title)
    _legend_below(ax)
    ax.grid(True, alpha=0.3)
    return fig


def _legend_below(ax: Axes, fontsize: int = 8, ncol: int = 1) -> None:
    """The legend under the axes (never over the data), only the entries drawn in them; one column
    by default (as wide as its longest entry, so the axes keep their width)."""
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(
            handles,
            labels,
            fontsize=fontsize,
            loc="upper center",
            bbox_to_anchor=(0.5, -0.14),
            ncol=ncol,
            frameon=False,
        )


def plot_certified_accuracy(
    radii: Any,
    certified_ade: Any,
    tolerances: Sequence[float] = (0.5, 1.0, 2.0),
    *,
    abstain: Any = None,
    radii_m: Any = None,
    ax: Axes | None = None,
    title: str | None = "certified accuracy",
) -> Figure:
    """Share of scenes whose certified ADE bound is at most each tolerance, over the radius.

    The "certified accuracy" curve of the smoothing literature: for tolerance tau and radius rho,
    the fraction of the B scenes with ``certified_ade[b, rho] <= tau``. Non-finite bounds and, when
    ``abstain`` [B, R] is given, abstentions count as not certified (the denominator stays B).
    Drawn as steps to the left of each grid radius (the share certified at rho_j holds on
    (rho_{j-1}, rho_j]), like :func:`plot_certified_ade_curve`.
    """
    r, v = _radii_and_values(radii, certified_ade, "certified_ade")
    if abstain is not None:
        ab = _np(abstain, "abstain").astype(bool)
        if ab.shape != v.shape:
            raise ValueError(
                f"plots: abstain: expected shape [B, R]={v.shape} like certified_ade, got {ab.shape}"
            )
    else:
        ab = np.zeros(v.shape, dtype=bool)
    tols = [float(t) for t in tolerances]
    if not tols or any(not (t > 0) for t in tols):
        raise ValueError(
            f"plots: tolerances: expected positive ADE tolerances in metres, got {list(tolerances)}"
        )
    fig, ax = _new_axes(ax)
    certified = np.isfinite(v) & ~ab
    for tol in tols:
        share = (certified & (v <= tol)).mean(axis=0)
        ax.plot(r, share, "o-", drawstyle="steps-pre", ms=3, lw=1.8, label=f"certified ADE <= {tol:g} m")
    if radii_m is not None:
        _metres_axis(ax, r, radii_m)
    ax.set_xlabel("whitened radius rho")
    ax.set_ylabel(f"share of scenes certified (of B={v.shape[0]})")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlim(left=0)
    if title:
        ax.set_title(title)
    _legend_below(ax)  # a legend inside would cover the lines at share 0 or 1
    ax.grid(True, alpha=0.3)
    return fig


# ---------------------------------------------------------------------------------- study lines
_STUDY_KEYS = ("model", "smoothing", "sigma", "applied", "d_max")


def _setting(row: Mapping[str, Any]) -> tuple[str, float, str]:
    """(smoothing, sigma, applied) of a study row; every unsmoothed row is ("none", 0, "")."""
    smoothing, sigma = row["smoothing"], row["sigma"]
    sigma = 0.0 if sigma is None else float(sigma)
    if smoothing in (None, "", "none") or sigma == 0.0 or math.isnan(sigma):
        return ("none", 0.0, "")
    return (str(smoothing), sigma, str(row["applied"]))


def _setting_label(setting: tuple[str, float, str]) -> str:
    smoothing, sigma, applied = setting
    return "no smoothing" if smoothing == "none" else f"{smoothing} sigma={sigma:g} ({applied})"


def plot_ade_vs_dmax(
    rows: Any,
    *,
    value: str = "ade",
    split_by: str = "model",
    title: str | None = "ADE versus attack budget d_max",
) -> Figure:
    """The study's lines: ``value`` (default ADE, metres) over d_max, one line per smoothing setting.

    Parameters
    ----------
    rows : a list of dicts (or anything with ``to_dict("records")``, e.g. a DataFrame) with keys
        ``model, smoothing, sigma, applied, d_max`` and ``value``. A setting is (smoothing, sigma,
        applied); rows without smoothing (``smoothing="none"`` or sigma 0/None/NaN) form one line,
        whatever their ``applied``. One subplot per distinct ``split_by`` value (default: per
        model), sharing the y axis. Colour encodes (smoothing, sigma), the line style ``applied``.
    Raises ``ValueError`` on a missing key or when two rows give the same panel, setting and d_max.
    """
    if hasattr(rows, "to_dict"):
        rows = rows.to_dict("records")
    rows = list(rows)
    if not rows:
        raise ValueError("plots.plot_ade_vs_dmax: rows: expected at least one row")
    for i, row in enumerate(rows):
        missing = [k for k in dict.fromkeys((*_STUDY_KEYS, value, split_by)) if k not in row]
        if missing:
            raise ValueError(
                f"plots.plot_ade_vs_dmax: row {i}: missing key(s) {missing}; expected keys "
                f"{list(_STUDY_KEYS) + [value]}"
            )
    panels = list(dict.fromkeys(str(row[split_by]) for row in rows))
    settings = list(dict.fromkeys(_setting(r) for r in rows))
    colours = list(dict.fromkeys(s[:2] for s in settings))
    modes = list(dict.fromkeys(s[2] for s in settings if s[0] != "none"))
    palette = [
        "black",
        "tab:blue",
        "tab:orange",
        "tab:green",
        "tab:red",
        "tab:purple",
        "tab:brown",
        "tab:pink",
        "tab:olive",
        "tab:cyan",
    ]
    styles = ["-", "--", "-.", ":"]

    fig = Figure(figsize=(5.2 * len(panels), 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(panels), sharey=True, squeeze=False)[0]
    for ax, panel in zip(axes, panels):
        lines: dict[tuple[str, float, str], dict[float, float]] = {}
        for i, row in enumerate(rows):
            if str(row[split_by]) != panel:
                continue
            setting, d = _setting(row), float(row["d_max"])
            if d in lines.setdefault(setting, {}):
                raise ValueError(
                    f"plots.plot_ade_vs_dmax: row {i}: a second value for {split_by}={panel!r}, "
                    f"{_setting_label(setting)}, d_max={d:g}; filter the rows to one value per "
                    "setting and d_max"
                )
            lines[setting][d] = float(row[value])
        for setting in settings:
            if setting not in lines:
                continue
            xs = sorted(lines[setting])
            colour = palette[colours.index(setting[:2]) % len(palette)]
            style = "-" if setting[0] == "none" else styles[modes.index(setting[2]) % len(styles)]
            ax.plot(
                xs,
                [lines[setting][x] for x in xs],
                style,
                marker="o",
                ms=3,
                color=colour,
                lw=1.6,
                label=_setting_label(setting),
            )
        ax.set_title(f"{split_by} = {panel}")
        ax.set_xlabel("d_max [m]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    axes[0].set_ylabel(f"{value} [m]")
    if title:
        fig.suptitle(title)
    return fig
