"""What a data path would load, summarised without holding its windows (``trajcert data inspect``).

:func:`inspect_path` loads a path with :func:`~trajectories.datasets.load_path` while a
:class:`WindowSummary` collects, scene by scene, the facts a user checks before training (windows
and why others were dropped, time steps, speeds over the observed past, the share of stationary
targets, agent types, groups, the coordinate extent): the track-table loaders then cut each
scene's windows chunk by chunk and drop them, so that the peak memory stays near the table's own
(issue 23 item 18). :meth:`WindowSummary.of_scenes` gives the same facts from loaded
:class:`~trajectories.Scenes`.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Iterator
from contextvars import ContextVar
from typing import Any

import numpy as np
import torch

from trajectories.scene import Scenes

__all__ = ["SPEED_QUANTILES", "WindowSummary", "active_summary", "inspect_path", "target_speed"]

#: Percentiles of the target speeds reported.
SPEED_QUANTILES = (0, 5, 25, 50, 75, 95, 100)

_ACTIVE: ContextVar[WindowSummary | None] = ContextVar("trajcert_window_summary", default=None)


def active_summary() -> WindowSummary | None:
    """The summary collecting the windows being loaded (inside :func:`inspect_path`), else None."""
    return _ACTIVE.get()


def target_speed(scenes: Scenes) -> np.ndarray:
    """[B] the target's speed over the observed past (m/s, float64): ``info["target_speed"]`` where
    the loader set it (the recorded speed or its own estimate), else the net displacement over the
    observed past divided by its duration ((H - 1) dt; 0 for H = 1)."""
    info = scenes.info or {}
    if "target_speed" in info:
        return info["target_speed"].detach().double().cpu().numpy()
    tp = scenes.target_past.detach().double().cpu()
    if scenes.H < 2:
        return np.zeros(scenes.B)
    return ((tp[:, -1] - tp[:, 0]).norm(dim=-1) / ((scenes.H - 1) * scenes.dt)).numpy()


class WindowSummary:
    """Accumulates the facts of windows part by part (one scene's arrays at a time)."""

    def __init__(self) -> None:
        self.speeds: list[np.ndarray] = []
        self.target_types: np.ndarray = np.zeros(0, np.int64)  # counts by type code + 1 (0: none)
        self.neighbour_types: np.ndarray = np.zeros(0, np.int64)
        self.slots = 0  # neighbour slots
        self.filled = 0  # neighbour slots observed at the last observed step
        self.groups: set[int] = set()
        self.lo = np.full(2, np.inf)
        self.hi = np.full(2, -np.inf)
        self.reach = 0.0
        self.windows = 0

    @staticmethod
    def _add_counts(acc: np.ndarray, codes: np.ndarray) -> np.ndarray:
        c = np.bincount(codes.ravel() + 1)
        if len(c) > len(acc):
            acc = np.pad(acc, (0, len(c) - len(acc)))
        acc[: len(c)] += c
        return acc

    def add(
        self,
        speed: np.ndarray,
        agent_type: np.ndarray,
        present: np.ndarray,
        groups: np.ndarray,
        origin: np.ndarray,
        reach: float,
    ) -> None:
        """One part: target speeds [S] (m/s), agent types [S, A] (codes, -1 none), observed at the last
        observed step [S, A], group ids [S], origins [S, 2], the largest scene-local |coordinate|."""
        self.windows += len(speed)
        self.speeds.append(np.asarray(speed, np.float64))
        self.target_types = self._add_counts(self.target_types, agent_type[:, 0])
        if agent_type.shape[1] > 1:
            self.neighbour_types = self._add_counts(self.neighbour_types, agent_type[:, 1:][present[:, 1:]])
            self.slots += present[:, 1:].size
            self.filled += int(present[:, 1:].sum())
        self.groups.update(np.unique(groups).tolist())
        if len(origin):
            self.lo = np.minimum(self.lo, origin.min(axis=0))
            self.hi = np.maximum(self.hi, origin.max(axis=0))
        self.reach = max(self.reach, float(reach))

    @classmethod
    def of_scenes(cls, scenes: Scenes) -> WindowSummary:
        """The summary of loaded scenes (speeds: ``info["target_speed"]`` where the loader set it, else
        the net displacement over the observed past over its duration)."""
        info = scenes.info or {}
        out = cls()
        speed = target_speed(scenes)
        at = info.get("agent_type")
        agent_type = at.numpy() if at is not None else np.full((scenes.B, scenes.A), -1, np.int64)
        present = torch.isfinite(scenes.past[:, :, -1, 0]).numpy()
        groups = scenes.group_id.numpy() if scenes.group_id is not None else np.zeros(0, np.int64)
        origin = info["origin"].numpy() if "origin" in info else np.zeros((0, 2))
        pos = torch.cat([scenes.past, scenes.future], dim=2)
        finite = torch.isfinite(pos)
        reach = float(pos[finite].abs().max()) if finite.any() else 0.0
        out.add(speed, agent_type, present, groups, origin, reach)
        return out

    def facts(self, meta: dict[str, Any], agents: int, past: int, future: int, dt: float) -> dict[str, Any]:
        """The JSON-able facts ``trajcert data inspect`` prints (see :mod:`trajcert.cli.data`)."""
        speed = np.concatenate(self.speeds) if self.speeds else np.zeros(0)
        types = meta.get("type_names") or []
        counts = meta.get("counts")
        out: dict[str, Any] = {
            "path": meta.get("path"),
            "format": meta.get("format", meta.get("source")),
            "scenes": self.windows,
            "agents": agents,
            "past": past,
            "future": future,
            "dt": dt,
            "native_dt": meta.get("native_dt"),
            "native_steps": meta.get("native_steps"),
            "frame_rate": meta.get("frame_rate"),
            "recordings": len(meta.get("scene_names") or []),
            "tracks": (counts or {}).get("tracks"),
            "groups": len(self.groups),
            "group_by": meta.get("group_by"),
            "counts": counts,
            "recorded_speed": bool(meta.get("recorded_speed", False)),
            "target_speed": (
                {f"p{q}": float(v) for q, v in zip(SPEED_QUANTILES, np.percentile(speed, SPEED_QUANTILES))}
                if len(speed)
                else {}
            ),
        }
        if meta.get("sizes"):
            out["sizes"] = meta["sizes"]
        limit = meta.get("stationary_speed")
        if limit is not None:
            out["stationary"] = {"speed": float(limit), "windows": int((speed < limit).sum())}
        if types:

            def named(c: np.ndarray) -> dict[str, int]:
                names = ["(none)", *types]
                return dict(sorted((names[i], int(n)) for i, n in enumerate(c) if n))

            out["target_types"] = named(self.target_types)
            out["neighbour_types"] = named(self.neighbour_types) if agents > 1 else {}
            out["neighbours_present"] = self.filled / self.slots if agents > 1 and self.slots else None
        if np.isfinite(self.lo).all():
            out["origin_extent"] = {
                "x": [float(self.lo[0]), float(self.hi[0])],
                "y": [float(self.lo[1]), float(self.hi[1])],
            }
        out["local_reach"] = self.reach
        return out


@contextlib.contextmanager
def _collecting(summary: WindowSummary) -> Iterator[WindowSummary]:
    token = _ACTIVE.set(summary)
    try:
        yield summary
    finally:
        _ACTIVE.reset(token)


def inspect_path(path: str | os.PathLike, format: str | None = None, **opts: Any) -> dict[str, Any]:
    """The facts of what ``load_path(path, format, **opts)`` would load (:meth:`WindowSummary.facts`),
    plus ``warnings`` (the loader's warnings, as text), without holding the windows of a track table
    (the other formats load their scenes and summarise them)."""
    from trajectories.datasets.detect import load_path

    with warnings.catch_warnings(record=True) as caught, _collecting(WindowSummary()) as summary:
        warnings.simplefilter("always")
        scenes = load_path(path, format=format, **opts)
    if not scenes.meta.get("summarised"):
        summary = WindowSummary.of_scenes(scenes)
    facts = summary.facts(scenes.meta, scenes.A, scenes.H, scenes.T, scenes.dt)
    seen: list[str] = []
    for w in caught:
        if issubclass(w.category, UserWarning) and str(w.message) not in seen:
            seen.append(str(w.message))
    facts["warnings"] = seen
    return facts
