"""Certified tubes and collision checks: what a planner consumes (DESIGN.md 6.6).

A certificate's boxes ``[lo_t, hi_t]`` (t = 1..T) at a radius rho form a *tube* around the
smoothed prediction of the target's reference point. This module measures the tube
(:func:`box_sizes`: ABD and FBD, Bahari et al.) and checks it against the ego's planned or
recorded future ``e_t`` (:func:`collision_status`, rates over rho with :func:`collision_rates`).

Footprints. Each agent's footprint is a *rounded rectangle*: a rectangle of length x width
centred at its reference point, turned to its heading, dilated by a disc of radius r (``r_ego``,
``r_tar``). ``footprint="disc"`` is the rectangle of size 0, i.e. discs of radii r_ego, r_tar.
Two footprints overlap (touching counts) iff the distance between the two rectangles is
``<= r_ego + r_tar``.

What is certified (at one radius rho, for a scene whose certificate holds):

* ``"free"``: for every observed ego step t, the target's footprint placed at *any* point of the
  box B_t (with the stated target heading) keeps a distance ``> r_ego + r_tar`` from the ego's
  rectangle, i.e. ``dist(E_t, B_t + Tar_t) > r_ego + r_tar + margin_t``, computed *exactly*
  as the distance from ``e_t`` to the convex polygon ``B_t (+) Tar_t (+) E_t`` (Minkowski sum of the
  box and the two centred rectangles; both are centrally symmetric); **and at every moment between
  two consecutive observed steps** (``between_steps=True``, the default; issue 23: an ego at 30 m/s
  crosses a 1 m box between two 0.1 s steps). Between steps t and t + 1 the ego moves on the
  straight line from ``e_t`` to ``e_{t+1}`` and the target on a straight line from any point of
  B_t to any point of B_{t+1}; at time ``t + s`` it is then in the box whose centre and half extents
  interpolate linearly (the Minkowski combination ``(1 - s) B_t + s B_{t+1}``, exactly the set of
  such positions), dilated by the interpolated margin. The clearance to that box is convex in s
  and its minimum is bounded from below to rounding (golden-section search plus a Lipschitz bound);
  for rectangles their headings are assumed to stay on the shorter arc between the two steps'
  headings, and each rectangle is taken at the arc's mid heading dilated by its turning slack
  ``2 r_c sin(|dh| / 4)`` (r_c its half diagonal), which contains every such rotation. Hence the
  smoothed prediction, linearly interpolated between its steps, at every input within rho, does not
  collide with the linearly interpolated ego anywhere from the first to the last observed step. No
  claim is made across a missing ego step, nor before the first predicted step.
  ``between_steps=False`` checks the sampled steps only (the weaker statement "at the sampled
  times").
* ``"colliding"``: for some observed step t the footprint at *every* point of the box overlaps the
  ego's: ``max_{c in B_t} dist(E_t, c + Tar_t) + margin_t <= r_ego + r_tar``. The distance is
  convex in c, so the maximum is attained at one of the 4 box corners (exact).
* ``"undecided"`` otherwise, and where no ego step is observed or the box is infinite (abstention).

These are statements about the *smoothed prediction* the planner is told, not about the real road
user; :mod:`certify.conformal` gives regions for the real road user, and ``margin_t`` (a disc
dilation of every box, e.g. the robust conformal tube's ``tau w_t``) reuses these checks on them.

Target heading: the certificate bounds a point, not an orientation. ``tar_heading="any"`` (the
default) certifies for every heading of the target's rectangle: the free check uses its
circumscribed disc (exact for "every heading"), the colliding check its inscribed disc (sound,
conservative). ``"path"`` takes the heading of the certificate's centre path (an assumption, stated
in the result); an array [B, T] gives headings in radians. The ego's heading comes from its path
(``ego_heading=None``: central differences of the observed steps, standing steps take the nearest
moving step's heading) or is given [B, T].
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
from statsmodels.stats.proportion import proportion_confint
from torch import Tensor

from certify.certificate import Certificate

__all__ = [
    "STATUSES",
    "box_sizes",
    "collision_rates",
    "collision_status",
    "headings_from_path",
    "status_from_boxes",
]

#: The values of :func:`collision_status`.
STATUSES = ("free", "colliding", "undecided")

Footprint = Literal["disc", "rectangle"]

#: Speed below which a path step is treated as standing when reading a heading off it (m/s).
STANDING_SPEED = 0.01


def _array(x: np.ndarray | Tensor | Sequence[Any], name: str) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a numeric array, got {type(x).__name__}") from None


def box_sizes(certificate: Certificate) -> tuple[np.ndarray, np.ndarray]:
    """Tube sizes ``(abd, fbd)``, each ``[B, R]`` in metres (for position outputs).

    ABD = mean over the T future steps of the half diagonal ``||(hi_t - lo_t) / 2||_2`` of the box,
    FBD = the half diagonal at t = T (Bahari et al.). inf where a box is infinite (abstention).
    """
    half = (certificate.upper - certificate.lower) / 2.0  # [B, R, T, 2]; inf where abstaining
    diag = np.sqrt((half**2).sum(axis=-1))  # [B, R, T]
    return diag.mean(axis=-1), diag[..., -1]


# --------------------------------------------------------------------------------- headings
def headings_from_path(
    path: np.ndarray | Tensor, dt: float = 1.0, where: str = "headings_from_path"
) -> np.ndarray:
    """Headings [B, T] in radians of paths ``path`` [B, T, 2] (NaN = missing step, skipped).

    Central differences over the observed steps (one-sided at the ends); where the speed is below
    :data:`STANDING_SPEED` the nearest moving step's heading is used. NaN at missing steps.
    Raises ValueError naming the scene when a path with observed steps never moves.
    """
    p = _array(path, where)
    if p.ndim != 3 or p.shape[-1] != 2:
        raise ValueError(f"{where}: expected a path [B, T, 2], got shape {p.shape}")
    out = np.full(p.shape[:2], np.nan)
    for b in range(p.shape[0]):
        idx = np.flatnonzero(np.isfinite(p[b]).all(axis=-1))
        if idx.size == 0:
            continue
        if idx.size == 1:
            raise ValueError(f"{where}: scene {b} has one observed step; pass the heading explicitly")
        pts = p[b, idx]
        grad = np.gradient(pts, idx.astype(np.float64), axis=0)  # metres per step
        speed = np.linalg.norm(grad, axis=-1) / dt
        moving = speed >= STANDING_SPEED
        if not moving.any():
            raise ValueError(
                f"{where}: scene {b}'s path does not move; its heading is undefined, pass it explicitly"
            )
        head = np.arctan2(grad[:, 1], grad[:, 0])
        mv = np.flatnonzero(moving)
        nearest = mv[np.abs(np.arange(idx.size)[:, None] - mv[None]).argmin(axis=1)]
        out[b, idx] = head[nearest]
    return out


def _heading(value: Any, name: str, B: int, T: int) -> np.ndarray:
    h = _array(value, name)
    if h.ndim == 0:
        h = np.full((B, T), float(h))
    if h.shape != (B, T):
        raise ValueError(f"collision_status: expected {name} [B={B}, T={T}] in radians, got shape {h.shape}")
    return h


# --------------------------------------------------------------------------------- geometry
def _rect_edges(length: float, width: float, heading: np.ndarray) -> np.ndarray:
    """Counter-clockwise edge vectors [..., 4, 2] of a centred rectangle at ``heading`` [...]."""
    u = np.stack([np.cos(heading), np.sin(heading)], axis=-1)  # [..., 2] length axis
    v = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)  # width axis
    return np.stack([width * v, -length * u, -width * v, length * u], axis=-2)


def _box_edges(half: np.ndarray) -> np.ndarray:
    """CCW edge vectors [..., 4, 2] of an axis-aligned box of half extents ``half`` [..., 2]."""
    w, h = 2 * half[..., 0], 2 * half[..., 1]
    z = np.zeros_like(w)
    return np.stack(
        [np.stack([z, h], -1), np.stack([-w, z], -1), np.stack([z, -h], -1), np.stack([w, z], -1)], -2
    )


def _polygon(edges: np.ndarray) -> np.ndarray:
    """Vertices [..., E, 2] (CCW) of the Minkowski sum whose edge vectors are ``edges`` [..., E, 2].

    The summands are centred, centrally symmetric convex polygons, so the sum is centred at 0:
    sorting the edge vectors by angle traces the sum's boundary, and the bounding box's centre
    (attained at true vertices, whatever the ties) fixes the translation.
    """
    angle = np.mod(np.arctan2(edges[..., 1], edges[..., 0]), 2 * np.pi)
    order = np.argsort(angle, axis=-1, kind="stable")
    e = np.take_along_axis(edges, order[..., None], axis=-2)
    verts = np.cumsum(e, axis=-2)
    centre = (verts.max(axis=-2) + verts.min(axis=-2)) / 2.0
    return verts - centre[..., None, :]


def _point_polygon_distance(q: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """Euclidean distance [...] from points ``q`` [..., 2] to the convex polygons ``verts`` [..., E, 2].

    0 inside. Degenerate polygons (a point, a segment) are their boundary: the distance to the edges.
    """
    a = verts
    b = np.roll(verts, -1, axis=-2)
    ab = b - a
    aq = q[..., None, :] - a
    len2 = (ab**2).sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.clip(np.where(len2 > 0, (aq * ab).sum(axis=-1) / len2, 0.0), 0.0, 1.0)
    d_edge = np.sqrt(((aq - s[..., None] * ab) ** 2).sum(axis=-1)).min(axis=-1)
    cross = ab[..., 0] * aq[..., 1] - ab[..., 1] * aq[..., 0]
    x, y = a[..., 0], a[..., 1]
    area2 = (x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y).sum(axis=-1)
    tol = 1e-12 * (np.abs(verts).max(axis=(-2, -1)) + np.abs(q).max(axis=-1) + 1.0) ** 2
    inside = (area2 > tol) & (cross >= -tol[..., None]).all(axis=-1)
    return np.where(inside, 0.0, d_edge)


# --------------------------------------------------------------------------------- the check
def _margin(margin: np.ndarray | float, B: int, R: int, T: int) -> np.ndarray:
    """A disc dilation [B, R, T] (metres) from a scalar, [T], [B, T] or [B, R, T]."""
    m = np.asarray(margin, dtype=np.float64)
    shapes = {0: (), 1: (T,), 2: (B, T), 3: (B, R, T)}
    if m.ndim not in shapes or m.shape != shapes[m.ndim]:
        raise ValueError(
            f"collision_status: expected margin as a scalar, [T={T}], [B={B}, T={T}] or "
            f"[B={B}, R={R}, T={T}] metres, got shape {m.shape}"
        )
    if not (np.isfinite(m).all() and (m >= 0).all()):
        raise ValueError("collision_status: expected finite margins >= 0 (metres)")
    return np.broadcast_to(m[:, None] if m.ndim == 2 else m, (B, R, T))


def _wrap(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return np.mod(angle + np.pi, 2 * np.pi) - np.pi


def _turn(heading: np.ndarray, size: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """A rectangle turning between consecutive steps: ``(mid heading, slack)`` [..., T - 1].

    Between steps t and t + 1 the heading is assumed to stay on the shorter arc between the two
    steps' headings (``heading`` [..., T]); every such rotation of the rectangle lies within the
    rectangle at the arc's mid heading dilated by a disc of radius ``slack = 2 r_c sin(|dh| / 4)``
    (r_c its half diagonal: a point at distance r_c from the centre moves by
    ``2 r_c sin(|theta - mid| / 2)``)."""
    dh = _wrap(heading[..., 1:] - heading[..., :-1])
    return heading[..., :-1] + dh / 2, 2 * 0.5 * math.hypot(*size) * np.sin(np.abs(dh) / 4)


def _swept_min(f: Any, lipschitz: np.ndarray, iterations: int = 60) -> np.ndarray:
    """A lower bound on ``min_{s in [0, 1]} f(s)`` for a convex ``f`` evaluated elementwise on
    arrays of s (shape of ``lipschitz``): golden-section search, then the Lipschitz bound
    ``|f(s) - f(s')| <= lipschitz |s - s'|`` over the final bracket, so the bound is sound to
    rounding (the bracket is 0.618^60 ~ 3e-13 wide)."""
    g = (math.sqrt(5) - 1) / 2
    a, b = np.zeros_like(lipschitz), np.ones_like(lipschitz)
    for _ in range(iterations):
        x1, x2 = b - g * (b - a), a + g * (b - a)
        left = f(x1) <= f(x2)  # convex: the minimum lies in [a, x2], else in [x1, b]
        a, b = np.where(left, a, x1), np.where(left, x2, b)
    best = np.minimum(f((a + b) / 2), np.minimum(f(np.zeros_like(a)), f(np.ones_like(a))))
    return best - lipschitz * (b - a)


def _swept_distance(
    centre: np.ndarray,
    half: np.ndarray,
    ego: np.ndarray,
    margin: np.ndarray,
    rect: Sequence[tuple[float, float, np.ndarray] | None],
) -> np.ndarray:
    """Lower bound [B, R, T - 1] on the clearance between consecutive steps t, t + 1.

    With the ego moving linearly from ``ego[t]`` to ``ego[t + 1]`` ([B, 1, T, 2]) and the target
    anywhere on a straight segment from a point of box t to a point of box t + 1 (boxes ``centre``
    +- ``half`` [B, R, T, 2]), the target lies at time ``t + s`` (s in [0, 1]) in the box whose
    centre and half extents interpolate linearly (the Minkowski combination of the two boxes), dilated
    by the interpolated ``margin`` [B, R, T]. The clearance at s is the distance from the ego to that
    dilated box (with the footprints' Minkowski sum where ``rect`` gives a rectangle
    ``(length, width, heading [B, R, T])`` for the ego and/or the target, each at its mid heading
    and dilated by its turning slack, :func:`_turn`); it is convex in s, and :func:`_swept_min`
    bounds its minimum from below. The caller compares it with ``r_ego + r_tar`` (plus the target's
    circumscribed radius when its heading is "any").
    """
    c0, c1 = centre[..., :-1, :], centre[..., 1:, :]
    h0, h1 = half[..., :-1, :], half[..., 1:, :]
    e0, e1 = ego[..., :-1, :], ego[..., 1:, :]
    m0, m1 = margin[..., :-1], margin[..., 1:]
    edges, slack = [], np.zeros(c0.shape[:-1])
    for part in rect:
        if part is not None:
            length, width, heading = part
            mid, extra = _turn(heading, (length, width))
            edges.append(_rect_edges(length, width, mid))
            slack = slack + extra
    k = np.concatenate(edges, axis=-2) if edges else None

    def clearance(s: np.ndarray) -> np.ndarray:
        x = s[..., None]
        q = e0 + x * (e1 - e0) - (c0 + x * (c1 - c0))  # the ego relative to the box centre
        h = h0 + x * (h1 - h0)
        if k is None:
            d = np.sqrt((np.maximum(np.abs(q) - h, 0.0) ** 2).sum(axis=-1))
        else:
            d = _point_polygon_distance(q, _polygon(np.concatenate([_box_edges(h), k], axis=-2)))
        return d - (m0 + s * (m1 - m0)) - slack

    norm = np.linalg.norm
    lipschitz = norm(e1 - e0, axis=-1) + norm(c1 - c0, axis=-1) + norm(h1 - h0, axis=-1) + np.abs(m1 - m0)
    return _swept_min(clearance, np.broadcast_to(lipschitz, c0.shape[:-1]).copy())


def status_from_boxes(
    lower: np.ndarray,
    upper: np.ndarray,
    ego_future: np.ndarray | Tensor,
    r_ego: float,
    r_tar: float,
    *,
    margin: np.ndarray | float = 0.0,
    ego_size: tuple[float, float] = (0.0, 0.0),
    tar_size: tuple[float, float] = (0.0, 0.0),
    ego_heading: np.ndarray | None = None,
    tar_heading: np.ndarray | None = None,
    between_steps: bool = True,
) -> np.ndarray:
    """Collision status [B, R] of boxes ``lower``/``upper`` [B, R, T, 2] (see :func:`collision_status`).

    ``margin`` [T], [B, T] or [B, R, T] (metres, >= 0) dilates every box by a disc of that radius
    (the region is ``B_t (+) disc(margin_t)``); ``tar_heading=None`` means "any heading".
    ``ego_heading`` [B, T] is required when ``ego_size`` is not (0, 0). ``between_steps``: also
    check every moment between consecutive observed steps (the module docstring).
    """
    lo, hi = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    B, R, T, _ = lo.shape
    e = _array(ego_future, "collision_status: ego_future")
    if e.shape != (B, T, 2):
        raise ValueError(
            f"collision_status: expected ego_future [B={B}, T={T}, 2] in metres, got shape {e.shape}"
        )
    r = float(r_ego) + float(r_tar)
    m = _margin(margin, B, R, T)
    observed = np.isfinite(e).all(axis=-1)  # [B, T]
    e0 = np.where(observed[..., None], e, 0.0)[:, None]  # [B, 1, T, 2]
    finite = np.asarray(np.isfinite(lo).all(axis=-1) & np.isfinite(hi).all(axis=-1), dtype=bool)  # [B, R, T]
    (le, we), (lt, wt) = ego_size, tar_size
    rect_ego = le > 0 or we > 0
    rect_tar = lt > 0 or wt > 0
    r_circ_tar = 0.5 * math.hypot(lt, wt)
    # reference footprints: the ego's rectangle, and the target's (with its heading, if known)
    r_free, r_coll = r, r  # the target's disc stand-in when its heading is "any"
    poly_edges = []
    rects: list[tuple[float, float, np.ndarray] | None] = [None, None]  # (length, width, heading [B, R, T])
    if rect_ego:
        if ego_heading is None:
            raise ValueError("collision_status: an ego rectangle needs ego_heading [B, T] in radians")
        eh = np.asarray(ego_heading, dtype=np.float64)
        he = np.broadcast_to(np.where(np.isfinite(eh), eh, 0.0)[:, None], (B, R, T))
        poly_edges.append(_rect_edges(le, we, he))
        rects[0] = (le, we, he)
    if rect_tar:
        if tar_heading is None:
            r_free, r_coll = r + r_circ_tar, r + 0.5 * min(lt, wt)
        else:
            th = np.asarray(tar_heading, dtype=np.float64)
            ht = np.broadcast_to(np.where(np.isfinite(th), th, 0.0)[:, None], (B, R, T))
            poly_edges.append(_rect_edges(lt, wt, ht))
            rects[1] = (lt, wt, ht)
    lo_f, hi_f = np.where(finite[..., None], lo, 0.0), np.where(finite[..., None], hi, 0.0)
    centre, half = (lo_f + hi_f) / 2.0, (hi_f - lo_f) / 2.0
    if poly_edges:
        k_edges = np.concatenate(poly_edges, axis=-2)  # [B, R, T, E, 2], the footprints' sum K
        k_poly = _polygon(k_edges)
        free_dist = _point_polygon_distance(
            e0 - centre, _polygon(np.concatenate([_box_edges(half), k_edges], -2))
        )
        signs = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=np.float64)
        corners = centre[..., None, :] + signs * half[..., None, :]  # [B, R, T, 4, 2]
        far = np.stack([_point_polygon_distance(corners[..., i, :] - e0, k_poly) for i in range(4)], -1).max(
            -1
        )
    else:
        free_dist = np.sqrt((np.maximum(np.maximum(lo - e0, e0 - hi), 0.0) ** 2).sum(axis=-1))
        far = np.sqrt((np.maximum(np.abs(lo - e0), np.abs(hi - e0)) ** 2).sum(axis=-1))
    # infinite (abstained) boxes: never free at that step, never colliding
    free_step = finite & (free_dist - m > r_free)
    coll_step = finite & (far + m <= r_coll)
    obs = observed[:, None]  # [B, 1, T]
    any_obs = obs.any(axis=-1)
    free = np.asarray(any_obs & np.where(obs, free_step, True).all(axis=-1), dtype=bool)
    if between_steps and T > 1:
        pair = (observed[:, 1:] & observed[:, :-1])[:, None] & finite[..., 1:] & finite[..., :-1]
        swept = _swept_distance(centre, half, e0, m, rects)  # [B, R, T - 1]
        free &= np.where(pair, swept > r_free, True).all(axis=-1)
    colliding = np.asarray((obs & coll_step).any(axis=-1), dtype=bool)
    out = np.full((B, R), "undecided", dtype="<U9")
    out[free] = "free"
    out[colliding] = "colliding"
    return out


def collision_status(
    certificate: Certificate,
    ego_future: np.ndarray | Tensor,
    r_ego: float,
    r_tar: float,
    footprint: Footprint = "disc",
    *,
    ego_size: tuple[float, float] | np.ndarray | None = None,
    tar_size: tuple[float, float] | np.ndarray | None = None,
    ego_heading: np.ndarray | Tensor | float | None = None,
    tar_heading: Literal["any", "path"] | np.ndarray | Tensor | float = "any",
    margin: np.ndarray | float = 0.0,
    dt: float = 1.0,
    between_steps: bool = True,
) -> np.ndarray:
    """Certified collision status [B, R] of the certificate's tubes against the ego's future.

    Parameters
    ----------
    certificate : Certificate
        Boxes ``[lo_t, hi_t]`` [B, R, T, 2] of the target's (smoothed) position per radius.
    ego_future : [B, T, 2]
        The ego's planned or recorded positions in metres at the same T steps (NaN steps skipped).
    r_ego, r_tar : float
        Disc radii (``footprint="disc"``) or the rounding radii of the rectangles (``"rectangle"``;
        0 for sharp rectangles), metres.
    footprint : "disc" | "rectangle"
        With ``"rectangle"``, ``ego_size`` and ``tar_size`` = (length, width) in metres are required:
        one pair for every scene, or one per scene [B, 2] (e.g. each road user's own size,
        :func:`trajectories.agent_types.footprints`).
    ego_heading : [B, T] radians, a scalar, or None (from the ego path, :func:`headings_from_path`).
    tar_heading : "any" (default: certified for every heading), "path" (the heading of the
        certificate's centre path, an assumption), or [B, T] radians.
    margin : [T], [B, T] or [B, R, T] metres >= 0
        Dilate every box by a disc of this radius (e.g. the robust conformal tube's ``tau w_t``).
    dt : float
        Time step (s), used only to tell standing from moving steps when reading headings off paths.

    between_steps : bool
        Also check every moment between consecutive observed steps (default; the module docstring):
        without it "free" holds at the sampled times only.

    Returns a string array [B, R] of ``"free"`` / ``"colliding"`` / ``"undecided"``:
    ``"free"`` iff for every observed t, ``dist(E_t, B_t (+) Tar_t) > r_ego + r_tar + margin_t``
    (every target position in the dilated box at every step keeps the footprints apart) and, with
    ``between_steps``, the same holds at every moment between consecutive observed steps (both
    moving on straight lines between the steps);
    ``"colliding"`` iff for some observed t every point of the dilated box puts the footprints within
    ``r_ego + r_tar`` (discs: the farthest box corner ``+ margin_t <= r_ego + r_tar``). With the
    certificate's probability (e.g. >= 1 - alpha over its draws) these hold for the smoothed
    prediction at every input within the radius; not a statement about the real road user
    (use :func:`certify.conformal.robust_tube` for that). Abstained (infinite) boxes are never
    free or colliding at their step; scenes without an observed ego step are ``"undecided"``.
    """
    if footprint not in ("disc", "rectangle"):
        raise ValueError(f"collision_status: footprint must be 'disc' or 'rectangle', got {footprint!r}")
    for name, val in (("r_ego", r_ego), ("r_tar", r_tar)):
        if not (math.isfinite(float(val)) and float(val) >= 0):
            raise ValueError(f"collision_status: expected {name} >= 0 metres, got {val!r}")
    B, T = certificate.B, certificate.T
    ego = _array(ego_future, "collision_status: ego_future")
    if ego.shape != (B, T, 2):
        raise ValueError(
            f"collision_status: expected ego_future [B={B}, T={T}, 2] in metres, got shape {ego.shape}"
        )
    boxes = (certificate.lower, certificate.upper, ego, r_ego, r_tar)
    if footprint == "disc":
        if ego_size is not None or tar_size is not None:
            raise ValueError("collision_status: ego_size / tar_size apply to footprint='rectangle' only")
        return status_from_boxes(*boxes, margin=margin, between_steps=between_steps)
    sizes = []
    for name, size in (("ego_size", ego_size), ("tar_size", tar_size)):
        arr = None if size is None else np.asarray(size, dtype=np.float64)
        if (
            arr is None
            or arr.shape not in ((2,), (B, 2))
            or not (np.isfinite(arr).all() and (arr >= 0).all())
        ):
            raise ValueError(
                f"collision_status: footprint='rectangle' needs {name}=(length, width) >= 0 metres "
                f"(or [B={B}, 2] of them), got {size!r}"
            )
        sizes.append(np.broadcast_to(arr, (B, 2)))
    eh = (
        headings_from_path(ego, dt, "collision_status: ego heading")
        if ego_heading is None
        else _heading(ego_heading, "ego_heading", B, T)
    )
    if isinstance(tar_heading, str):
        if tar_heading not in ("any", "path"):
            raise ValueError(
                f"collision_status: tar_heading must be 'any', 'path' or [B, T] radians, got {tar_heading!r}"
            )
        th = (
            None
            if tar_heading == "any"
            else headings_from_path(certificate.center, dt, "collision_status: target heading")
        )
    else:
        th = _heading(tar_heading, "tar_heading", B, T)
    # one check per distinct (ego size, target size) pair of scenes
    pairs = np.concatenate(sizes, axis=1)  # [B, 4]
    keys, which = np.unique(pairs, axis=0, return_inverse=True)
    which = which.reshape(-1)
    m = _margin(margin, B, certificate.R, T)
    out = np.full((B, certificate.R), "undecided", dtype="<U9")
    for j, key in enumerate(keys):
        idx = np.flatnonzero(which == j)
        out[idx] = status_from_boxes(
            certificate.lower[idx],
            certificate.upper[idx],
            ego[idx],
            r_ego,
            r_tar,
            margin=m[idx],
            ego_size=(float(key[0]), float(key[1])),
            tar_size=(float(key[2]), float(key[3])),
            ego_heading=eh[idx],
            tar_heading=None if th is None else th[idx],
            between_steps=between_steps,
        )
    return out


def collision_rates(
    status: np.ndarray, radii: Sequence[float] | np.ndarray | None = None, level: float = 0.95
) -> dict[float, dict[str, Any]]:
    """Rates of each status per radius: ``{rho: {"free": share, "colliding": ..., "undecided": ...,
    "n": B, "free_ci": (lo, hi), "colliding_ci": (lo, hi)}}``.

    ``status`` [B, R] from :func:`collision_status`; keys are ``radii`` [R] (default 0..R-1).
    The intervals are two-sided Clopper-Pearson at ``level`` over the B scenes
    (``statsmodels.stats.proportion.proportion_confint(method="beta")``).
    """
    s = np.asarray(status)
    if s.ndim != 2:
        raise ValueError(f"collision_rates: expected status [B, R], got shape {s.shape}")
    bad = ~np.isin(s, STATUSES)
    if bad.any():
        raise ValueError(f"collision_rates: unexpected status {s[bad][0]!r}; expected one of {STATUSES}")
    keys = list(range(s.shape[1])) if radii is None else [float(r) for r in np.asarray(radii).reshape(-1)]
    if len(keys) != s.shape[1]:
        raise ValueError(f"collision_rates: expected {s.shape[1]} radii like status [B, R], got {len(keys)}")
    B = s.shape[0]
    out: dict[float, dict[str, Any]] = {}
    for j, key in enumerate(keys):
        row: dict[str, Any] = {"n": B}
        for name in STATUSES:
            count = int((s[:, j] == name).sum())
            row[name] = count / B if B else math.nan
            if name != "undecided" and B:
                lo, hi = proportion_confint(count, B, alpha=1 - level, method="beta")
                row[f"{name}_ci"] = (float(lo), float(hi))
        out[key] = row
    return out
