"""The commonroad-reach variant (trajcert.planner.reach_cr): the occupancies hold the target."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytestmark = pytest.mark.planner
pytest.importorskip("commonroad_reach", reason="needs the planner extra (pip install -e '.[planner]')")

from commonroad.geometry.shape import Circle, Polygon, Rectangle  # noqa: E402
from shapely.geometry import Point  # noqa: E402
from shapely.geometry import Polygon as ShapelyPolygon  # noqa: E402

from trajcert.planner.lead import highway_lead_episodes  # noqa: E402
from trajcert.planner.reach_cr import A_MAX, reach_cr_sets  # noqa: E402


def _covers(shapes, q: np.ndarray) -> bool:
    pt = Point(float(q[0]), float(q[1]))
    for s in shapes:
        if isinstance(s, Circle) and np.hypot(*(q - s.center)) <= s.radius + 1e-6:
            return True
        if isinstance(s, (Polygon, Rectangle)) and ShapelyPolygon(s.vertices).buffer(1e-6).contains(pt):
            return True
    return False


def test_reach_cr_occupancies_hold_a_lead_that_brakes_within_the_bound():
    # a lead at 12 m/s that brakes at 7 m/s^2 (within A_MAX) half a second into the prediction
    ep = highway_lead_episodes(1, speed=(12.0, 12.0), brake=(7.0, 7.0), brake_at=(0.5, 0.5))[0]
    T = 20
    sets = reach_cr_sets(ep, [ep.start], past=12, future=T)
    pred = sets.prediction(ep.start)
    assert pred is not None and sets.failed == 0
    occ = pred.occupancy_set
    assert [o.time_step for o in occ] == list(range(ep.start + 1, ep.start + T + 1))  # contiguous
    r_foot = 0.5 * math.hypot(*ep.target_size)
    for t, o in enumerate(occ, start=1):
        true = ep.target[ep.start + t]
        assert _covers(o.shape.shapes, true), f"step {t}: the recorded lead lies outside the reachable set"
        # and its footprint: every point r_foot away from the centre along the road
        for d in (np.array([r_foot, 0.0]), np.array([-r_foot, 0.0])):
            assert _covers(o.shape.shapes, true + 0.99 * d)
    # not everything: far beyond what the bound allows (constant speed + A_MAX t^2 / 2 + footprint)
    t_end = T * ep.dt
    beyond = ep.target[ep.start] + np.array([12.0 * t_end + 0.5 * A_MAX * t_end**2 + r_foot + 2.0, 0.0])
    assert not _covers(occ[-1].shape.shapes, beyond)
    assert 0 < sets.mean_radius() < math.inf
