"""Certified tubes and collision checks (DESIGN 6.6) on constructed scenes with known answers."""

from __future__ import annotations

import math

import cvxpy as cp
import numpy as np
import pytest

from certify.certificate import Certificate
from certify.tubes import box_sizes, collision_rates, collision_status, headings_from_path, status_from_boxes


def _cert(lower: np.ndarray, upper: np.ndarray, radii: list[float] | None = None) -> Certificate:
    """A hand-made certificate with boxes [B, R, T, 2]."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    B, R, T, _ = lower.shape
    radii = list(np.arange(R, dtype=float)) if radii is None else radii
    return Certificate(
        method="test",
        noise="PositionNoise",
        sigma=1.0,
        n=1,
        alpha=0.05,
        seed=0,
        radii=np.asarray(radii),
        lower=lower,
        upper=upper,
        abstain=~np.isfinite(lower).all(axis=(2, 3)),
        reasons=[[""] * R] * B,
        n_needed=np.full((B, R), np.nan),
        center=_centre(lower[:, 0], upper[:, 0]),
    )


def _centre(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    finite = np.isfinite(lo) & np.isfinite(hi)
    return np.where(finite, (np.where(finite, lo, 0) + np.where(finite, hi, 0)) / 2, 0.0)


def _boxes_at(centres: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return centres - half, centres + half


def test_box_sizes_by_hand() -> None:
    lo = np.zeros((2, 2, 3, 2))
    hi = np.zeros((2, 2, 3, 2))
    hi[0, 0] = [[2, 0], [6, 8], [0, 2]]  # half diagonals 1, 5, 1
    hi[0, 1] = [[2, 2], [2, 2], [6, 8]]  # sqrt2, sqrt2, 5
    hi[1, 0] = 1.0
    lo[1, 1, 1] = -np.inf  # abstention at one step -> infinite sizes
    hi[1, 1] = 1.0
    abd, fbd = box_sizes(_cert(lo, hi))
    assert abd.shape == fbd.shape == (2, 2)
    np.testing.assert_allclose(abd[0], [7 / 3, (2 * math.sqrt(2) + 5) / 3])
    np.testing.assert_allclose(fbd[0], [1.0, 5.0])
    assert abd[1, 0] == pytest.approx(math.sqrt(2) / 2) and fbd[1, 0] == pytest.approx(math.sqrt(2) / 2)
    assert math.isinf(abd[1, 1]) and fbd[1, 1] == pytest.approx(math.sqrt(2) / 2)


def _disc_scene() -> tuple[Certificate, np.ndarray]:
    """Ego at the origin for T = 4 steps; r_ego + r_tar = 2. Scenes (one radius each):
    0 misses at every step (distance 3), 1 touches at step 2 (distance exactly 2), 2 lies inside the
    collision zone at step 2 (farthest corner 1.118), 3 overlaps it partly at step 1."""
    T = 4
    far = np.array([[3.5, 0.0]] * T)  # box [3, 4] x [-1, 1]: distance 3 from the origin
    centres = np.stack([far] * 4)  # [B, T, 2]
    half = np.broadcast_to(np.array([0.5, 1.0]), (4, T, 2)).copy()
    centres[1, 2] = [2.5, 0.0]  # box [2, 3] x [-1, 1]: touches the zone at step 2
    centres[2, 2], half[2, 2] = [0.75, 0.0], [0.25, 0.5]  # box [0.5, 1] x [-0.5, 0.5]
    centres[3, 1] = [1.5, 0.0]  # box [1, 2] x [-1, 1]: partly inside
    lo, hi = _boxes_at(centres, half)
    return _cert(lo[:, None], hi[:, None]), np.zeros((4, T, 2))


def test_disc_collision_known_answers() -> None:
    cert, ego = _disc_scene()
    status = collision_status(cert, ego, 1.0, 1.0)
    assert status.shape == (4, 1)
    assert status[:, 0].tolist() == ["free", "undecided", "colliding", "undecided"]
    # a slightly smaller footprint makes the touching box free, a larger one makes the partial box colliding
    assert collision_status(cert, ego, 1.0, 0.999)[1, 0] == "free"
    assert collision_status(cert, ego, 1.0, 1.0 + math.sqrt(5) - 2)[3, 0] == "colliding"
    # the containing box is colliding only while its farthest corner (sqrt(1.25)) is within reach
    assert collision_status(cert, ego, 0.5, 0.62)[2, 0] == "colliding"
    assert collision_status(cert, ego, 0.5, 0.62)[0, 0] == "free"
    assert collision_status(cert, ego, 0.5, 0.61)[2, 0] == "undecided"
    # NaN ego steps are skipped: without step 2 the touching scene is free, the containing one not colliding
    ego_nan = ego.copy()
    ego_nan[:, 2] = np.nan
    assert collision_status(cert, ego_nan, 1.0, 1.0)[:, 0].tolist() == ["free", "free", "free", "undecided"]
    # no observed ego step: nothing is certified
    assert (collision_status(cert, np.full_like(ego, np.nan), 1.0, 1.0) == "undecided").all()


def test_disc_status_over_radii_and_abstention() -> None:
    T = 3
    ego = np.stack([np.stack([np.arange(T) * 1.0, np.zeros(T)], -1)])  # ego moves along x
    centre = ego + np.array([0.0, 4.0])  # the target 4 m to the side
    halves = [0.5, 1.5, 2.5]  # growing boxes over rho
    lo = np.stack([centre - h for h in halves], axis=1)
    hi = np.stack([centre + h for h in halves], axis=1)
    lo[:, 2] = -np.inf  # the last radius abstains
    hi[:, 2] = np.inf
    cert = _cert(lo, hi, radii=[0.0, 0.5, 1.0])
    status = collision_status(cert, ego, 1.0, 1.0)
    # rho 0: distance 3.5 > 2 free; rho 0.5: distance 2.5 > 2 free... with r = 2.6: undecided
    assert status[0].tolist() == ["free", "free", "undecided"]
    assert collision_status(cert, ego, 1.3, 1.3)[0].tolist() == ["free", "undecided", "undecided"]
    rates = collision_rates(np.concatenate([status, collision_status(cert, ego, 1.3, 1.3)]), cert.radii)
    assert list(rates) == [0.0, 0.5, 1.0]
    assert rates[0.0]["free"] == 1.0 and rates[0.5]["free"] == 0.5 and rates[1.0]["undecided"] == 1.0
    assert rates[0.5]["n"] == 2 and rates[0.5]["free_ci"][0] < 0.5 < rates[0.5]["free_ci"][1]
    assert sum(rates[0.5][s] for s in ("free", "colliding", "undecided")) == pytest.approx(1.0)
    # a dilation of the boxes by a margin (the robust tube) shrinks what is free
    assert collision_status(cert, ego, 1.0, 1.0, margin=1.0)[0].tolist() == ["free", "undecided", "undecided"]
    with pytest.raises(ValueError, match="ego_future"):
        collision_status(cert, ego[:, :2], 1.0, 1.0)
    with pytest.raises(ValueError, match="status"):
        collision_rates(np.array([["free", "maybe"]]))


def _point_cert(points: np.ndarray) -> Certificate:
    """Degenerate boxes (single points) [B, T, 2], one radius."""
    return _cert(points[:, None], points[:, None])


def test_rectangle_collision_known_answers() -> None:
    T = 2
    ego = np.zeros((1, T, 2))
    ego[0, :, 0] = [0.0, 0.0]
    heading0 = np.zeros((1, T))
    kw = dict(ego_size=(4.0, 2.0), tar_size=(2.0, 1.0), ego_heading=heading0, tar_heading=heading0)
    # ego spans x in [-2, 2]; a target of half length 1 at x = 3.5 leaves a 0.5 m gap
    for x, r, want in [
        (3.5, 0.0, "free"),
        (3.5, 0.499, "free"),
        (3.5, 0.5, "colliding"),
        (3.0, 0.0, "colliding"),
    ]:  # x = 3: the rectangles touch
        pts = np.array([[[x, 0.0], [10.0, 0.0]]])
        got = collision_status(_point_cert(pts), ego, r, 0.0, "rectangle", **kw)[0, 0]
        assert got == want, (x, r, got)
    # the ego turned by 90 degrees spans x in [-1, 1]: a target at x = 2.2 (heading 0) leaves 0.2 m
    kw90 = {**kw, "ego_heading": np.full((1, T), math.pi / 2)}
    pts = np.array([[[2.2, 0.0], [10.0, 0.0]]])
    assert collision_status(_point_cert(pts), ego, 0.0, 0.1999, "rectangle", **kw90)[0, 0] == "free"
    assert collision_status(_point_cert(pts), ego, 0.0, 0.2001, "rectangle", **kw90)[0, 0] == "colliding"
    # corner to corner: target 2 x 2 at (4, 3) against the ego's corner (2, 1): distance sqrt(2)
    kwc = {**kw, "tar_size": (2.0, 2.0)}
    pts = np.array([[[4.0, 3.0], [10.0, 10.0]]])
    assert collision_status(_point_cert(pts), ego, 0.7, 0.71, "rectangle", **kwc)[0, 0] == "free"
    assert collision_status(_point_cert(pts), ego, 0.7, 0.72, "rectangle", **kwc)[0, 0] == "colliding"
    # a box around the target: free iff the box's nearest point keeps the gap, colliding iff its farthest does
    lo, hi = np.array([[[3.0, -0.5], [10.0, 0.0]]]), np.array([[[4.0, 0.5], [10.0, 0.0]]])  # centres 3..4
    box = _cert(lo[:, None], hi[:, None])
    assert collision_status(box, ego, 0.0, 0.0, "rectangle", **kw)[0, 0] == "undecided"  # touches at x = 3
    assert collision_status(box, ego, 0.0, 0.499, "rectangle", **kw)[0, 0] == "undecided"
    # farthest corner (4, 0.5): x-gap 1, y overlap -> distance 1
    assert collision_status(box, ego, 0.5, 0.5, "rectangle", **kw)[0, 0] == "colliding"
    box_far = _cert((lo + [1.0, 0.0])[:, None], (hi + [1.0, 0.0])[:, None])  # centres 4..5: gap >= 1
    assert collision_status(box_far, ego, 0.5, 0.49, "rectangle", **kw)[0, 0] == "free"
    with pytest.raises(ValueError, match="tar_size"):
        collision_status(box, ego, 0.0, 0.0, "rectangle", ego_size=(4.0, 2.0))


def test_rectangle_with_any_target_heading_and_path_headings() -> None:
    ego = np.stack([np.stack([np.linspace(0, 3, 4), np.zeros(4)], -1)])  # moving along +x: heading 0
    np.testing.assert_allclose(headings_from_path(ego), 0.0)
    up = ego[..., ::-1].copy()  # moving along +y
    np.testing.assert_allclose(headings_from_path(up), math.pi / 2)
    with pytest.raises(ValueError, match="does not move"):
        headings_from_path(np.zeros((1, 4, 2)))
    # a point ego and a 2 x 1 target 3 m away at some step: any heading -> circumscribed radius sqrt(1.25)
    pts = ego + np.array([0.0, 3.0])
    cert = _point_cert(pts)
    kw = dict(ego_size=(0.0, 0.0), tar_size=(2.0, 1.0), ego_heading=0.0)
    assert collision_status(cert, ego, 0.0, 3 - math.sqrt(1.25) - 1e-3, "rectangle", **kw)[0, 0] == "free"
    assert collision_status(cert, ego, 0.0, 3 - math.sqrt(1.25) + 1e-3, "rectangle", **kw)[0, 0] != "free"
    # heading along the path (x): the target's half width 0.5 faces the ego
    assert collision_status(cert, ego, 0.0, 2.49, "rectangle", tar_heading="path", **kw)[0, 0] == "free"
    # colliding for every heading: within the inscribed disc's reach (half width 0.5)
    assert collision_status(cert, ego, 0.0, 2.5, "rectangle", **kw)[0, 0] == "colliding"
    assert collision_status(cert, ego, 0.0, 2.49, "rectangle", **kw)[0, 0] == "undecided"


def _cvx_distance(
    c_lo: np.ndarray,
    c_hi: np.ndarray,
    e: np.ndarray,
    he: float,
    ht: float,
    ego_size: tuple[float, float],
    tar_size: tuple[float, float],
) -> float:
    """min over c in the box, target and ego rectangle points of the distance (cvxpy)."""

    def rot(h: float) -> np.ndarray:
        return np.array([[math.cos(h), -math.sin(h)], [math.sin(h), math.cos(h)]])

    c, a, b = cp.Variable(2), cp.Variable(2), cp.Variable(2)
    ht_half, he_half = np.array(tar_size) / 2, np.array(ego_size) / 2
    cons = [c >= c_lo, c <= c_hi, cp.abs(a) <= ht_half, cp.abs(b) <= he_half]
    prob = cp.Problem(cp.Minimize(cp.norm(c + rot(ht) @ a - e - rot(he) @ b)), cons)
    prob.solve(solver=cp.CLARABEL)
    return float(prob.value)


def test_rectangle_distances_match_a_convex_solver() -> None:
    """The free check's exact distance against cvxpy on random boxes, headings and sizes."""
    rng = np.random.default_rng(0)
    n = 25
    centres = rng.uniform(-6, 6, size=(n, 1, 2))
    half = rng.uniform(0, 1.5, size=(n, 1, 2))
    lo, hi = centres - half, centres + half
    ego = rng.uniform(-1, 1, size=(n, 1, 2))
    he, ht = rng.uniform(-math.pi, math.pi, size=(n, 1)), rng.uniform(-math.pi, math.pi, size=(n, 1))
    ego_size, tar_size = (4.5, 1.8), (4.0, 2.0)
    want = np.array(
        [
            _cvx_distance(lo[i, 0], hi[i, 0], ego[i, 0], he[i, 0], ht[i, 0], ego_size, tar_size)
            for i in range(n)
        ]
    )
    assert (want > 0.05).sum() > 5 and (want < 1e-6).sum() > 2  # both sides of the check are exercised
    for i in range(n):  # free exactly when the distance exceeds r_ego + r_tar
        for r in (want[i] - 1e-4, want[i] + 1e-4):
            if r < 0:
                continue
            got = status_from_boxes(
                lo[i : i + 1, None],
                hi[i : i + 1, None],
                ego[i : i + 1],
                r,
                0.0,
                ego_size=ego_size,
                tar_size=tar_size,
                ego_heading=he[i : i + 1],
                tar_heading=ht[i : i + 1],
            )[0, 0]
            assert (got == "free") == (r < want[i]), (i, r, want[i], got)
    # colliding: the farthest corner's distance against cvxpy at the 4 corners (the convex maximum)
    for i in range(n):
        corners = [np.array([x, y]) for x in (lo[i, 0, 0], hi[i, 0, 0]) for y in (lo[i, 0, 1], hi[i, 0, 1])]
        far = max(_cvx_distance(k, k, ego[i, 0], he[i, 0], ht[i, 0], ego_size, tar_size) for k in corners)
        for r in (far - 1e-4, far + 1e-4):
            if r < 0:
                continue
            got = status_from_boxes(
                lo[i : i + 1, None],
                hi[i : i + 1, None],
                ego[i : i + 1],
                r,
                0.0,
                ego_size=ego_size,
                tar_size=tar_size,
                ego_heading=he[i : i + 1],
                tar_heading=ht[i : i + 1],
            )[0, 0]
            assert (got == "colliding") == (r >= far), (i, r, far, got)


