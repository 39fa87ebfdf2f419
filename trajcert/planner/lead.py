"""Episodes in which the prediction matters: the ego follows a recorded road user on its own path.

Replayed recordings rarely need the ego to do anything: the recorded ego passed, so a planner
that ignores the target passes too. Here the ego is put *behind* a recorded road user (the lead,
the episode's target), on the lead's own recorded path: whatever the lead recorded -- braking,
slowing for a crossing pedestrian, waiting at a junction -- is what the ego must respect, and a
planner told a wrong future (braking hidden) runs into it.

:func:`follow` builds one such episode from a recorded track [N, 2] at step ``dt``: the ego starts
``gap`` metres (centre to centre: both half lengths plus ``max(min_gap, headway * v0)``) behind the
lead's position at the loop's first step ``start``, on the lead's path (extended straight
backwards where the recording begins later), heading along it, at the lead's speed ``v0`` there;
it wants to drive at the fastest speed the lead recorded over the loop (the road's speed), and
its reference path is the lead's path. The ego has no recorded positions besides its start (NaN,
like a CommonRoad planning problem): predictors only see the lead's past.

Candidates per source (pure numpy; no CommonRoad import here), each window chosen where the lead
slows down most (:func:`slowdown_start`):

* :func:`dut_lead_episodes` -- every DUT vehicle track long enough (campus crosswalk and shared
  space: vehicles yield to pedestrians);
* :func:`commonroad_lead_episodes` -- every obstacle of a CommonRoad file recorded over the whole
  file (the ego follows it on its path; the map and the other obstacles are left out);
* :func:`scenes_lead_episodes` -- either agent of Scenes windows (past and future concatenated),
  e.g. L-GAP's straight-driving ego or its turning car as the lead;
* :func:`highway_lead_episodes` -- generated highway vehicles that brake (constant deceleration),
  for a controlled check.

Whether a candidate is kept (told the truth the ego keeps clear; blind it collides or comes close)
is decided by closed loops: :mod:`trajcert.planner.screen`.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from trajcert.planner.episodes import CAR_SIZE, Episode, _along, _project, _resample, extend_path, headings
from trajectories.datasets.commonroad import read_commonroad
from trajectories.datasets.dut import DUT_FRAME_RATE, dut_files
from trajectories.scene import Scenes

__all__ = [
    "FollowSettings",
    "commonroad_lead_episodes",
    "dut_lead_episodes",
    "follow",
    "highway_lead_episodes",
    "scenes_lead_episodes",
    "slowdown_start",
]


@dataclass(frozen=True)
class FollowSettings:
    """Where the ego starts behind the lead: a gap of ``max(min_gap, headway * v0)`` metres between
    the bumpers (``v0``: the lead's speed at the start); ``past`` observed steps before the loop,
    at most ``steps`` closed-loop steps (the prediction horizon of 3 s covers what the ego must
    react to within the next replanning cycles: a lead that brakes at 8 m/s^2 from 15 m/s stops
    within 1.9 s)."""

    headway: float = 1.0
    min_gap: float = 3.0
    past: int = 12
    steps: int = 40
    min_steps: int = 15

    def config(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _speeds(track: np.ndarray, dt: float) -> np.ndarray:
    """Speeds [N] (m/s) of a track [N, 2]: step lengths over dt, the first repeated."""
    v = np.hypot(*np.diff(track, axis=0).T) / dt
    return np.concatenate([v[:1], v])


def slowdown_start(track: np.ndarray, dt: float, settings: FollowSettings) -> tuple[int, float] | None:
    """The loop's first step (>= ``past - 1``) where the lead's speed drops most within the next
    ``steps`` steps, and that drop (m/s): ``max over k of v[k] - min v[k .. k + steps]``; None where
    the track is shorter than ``past + min_steps``."""
    v = _speeds(track, dt)
    first, n = settings.past - 1, len(track)
    if n < settings.past + settings.min_steps:
        return None
    best: tuple[int, float] | None = None
    for k in range(first, n - settings.min_steps):
        drop = float(v[k] - v[k : k + settings.steps + 1].min())
        if best is None or drop > best[1]:
            best = (k, drop)
    return best


def follow(
    track: np.ndarray,
    dt: float,
    start: int,
    name: str,
    source: str,
    settings: FollowSettings | None = None,
    lead_size: tuple[float, float] = CAR_SIZE,
    ego_size: tuple[float, float] = CAR_SIZE,
    info: dict | None = None,
) -> Episode:
    """A lead-vehicle episode: the ego behind ``track`` [N, 2] (the lead; finite) from step ``start``
    (see the module docstring); the loop lasts at most ``settings.steps`` steps."""
    s = settings or FollowSettings()
    t = np.asarray(track, dtype=np.float64)
    if t.ndim != 2 or t.shape[1] != 2 or not np.isfinite(t).all():
        raise ValueError(f"follow: {name}: track must be finite [N, 2] metres, got shape {t.shape}")
    if not (s.past - 1 <= start < len(t) - 1):
        raise ValueError(f"follow: {name}: start {start} must lie in {s.past - 1}..{len(t) - 2}")
    t = t[start - s.past + 1 : start + s.steps + 1]
    k = s.past - 1
    v = _speeds(t, dt)
    v0 = float(v[k])
    path = extend_path(t, ahead=150.0, behind=60.0 + 2.0 * v0, min_step=0.5)  # 0.5 m: no tracking jitter
    p, cum = _along(path)
    s_lead = _project(p, cum, t[k])[1]
    gap = 0.5 * (lead_size[0] + ego_size[0]) + max(s.min_gap, s.headway * v0)
    s_ego = s_lead - gap
    pos = np.array([np.interp(s_ego, cum, p[:, 0]), np.interp(s_ego, cum, p[:, 1])])
    h = headings(p)
    heading = float(h[min(int(np.searchsorted(cum, s_ego)), len(h) - 1)])
    ego = np.full_like(t, np.nan)
    ego[k] = pos
    return Episode(
        name=name,
        source=source,
        dt=float(dt),
        target=t,
        ego=ego,
        start=k,
        ego_speed=v0,
        ego_heading=heading,
        desired_speed=float(max(v[k:].max(), 1.0)),
        reference=path,
        ego_size=ego_size,
        target_size=lead_size,
        info={
            **(info or {}),
            "kind": "follow",
            "gap": float(gap),
            "lead_speed": v0,
            "lead_min_speed": float(v[k:].min()),
        },
    )


def _candidate(
    track: np.ndarray,
    dt: float,
    name: str,
    source: str,
    settings: FollowSettings,
    min_drop: float,
    size: tuple[float, float] = CAR_SIZE,
    info: dict | None = None,
) -> tuple[float, Episode] | None:
    st = slowdown_start(track, dt, settings)
    if st is None or st[1] < min_drop:
        return None
    k, drop = st
    ep = follow(track, dt, k, name, source, settings, lead_size=size, info={**(info or {}), "drop": drop})
    return drop, ep


def dut_lead_episodes(
    directory: str | os.PathLike | None = None,
    settings: FollowSettings | None = None,
    dt: float = 0.1,
    min_drop: float = 0.5,
    min_speed: float = 1.5,
) -> list[Episode]:
    """Every DUT vehicle track (resampled to ``dt``) whose speed drops by at least ``min_drop`` m/s
    within a window and that drives at least ``min_speed`` m/s at the window's start, as a
    lead-vehicle episode; largest drop first."""
    s = settings or FollowSettings()
    out: list[tuple[float, Episode]] = []
    for clip, vid, track in dut_vehicle_tracks(directory, dt, s.past + s.min_steps):
        c = _candidate(track, dt, f"dut-lead-{clip}-{vid}", "dut", s, min_drop, info={"clip": clip})
        if c is not None and c[1].ego_speed >= min_speed:
            out.append(c)
    out.sort(key=lambda c: -c[0])
    return [ep for _, ep in out]


def dut_vehicle_tracks(
    directory: str | os.PathLike | None, dt: float, min_steps: int
) -> Iterator[tuple[str, int, np.ndarray]]:
    """``(clip, vehicle id, track [T, 2])`` for every DUT vehicle track (``*_traj_veh_filtered.csv``)
    resampled to ``dt`` seconds with at least ``min_steps`` steps, in file and id order."""
    for file in dut_files(directory):
        if not file.name.endswith("_traj_veh_filtered.csv"):
            continue
        df = pd.read_csv(file)
        clip = file.name.replace("_traj_veh_filtered.csv", "")
        for vid, g in df.groupby("id"):
            g = g.sort_values("frame")
            frames = g["frame"].to_numpy(float)
            times = np.arange(frames[0], frames[-1], DUT_FRAME_RATE * dt) / DUT_FRAME_RATE
            if len(times) < min_steps:
                continue
            yield (
                clip,
                int(vid),
                _resample(frames, g[["x_est", "y_est"]].to_numpy(float), times, DUT_FRAME_RATE),
            )


def commonroad_lead_episodes(
    path: str | os.PathLike,
    settings: FollowSettings | None = None,
    min_drop: float = 0.5,
    min_speed: float = 1.5,
) -> list[Episode]:
    """Every obstacle of a CommonRoad file recorded over the whole file as a lead (the ego follows
    it on its recorded path; map-free: the file's lanelets and other obstacles are left out, as the
    inserted ego could overlap them); largest drop first. The lead's ``past`` observed steps must be
    recorded (windows start at step ``past - 1`` or later)."""
    s = settings or FollowSettings()
    f = read_commonroad(path)
    out: list[tuple[float, Episode]] = []
    for tr in f.tracks:
        steps = tr.time_steps
        if len(steps) < 2 or np.any(np.diff(steps) != 1):
            continue
        size = (tr.length, tr.width) if tr.radius == 0 else (2 * tr.radius, 2 * tr.radius)
        c = _candidate(
            tr.positions,
            f.dt,
            f"commonroad-lead-{f.benchmark_id}-{tr.obstacle_id}",
            "commonroad",
            s,
            min_drop,
            size=size,
            info={"obstacle_id": tr.obstacle_id, "file": Path(f.path).name},
        )
        if c is not None and c[1].ego_speed >= min_speed:
            out.append(c)
    out.sort(key=lambda c: -c[0])
    return [ep for _, ep in out]


def scenes_lead_episodes(
    scenes: Scenes,
    source: str,
    agents: tuple[int, ...] | None = (0, 1),
    settings: FollowSettings | None = None,
    min_drop: float = 0.5,
    min_speed: float = 1.5,
) -> list[Episode]:
    """The ``agents`` of each window (past and future concatenated up to the first missing step) as
    leads; ``agents=None``: each window's target (``Scenes.target``, an index per window or one for
    all); largest drop first. ``settings.past`` must not exceed the windows' ``H``."""
    s = settings or FollowSettings()
    if s.past > scenes.H:
        raise ValueError(f"scenes_lead_episodes: settings.past {s.past} > the windows' H = {scenes.H}")
    out: list[tuple[float, Episode]] = []
    for i in range(scenes.B):
        if agents is None:
            t = scenes.target
            agents_i: tuple[int, ...] = (int(t) if isinstance(t, int) else int(t[i]),)
        else:
            agents_i = agents
        for a in agents_i:
            track = np.vstack([scenes.past[i, a].double().numpy(), scenes.future[i, a].double().numpy()])
            ok = np.isfinite(track).all(axis=1)
            if not ok[: scenes.H].all():
                continue
            n = int(np.argmin(ok)) if not ok.all() else len(ok)
            track = track[scenes.H - s.past : n]
            name = scenes.agent_names[a] if scenes.agent_names and a < len(scenes.agent_names) else str(a)
            try:
                c = _candidate(
                    track,
                    scenes.dt,
                    f"{source}-lead-{i}-{name}",
                    source,
                    s,
                    min_drop,
                    info={"scene": i, "lead": name},
                )
            except ValueError:  # a jittering track that does not move: no lead to follow
                continue
            if c is not None and c[1].ego_speed >= min_speed:
                out.append(c)
    out.sort(key=lambda c: -c[0])
    return [ep for _, ep in out]


