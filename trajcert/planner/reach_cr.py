"""The target's reachable set from ``commonroad-reach`` as its prediction (the ``reach-cr`` variant).

At each planning step k the target's clean observed state (position, speed from its last two
observed positions, heading of its observed path) becomes the initial state of a commonroad-reach
planning problem on a stand-in road: a corridor lanelet of ``2 x HALF_WIDTH`` metres around the
target's *observed* path extended straight ahead (no future knowledge; map-free episodes have no
lanelets, and the conflict episodes are map-free). commonroad-reach propagates its model -- a
longitudinal and a lateral double integrator in the corridor's curvilinear frame, ``|a_lon|``,
``|a_lat|`` <= ``A_MAX`` m/s^2 (the point-mass stand-in's bound), ``0 <= v_lon``, ``|v_lat|`` <=
``V_LAT`` m/s, the road boundary of the corridor -- over the next ``T`` steps (C++ backend, one
thread), no other traffic. Its drivable area per step (curvilinear rectangles of the reference
point) is mapped to Cartesian quadrilaterals (their four corners; exact on the straight part of the
corridor) and each is dilated exactly by the target's circumscribed disc, so the occupancy holds the
whole footprint: a ``SetBasedPrediction`` from step k + 1 on. A step where commonroad-reach finds no
drivable area (or fails) gives no set: the closed loop brakes (counted), as for an abstaining
certificate.
"""

from __future__ import annotations

import copy
import logging
import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
from commonroad.common.util import Interval
from commonroad.geometry.shape import Circle, ShapeGroup
from commonroad.planning.goal import GoalRegion
from commonroad.planning.planning_problem import PlanningProblem
from commonroad.prediction.prediction import Occupancy, SetBasedPrediction
from commonroad.scenario.scenario import Scenario, ScenarioID
from commonroad.scenario.state import CustomState, InitialState

from trajcert.planner.episodes import Episode, extend_path, headings
from trajcert.planner.export import corridor_lanelet
from trajcert.planner.occupancy import _dilated_polygon, _hull

__all__ = ["A_MAX", "HALF_WIDTH", "V_LAT", "ReachCRSets", "reach_cr_sets"]

A_MAX = 8.0  #: m/s^2, longitudinal and lateral bound
V_LAT = 4.0  #: m/s, lateral speed bound (commonroad-reach's default)
HALF_WIDTH = 15.0  #: m, half width of the stand-in corridor


def _configuration(dt: float, T: int) -> Any:
    import commonroad_reach
    from commonroad_reach.data_structure.configuration import Configuration
    from omegaconf import OmegaConf

    folder = os.path.join(os.path.dirname(commonroad_reach.__file__), "configurations_default")
    conf = OmegaConf.create(
        {
            f[:-5]: OmegaConf.load(os.path.join(folder, f))
            for f in sorted(os.listdir(folder))
            if f.endswith(".yaml")
        }
    )
    tmp = os.path.join(os.environ.get("TMPDIR", "/tmp"), "trajcert-reach")
    for key in ("path_output", "path_logs", "path_pickles", "path_offline_data", "path_scenarios"):
        conf.general[key] = tmp + "/"
    conf.general.name_scenario = "trajcert"
    conf.planning.dt = float(dt)
    conf.planning.steps_computation = int(T)
    conf.planning.coordinate_system = "CVLN"
    conf.reachable_set.mode_computation = 2  # C++ backend
    conf.reachable_set.num_threads = 1
    conf.reachable_set.consider_traffic = False
    ego = conf.vehicle.ego
    ego.a_lon_min, ego.a_lon_max, ego.a_lat_min, ego.a_lat_max = -A_MAX, A_MAX, -A_MAX, A_MAX
    ego.a_max = A_MAX
    ego.v_lon_min, ego.v_lat_min, ego.v_lat_max = 0.0, -V_LAT, V_LAT
    conf.debug.save_plots = conf.debug.save_config = conf.debug.verbose_info = 0
    return Configuration(conf)