def test_zero_rectangles_equal_discs() -> None:
    rng = np.random.default_rng(1)
    B, R, T = 30, 2, 5
    centres = rng.uniform(-4, 4, size=(B, R, T, 2))
    half = rng.uniform(0, 1.5, size=(B, R, T, 2))
    ego = rng.uniform(-1, 1, size=(B, T, 2))
    cert = _cert(centres - half, centres + half)
    out = {}
    for between in (True, False):
        disc = collision_status(cert, ego, 1.0, 0.8, between_steps=between)
        rect = collision_status(
            cert,
            ego,
            1.0,
            0.8,
            "rectangle",
            ego_size=(0.0, 0.0),
            tar_size=(0.0, 0.0),
            ego_heading=0.0,
            tar_heading=0.0,
            between_steps=between,
        )
        np.testing.assert_array_equal(disc, rect)
        out[between] = disc
    assert len(set(out[False].ravel())) == 3  # all three outcomes occur at the sampled steps
    # between the steps (boxes jumping up to 8 m per step here) "free" only gets rarer
    assert not ((out[True] == "free") & (out[False] != "free")).any()
    assert (out[True] == "colliding").sum() == (out[False] == "colliding").sum()


def test_plot_tube_draws_boxes_robust_region_and_ego() -> None:
    from matplotlib.patches import Circle, FancyBboxPatch, Rectangle

    from certify.conformal import RobustTube
    from trajcert.report.tubes import plot_tube
    from trajectories.scene import Scenes

    B, H, T = 2, 4, 3
    past = np.zeros((B, 2, H, 2))
    past[:, 1, :, 0] = np.arange(H)
    future = np.zeros((B, 2, T, 2))
    future[:, 1, :, 0] = H + np.arange(T)
    scenes = Scenes(past=past, future=future, dt=0.1, target=1, ego=0, scene_id=np.arange(B))
    centre = future[:, 1]
    cert = _cert(
        np.stack([centre - 0.2, centre - 0.5], 1), np.stack([centre + 0.2, centre + 0.5], 1), radii=[0.0, 1.0]
    )
    robust = RobustTube(cert, 0.5, np.array([0.1, 0.2, 0.3]), 0.1, 0.01, np.zeros(5))
    ego = np.stack([np.stack([np.zeros(T), 3.0 - np.arange(T)], -1)] * B)
    status = collision_status(cert, ego, 1.0, 1.0)
    fig = plot_tube(scenes, 1, cert, robust=robust, ego_future=ego, r_ego=1.0, status=status)
    ax = fig.axes[0]
    assert sum(isinstance(p, Rectangle) and not isinstance(p, FancyBboxPatch) for p in ax.patches) == 2 * T
    assert sum(isinstance(p, FancyBboxPatch) for p in ax.patches) == T
    assert sum(isinstance(p, Circle) for p in ax.patches) == T
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any(status[1, 1] in lab and "rho=1" in lab for lab in labels)
    with pytest.raises(ValueError, match="index"):
        plot_tube(scenes, 5, cert)

    # an ego far away (issue 23 item 10: the worst scenes showed the ego's whole path, the target a few
    # pixels): the view keeps the target and the ego's closest point; the legend states the gap
    far = np.stack([np.stack([-50.0 * np.arange(T), np.full(T, -3.0)], -1)] * B)  # x 0, -50, -100 at y -3
    ax = plot_tube(scenes, 1, cert, ego_future=far, r_ego=1.0).axes[0]
    x0, x1 = sorted(ax.get_xlim())
    assert -50 < x0 <= 0 and H + T - 1 <= x1 < 20
    # the closest step is the first: the ego at (0, -3), the largest box there [H - 0.5, H + 0.5] x [-0.5, 0.5]
    gap = np.hypot(H - 0.5, 2.5)
    assert any(f"ego future (closest {gap:.3g} m to the tube, step 1)" == lab for lab in _labels(ax))
    # an ego that never comes within the target's extent: the view stays the target's; the legend says
    # where the ego was and lists no footprint it cannot show
    away = np.stack([np.stack([np.full(T, -100.0), np.full(T, -3.0)], -1)] * B)
    ax = plot_tube(scenes, 1, cert, ego_future=away, r_ego=1.0).axes[0]
    assert sorted(ax.get_xlim())[0] > -50
    assert any(lab.startswith("ego future (off view; closest ") for lab in _labels(ax))
    assert not any("ego footprint" in lab for lab in _labels(ax))


