"""What happened in an episode: ego-caused collisions, progress, minimum distance, TTC*.

* Collisions: the ego's rectangle (the planner's vehicle, at its centre and heading) against the
  real target's rectangle (its recorded position, heading along its path) at every executed step,
  with the drivability checker (touching counts). Replayed traffic does not react, so a collision
  counts as **ego-caused** unless at its first step the ego stands (speed <= ``standing`` m/s) or
  the target comes from behind (its centre lies behind the ego's rear bumper in the ego's frame: a
  rear-end collision by the target). ``fault`` (None without a collision) classifies the first
  collision step with nuPlan's at-fault taxonomy as well (:func:`trajcert.planner.fault.classify`:
  type, nuPlan's verdict, where on the ego, both speeds); a lateral collision counts as at fault
  where the ego's body leaves a ``LANE_WIDTH`` (3.5 m) lane centred on the reference path (nuPlan's
  "in several lanes"; ``lateral_offset`` is the ego centre's distance from that path).
* Progress: the arc length gained along the episode's reference path (the ego's centre projected
  on the polyline), per step (``progress_curve``) and in total.
* Minimum distance between the two rectangles over the executed steps (0 when they touch).
* TTC* (``commonroad-crime``'s ``TTCStar``): at the loop's first step, the time until the ego, on
  its executed trajectory, first collides with the target's recorded one or another road user
  (inf: never). The road boundary is left out (crime adds it; map-free episodes get a stand-in
  corridor lanelet only because crime needs the ego on a lanelet, and triangulating that
  corridor's boundary on a tight DUT roundabout path crashed the drivability checker with a
  segmentation fault).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
from commonroad_dc import pycrcc
from shapely.geometry import Polygon as ShapelyPolygon

from trajcert.planner.closed_loop import LoopTrace
from trajcert.planner.episodes import Episode
from trajcert.planner.fault import classify

__all__ = ["arc_length", "episode_metrics", "ttc_star"]


def arc_length(path: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Arc length [P] along the polyline ``path`` [M, 2] of each point's projection (``points`` [P, 2])."""
    a, b = path[:-1], path[1:]
    seg = b - a
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    out = np.empty(len(points))
    for i, q in enumerate(points):
        with np.errstate(invalid="ignore", divide="ignore"):
            u = np.clip(((q - a) * seg).sum(1) / np.maximum(seg_len**2, 1e-12), 0.0, 1.0)
        proj = a + u[:, None] * seg
        j = int(np.argmin(np.hypot(*(proj - q).T)))
        out[i] = cum[j] + u[j] * seg_len[j]
    return out


#: the lane width (m) assumed around a map-free episode's reference path when nuPlan's lateral rule
#: asks whether the ego straddled lanes
LANE_WIDTH = 3.5


def _distance_to_polyline(path: np.ndarray, q: np.ndarray) -> float:
    a, b = path[:-1], path[1:]
    seg = b - a
    u = np.clip(((q - a) * seg).sum(1) / np.maximum((seg**2).sum(1), 1e-12), 0.0, 1.0)
    return float(np.hypot(*(a + u[:, None] * seg - q).T).min())


def _corners(x: float, y: float, h: float, size: tuple[float, float]) -> np.ndarray:
    u, v = np.array([math.cos(h), math.sin(h)]), np.array([-math.sin(h), math.cos(h)])
    c = np.array([x, y])
    return np.array(
        [c + s * size[0] / 2 * u + q * size[1] / 2 * v for s, q in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    )


def episode_metrics(
    episode: Episode, trace: LoopTrace, reference: np.ndarray | None = None, standing: float = 0.1
) -> dict[str, Any]:
    """Scores of one executed episode (see the module docstring); JSON-ready."""
    S = len(trace.states)
    steps = np.arange(episode.start, episode.start + S)
    tar = episode.target[steps]
    th = episode.target_headings()[steps]
    ego = trace.states
    collided, first, caused = False, None, False
    fault: dict[str, Any] | None = None
    # the target's speed at each step: central differences of its recorded positions
    speed = np.gradient(episode.target, episode.dt, axis=0)
    speed = np.hypot(speed[:, 0], speed[:, 1])[steps]
    dmin = math.inf
    for j in range(S):
        e_rect = pycrcc.RectOBB(
            trace.ego_size[0] / 2, trace.ego_size[1] / 2, float(ego[j, 2]), float(ego[j, 0]), float(ego[j, 1])
        )
        t_rect = pycrcc.RectOBB(
            episode.target_size[0] / 2,
            episode.target_size[1] / 2,
            float(th[j]),
            float(tar[j, 0]),
            float(tar[j, 1]),
        )
        hit = bool(e_rect.collide(t_rect))
        d = (
            0.0
            if hit
            else ShapelyPolygon(_corners(ego[j, 0], ego[j, 1], ego[j, 2], trace.ego_size)).distance(
                ShapelyPolygon(_corners(tar[j, 0], tar[j, 1], th[j], episode.target_size))
            )
        )
        dmin = min(dmin, float(d))
        if hit and not collided:
            collided, first = True, j
            rel = tar[j] - ego[j, :2]
            ahead = rel @ np.array([math.cos(ego[j, 2]), math.sin(ego[j, 2])])
            from_behind = ahead < -trace.ego_size[0] / 2
            caused = bool(ego[j, 3] > standing and not from_behind)
            fault = classify(
                tuple(ego[j]),
                trace.ego_size,
                trace.rear_axle,
                (float(tar[j, 0]), float(tar[j, 1]), float(th[j]), float(speed[j])),
                episode.target_size,
                standing=standing,
            )
    ref = (
        reference
        if reference is not None
        else (trace.reference if trace.reference is not None else episode.reference)
    )
    if fault is not None and first is not None and ref is not None:
        # nuPlan blames a lateral collision on the ego only where it straddles lanes: here, where its
        # body leaves a LANE_WIDTH lane centred on the reference path
        off = _distance_to_polyline(np.asarray(ref, dtype=np.float64), ego[first, :2])
        fault["lateral_offset"] = round(off, 3)
        fault["multiple_lanes"] = bool(off + trace.ego_size[1] / 2 > LANE_WIDTH / 2)
        if fault["type"] == "active-lateral":
            fault["at_fault_nuplan"] = fault["multiple_lanes"]
    if ref is not None:
        s = arc_length(np.asarray(ref, dtype=np.float64), ego[:, :2])
        curve = (s - s[0]).tolist()
    else:
        curve = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(ego[:, :2], axis=0).T))]).tolist()
    return {
        "collision": collided,
        "ego_caused": caused,
        "collision_step": first,
        "fault": fault,
        "min_distance": dmin,
        "progress": float(curve[-1]),
        "progress_curve": [round(c, 3) for c in curve],
        "final_speed": float(ego[-1, 3]),
        "cycles": trace.cycles,
        "fallbacks": trace.fallbacks,
        "fallback_share": trace.fallbacks / max(trace.cycles, 1),
        "fallback_reasons": trace.reasons[:5],
        "plan_seconds": round(trace.plan_seconds, 3),
    }