def highway_lead_episodes(
    n: int,
    seed: int = 0,
    settings: FollowSettings | None = None,
    speed: tuple[float, float] = (10.0, 25.0),
    brake: tuple[float, float] = (3.0, 7.0),
    brake_at: tuple[float, float] = (0.3, 1.5),
    dt: float = 0.1,
) -> list[Episode]:
    """``n`` generated lead vehicles on a straight road: speed ~ U(speed), cruising, then braking at
    ~ U(brake) m/s^2 from a time ~ U(brake_at) s after the loop starts until they stand (seeded)."""
    s = settings or FollowSettings()
    rng = np.random.default_rng(seed)
    out = []
    N = s.past + s.steps
    for i in range(int(n)):
        v0, a, t_b = rng.uniform(*speed), rng.uniform(*brake), rng.uniform(*brake_at)
        t = (np.arange(N) - (s.past - 1)) * dt
        tau = np.clip(t - t_b, 0.0, v0 / a)  # braking time so far (until it stands)
        x = v0 * np.minimum(t, t_b) + v0 * tau - 0.5 * a * tau**2
        track = np.stack([x, np.zeros(N)], axis=1)
        out.append(
            follow(
                track,
                dt,
                s.past - 1,
                f"highway-lead-{i}",
                "highway",
                s,
                info={"speed": float(v0), "brake": float(a), "brake_at": float(t_b), "drop": float(v0)},
            )
        )
    return out