def _step_set(
    past: np.ndarray, dt: float, T: int, k: int, r_foot: float, size: tuple[float, float]
) -> SetBasedPrediction | None:
    from commonroad_reach.data_structure.reach.reach_interface import ReachableSetInterface
    from commonroad_reach.utility.coordinate_system import convert_to_cartesian_polygon

    p, v_vec = past[-1], (past[-1] - past[-2]) / dt
    speed = float(np.hypot(*v_vec))
    h = float(headings(past)[-1])
    try:
        ref = extend_path(
            past, ahead=max(60.0, 2.0 * (speed * T * dt + 0.5 * A_MAX * (T * dt) ** 2)), behind=30.0
        )
    except ValueError:  # a standing target: a straight stand-in along its heading
        u = np.array([math.cos(h), math.sin(h)])
        ref = p + np.outer(np.arange(-30.0, 61.0), u)
    scenario = Scenario(dt, ScenarioID(country_id="ZAM", map_name="reach"))
    scenario.add_objects(corridor_lanelet(ref, half_width=HALF_WIDTH))
    init = InitialState(
        time_step=0,
        position=p.copy(),
        orientation=h,
        velocity=speed,
        acceleration=0.0,
        yaw_rate=0.0,
        slip_angle=0.0,
    )
    goal = GoalRegion([CustomState(time_step=Interval(1, int(T)), position=Circle(3.0, ref[-1].copy()))])
    problem = PlanningProblem(1, init, goal)
    config = _configuration(dt, T)
    config.vehicle.ego.length, config.vehicle.ego.width = float(size[0]), float(size[1])
    config.update(scenario=scenario, planning_problem=copy.deepcopy(problem))
    ri = ReachableSetInterface(config)
    ri.compute_reachable_sets(verbose=False)
    clcs = config.planning.CLCS
    occ = []
    for t in range(1, int(T) + 1):
        shapes: list[Any] = []
        for node in ri.drivable_area_at_step(t):
            for poly in convert_to_cartesian_polygon(node.bounds, clcs, False):
                verts = _hull(np.asarray(poly.vertices, dtype=np.float64).reshape(-1, 2))
                shapes += _dilated_polygon(verts, r_foot)
        if not shapes:
            return None
        occ.append(Occupancy(k + t, ShapeGroup(shapes)))
    return SetBasedPrediction(k + 1, occ)


class ReachCRSets:
    """The ``reach-cr`` sets of one episode at its planning steps (module docstring), computed on
    first use per step; ``half`` [K] the mean over the steps of the largest distance (m) from the
    predicted centre to the set's bounding box corner (the summary's set radius)."""

    name = "reach-cr"
    kind = "reach-cr"
    abstained = None
    attack_info = None

    def __init__(self, episode: Episode, steps: Sequence[int], past: int, future: int) -> None:
        self.episode, self.steps, self.past, self.future = episode, list(steps), int(past), int(future)
        self.r_foot = 0.5 * math.hypot(*episode.target_size)
        self.radii: list[float] = []
        self.failed = 0

    def prediction(self, k: int) -> SetBasedPrediction | None:
        logging.getLogger("REACH_LOGGER").setLevel(logging.ERROR)
        ep = self.episode
        past = ep.target[max(0, int(k) - self.past + 1) : int(k) + 1]
        try:
            pred = _step_set(past, ep.dt, self.future, int(k), self.r_foot, ep.target_size)
        except Exception:  # noqa: BLE001 - commonroad-reach raises on degenerate corridors
            pred = None
        if pred is None:
            self.failed += 1
            return None
        r = []
        for o in pred.occupancy_set:
            b = np.array(
                [s.center if isinstance(s, Circle) else np.mean(s.vertices, axis=0) for s in o.shape.shapes]
            )
            r.append(float(np.max(np.linalg.norm(b - b.mean(axis=0), axis=1))) + self.r_foot)
        self.radii.append(float(np.mean(r)))
        return pred

    def mean_radius(self) -> float:
        return float(np.mean(self.radii)) if self.radii else math.inf


def reach_cr_sets(episode: Episode, steps: Sequence[int], past: int, future: int) -> ReachCRSets:
    """The ``reach-cr`` variant's sets of ``episode`` (see :class:`ReachCRSets`)."""
    return ReachCRSets(episode, steps, past, future)
