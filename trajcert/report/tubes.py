"""The certified tube on the scene (issue 12, item 1): boxes per radius, the robust conformal tube,
the ego's future with its footprint, and the certified collision status per radius.

Like :mod:`trajcert.report.figures`, the function returns a :class:`matplotlib.figure.Figure`
built on an Agg canvas (never ``pyplot``), or draws on a given ``ax``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Circle, FancyBboxPatch, Rectangle

from certify.certificate import Certificate
from certify.conformal import RobustTube
from trajcert.report.figures import (
    ATTACK_COLOR,
    TARGET_COLOR,
    TRUTH_COLOR,
    TUBE_COLOR,
    _legend_below,
    _new_axes,
    _np,
)
from trajectories.scene import Scenes

__all__ = ["EGO_COLOR", "ROBUST_COLOR", "plot_tube", "scene_legend"]

EGO_COLOR = "tab:olive"
ROBUST_COLOR = "tab:cyan"


def _radius_label(cert: Certificate, j: int) -> str:
    label = f"rho={cert.radii[j]:.3g}"
    if cert.radii_m is not None:
        label += f" ({cert.radii_m[j]:.3g} m)"
    return label


def _draw_boxes(ax: Axes, cert: Certificate, index: int, radii: list[int], status: Any) -> list[np.ndarray]:
    pts: list[np.ndarray] = []
    for rank, j in enumerate(sorted(radii, reverse=True)):  # largest first, underneath
        lo, hi = cert.lower[index, j], cert.upper[index, j]
        label = f"certified tube, {_radius_label(cert, j)}"
        if status is not None:
            label += f": {np.asarray(status)[index, j]}"
        if cert.abstain[index, j]:
            ax.plot([], [], color=TUBE_COLOR, label=f"{label} (abstained)")
            continue
        shade = 0.12 + 0.2 * rank / max(1, len(radii) - 1)
        for t in range(cert.T):
            if np.isfinite(lo[t]).all() and np.isfinite(hi[t]).all():
                ax.add_patch(
                    Rectangle(
                        tuple(lo[t]),
                        *(hi[t] - lo[t]),
                        facecolor=TUBE_COLOR,
                        edgecolor=TUBE_COLOR,
                        alpha=shade,
                        lw=0.6,
                        label=label if t == 0 else None,
                    )
                )
                pts += [lo[t], hi[t]]
    return pts


def _draw_robust(ax: Axes, robust: RobustTube, index: int) -> list[np.ndarray]:
    pts: list[np.ndarray] = []
    lo, hi = robust.certificate.lower[index, 0], robust.certificate.upper[index, 0]
    label = f"robust region (level {robust.level:.2f}, {_radius_label(robust.certificate, 0)})"
    for t, pad in enumerate(robust.margin):
        if np.isfinite(lo[t]).all() and np.isfinite(hi[t]).all() and np.isfinite(pad):
            w, h = (float(v) for v in hi[t] - lo[t])
            ax.add_patch(
                FancyBboxPatch(
                    tuple(lo[t]),
                    w,
                    h,
                    boxstyle=f"round,pad={pad}",
                    facecolor="none",
                    edgecolor=ROBUST_COLOR,
                    lw=0.9,
                    label=label if t == 0 else None,
                )
            )
            pts += [lo[t] - pad, hi[t] + pad]
    return pts


def _step_boxes(cert: Certificate, index: int, radii: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Per future step the union's bounding box of the drawn radii's finite boxes: lower, upper [T, 2]
    (NaN where no drawn radius has a finite box at that step)."""
    lo = np.full((cert.T, 2), np.nan)
    hi = np.full((cert.T, 2), np.nan)
    for j in radii:
        if cert.abstain[index, j]:
            continue
        lj, hj = _np(cert.lower[index, j], "lower"), _np(cert.upper[index, j], "upper")
        ok = np.isfinite(lj).all(axis=1) & np.isfinite(hj).all(axis=1)
        lo[ok] = np.fmin(lo[ok], lj[ok])
        hi[ok] = np.fmax(hi[ok], hj[ok])
    return lo, hi


def _draw_ego(
    ax: Axes,
    ego_future: Any,
    index: int,
    T: int,
    r_ego: float | None,
    boxes: tuple[np.ndarray, np.ndarray],
    truth: np.ndarray,
    target_pts: np.ndarray,
) -> np.ndarray:
    """The ego's future (and footprints). Its point closest to the target at the same step (to the
    tube's box there, or to the true position where no box is finite) is returned for the view to
    keep when that gap is at most the target's own extent ``target_pts`` [N, 2] (at least 2 m);
    farther, the view stays the target's ([2] NaN returned) and the legend says where the ego was."""
    ego = _np(ego_future, "ego_future")
    ego = ego[index] if ego.ndim == 3 else ego
    if ego.shape != (T, 2):
        raise ValueError(f"plot_tube: ego_future: expected [T={T}, 2] for the scene, got {ego.shape}")
    lo, hi = boxes
    boxed = np.isfinite(lo).all(axis=1)
    gap = np.where(
        boxed[:, None], np.maximum(np.maximum(lo - ego, ego - hi), 0.0), np.abs(ego - truth)
    )  # [T, 2] per-axis gap to the box (0 inside) or to the true position
    dist = np.linalg.norm(gap, axis=1)
    dist[~np.isfinite(dist)] = np.inf
    t = int(np.argmin(dist))
    pts = target_pts[np.isfinite(target_pts).all(axis=1)]
    extent = max(float(np.ptp(pts, axis=0).max()) if len(pts) else 0.0, 2.0)
    shown = bool(dist[t] <= extent)
    label = "ego future"
    if np.isfinite(dist[t]):
        where = "the tube" if boxed[t] else "the truth"
        label += f" ({'' if shown else 'off view; '}closest {dist[t]:.3g} m to {where}, step {t + 1})"
    ax.plot(ego[:, 0], ego[:, 1], "s-", color=EGO_COLOR, lw=1.5, ms=3, zorder=4, label=label)
    for k, e in enumerate(ego):
        if r_ego and np.isfinite(e).all():
            ax.add_patch(
                Circle(
                    tuple(e),
                    r_ego,
                    facecolor="none",
                    edgecolor=EGO_COLOR,
                    lw=0.6,
                    label=f"ego footprint (r={r_ego:g} m)" if k == 0 and shown else None,
                )
            )
    return ego[t] if shown else np.full(2, np.nan)


