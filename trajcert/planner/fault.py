"""Who caused a collision: nuPlan's at-fault taxonomy beside the study's own rule (numpy only).

nuPlan (``no_ego_at_fault_collisions``, devkit metrics) classifies the first step at which the ego's
box touches a road user's box, in this order:

1. ``stopped-ego``: the ego's speed is at most ``stopped`` (0.05 m/s) -- not at fault;
2. ``stopped-track``: the road user's speed is at most ``stopped`` -- at fault;
3. ``active-rear``: the road user's centre lies more than 150 degrees away from the ego's heading,
   seen from the ego's rear axle (it came from behind) -- not at fault;
4. ``active-front``: the ego's front bumper (the box's front edge) touches the road user's box --
   at fault;
5. ``active-lateral``: anything else -- at fault only where the ego is in several lanes at once or
   off the drivable area (nuPlan reads that from the map).

The study's own rule (:func:`trajcert.planner.metrics.episode_metrics`) calls a collision
ego-caused unless the ego stands (speed <= 0.1 m/s) or the road user's centre lies behind the ego's
rear bumper. :func:`classify` returns both views plus where on the ego the boxes overlap.

Boxes are (x, y, heading, length, width) with (x, y) the centre; positions in metres.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["AT_FAULT", "box_corners", "classify", "clip_convex", "segment_touches"]

#: nuPlan's verdict per type; ``active-lateral`` is at fault only with the ego in several lanes or
#: off the drivable area (``classify``'s ``multiple_lanes``)
AT_FAULT = {
    "stopped-ego": False,
    "stopped-track": True,
    "active-rear": False,
    "active-front": True,
    "active-lateral": None,
}


def box_corners(x: float, y: float, heading: float, length: float, width: float) -> np.ndarray:
    """The box's corners [4, 2], counter-clockwise: front-left, rear-left, rear-right, front-right."""
    u = np.array([math.cos(heading), math.sin(heading)])
    v = np.array([-math.sin(heading), math.cos(heading)])
    c = np.array([x, y], dtype=np.float64)
    return np.array(
        [c + s * length / 2 * u + q * width / 2 * v for s, q in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    )


def _inside(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """> 0 where ``p`` [.., 2] lies left of the edge a -> b (inside a counter-clockwise polygon)."""
    return float((b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]))


def clip_convex(subject: np.ndarray, clip: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """The intersection [K, 2] of two convex counter-clockwise polygons (Sutherland-Hodgman); K = 0
    where they do not overlap (touching edges give a degenerate polygon of K >= 1 points)."""
    out = [np.asarray(p, dtype=np.float64) for p in subject]
    for i in range(len(clip)):
        a, b = clip[i], clip[(i + 1) % len(clip)]
        pts, out = out, []
        for j in range(len(pts)):
            p, q = pts[j], pts[(j + 1) % len(pts)]
            ip, iq = _inside(p, a, b) >= -eps, _inside(q, a, b) >= -eps
            if ip:
                out.append(p)
            if ip != iq:
                dp, dq = _inside(p, a, b), _inside(q, a, b)
                t = dp / (dp - dq) if dp != dq else 0.0
                out.append(p + t * (q - p))
        if not out:
            return np.zeros((0, 2))
    return np.array(out)


def segment_touches(p: np.ndarray, q: np.ndarray, polygon: np.ndarray, eps: float = 1e-9) -> bool:
    """Whether the segment p -> q meets the convex counter-clockwise ``polygon`` [K, 2] (Cyrus-Beck)."""
    t0, t1, d = 0.0, 1.0, np.asarray(q, dtype=np.float64) - np.asarray(p, dtype=np.float64)
    for i in range(len(polygon)):
        a, b = polygon[i], polygon[(i + 1) % len(polygon)]
        num = _inside(np.asarray(p, dtype=np.float64), a, b)  # >= 0 inside
        den = float((b[0] - a[0]) * d[1] - (b[1] - a[1]) * d[0])  # change of num along d
        if abs(den) < 1e-15:
            if num < -eps:
                return False
            continue
        t = -num / den
        if den > 0:
            t0 = max(t0, t)
        else:
            t1 = min(t1, t)
        if t0 > t1 + eps:
            return False
    return True


def classify(
    ego: tuple[float, float, float, float],
    ego_size: tuple[float, float],
    rear_axle: float,
    target: tuple[float, float, float, float],
    target_size: tuple[float, float],
    *,
    stopped: float = 0.05,
    standing: float = 0.1,
    behind_deg: float = 150.0,
    multiple_lanes: bool = False,
) -> dict[str, Any]:
    """One collision step seen both ways. ``ego`` / ``target`` = (x, y, heading, speed) of the centres
    (m, rad, m/s), ``ego_size`` / ``target_size`` = (length, width), ``rear_axle`` = distance from the
    ego's centre back to its rear axle (nuPlan measures the "behind" angle from there).

    Returns ``type`` (nuPlan's, see the module docstring), ``at_fault_nuplan`` (True / False;
    ``active-lateral`` is at fault only with ``multiple_lanes``), ``ego_caused_rule`` (the study's
    rule: not standing at ``standing`` m/s and not from behind the rear bumper), ``contact`` (where
    the boxes overlap on the ego: "front", "rear", "left", "right", from the overlap's centre in the
    ego's frame), ``contact_xy`` (that centre: metres ahead of / left of the ego's centre),
    ``ego_speed``, ``target_speed``, ``relative_heading_deg`` (target minus ego, in (-180, 180]).
    """
    ex, ey, eh, ev = (float(v) for v in ego)
    tx, ty, th, tv = (float(v) for v in target)
    e_box = box_corners(ex, ey, eh, *ego_size)
    t_box = box_corners(tx, ty, th, *target_size)
    u = np.array([math.cos(eh), math.sin(eh)])
    axle = np.array([ex, ey]) - rear_axle * u
    rel = np.array([tx, ty]) - axle
    norm = float(np.hypot(*rel))
    angle = math.degrees(math.acos(max(-1.0, min(1.0, float(rel @ u) / norm)))) if norm > 1e-9 else 0.0
    if ev <= stopped:
        kind = "stopped-ego"
    elif tv <= stopped:
        kind = "stopped-track"
    elif angle > behind_deg:
        kind = "active-rear"
    elif segment_touches(e_box[0], e_box[3], t_box):
        kind = "active-front"
    else:
        kind = "active-lateral"
    fault = AT_FAULT[kind]
    overlap = clip_convex(t_box, e_box)
    centre = overlap.mean(axis=0) if len(overlap) else 0.5 * (np.array([ex, ey]) + np.array([tx, ty]))
    v = np.array([-math.sin(eh), math.cos(eh)])
    along, left = float((centre - [ex, ey]) @ u), float((centre - [ex, ey]) @ v)
    length, width = ego_size
    # the side whose edge the overlap's centre is nearest to, relative to the box's half sizes
    scores = {
        "front": along / (length / 2),
        "rear": -along / (length / 2),
        "left": left / (width / 2),
        "right": -left / (width / 2),
    }
    from_behind = float((np.array([tx, ty]) - [ex, ey]) @ u) < -length / 2
    return {
        "type": kind,
        "at_fault_nuplan": bool(multiple_lanes) if fault is None else fault,
        "ego_caused_rule": bool(ev > standing and not from_behind),
        "contact": max(scores, key=lambda k: scores[k]),
        "contact_xy": [round(along, 3), round(left, 3)],
        "ego_speed": round(ev, 3),
        "target_speed": round(tv, 3),
        "relative_heading_deg": round((math.degrees(th - eh) + 180.0) % 360.0 - 180.0, 1),
        "behind_angle_deg": round(angle, 1),
    }
