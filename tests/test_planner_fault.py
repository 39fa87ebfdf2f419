"""Who caused a collision (trajcert.planner.fault) and the exact linear tube (trajcert.planner.linear_tube).

Both are free of CommonRoad: they run in the normal environment.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from certify.percentile import percentile_certificate
from certify.threat import RealisticThreat
from certify.threat_radius import threat_radius
from smoothing.denoisers import denoiser_from_spec
from smoothing.noise import PositionNoise
from trajcert.planner.fault import box_corners, classify, clip_convex, segment_touches
from trajcert.planner.linear_tube import linear_map, linear_tube
from trajectories.predictors.constant_velocity import ConstantVelocity
from trajectories.scene import Scenes

CAR = (4.5, 1.8)
PED = (0.5, 0.5)


def test_the_five_nuplan_types_and_their_verdicts():
    # ego at the origin heading +x, 10 m/s; rear axle 1.4 m behind the centre
    moving = (0.0, 0.0, 0.0, 10.0)
    ahead = classify(moving, CAR, 1.4, (4.4, 0.0, 0.0, 3.0), CAR)
    assert ahead["type"] == "active-front" and ahead["at_fault_nuplan"] and ahead["ego_caused_rule"]
    assert ahead["contact"] == "front"
    standing = classify(moving, CAR, 1.4, (4.4, 0.0, 0.0, 0.0), CAR)
    assert standing["type"] == "stopped-track" and standing["at_fault_nuplan"]
    stopped = classify((0.0, 0.0, 0.0, 0.0), CAR, 1.4, (4.4, 0.0, math.pi, 5.0), CAR)
    assert (
        stopped["type"] == "stopped-ego" and not stopped["at_fault_nuplan"] and not stopped["ego_caused_rule"]
    )
    rear = classify(moving, CAR, 1.4, (-4.4, 0.0, 0.0, 15.0), CAR)
    assert rear["type"] == "active-rear" and not rear["at_fault_nuplan"] and not rear["ego_caused_rule"]
    assert rear["contact"] == "rear"
    # a car from the left hitting the ego's left side behind the front bumper
    side = classify(moving, CAR, 1.4, (-0.5, 2.95, -math.pi / 2, 6.0), CAR)
    assert side["type"] == "active-lateral" and side["contact"] == "left"
    assert side["at_fault_nuplan"] is False and side["ego_caused_rule"]  # the study's rule blames the ego
    assert classify(moving, CAR, 1.4, (-0.5, 2.95, -math.pi / 2, 6.0), CAR, multiple_lanes=True)[
        "at_fault_nuplan"
    ]
    right = classify(moving, CAR, 1.4, (0.3, -1.0, math.pi / 2, 1.0), PED)
    assert right["contact"] == "right" and right["type"] == "active-lateral"
    assert side["relative_heading_deg"] == pytest.approx(-90.0)


def test_rear_is_measured_from_the_rear_axle_at_150_degrees():
    moving = (0.0, 0.0, 0.0, 10.0)
    # a pedestrian just behind the rear-left corner: 146 degrees from the axle 1.4 m behind the centre
    # (not rear), but behind the rear bumper (the study's rule: not ego-caused)
    y = 1.2
    x = -1.4 - y / math.tan(math.radians(34.0))
    r = classify(moving, CAR, 1.4, (x, y, 0.0, 1.0), (4.0, 4.0))
    assert r["behind_angle_deg"] == pytest.approx(146.0, abs=0.1)
    assert r["type"] != "active-rear" and not r["ego_caused_rule"]
    x = -1.4 - y / math.tan(math.radians(25.0))
    assert classify(moving, CAR, 1.4, (x, y, 0.0, 1.0), (4.0, 4.0))["type"] == "active-rear"


def test_convex_clipping_and_segment_contact_on_the_boundary():
    a = box_corners(0.0, 0.0, 0.0, 2.0, 2.0)
    b = box_corners(1.0, 1.0, 0.0, 2.0, 2.0)
    inter = clip_convex(b, a)
    x, y = inter[:, 0], inter[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    assert area == pytest.approx(1.0)
    assert len(clip_convex(box_corners(5.0, 0.0, 0.0, 2.0, 2.0), a)) == 0
    # the segment x = 1 from y = -3 to 3 touches the box's right edge exactly; shifted by 1e-6 it does not
    assert segment_touches(np.array([1.0, -3.0]), np.array([1.0, 3.0]), a)
    assert not segment_touches(np.array([1.0 + 1e-6, -3.0]), np.array([1.0 + 1e-6, 3.0]), a)
    assert segment_touches(np.array([-0.1, -0.1]), np.array([0.1, 0.1]), a)  # inside
    assert not segment_touches(np.array([1.5, 0.0]), np.array([3.0, 2.0]), a)
    rotated = box_corners(0.0, 0.0, math.pi / 4, 2.0, 2.0)  # a diamond reaching x = sqrt(2)
    assert segment_touches(np.array([1.41, -1.0]), np.array([1.41, 1.0]), rotated)
    assert not segment_touches(np.array([1.42, -1.0]), np.array([1.42, 1.0]), rotated)


H, T, DT = 12, 30, 0.1


def _pasts(rng: np.random.Generator, k: int) -> np.ndarray:
    t = np.arange(H) * DT
    v = rng.uniform(2.0, 20.0, size=k)
    a = rng.uniform(-5.0, 1.0, size=k)
    x = v[:, None] * t + 0.5 * a[:, None] * t**2
    y = rng.uniform(-0.5, 0.5, size=k)[:, None] * t
    return np.stack([x, y], axis=-1) + rng.normal(0.0, 0.05, size=(k, H, 2))


def test_linear_map_of_the_constant_velocity_model():
    A = linear_map(ConstantVelocity(), None, H, T, DT)
    expect = np.zeros((T, H))
    steps = np.arange(1, T + 1)
    expect[:, -1], expect[:, -2] = 1 + steps, -steps
    np.testing.assert_allclose(A, expect, atol=1e-9)


@pytest.mark.parametrize("spec", ["projection:1", "projection:2:4", None])
def test_the_linear_tube_is_the_exact_range_over_the_disc_set(spec):
    rng = np.random.default_rng(3)
    den = None if spec is None else denoiser_from_spec(spec, PositionNoise(1.0))
    past = _pasts(rng, 4)
    d, fixed = 0.3, 2
    lo, hi = linear_tube(ConstantVelocity(), den, past, T, DT, d, fixed)
    A = linear_map(ConstantVelocity(), den, H, T, DT)
    # random members of the disc set (the first `fixed` steps pinned), scaled out to the rim
    for _ in range(200):
        delta = rng.normal(size=past.shape)
        delta *= (d * rng.uniform(0.5, 1.0, size=past.shape[:2]) / np.linalg.norm(delta, axis=-1))[..., None]
        delta[:, :fixed] = 0.0
        med = np.einsum("th,khc->ktc", A, past + delta)
        assert (med >= lo - 1e-9).all() and (med <= hi + 1e-9).all()
    # the bound is attained: every free position moved by d along x with the sign of A[t]
    t = 17
    delta = np.zeros_like(past)
    delta[:, fixed:, 0] = d * np.sign(A[t, fixed:])
    med = np.einsum("h,khc->kc", A[t], past + delta)
    np.testing.assert_allclose(med[:, 0], hi[:, t, 0], atol=1e-9)


def test_the_linear_tube_lies_inside_the_percentile_certificate():
    rng = np.random.default_rng(5)
    noise, spec, d = PositionNoise(2.0), "projection:2:4", 0.25
    den = denoiser_from_spec(spec, noise)
    past = _pasts(rng, 3)
    p = torch.as_tensor(past)
    scenes = Scenes(
        past=torch.stack([p, p], dim=1),
        future=torch.zeros(3, 2, T, 2, dtype=torch.float64),
        dt=DT,
        target=1,
        ego=0,
    )
    rho = float(np.max(threat_radius(RealisticThreat(d, fixed=2), noise, scenes, denoiser=den).upper))
    cert = percentile_certificate(
        ConstantVelocity(),
        scenes,
        noise,
        [rho],
        2000,
        0.05,
        summary="sample",
        k=1,
        band="binomial",
        seed=1,
        denoiser=den,
    )
    plo, phi = cert.box(0)
    lo, hi = linear_tube(ConstantVelocity(), den, past, T, DT, d, 2)
    assert (lo >= plo).all() and (hi <= phi).all()
    # and markedly tighter at 3 s (the percentile box pays the single radius and its sampling band)
    assert ((hi - lo)[:, -1] < 0.7 * (phi - plo)[:, -1]).all()


class _Squares(ConstantVelocity):
    def sample(self, scenes, k, generator=None):
        out = super().sample(scenes, k, generator)
        return out + 0.01 * out**2


def test_the_linear_tube_refuses_a_nonlinear_model():
    past = _pasts(np.random.default_rng(0), 2)
    with pytest.raises(ValueError, match="not linear"):
        linear_tube(_Squares(), None, past, T, DT, 0.25, 2)
    with pytest.raises(ValueError, match="fixed"):
        linear_tube(ConstantVelocity(), None, past, T, DT, 0.25, H + 1)
