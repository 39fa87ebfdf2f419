"""Lead-vehicle episodes and the screening checks (trajcert.planner.lead / screen: no CommonRoad)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from trajcert.planner.episodes import CAR_SIZE
from trajcert.planner.lead import FollowSettings, follow, highway_lead_episodes, slowdown_start
from trajcert.planner.screen import screen_counts, verdict


def _braking_track(v0: float = 10.0, a: float = 5.0, t_b: float = 1.0, n: int = 60) -> np.ndarray:
    t = (np.arange(n) - 11) * 0.1
    tau = np.clip(t - t_b, 0.0, v0 / a)
    x = v0 * np.minimum(t, t_b) + v0 * tau - 0.5 * a * tau**2
    return np.stack([x, np.full(n, 2.0)], axis=1)


def test_follow_puts_the_ego_behind_the_lead_on_its_path():
    track = _braking_track()
    s = FollowSettings(headway=1.0, min_gap=3.0, past=12, steps=40)
    ep = follow(track, 0.1, 11, "lead", "test", s)
    assert ep.start == 11 and ep.steps == 40 and len(ep.target) == 52
    gap = 0.5 * (CAR_SIZE[0] + CAR_SIZE[0]) + max(3.0, 1.0 * 10.0)
    assert ep.info["gap"] == pytest.approx(gap)
    np.testing.assert_allclose(ep.ego_start, [track[11, 0] - gap, 2.0], atol=1e-6)
    assert ep.ego_heading == pytest.approx(0.0, abs=1e-9)
    assert ep.ego_speed == pytest.approx(10.0, rel=1e-6)
    assert ep.desired_speed == pytest.approx(10.0, rel=1e-6)  # the fastest the lead drove
    assert ep.info["lead_min_speed"] == pytest.approx(0.0, abs=1e-6)
    assert np.isnan(np.delete(ep.ego, 11, axis=0)).all()  # only the start is "recorded"
    # the reference path runs along the lead's path, behind the ego's start and far ahead
    assert ep.reference is not None
    assert ep.reference[0, 0] < ep.ego_start[0] and ep.reference[-1, 0] > track[-1, 0] + 100
    np.testing.assert_allclose(ep.reference[:, 1], 2.0, atol=1e-9)
    with pytest.raises(ValueError, match="start"):
        follow(track, 0.1, 5, "lead", "test", s)
    with pytest.raises(ValueError, match="finite"):
        follow(np.full((30, 2), np.nan), 0.1, 11, "lead", "test", s)


def test_slowdown_start_finds_the_braking():
    track = _braking_track(v0=10.0, a=5.0, t_b=1.0, n=60)
    k, drop = slowdown_start(track, 0.1, FollowSettings(past=12, steps=40, min_steps=15))
    assert drop == pytest.approx(10.0, abs=0.3)
    assert 11 <= k <= 11 + 10  # any window that starts before the braking holds the whole drop
    assert slowdown_start(track[:20], 0.1, FollowSettings(past=12, min_steps=15)) is None


def test_generated_leads_brake_and_stand():
    eps = highway_lead_episodes(4, seed=3, brake=(6.0, 6.0), brake_at=(0.5, 0.5))
    for ep in eps:
        v = np.hypot(*np.diff(ep.target, axis=0).T) / ep.dt
        assert v[ep.start] == pytest.approx(ep.info["speed"], rel=1e-6)
        stop = int(ep.start + math.ceil((0.5 + ep.info["speed"] / 6.0) / ep.dt)) + 1
        if stop < len(v):
            assert np.allclose(v[stop:], 0.0, atol=1e-9)  # it stands once stopped
        assert (np.diff(v[ep.start :]) <= 1e-9).all()  # never speeds up


def test_verdict_and_counts():
    ok = {"collision": False, "min_distance": 2.0}
    hit = {"collision": True, "min_distance": 0.0}
    close = {"collision": False, "min_distance": 0.8}
    assert verdict(ok, hit, 1.0) == {"truth_clear": True, "blind_conflict": True, "kept": True}
    assert verdict(ok, close, 1.0)["kept"] and not verdict(ok, close, 0.5)["kept"]
    assert not verdict(hit, hit, 1.0)["kept"] and not verdict(ok, ok, 1.0)["kept"]
    eps = highway_lead_episodes(3, seed=0)
    recs = []
    for ep, (o, b) in zip(eps, [(ok, hit), (hit, hit), (ok, ok)], strict=True):
        recs += [
            {"episode": ep.name, "variant": "oracle", "d_max": None, **o},
            {"episode": ep.name, "variant": "blind", "d_max": None, **b},
        ]
    c = screen_counts(eps, recs, 1.0)
    assert c["all"] == {
        "candidates": 3,
        "truth_clear": 2,
        "blind_conflict": 2,
        "blind_collision": 2,
        "kept": 1,
    }
    assert c["highway/follow"]["kept"] == 1


def test_commonroad_crossings_from_pairs_of_a_files_obstacles(tmp_path):
    from test_commonroad import _state

    from trajcert.planner.episodes import commonroad_pair_episodes
    from trajcert.planner.screen import ConflictSettings, conflict_candidates

    # car 7 drives along y = 50 at 5 m/s from x = 100; car 8 crosses x = 130 northwards at 4 m/s and
    # reaches y = 50 at step 25, long after car 7 passed x = 130 (step 60 never comes: 40 steps)
    n = 40

    def obstacle(i: int, xy, ori: float, v: float) -> str:
        states = [_state("state", t, *xy(t), ori, v) for t in range(1, n)]
        return (
            f'<dynamicObstacle id="{i}"><type>car</type><shape><rectangle><length>4.5</length><width>1.8'
            f"</width></rectangle></shape>{_state('initialState', 0, *xy(0), ori, v)}<trajectory>"
            f"{''.join(states)}</trajectory></dynamicObstacle>"
        )

    cars = obstacle(7, lambda t: (100.0 + 0.5 * t, 50.0), 0.0, 5.0) + obstacle(
        8, lambda t: (130.0, 40.0 + 0.4 * t), math.pi / 2, 4.0
    )
    (tmp_path / "commonroad").mkdir()
    (tmp_path / "commonroad" / "x.xml").write_text(
        '<?xml version="1.0" encoding="UTF-8"?><commonRoad timeStepSize="0.1" commonRoadVersion="2020a" '
        f'benchmarkID="ZAM_Pair-1_1_T-1">{cars}</commonRoad>',
        encoding="utf-8",
    )
    pairs = commonroad_pair_episodes(tmp_path / "commonroad" / "x.xml", past=12)
    assert [(e.info["ego_id"], e.info["obstacle_id"]) for e in pairs] == [(7, 8), (8, 7)]
    assert pairs[0].start == 11 and pairs[0].ego_speed == pytest.approx(5.0) and len(pairs[0].target) == n
    none = dict(dut_lead=0, commonroad_lead=0, lgap_lead=0, lgap_crossing=0, dut_crossing=0, highway_lead=0)
    assert "commonroad_crossing" not in ConflictSettings(**none).config()  # old runs keep their fingerprint
    cs = ConflictSettings(**none, commonroad_crossing=5)
    assert cs.config()["commonroad_crossing"] == 5
    eps = conflict_candidates(cs, tmp_path, None)
    assert {e.info["kind"] for e in eps} == {"crossing"} and {e.source for e in eps} == {"commonroad"}
    crossing = next(e for e in eps if e.info["ego_id"] == 7)
    j = crossing.info["conflict_step"]  # the shifted car 7 reaches x = 130 when car 8 crosses y = 50
    np.testing.assert_allclose(crossing.ego[j], crossing.target[j], atol=0.6)


def test_scenes_leads_follow_each_windows_own_target():
    import torch

    from trajcert.planner.lead import scenes_lead_episodes
    from trajectories.scene import Scenes

    braking = torch.tensor(_braking_track(n=30), dtype=torch.float32)
    standing = torch.zeros_like(braking)
    past = torch.stack([torch.stack([braking, standing]), torch.stack([standing, braking])])  # [2, 2, 30, 2]
    scenes = Scenes(past=past[:, :, :12], future=past[:, :, 12:], dt=0.1, target=torch.tensor([0, 1]))
    eps = scenes_lead_episodes(scenes, "t", agents=None, settings=FollowSettings(past=12, min_steps=10))
    assert sorted((e.info["scene"], e.info["lead"]) for e in eps) == [(0, "0"), (1, "1")]
    assert (
        scenes_lead_episodes(scenes, "t", agents=(0,), settings=FollowSettings(past=12, min_steps=10))[
            0
        ].info["scene"]
        == 0
    )
