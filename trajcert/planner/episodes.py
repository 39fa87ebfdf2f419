"""Closed-loop episodes: an ego, a target and (optionally) other replayed road users on one time axis.

An :class:`Episode` holds recorded tracks at one time step ``dt``: the target's positions
``target`` [N, 2] (every step finite; the real target replays them whatever the ego does), the
ego's recorded positions ``ego`` [N, 2] (NaN where not recorded: a CommonRoad planning problem
records only the initial state), the step ``start`` at which the closed loop begins (the target
has ``past`` observed steps up to it), the ego's reference path, desired speed and footprints.

Sources (pure numpy; no CommonRoad import here):

* :func:`from_scenes` -- any Scenes with an ego (L-GAP: ego and ``tar``; users' tables): past and
  future concatenated; the ego's recorded path is the reference path.
* :func:`lgap_episodes` -- the L-GAP scenes where the target accepted the gap (it turns across
  the ego's lane before the ego passes), those with the smallest time gap first.
* :func:`dut_episodes` -- DUT vehicle pairs that come close in one clip, resampled to ``dt``.
* :func:`critical` -- an episode made interactive: the ego's recorded track shifted along its path
  so that it would reach the target's path when the target does.
* :func:`commonroad_episodes` -- a CommonRoad file's planning problem (ego) against each of its
  obstacles that comes within reach of the ego's initial position; the target's ``past`` steps
  before the file's first state are extrapolated backwards at its initial velocity (stated in
  ``info["padded"]``).
* :func:`commonroad_pair_episodes` -- pairs of a CommonRoad file's obstacles (one replays as the ego
  on its recorded path, the other is the target), for :func:`critical` crossings.

:meth:`Episode.scenes` cuts the target's observed past at any step into a :class:`Scenes` of
one window (scene-local coordinates, ``info["origin"]``), which is what every predictor sees.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from trajectories.datasets.commonroad import read_commonroad
from trajectories.datasets.dut import DUT_FRAME_RATE, dut_files
from trajectories.scene import Scenes

__all__ = [
    "CAR_SIZE",
    "Episode",
    "commonroad_episodes",
    "commonroad_pair_episodes",
    "critical",
    "dut_episodes",
    "extend_path",
    "from_scenes",
    "lgap_episodes",
]

#: (length, width) in metres of a car where the data gives none (L-GAP, DUT)
CAR_SIZE = (4.5, 1.8)


def headings(path: np.ndarray, min_step: float = 1e-3) -> np.ndarray:
    """Headings [N] (rad) of a path [N, 2] from its steps; standing steps take the nearest moving one's."""
    p = np.asarray(path, dtype=np.float64)
    d = np.diff(p, axis=0)
    moving = np.hypot(d[:, 0], d[:, 1]) > min_step
    if not moving.any():
        return np.zeros(len(p))
    h = np.arctan2(d[:, 1], d[:, 0])
    idx = np.nonzero(moving)[0]
    nearest = idx[np.clip(np.searchsorted(idx, np.arange(len(d))), 0, len(idx) - 1)]
    h = h[nearest]
    return np.concatenate([h, h[-1:]])