def _labels(ax) -> list[str]:
    return [t.get_text() for t in ax.get_legend().get_texts()]


# ------------------------------------------------------------------------- between the sampled steps
def test_an_ego_crossing_a_box_between_two_steps_is_not_free() -> None:
    """Issue 23 item 5: an ego at 30 m/s crosses a 1 m box between two 0.1 s steps; at both sampled
    steps it is 1.5 m from the box centre, so a sampled-time check calls the scene free."""
    lo, hi = np.full((1, 1, 2, 2), -0.5), np.full((1, 1, 2, 2), 0.5)
    ego = np.array([[[-1.5, 0.0], [1.5, 0.0]]])  # 3 m in 0.1 s
    assert status_from_boxes(lo, hi, ego, 0.2, 0.2, between_steps=False)[0, 0] == "free"
    assert status_from_boxes(lo, hi, ego, 0.2, 0.2)[0, 0] == "undecided"
    assert collision_status(_cert(lo, hi), ego, 0.2, 0.2)[0, 0] == "undecided"
    # passing 1 m beside it, the swept ego keeps 0.5 m from the box: free
    beside = ego + np.array([0.0, 1.0])
    assert status_from_boxes(lo, hi, beside, 0.2, 0.2)[0, 0] == "free"
    assert status_from_boxes(lo, hi, beside, 0.2, 0.31)[0, 0] == "undecided"