def ttc_star(episode: Episode, trace: LoopTrace, time_steps: int = 1) -> float:
    """``commonroad-crime`` TTC* (s) at the loop's first step: the ego on its executed trajectory
    against the target's recorded one (and the other road users); inf when it never collides, NaN
    where crime cannot evaluate the scene (the reason is not raised: TTC* is a report, not a check)."""
    try:
        from commonroad.geometry.shape import Rectangle
        from commonroad.prediction.prediction import TrajectoryPrediction
        from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
        from commonroad.scenario.state import CustomState, InitialState
        from commonroad.scenario.trajectory import Trajectory
        from commonroad_crime.data_structure.base import CriMeBase
        from commonroad_crime.data_structure.configuration import CriMeConfiguration
        from commonroad_crime.measure.time.ttc_star import TTCStar
        from commonroad_dc.collision.collision_detection.pycrcc_collision_dispatch import (
            create_collision_checker,
        )

        from trajcert.planner.export import corridor_lanelet, episode_scenario

        # crime's TTCStar loops over time steps time_step .. len(trajectory) - 1 as if the ego's
        # trajectory began at step 0: put the loop's first step at 1 (the episode cut one step before
        # it) and pad the trajectory with two standing copies of the last state (never checked)
        cut = episode.start - 1
        episode = dataclasses.replace(
            episode,
            target=episode.target[cut:],
            ego=episode.ego[cut:],
            start=1,
            others=[(p[cut:], size) for p, size in episode.others],
        )
        scenario, _ = episode_scenario(episode, with_target=True)
        if not scenario.lanelet_network.lanelets:  # crime needs the ego on a lanelet: a wide corridor
            path = episode.reference if episode.reference is not None else trace.states[:, :2]
            scenario.add_objects(corridor_lanelet(path))
        st = trace.states
        t0 = episode.start
        init = InitialState(
            time_step=t0,
            position=st[0, :2].copy(),
            orientation=float(st[0, 2]),
            velocity=float(st[0, 3]),
            acceleration=0.0,
            yaw_rate=0.0,
            slip_angle=0.0,
        )
        states = [
            CustomState(
                time_step=t0 + j,
                position=st[j, :2].copy(),
                orientation=float(st[j, 2]),
                velocity=float(st[j, 3]),
            )
            for j in range(1, len(st))
        ]
        states += [
            CustomState(
                time_step=t0 + len(st) - 1 + j,
                position=st[-1, :2].copy(),
                orientation=float(st[-1, 2]),
                velocity=0.0,
            )
            for j in (1, 2)
        ]
        shape = Rectangle(trace.ego_size[0], trace.ego_size[1])
        ego_id = 999
        scenario.add_objects(
            DynamicObstacle(
                ego_id, ObstacleType.CAR, shape, init, TrajectoryPrediction(Trajectory(t0 + 1, states), shape)
            )
        )
        scenario.assign_obstacles_to_lanelets(obstacle_ids={ego_id}, use_center_only=True)
        cfg = CriMeConfiguration()
        cfg.update(ego_id=ego_id, sce=scenario)
        cfg.debug.draw_visualization = False

        class RoadUsersTTCStar(TTCStar):  # TTC* against the road users only (no road boundary)
            def __init__(self, config: CriMeConfiguration) -> None:
                CriMeBase.__init__(self, config)
                self.sce.remove_obstacle(self.ego_vehicle)
                self.collision_checker = create_collision_checker(self.sce)
                self.sce.add_objects(self.ego_vehicle)

        measure = RoadUsersTTCStar(cfg)
        value = measure.compute(time_step=t0, verbose=False)
        return float(value)
    except Exception:  # noqa: BLE001 - crime raises many kinds of errors on unusual scenes
        return math.nan
