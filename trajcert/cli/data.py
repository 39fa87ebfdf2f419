"""``trajcert data inspect PATH``: what a data path would load, before any training.

Prints the format, the number of scenes (windows) and agents, the original and resampled time
step, the windows dropped and why (gaps, short tracks, type and speed filters), the targets'
speed quantiles at the last observed step, the agent types, the groups for held-out splits and
the coordinate extent (the origins removed to make scenes local, and the scene-local reach).
``--json`` prints the same as one JSON object. Loading options as in every command's ``--data``
(:mod:`trajcert.cli.data_args`).

Example::

    trajcert data inspect ../shared/data/dut --target-types veh --dt 0.1
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from typing import Any

import numpy as np
import torch

from trajcert.cli.data_args import add_loading_arguments, load_from_args
from trajectories import Scenes

HELP = "inspect data: what a file or folder would load (scenes, agents, dt, speeds, gaps, types)"

__all__ = ["HELP", "add_arguments", "run", "summary"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    inspect = sub.add_parser(
        "inspect",
        help="print what PATH would load",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    inspect.add_argument("path", metavar="PATH", help="a data file or folder (any format of --data)")
    inspect.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    inspect.add_argument(
        "--debug",
        action="store_true",
        default=argparse.SUPPRESS,
        help="show the traceback of an internal error",
    )
    add_loading_arguments(inspect)


def _quantiles(x: np.ndarray) -> dict[str, float]:
    if len(x) == 0:
        return {}
    qs = (0, 5, 25, 50, 75, 95, 100)
    return {f"p{q}": float(v) for q, v in zip(qs, np.percentile(x, qs))}


def summary(scenes: Scenes) -> dict[str, Any]:
    """The facts ``trajcert data inspect`` prints, as a JSON-able dict."""
    meta, info = scenes.meta, scenes.info or {}
    tp = scenes.target_past.detach().double()
    speed = ((tp[:, -1] - tp[:, -2]).norm(dim=-1) / scenes.dt).numpy()
    types = meta.get("type_names") or []
    out: dict[str, Any] = {
        "path": meta.get("path"),
        "format": meta.get("format", meta.get("source")),
        "scenes": scenes.B,
        "agents": scenes.A,
        "past": scenes.H,
        "future": scenes.T,
        "dt": scenes.dt,
        "native_dt": meta.get("native_dt"),
        "frame_rate": meta.get("frame_rate"),
        "recordings": len(meta.get("scene_names") or []),
        "tracks": (meta.get("counts") or {}).get("tracks"),
        "groups": int(torch.unique(scenes.group_id).numel()) if scenes.group_id is not None else 0,
        "group_by": meta.get("group_by"),
        "counts": meta.get("counts"),
        "target_speed": _quantiles(speed),
    }
    if "agent_type" in info:
        at = info["agent_type"]

        def named(codes: torch.Tensor) -> dict[str, int]:
            c = Counter(types[int(t)] if t >= 0 else "(none)" for t in codes.flatten().tolist())
            return dict(sorted(c.items()))

        observed = scenes.agent_mask[:, 1:]
        out["target_types"] = named(at[:, 0])
        out["neighbour_types"] = named(at[:, 1:][observed]) if scenes.A > 1 else {}
        out["neighbours_present"] = float(observed.float().mean()) if scenes.A > 1 else None
    if "origin" in info:
        o = info["origin"]
        out["origin_extent"] = {
            "x": [float(o[:, 0].min()), float(o[:, 0].max())],
            "y": [float(o[:, 1].min()), float(o[:, 1].max())],
        }
    pos = torch.cat([scenes.past, scenes.future], dim=2)
    finite = torch.isfinite(pos)
    out["local_reach"] = float(pos[finite].abs().max()) if finite.any() else 0.0
    return out


def _format(s: dict[str, Any]) -> str:
    def fmt(v: float | None, digits: int = 4) -> str:
        return "?" if v is None else f"{v:.{digits}g}"

    lines = [
        f"path: {s['path']} (format {s['format']})",
        f"scenes (windows): {s['scenes']}, agents per scene A = {s['agents']}, past H = {s['past']}, "
        f"future T = {s['future']} steps",
        f"time step: original {fmt(s['native_dt'])} s ({fmt(s['frame_rate'])} frames/s), resampled dt = "
        f"{fmt(s['dt'])} s",
        f"recordings/scenes: {s['recordings']}, tracks: {s['tracks']}, groups for held-out splits: "
        f"{s['groups']} (by {s['group_by']})",
    ]
    c = s.get("counts")
    if c:
        lines.append(
            f"windows: {c['candidates']} candidates, {c['gap_windows']} dropped for gaps ({c['gaps']} gaps in the "
            f"tracks), {c['type_filtered']} by type, {c['slow_filtered']} by speed, {c['kept']} kept; "
            f"{c['short_tracks']} tracks too short for a window"
        )
    q = s["target_speed"]
    if q:
        lines.append(
            "target speed at the last observed step (m/s): " + ", ".join(f"{k} {v:.3g}" for k, v in q.items())
        )
    if "target_types" in s:
        lines.append("target types: " + ", ".join(f"{k} {v}" for k, v in s["target_types"].items()))
        if s["neighbour_types"]:
            lines.append(
                "neighbour types (present at the last observed step): "
                + ", ".join(f"{k} {v}" for k, v in s["neighbour_types"].items())
                + f"; neighbour slots filled: {s['neighbours_present']:.0%}"
            )
    if "origin_extent" in s:
        e = s["origin_extent"]
        lines.append(
            f"coordinate extent (origins removed, source frame): x {e['x'][0]:.1f} .. {e['x'][1]:.1f} m, "
            f"y {e['y'][0]:.1f} .. {e['y'][1]:.1f} m"
        )
    lines.append(f"scene-local reach: {s['local_reach']:.1f} m (max |position| after removing the origin)")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    scenes = load_from_args(args, args.path)
    s = summary(scenes)
    print(json.dumps(s) if args.json else _format(s))
    return 0
