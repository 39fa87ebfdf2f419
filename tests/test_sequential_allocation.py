"""The cross-scene allocation of certify.sequential_allocation (SequentialPlan(allocation=...)).

Validity is tested statistically: the allocation stops each scene by a rule that reads the other
scenes' boxes (optional stopping driven by the other scenes); over 400 scenes with known shifted
percentiles the anytime-valid certificate fails no more often than alpha plus 3 standard errors,
and the same code with fixed-n order statistics at every look fails that test. The rest checks
the mechanics: which scenes stop, the recorded reasons, the threshold decision, the floor of a
bound, records and bad input.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import failure_limit, straight_line_scenes
from test_sequential_certificates import SIGMA, Spread, _cv_truth, _fails, _fixed_n_indices

import certify.sequential_certificates as seqc
from certify.certificate import worst_distance
from certify.sequential import SequentialPlan
from certify.sequential_allocation import CrossSceneAllocation, floor_distance
from certify.sequential_certificates import (
    sequential_bounded_mean_certificate,
    sequential_percentile_certificate,
)
from smoothing import PositionNoise
from trajectories.predictors import ConstantVelocity
from trajectories.scene import Scenes


def _with_future(sc: Scenes, future: torch.Tensor, scene_id: torch.Tensor | None = None) -> Scenes:
    return Scenes(past=sc.past, future=future, dt=sc.dt, target=0, scene_id=scene_id)


@pytest.mark.parametrize("allocation", ["median", "threshold"])
def test_the_allocation_keeps_the_guarantee_and_a_fixed_n_bound_does_not(monkeypatch, allocation) -> None:
    """400 copies of one scene (known percentiles of the constant-velocity prediction under
    position noise), each measured against its own ground truth: the truths lie below-left of the
    box at distances spread over 0.75 to 1.5 standard deviations, so the scenes' bounds differ by
    about as much as the boxes' slack, and the median rule stops scenes at different looks by
    comparing them with the others (the threshold rule: with the threshold at the scenes' median
    ideal bound, by the side each scene's interval settles on)."""
    reps, alpha, radii = 400, 0.2, np.array([0.5])
    sc = straight_line_scenes(reps)
    lo, hi = _cv_truth(reps, radii)
    centre = torch.as_tensor((lo + hi)[:, 0] / 2, dtype=torch.float32)  # [B, 1, 2]
    offset = torch.linspace(0.75, 1.5, reps)[:, None, None] * W
    sc = _with_future(sc, (centre - offset)[:, None])
    y = sc.target_future.double().numpy()
    thr = float(np.median(worst_distance(lo, hi, y))) if allocation == "threshold" else None
    plan = SequentialPlan(
        n_max=600, n_first=20, growth=1.5, tolerance=0.0, allocation=allocation, threshold=thr
    )
    args = (ConstantVelocity(), sc, PositionNoise(SIGMA), radii, alpha, plan)
    cert = sequential_percentile_certificate(*args, summary="sample", seed=5)
    assert _fails(cert, lo, hi).mean() <= failure_limit(alpha, reps)
    n, why = cert.per_scene["n"], cert.per_scene["stopped_by"]
    assert (why == allocation).sum() >= reps // 4 and np.unique(n[why == allocation]).size >= 3
    monkeypatch.setattr(seqc, "sequential_order_statistic_indices", _fixed_n_indices)
    naive = sequential_percentile_certificate(*args, summary="sample", seed=5)
    assert _fails(naive, lo, hi).mean() > failure_limit(alpha, reps)


W = SIGMA * math.sqrt(5.0)


def _separated(B: int = 5) -> Scenes:
    """B scenes of small noise whose bounds lie about 1, 2, ..., B m from their ground truth."""
    sc = straight_line_scenes(B)
    m = ConstantVelocity().sample(sc, 1)[:, 0]  # [B, T, 2]
    d = torch.arange(1, B + 1, dtype=torch.float32)[:, None, None] / math.sqrt(2.0)
    return _with_future(sc, (m - d)[:, None], torch.ones(B, dtype=torch.long))


def test_only_the_scenes_the_median_needs_draw_on() -> None:
    sc = _separated()
    noise, radii = PositionNoise(0.01), [0.5]
    plan = SequentialPlan(n_max=1600, n_first=100, tolerance=0.0, allocation="median")
    cert = sequential_percentile_certificate(Spread(), sc, noise, radii, 0.05, plan, seed=2, k=1)
    np.testing.assert_array_equal(cert.per_scene["n"], [100, 100, 1600, 100, 100])
    why = list(cert.per_scene["stopped_by"])
    assert why[:2] == why[3:] == ["median", "median"] and why[2] != "median"  # the median scene ran to n_max
    assert cert.params["plan"]["allocation"] == "median" and "stopping time" in cert.statement
    per_scene = sequential_percentile_certificate(
        Spread(), sc, noise, radii, 0.05, SequentialPlan(n_max=1600, n_first=100, tolerance=0.0), seed=2, k=1
    )
    assert np.all(per_scene.per_scene["n"] == 1600) and "allocation" not in per_scene.params["plan"]
    bound, ref = cert.certified_ade(sc.target_future), per_scene.certified_ade(sc.target_future)
    assert np.median(bound) == pytest.approx(np.median(ref), rel=0.02)  # the median scene drew the same
    assert np.all(np.argsort(bound[:, 0]) == np.arange(5))  # the stopped scenes stay on their side


def test_a_threshold_stops_every_scene_once_the_median_side_is_settled() -> None:
    sc = _separated()
    noise, radii = PositionNoise(0.01), [0.5]
    for thr, side in [(2.5, False), (3.5, True)]:
        plan = SequentialPlan(n_max=1600, n_first=100, tolerance=0.0, allocation="threshold", threshold=thr)
        cert = sequential_percentile_certificate(Spread(), sc, noise, radii, 0.05, plan, seed=2, k=1)
        np.testing.assert_array_equal(cert.per_scene["n"], [100] * 5)
        assert set(cert.per_scene["stopped_by"]) == {"threshold"}
        assert (np.median(cert.certified_ade(sc.target_future)) <= thr) == side


def test_the_floor_is_the_smallest_bound_of_any_box_around_the_inside_bounds() -> None:
    rng = np.random.default_rng(0)
    B, R, T = 40, 2, 3
    up, low = rng.normal(size=(B, R, T, 2)), rng.normal(size=(B, R, T, 2))  # nested where up <= low
    y = rng.normal(size=(B, T, 2)) * 2
    y[0, 1] = np.nan  # a missing step
    floor = floor_distance(up, low, y)
    for _ in range(200):  # random boxes [a, b] with a <= up, b >= low, a <= b
        a = up - rng.exponential(size=up.shape) * rng.integers(0, 2, size=up.shape)
        b = np.maximum(low, a) + rng.exponential(size=up.shape) * rng.integers(0, 2, size=up.shape)
        assert np.all(worst_distance(a, b, y) >= floor - 1e-12)
    nested = up <= low
    point = np.clip(np.nan_to_num(y)[:, None], low, up)  # crossed: one point between the half-lines
    box_lo, box_hi = np.where(nested, up, point), np.where(nested, low, point)
    np.testing.assert_allclose(worst_distance(box_lo, box_hi, y), floor)  # attained: the floor is tight
    assert np.all(floor_distance(np.full_like(up, np.inf), np.full_like(low, -np.inf), y)[1:] == 0)


def test_bad_allocations_are_refused() -> None:
    for kw, match in [
        ({"allocation": "scenes"}, "allocation"),
        ({"allocation": "threshold"}, "threshold"),
        ({"allocation": "median", "threshold": 1.0}, "threshold"),
        ({"allocation": "threshold", "threshold": -1.0}, "threshold"),
        ({"allocation": "threshold", "threshold": math.inf}, "threshold"),
    ]:
        with pytest.raises(ValueError, match=match):
            SequentialPlan(**kw)
    sc = _separated(2)
    with pytest.raises(ValueError, match="allocation 'median'"):
        sequential_bounded_mean_certificate(
            ConstantVelocity(), sc, PositionNoise(SIGMA), [0.5], 0.05, SequentialPlan(allocation="median")
        )
    with pytest.raises(ValueError, match="one per radius"):
        CrossSceneAllocation("threshold", np.zeros((2, 1, 2)), 3, (1.0, 2.0))
    plan = SequentialPlan(n_max=200, allocation="threshold", threshold=(1.0, 2.0))
    assert plan.threshold == (1.0, 2.0) and plan.describe()["threshold"] == (1.0, 2.0)
