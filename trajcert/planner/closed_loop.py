"""One closed-loop episode: the reactive planner replans the ego around the target's set.

Every ``replan`` steps k (from ``episode.start``) the ego asks ``target_set(k)`` for the target's
set from step k + 1 on (a ``SetBasedPrediction``; ``None``: no usable set, e.g. an abstaining
certificate), builds a drivability-checker ``CollisionChecker`` (the set, the other road users'
recorded trajectories, the road boundary where the episode has a map) and plans with
``commonroad-reactive-planner`` (sampling levels capped, multiprocessing off). The ego executes
the first ``replan`` steps of the plan. Where no plan is feasible (or the set is ``None``, or the
ego has left the reference path's curvilinear domain) it brakes at ``brake`` m/s^2 along its
heading for ``replan`` steps (the emergency-brake fallback, counted; once the ego stands, the
planner returns its own standstill trajectory, which it does not collision-check, and that is
executed, not counted). The real target replays its
recorded track meanwhile; :func:`evaluate` scores what happened.

Pitfalls handled: ``set_reference_path`` gets a prebuilt ``CoordinateSystem``; a position outside
the curvilinear domain raises (caught: fallback); the planning problem is deep-copied (the planner
deletes ``slip_angle`` from it); occupancies are contiguous (the checker ignores their
``time_step``); planner positions are at the rear axle (shifted to the centre for scoring).
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from commonroad.prediction.prediction import SetBasedPrediction
from commonroad.scenario.state import InitialState
from commonroad_dc import pycrcc
from commonroad_dc.boundary.boundary import create_road_boundary_obstacle
from commonroad_dc.collision.collision_detection.pycrcc_collision_dispatch import create_collision_object
from commonroad_rp.reactive_planner import ReactivePlanner
from commonroad_rp.state import ReactivePlannerState
from commonroad_rp.utility.config import ReactivePlannerConfiguration
from commonroad_rp.utility.utils_coordinate_system import create_coordinate_system, create_initial_ref_path

from trajcert.planner.episodes import Episode
from trajcert.planner.export import episode_scenario
from trajcert.planner.occupancy import set_obstacle

__all__ = ["IGNORE", "LoopSettings", "LoopTrace", "run_episode"]


class _Ignore:
    """``target_set(k)`` returning :data:`IGNORE`: plan as if the target were not there (the blind
    reference that shows whether an episode needs the planner to yield at all)."""

    def __repr__(self) -> str:
        return "IGNORE"


IGNORE = _Ignore()

TargetSet = Callable[[int], "SetBasedPrediction | _Ignore | None"]


@dataclass(frozen=True)
class LoopSettings:
    """The planner's settings: ``horizon`` planned steps, a replan every ``replan`` steps, at most
    ``sampling_levels - 1`` sampling levels tried per plan (the planner counts from 1; the default
    2 tries level 1 only: on three L-GAP episodes level 2 changed nothing and cost 3.5x), lateral
    samples within ``d_range`` metres of the reference, ``brake`` m/s^2 for the fallback."""

    horizon: int = 30
    replan: int = 3
    sampling_levels: int = 2
    d_range: tuple[float, float] = (-3.0, 3.0)
    t_min: float = 0.4
    brake: float = 8.0

    def config(self) -> dict[str, Any]:
        return {
            "horizon": self.horizon,
            "replan": self.replan,
            "sampling_levels": self.sampling_levels,
            "d_range": list(self.d_range),
            "t_min": self.t_min,
            "brake": self.brake,
        }


@dataclass
class LoopTrace:
    """What the ego did: ``states`` [S + 1, 4] = (x, y, heading, speed) of its *centre* at steps
    ``episode.start .. start + S``; per planning cycle whether the fallback braked and why; the
    reference path [M, 2] the planner followed."""

    states: np.ndarray
    cycles: int = 0
    fallbacks: int = 0
    reasons: list[str] = field(default_factory=list)
    plan_seconds: float = 0.0
    ego_size: tuple[float, float] = (0.0, 0.0)
    reference: np.ndarray | None = None
    rear_axle: float = 0.0  # metres from the centre back to the rear axle


def _others_collision_objects(episode: Episode) -> list[Any]:
    objs = []
    for pos, (length, width) in episode.others:
        ok = np.isfinite(pos).all(axis=1)
        if ok.sum() < 2:
            continue
        first = int(np.argmax(ok))
        last = first
        while last + 1 < len(pos) and ok[last + 1]:
            last += 1
        seg = pos[first : last + 1]
        d = np.diff(seg, axis=0)
        h = np.arctan2(d[:, 1], d[:, 0])
        h = np.concatenate([h, h[-1:]])
        tvo = pycrcc.TimeVariantCollisionObject(first)
        for j in range(len(seg)):
            tvo.append_obstacle(
                pycrcc.RectOBB(length / 2, width / 2, float(h[j]), float(seg[j, 0]), float(seg[j, 1]))
            )
        objs.append(tvo)
    return objs


def _config(
    episode: Episode, settings: LoopSettings, scenario: Any, problem: Any
) -> ReactivePlannerConfiguration:
    cfg = ReactivePlannerConfiguration()
    cfg.planning.dt = episode.dt
    cfg.planning.time_steps_computation = int(settings.horizon)
    cfg.planning.replanning_frequency = int(settings.replan)
    cfg.planning.__post_init__()  # planning_horizon = dt * steps
    cfg.sampling.num_sampling_levels = int(settings.sampling_levels)
    cfg.sampling.t_min = float(settings.t_min)
    cfg.sampling.d_min, cfg.sampling.d_max = (float(v) for v in settings.d_range)
    cfg.debug.multiproc = False
    cfg.debug.logging_level = "ERROR"
    cfg.debug.show_plots = cfg.debug.save_plots = cfg.debug.draw_traj_set = False
    cfg.update(scenario=scenario, planning_problem=copy.deepcopy(problem))
    return cfg


def _brake(x: ReactivePlannerState, steps: int, dt: float, a: float) -> list[ReactivePlannerState]:
    out, v, pos = [], float(x.velocity), np.asarray(x.position, dtype=np.float64)
    u = np.array([math.cos(x.orientation), math.sin(x.orientation)])
    for j in range(1, steps + 1):
        v_new = max(v - a * dt, 0.0)
        pos = pos + u * (v + v_new) / 2 * dt
        out.append(
            ReactivePlannerState(
                time_step=int(x.time_step) + j,
                position=pos.copy(),
                orientation=float(x.orientation),
                velocity=v_new,
                acceleration=-a if v > 0 else 0.0,
                steering_angle=0.0,
                yaw_rate=0.0,
            )
        )
        v = v_new
    return out


def run_episode(episode: Episode, target_set: TargetSet, settings: LoopSettings | None = None) -> LoopTrace:
    """Drive ``episode`` with the reactive planner around ``target_set(k)`` (see the module docstring)."""
    s = settings or LoopSettings()
    logging.getLogger("RP_LOGGER").setLevel(logging.ERROR)
    scenario, problems = episode_scenario(episode, with_target=False)
    problem = next(iter(problems.planning_problem_dict.values()))
    cfg = _config(episode, s, scenario, problem)
    ref = episode.reference
    if ref is None:
        ref = create_initial_ref_path(scenario.lanelet_network, copy.deepcopy(problem))
    cosy = create_coordinate_system(np.asarray(ref, dtype=np.float64))
    static = _others_collision_objects(episode)
    if scenario.lanelet_network.lanelets:
        static.append(create_road_boundary_obstacle(scenario)[1])
    veh = cfg.vehicle
    init = InitialState(
        time_step=episode.start,
        position=np.asarray(episode.ego_start, dtype=np.float64).copy(),
        orientation=float(episode.ego_heading),
        velocity=float(episode.ego_speed),
        acceleration=0.0,
        yaw_rate=0.0,
        slip_angle=0.0,
    )
    x = ReactivePlannerState.create_from_initial_state(init, veh.wheelbase, veh.wb_rear_axle)
    planner = ReactivePlanner(cfg)
    executed = [x]
    trace = LoopTrace(
        states=np.zeros((0, 4)), ego_size=(float(veh.length), float(veh.width)), reference=np.asarray(ref)
    )
    x_cl: Any = None
    end = episode.start + episode.steps
    k = episode.start
    while k < end:
        n_exec = min(s.replan, end - k)
        trace.cycles += 1
        pred = target_set(k)
        states = None
        reason = ""
        if pred is None:
            reason = "no set"
        else:
            cc = pycrcc.CollisionChecker()
            for obj in static:
                cc.add_collision_object(obj)
            if not isinstance(pred, _Ignore):
                tar = set_obstacle(1000, pred, episode.target[k], 0.0, 0.0, episode.target_size, k)
                cc.add_collision_object(create_collision_object(tar))
            t0 = time.perf_counter()
            try:
                planner.reset(
                    initial_state_cart=x,
                    initial_state_curv=x_cl,
                    collision_checker=cc,
                    coordinate_system=cosy,
                )
                planner.set_desired_velocity(
                    desired_velocity=float(episode.desired_speed), current_speed=float(x.velocity)
                )
                result = planner.plan()
            except (
                Exception
            ) as err:  # the planner raises (ValueError, AssertionError, ...) outside its domain
                result, reason = None, f"planner error: {type(err).__name__}: {err}"[:120]
            trace.plan_seconds += time.perf_counter() - t0
            if result is not None:
                traj, lon, lat = result
                states = [traj.state_list[j] for j in range(1, n_exec + 1)]
                x_cl = (lon[n_exec], lat[n_exec])
            elif not reason:
                reason = "infeasible"
        if states is None:
            trace.fallbacks += 1
            trace.reasons.append(f"step {k}: {reason}")
            states = _brake(x, n_exec, episode.dt, s.brake)
            x_cl = None
        executed.extend(states)
        x = states[-1]
        k += n_exec
    wb = veh.wb_rear_axle
    trace.rear_axle = float(wb)
    trace.states = np.array(
        [
            [
                st.position[0] + wb * math.cos(st.orientation),
                st.position[1] + wb * math.sin(st.orientation),
                st.orientation,
                st.velocity,
            ]
            for st in executed
        ]
    )
    return trace