def extend_path(
    path: np.ndarray, ahead: float = 150.0, behind: float = 30.0, min_step: float = 0.05
) -> np.ndarray:
    """The path [N, 2] without standing points, extended straight by ``ahead`` / ``behind`` metres
    along its end headings (a reference path the curvilinear frame can hold the ego on)."""
    p = np.asarray(path, dtype=np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    keep = [p[0]]
    for q in p[1:]:
        if np.hypot(*(q - keep[-1])) >= min_step:
            keep.append(q)
    p = np.array(keep)
    if len(p) < 2:
        raise ValueError("extend_path: the path does not move (needs two points at least min_step apart)")
    h = headings(p)
    u0, u1 = np.array([math.cos(h[0]), math.sin(h[0])]), np.array([math.cos(h[-1]), math.sin(h[-1])])
    back = p[0] - np.outer(np.arange(int(behind), 0, -1), u0)
    front = p[-1] + np.outer(np.arange(1, int(ahead) + 1), u1)
    return np.vstack([back, p, front])


@dataclass
class Episode:
    """One closed-loop episode (see the module docstring). Arrays in metres at steps ``dt`` apart."""

    name: str
    source: str
    dt: float
    target: np.ndarray  # [N, 2]
    ego: np.ndarray  # [N, 2], NaN where not recorded
    start: int
    ego_speed: float
    ego_heading: float
    desired_speed: float
    reference: np.ndarray | None = None  # [M, 2]; None: the route planner's (CommonRoad map)
    ego_size: tuple[float, float] = CAR_SIZE
    target_size: tuple[float, float] = CAR_SIZE
    others: list[tuple[np.ndarray, tuple[float, float]]] = field(default_factory=list)
    scenario_file: str | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = np.asarray(self.target, dtype=np.float64)
        if t.ndim != 2 or t.shape[1] != 2 or not np.isfinite(t).all():
            raise ValueError(f"Episode {self.name}: target must be finite [N, 2] metres, got shape {t.shape}")
        e = np.asarray(self.ego, dtype=np.float64)
        if e.shape != t.shape:
            raise ValueError(f"Episode {self.name}: ego must be [N={len(t)}, 2] like target, got {e.shape}")
        if not (0 < self.start < len(t)) or not np.isfinite(e[self.start]).all():
            raise ValueError(
                f"Episode {self.name}: start {self.start} must be a recorded ego step in 1..{len(t) - 1}"
            )
        self.target, self.ego = t, e

    @property
    def steps(self) -> int:
        """Closed-loop steps: from ``start`` to the target's last recorded step."""
        return len(self.target) - 1 - self.start

    @property
    def ego_start(self) -> np.ndarray:
        return self.ego[self.start]

    def target_headings(self) -> np.ndarray:
        return headings(self.target)

    def scenes(self, steps: Sequence[int], past: int, future: int) -> Scenes:
        """Windows whose last observed step is each of ``steps``: agents [ego, tar], ``past`` [B, 2, H, 2]
        and ``future`` [B, 2, T, 2] (NaN beyond the recording), scene-local (``info["origin"]``
        [B, 2] is the target's position at the step), ``info["step"]`` [B]."""
        H, T, N = int(past), int(future), len(self.target)
        pasts, futures, origins = [], [], []
        for k in steps:
            k = int(k)
            if k - H + 1 < 0 or k >= N:
                raise ValueError(
                    f"Episode {self.name}: step {k} needs {H} observed steps (0 <= k - H + 1, k < {N})"
                )
            origin = self.target[k]
            idx_f = np.arange(k + 1, k + T + 1)
            fut = np.full((2, T, 2), np.nan)
            ok = idx_f < N
            fut[0, ok], fut[1, ok] = self.ego[idx_f[ok]], self.target[idx_f[ok]]
            pasts.append(np.stack([self.ego[k - H + 1 : k + 1], self.target[k - H + 1 : k + 1]]) - origin)
            futures.append(fut - origin)
            origins.append(origin)
        return Scenes(
            past=torch.as_tensor(np.stack(pasts), dtype=torch.float32),
            future=torch.as_tensor(np.stack(futures), dtype=torch.float32),
            dt=self.dt,
            target=1,
            ego=0,
            agent_names=("ego", "tar"),
            info={
                "origin": torch.as_tensor(np.stack(origins), dtype=torch.float64),
                "step": torch.as_tensor(list(steps), dtype=torch.long),
            },
            meta={"episode": self.name, "source": self.source},
        )


def _speed_heading(path: np.ndarray, k: int, dt: float) -> tuple[float, float]:
    d = path[k] - path[k - 1]
    h = headings(path[: k + 1])[-1]
    return float(np.hypot(*d) / dt), float(h)


def from_scenes(scenes: Scenes, index: int, name: str | None = None, source: str = "scenes") -> Episode:
    """An episode from one scene with an ego: the ego's and target's past and future concatenated
    (the target's future must be recorded to its end: steps after its first NaN are dropped); the
    loop starts at the last observed step, the ego's recorded path is the reference path and its
    mean recorded speed the desired speed."""
    if scenes.ego is None:
        raise ValueError("from_scenes: the scenes have no ego (Scenes.ego is None)")
    i = int(index)
    ego_i = int(scenes.ego if isinstance(scenes.ego, int) else scenes.ego[i])
    tar_i = int(scenes.target if isinstance(scenes.target, int) else scenes.target[i])
    past, fut = scenes.past[i].double().numpy(), scenes.future[i].double().numpy()
    ok = np.isfinite(fut[tar_i]).all(axis=1) & np.isfinite(fut[ego_i]).all(axis=1)
    n_f = int(np.argmin(ok)) if not ok.all() else len(ok)
    if n_f < 1:
        raise ValueError(f"from_scenes: scene {i} has no recorded future step of both the ego and the target")
    target = np.vstack([past[tar_i], fut[tar_i, :n_f]])
    ego = np.vstack([past[ego_i], fut[ego_i, :n_f]])
    start = scenes.H - 1
    v, h = _speed_heading(ego, start, scenes.dt)
    speeds = np.hypot(*np.diff(ego, axis=0).T) / scenes.dt
    return Episode(
        name=name or f"{source}-{i}",
        source=source,
        dt=float(scenes.dt),
        target=target,
        ego=ego,
        start=start,
        ego_speed=v,
        ego_heading=h,
        desired_speed=float(speeds.mean()),
        reference=extend_path(ego),
        info={"scene": i},
    )


def lgap_episodes(scenes: Scenes, count: int) -> list[Episode]:
    """The ``count`` L-GAP scenes (of ``load_lgap()``) where the target accepted the gap, smallest
    time gap first: the gap is the time between the target's and the ego's arrival at the point of
    the ego's path closest to the target's future (the tightest interactions)."""
    if scenes.info is None or "accepted" not in scenes.info:
        raise ValueError("lgap_episodes: expected L-GAP scenes with info['accepted']")
    accepted = np.nonzero(scenes.info["accepted"].numpy().astype(bool))[0]
    gaps = []
    for i in accepted.tolist():
        ep = from_scenes(scenes, int(i), source="lgap")
        d = np.linalg.norm(ep.ego[:, None, :] - ep.target[None, ep.start :, :], axis=-1)  # [N, N - start]
        a, b = np.unravel_index(np.argmin(d), d.shape)
        gaps.append((abs(a - (b + ep.start)) * ep.dt + float(d[a, b]) / 10.0, int(i)))
    chosen = [i for _, i in sorted(gaps)[: int(count)]]
    out = []
    for i in chosen:
        ep = from_scenes(scenes, i, name=f"lgap-{i}", source="lgap")
        if scenes.info is not None and "subject_id" in scenes.info:
            ep.info["subject_id"] = int(scenes.info["subject_id"][i])
        out.append(ep)
    return out


def _along(path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    seg = np.hypot(*np.diff(path, axis=0).T)
    return path, np.concatenate([[0.0], np.cumsum(seg)])


def _project(path: np.ndarray, cum: np.ndarray, q: np.ndarray) -> tuple[float, float]:
    """(distance, arc length) of the point of polyline ``path`` nearest to ``q``."""
    a, b = path[:-1], path[1:]
    seg = b - a
    ll = np.maximum((seg**2).sum(1), 1e-12)
    u = np.clip(((q - a) * seg).sum(1) / ll, 0.0, 1.0)
    proj = a + u[:, None] * seg
    d = np.hypot(*(proj - q).T)
    j = int(np.argmin(d))
    return float(d[j]), float(cum[j] + u[j] * np.sqrt(ll[j]))


def critical(
    episode: Episode,
    max_offset: float = 2.0,
    brake: float = 8.0,
    margin: float = 3.0,
    check_brake: bool = True,
) -> Episode | None:
    """The episode made interactive: the ego's recorded track shifted along its own path so that,
    at its recorded speeds, it reaches the point of its path nearest to the target's future when
    the target does (``max_offset``: the target must come that close to the ego's path, else None),
    provided that the conflict can be avoided: an ego that brakes at ``brake`` m/s^2 along its path
    from the first step keeps its circumscribed disc more than ``margin`` metres clear of the
    target's at every step (else None: no planner could be asked to avoid it). ``check_brake=False``
    skips that check (a closed loop told the truth decides instead: :mod:`trajcert.planner.screen`).

    Replayed traffic that never met the recorded ego cannot show what a wrong prediction costs: an
    ego that drives as recorded passes untouched whatever it is told. Shifted, an ego that ignored
    the target would meet it, so the planner has to yield to what it is told. ``info["shift"]`` is
    the shift in metres (positive: the ego starts further ahead).
    """
    if episode.reference is None or not np.isfinite(episode.ego).all():
        return None
    path, cum = _along(episode.reference)
    s_ego = np.array([_project(path, cum, q)[1] for q in episode.ego])
    best = min(
        _project(path, cum, episode.target[j]) + (j,) for j in range(episode.start + 1, len(episode.target))
    )
    dist, s_conflict, j = best
    if dist > max_offset:
        return None
    shift = s_conflict - s_ego[j]
    s_new = s_ego + shift
    if s_new.min() < 0 or s_new.max() > cum[-1]:
        return None
    ego = np.stack([np.interp(s_new, cum, path[:, 0]), np.interp(s_new, cum, path[:, 1])], axis=1)
    v, h = _speed_heading(ego, episode.start, episode.dt)
    if check_brake:
        k = np.arange(len(ego) - episode.start) * episode.dt  # braking from the start along the path
        s_brake = s_new[episode.start] + np.where(
            k < v / brake, v * k - 0.5 * brake * k**2, v**2 / (2 * brake)
        )
        braked = np.stack([np.interp(s_brake, cum, path[:, 0]), np.interp(s_brake, cum, path[:, 1])], axis=1)
        reach = 0.5 * (np.hypot(*episode.ego_size) + np.hypot(*episode.target_size)) + margin
        if np.linalg.norm(braked - episode.target[episode.start :], axis=1).min() <= reach:
            return None
    return replace(
        episode,
        name=f"{episode.name}-critical",
        ego=ego,
        ego_speed=v,
        ego_heading=h,
        info={**episode.info, "shift": float(shift), "conflict_step": int(j), "conflict_offset": float(dist)},
    )


def _resample(frames: np.ndarray, xy: np.ndarray, times: np.ndarray, frame_rate: float) -> np.ndarray:
    t = frames / frame_rate
    return np.stack([np.interp(times, t, xy[:, 0]), np.interp(times, t, xy[:, 1])], axis=1)


def dut_episodes(
    directory: str | os.PathLike | None = None,
    count: int = 10,
    dt: float = 0.1,
    past: int = 12,
    min_steps: int = 30,
    max_steps: int = 40,
    near: float = 10.0,
    min_ego_speed: float = 1.5,
) -> list[Episode]:
    """Vehicle pairs of the DUT clips (``*_traj_veh_filtered.csv``) as episodes, resampled to ``dt``.

    A pair (ego, target) of one clip qualifies when both are recorded over a common span of at least
    ``past + min_steps`` steps, the ego drives (mean speed >= ``min_ego_speed`` m/s after ``past``
    steps) and the two come within ``near`` metres (centre distance) after the loop starts; the
    loop starts ``past - 1`` steps into the span and lasts at most ``max_steps``. The ``count``
    closest pairs are returned (at most one per ordered pair).
    """
    cands: list[tuple[float, Episode]] = []
    for file in dut_files(directory):
        if not file.name.endswith("_traj_veh_filtered.csv"):
            continue
        df = pd.read_csv(file)
        clip = file.name.replace("_traj_veh_filtered.csv", "")
        tracks = {int(i): g.sort_values("frame") for i, g in df.groupby("id")}
        for a, ga in tracks.items():
            for b, gb in tracks.items():
                if a == b:
                    continue
                lo = max(ga["frame"].iloc[0], gb["frame"].iloc[0]) / DUT_FRAME_RATE
                hi = min(ga["frame"].iloc[-1], gb["frame"].iloc[-1]) / DUT_FRAME_RATE
                n = int(math.floor((hi - lo) / dt)) + 1
                if n < past + min_steps:
                    continue
                n = min(n, past + max_steps)
                times = lo + dt * np.arange(n)
                ego = _resample(
                    ga["frame"].to_numpy(), ga[["x_est", "y_est"]].to_numpy(float), times, DUT_FRAME_RATE
                )
                tar = _resample(
                    gb["frame"].to_numpy(), gb[["x_est", "y_est"]].to_numpy(float), times, DUT_FRAME_RATE
                )
                speeds = np.hypot(*np.diff(ego[past - 1 :], axis=0).T) / dt
                closest = float(np.linalg.norm(ego[past - 1 :] - tar[past - 1 :], axis=1).min())
                if speeds.mean() < min_ego_speed or closest > near:
                    continue
                v, h = _speed_heading(ego, past - 1, dt)
                ep = Episode(
                    name=f"dut-{clip}-{a}-{b}",
                    source="dut",
                    dt=dt,
                    target=tar,
                    ego=ego,
                    start=past - 1,
                    ego_speed=v,
                    ego_heading=h,
                    desired_speed=float(speeds.mean()),
                    reference=extend_path(ego),
                    info={"clip": clip, "ego_id": a, "target_id": b, "closest": closest},
                )
                cands.append((closest, ep))
    cands.sort(key=lambda c: c[0])
    return [ep for _, ep in cands[: int(count)]]


def commonroad_episodes(
    path: str | os.PathLike, past: int = 12, near: float = 60.0, max_targets: int = 1
) -> list[Episode]:
    """Episodes of a CommonRoad file: the planning problem's vehicle as ego (initial state only: its
    reference path comes from the route planner on the file's lanelet map) against each of the
    ``max_targets`` obstacles nearest to it that come within ``near`` metres of its initial
    position; every other obstacle replays its recorded trajectory as a known obstacle."""
    f = read_commonroad(path)
    if not f.problems:
        raise ValueError(f"commonroad_episodes: {f.path} has no planning problem")
    pr = f.problems[0]
    if pr.time_step != 0:
        raise ValueError(
            f"commonroad_episodes: {f.path}: the planning problem starts at step {pr.time_step}, expected 0"
        )
    start = int(past) - 1
    n_steps = max(int(t.time_steps[-1]) for t in f.tracks) + 1
    N = start + n_steps

    def on_axis(tr: Any) -> np.ndarray:
        out = np.full((N, 2), np.nan)
        out[start + tr.time_steps] = tr.positions
        first = int(tr.time_steps[0])
        if first == 0:  # extrapolate backwards at the initial velocity (the file has no earlier states)
            v0 = 0.0 if math.isnan(tr.velocity[0]) else float(tr.velocity[0])
            u = np.array([math.cos(tr.orientation[0]), math.sin(tr.orientation[0])])
            out[:start] = tr.positions[0] - np.outer(np.arange(start, 0, -1) * f.dt * v0, u)
        return out

    def size(tr: Any) -> tuple[float, float]:
        return (tr.length, tr.width) if tr.radius == 0 else (2 * tr.radius, 2 * tr.radius)

    ranked = []
    for tr in f.tracks:
        d = np.linalg.norm(tr.positions - pr.position, axis=1).min()
        if d <= near and tr.time_steps[0] == 0 and tr.time_steps[-1] + 1 == n_steps:
            ranked.append((float(d), tr))
    ranked.sort(key=lambda r: r[0])
    out = []
    for d, tr in ranked[: int(max_targets)]:
        ego = np.full((N, 2), np.nan)
        ego[start] = pr.position
        others = [(on_axis(o), size(o)) for o in f.tracks if o.obstacle_id != tr.obstacle_id]
        out.append(
            Episode(
                name=f"commonroad-{f.benchmark_id}-{tr.obstacle_id}",
                source="commonroad",
                dt=f.dt,
                target=on_axis(tr),
                ego=ego,
                start=start,
                ego_speed=pr.velocity,
                ego_heading=pr.orientation,
                desired_speed=pr.velocity,
                reference=None,
                target_size=size(tr),
                others=others,
                scenario_file=str(Path(f.path)),
                info={"obstacle_id": tr.obstacle_id, "padded": start, "closest_to_start": d},
            )
        )
    return out


def commonroad_pair_episodes(
    path: str | os.PathLike, past: int = 12, min_ego_speed: float = 1.5
) -> list[Episode]:
    """Ordered pairs (ego, target) of the obstacles of a CommonRoad file that are both recorded at
    every step of the file, as episodes on the file's time axis: the ego is the one obstacle
    (its recorded track, reference path and mean speed after ``past`` steps, at least
    ``min_ego_speed`` m/s), the target the other; the loop starts at step ``past - 1``. Map-free
    like :func:`trajcert.planner.lead.commonroad_lead_episodes` (the lanelets and the other obstacles
    are left out). Closest pairs first (smallest centre distance after the loop starts). Meant for
    :func:`critical` (the recorded pairs of one file rarely meet)."""
    f = read_commonroad(path)
    n_steps = max(int(t.time_steps[-1]) for t in f.tracks) + 1 if f.tracks else 0
    full = [
        t for t in f.tracks if len(t.time_steps) == n_steps and np.all(t.time_steps == np.arange(n_steps))
    ]
    k = int(past) - 1
    if n_steps < past + 2:
        return []

    def size(tr: Any) -> tuple[float, float]:
        return (tr.length, tr.width) if tr.radius == 0 else (2 * tr.radius, 2 * tr.radius)

    cands: list[tuple[float, Episode]] = []
    for a in full:
        ego = np.asarray(a.positions, dtype=np.float64)
        speeds = np.hypot(*np.diff(ego[k:], axis=0).T) / f.dt
        if speeds.mean() < min_ego_speed:
            continue
        v, h = _speed_heading(ego, k, f.dt)
        for b in full:
            if b is a:
                continue
            tar = np.asarray(b.positions, dtype=np.float64)
            closest = float(np.linalg.norm(ego[k:] - tar[k:], axis=1).min())
            ep = Episode(
                name=f"commonroad-{f.benchmark_id}-{a.obstacle_id}-{b.obstacle_id}",
                source="commonroad",
                dt=f.dt,
                target=tar,
                ego=ego,
                start=k,
                ego_speed=v,
                ego_heading=h,
                desired_speed=float(speeds.mean()),
                reference=extend_path(ego),
                ego_size=size(a),
                target_size=size(b),
                info={
                    "ego_id": a.obstacle_id,
                    "obstacle_id": b.obstacle_id,
                    "file": Path(f.path).name,
                    "closest": closest,
                },
            )
            cands.append((closest, ep))
    cands.sort(key=lambda c: c[0])
    return [ep for _, ep in cands]