def plot_tube(
    scenes: Scenes,
    index: int,
    certificate: Certificate,
    *,
    radius_indices: Sequence[int] | None = None,
    robust: RobustTube | None = None,
    ego_future: Any = None,
    r_ego: float | None = None,
    status: np.ndarray | None = None,
    attacked_past: Any = None,
    ax: Axes | None = None,
    title: str | None = None,
) -> Figure:
    """The target's past and true future with the certified tube of scene ``index``.

    ``certificate`` [B, R, T, 2]: one translucent box per future step for each radius in
    ``radius_indices`` (default all; larger radii lighter). ``robust``: the robust conformal tube of
    the same scenes, drawn at its first radius as rounded boxes (each box dilated by ``tau w_t``).
    ``ego_future`` [B, T, 2] or [T, 2]: the ego's planned / recorded path, with discs of radius
    ``r_ego`` at each step when given. ``status`` [B, R] (from ``certify.tubes.collision_status``)
    is written in the legend per radius. ``attacked_past`` [B, H, 2] or [H, 2]: the input the
    certificate was computed at, when attacked.

    The view fits the target (tube, past, true future, attacked past) and, when it is no farther than
    the target's own extent (at least 2 m), the ego's point closest to the target at the same step;
    the rest of the ego's path may run off the view (a far-away ego would otherwise shrink the target
    to a few pixels), and the ego's legend entry states that closest gap (and, for an ego outside the
    view, says so).
    """
    if not isinstance(scenes, Scenes):
        raise ValueError(f"plot_tube: scenes: expected a trajectories.Scenes, got {type(scenes).__name__}")
    if certificate.B != scenes.B or certificate.T != scenes.T:
        raise ValueError(
            f"plot_tube: certificate has B={certificate.B}, T={certificate.T}; expected the scenes' "
            f"B={scenes.B}, T={scenes.T}"
        )
    if not -scenes.B <= index < scenes.B:
        raise ValueError(f"plot_tube: index {index} out of range for B={scenes.B} scenes")
    index %= scenes.B
    radii = list(range(certificate.R)) if radius_indices is None else [int(j) for j in radius_indices]
    fig, ax = _new_axes(ax, figsize=(6.4, 5.6))  # room for the legend under the axes
    pts = _draw_boxes(ax, certificate, index, radii, status)
    if robust is not None:
        pts += _draw_robust(ax, robust, index)
    tp = _np(scenes.target_past[index], "scenes.target_past")
    truth = _np(scenes.target_future[index], "scenes.target_future")
    ax.plot(tp[:, 0], tp[:, 1], "o-", color=TARGET_COLOR, lw=2.0, ms=3, zorder=4, label="target past")
    ax.plot(truth[:, 0], truth[:, 1], "--", color=TRUTH_COLOR, lw=1.8, zorder=4, label="ground truth future")
    pts += list(tp) + list(truth)
    if attacked_past is not None:
        ap = _np(attacked_past, "attacked_past")
        ap = ap[index] if ap.ndim == 3 else ap
        ax.plot(ap[:, 0], ap[:, 1], "x--", color=ATTACK_COLOR, lw=1.0, ms=4, zorder=5, label="attacked past")
        pts += list(ap)
    if ego_future is not None:
        target_pts = np.asarray(pts, dtype=float).reshape(-1, 2)
        boxes = _step_boxes(certificate, index, radii)
        pts.append(_draw_ego(ax, ego_future, index, scenes.T, r_ego, boxes, truth, target_pts))
    arr = np.asarray(pts, dtype=float).reshape(-1, 2)
    arr = arr[np.isfinite(arr).all(axis=1)]
    if arr.size:
        low, high = arr.min(axis=0), arr.max(axis=0)
        margin = max(0.1 * float((high - low).max()), 1.0)
        ax.ignore_existing_data_limits = True  # the view is the target's (the ego's path may run off it)
        ax.update_datalim(np.stack([low - margin, high + margin]))
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    sid = int(scenes.scene_id[index]) if scenes.scene_id is not None else index
    ax.set_title(title if title is not None else f"scene {sid}: certified tube")
    scene_legend(ax)
    ax.grid(True, alpha=0.3)
    return fig


def scene_legend(ax: Axes) -> None:
    """A scene's legend under the axes in two columns (inside, 'best' placed it over the tube or the
    true future); call it again after drawing more lines."""
    _legend_below(ax, fontsize=7, ncol=2)
