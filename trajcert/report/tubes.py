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
from trajcert.report.figures import ATTACK_COLOR, TARGET_COLOR, TRUTH_COLOR, TUBE_COLOR, _new_axes, _np
from trajectories.scene import Scenes

__all__ = ["EGO_COLOR", "ROBUST_COLOR", "plot_tube"]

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


def _draw_ego(ax: Axes, ego_future: Any, index: int, T: int, r_ego: float | None) -> list[np.ndarray]:
    ego = _np(ego_future, "ego_future")
    ego = ego[index] if ego.ndim == 3 else ego
    if ego.shape != (T, 2):
        raise ValueError(f"plot_tube: ego_future: expected [T={T}, 2] for the scene, got {ego.shape}")
    ax.plot(ego[:, 0], ego[:, 1], "s-", color=EGO_COLOR, lw=1.5, ms=3, zorder=4, label="ego future")
    for t, e in enumerate(ego):
        if r_ego and np.isfinite(e).all():
            ax.add_patch(
                Circle(
                    tuple(e),
                    r_ego,
                    facecolor="none",
                    edgecolor=EGO_COLOR,
                    lw=0.6,
                    label=f"ego footprint (r={r_ego:g} m)" if t == 0 else None,
                )
            )
    return list(ego)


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
    fig, ax = _new_axes(ax)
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
        pts += _draw_ego(ax, ego_future, index, scenes.T, r_ego)
    arr = np.asarray(pts, dtype=float).reshape(-1, 2)
    arr = arr[np.isfinite(arr).all(axis=1)]
    if arr.size:
        low, high = arr.min(axis=0), arr.max(axis=0)
        margin = max(0.1 * float((high - low).max()), 1.0)
        ax.update_datalim(np.stack([low - margin, high + margin]))
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    sid = int(scenes.scene_id[index]) if scenes.scene_id is not None else index
    ax.set_title(title if title is not None else f"scene {sid}: certified tube")
    ax.legend(fontsize=7, loc="best")
    ax.grid(True, alpha=0.3)
    return fig