def _random_segments(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    """n two-step cases [n, 1, 2, 2]: boxes that move and change size, an ego that moves fast."""
    c0 = rng.uniform(-3, 3, size=(n, 2))
    c1 = c0 + rng.uniform(-2, 2, size=(n, 2))
    h = rng.uniform(0.0, 1.2, size=(n, 2, 2))
    centre = np.stack([c0, c1], axis=1)[:, None]
    lo, hi = centre - h[:, None], centre + h[:, None]
    e0 = rng.uniform(-4, 4, size=(n, 2))
    ego = np.stack([e0, e0 + rng.uniform(-4, 4, size=(n, 2))], axis=1)
    margin = rng.uniform(0, 0.4, size=(n, 1, 2))
    return lo, hi, ego, margin


def _point_box_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.sqrt((np.maximum(np.maximum(lo - p, p - hi), 0.0) ** 2).sum(axis=-1))


def test_the_swept_disc_check_is_sound_and_exact_against_brute_force() -> None:
    """Brute force on 3000 random two-step cases: (a) straight target paths between random points of
    the two boxes, on a dense time grid, never come within r of the ego where the check says free;
    (b) the clearance on a dense time grid (distance to the interpolated box, exact in space) is above
    r wherever the check says free, and the check says free wherever it is above r by the grid's
    resolution: exact, not merely conservative."""
    rng = np.random.default_rng(3)
    n, r_ego, r_tar = 3000, 0.3, 0.4
    lo, hi, ego, margin = _random_segments(rng, n)
    status = status_from_boxes(lo, hi, ego, r_ego, r_tar, margin=margin)[:, 0]
    step = status_from_boxes(lo, hi, ego, r_ego, r_tar, margin=margin, between_steps=False)[:, 0]
    s = np.linspace(0.0, 1.0, 2001)[:, None, None]  # [S, 1, 1]
    e = ego[None, :, 0] + s * (ego[None, :, 1] - ego[None, :, 0])  # [S, n, 2]
    blo = lo[None, :, 0, 0] + s * (lo[None, :, 0, 1] - lo[None, :, 0, 0])
    bhi = hi[None, :, 0, 0] + s * (hi[None, :, 0, 1] - hi[None, :, 0, 0])
    m = margin[None, :, 0, 0] + s[..., 0] * (margin[None, :, 0, 1] - margin[None, :, 0, 0])
    clearance = (_point_box_distance(e, blo, bhi) - m).min(axis=0)  # [n]
    r = r_ego + r_tar
    free = status == "free"
    assert (clearance[free] > r).all()
    resolution = (
        np.abs(ego[:, 1] - ego[:, 0]).sum(-1) + np.abs(lo[:, 0, 1] - lo[:, 0, 0]).sum(-1)
    ) / 2000 + 1e-9
    resolution += (
        np.abs(hi[:, 0, 1] - hi[:, 0, 0]).sum(-1) + np.abs(margin[:, 0, 1] - margin[:, 0, 0])
    ) / 2000
    assert free[(clearance > r + resolution) & (step == "free")].all()
    assert 0.1 < free.mean() < 0.9 and (free < (step == "free")).sum() > 50  # the sweep changes answers
    # (a): target points moving on straight lines between the boxes (with the dilation's discs)
    for _ in range(20):
        p0 = lo[:, 0, 0] + rng.uniform(size=(n, 2)) * (hi[:, 0, 0] - lo[:, 0, 0])
        p1 = lo[:, 0, 1] + rng.uniform(size=(n, 2)) * (hi[:, 0, 1] - lo[:, 0, 1])
        p = p0 + s * (p1 - p0)
        gap = np.linalg.norm(e - p, axis=-1) - m  # the dilated target's nearest point
        assert (gap.min(axis=0)[free] > r).all()


def _rect_points(
    centre: np.ndarray, heading: np.ndarray, size: tuple[float, float], k: int = 24
) -> np.ndarray:
    """Points [..., 4 k, 2] on the boundary of rectangles (length, width) at ``centre`` [..., 2]."""
    length, width = size
    t = (np.arange(k) + 0.5) / k - 0.5
    body = np.concatenate(
        [
            np.stack([t * length, np.full(k, width / 2)], -1),
            np.stack([t * length, np.full(k, -width / 2)], -1),
            np.stack([np.full(k, length / 2), t * width], -1),
            np.stack([np.full(k, -length / 2), t * width], -1),
        ]
    )  # [4k, 2]
    cos, sin = np.cos(heading)[..., None], np.sin(heading)[..., None]
    x, y = body[:, 0], body[:, 1]
    return centre[..., None, :] + np.stack([cos * x - sin * y, sin * x + cos * y], axis=-1)


def test_the_swept_rectangle_check_is_sound_against_brute_force() -> None:
    """Rectangles (4.7 x 2.1 m ego, 4.5 x 1.9 m target) turning by up to 0.4 rad per step along the
    shorter arc, the target's centre on straight paths between random points of its boxes: wherever
    the check says free, the brute-force distance between the two outlines (points on each boundary,
    an over-estimate of the true distance) stays above r_ego + r_tar at every time of a dense grid."""
    rng = np.random.default_rng(4)
    n, r_ego, r_tar = 300, 0.2, 0.1
    lo, hi, ego, margin = _random_segments(rng, n)
    lo, hi, ego = lo * 3, hi * 3, ego * 3  # room for cars
    margin = np.zeros_like(margin)
    eh = rng.uniform(-np.pi, np.pi, size=(n, 1)) + np.array([0.0, 1.0]) * rng.uniform(-0.4, 0.4, size=(n, 1))
    th = rng.uniform(-np.pi, np.pi, size=(n, 1)) + np.array([0.0, 1.0]) * rng.uniform(-0.4, 0.4, size=(n, 1))
    sizes = {"ego_size": (4.7, 2.1), "tar_size": (4.5, 1.9)}
    status = status_from_boxes(lo, hi, ego, r_ego, r_tar, ego_heading=eh, tar_heading=th, **sizes)[:, 0]
    free = status == "free"
    assert 0.1 < free.mean() < 0.9
    s = np.linspace(0.0, 1.0, 41)
    r = r_ego + r_tar
    worst = np.full(n, np.inf)
    for _ in range(5):
        p0 = lo[:, 0, 0] + rng.uniform(size=(n, 2)) * (hi[:, 0, 0] - lo[:, 0, 0])
        p1 = lo[:, 0, 1] + rng.uniform(size=(n, 2)) * (hi[:, 0, 1] - lo[:, 0, 1])
        for si in s:
            e = ego[:, 0] + si * (ego[:, 1] - ego[:, 0])
            p = p0 + si * (p1 - p0)
            he = eh[:, 0] + si * ((eh[:, 1] - eh[:, 0] + np.pi) % (2 * np.pi) - np.pi)
            ht = th[:, 0] + si * ((th[:, 1] - th[:, 0] + np.pi) % (2 * np.pi) - np.pi)
            a, b = _rect_points(e, he, sizes["ego_size"]), _rect_points(p, ht, sizes["tar_size"])
            d = np.linalg.norm(a[:, :, None] - b[:, None], axis=-1).min(axis=(1, 2))
            worst = np.minimum(worst, d)
    assert (worst[free] > r).all()
    # and between the steps the rectangles cost at most their turning slack: cases comfortably clear
    # (brute force 1 m beyond r) are certified free
    assert free[worst > r + 1.0].mean() > 0.9
