"""``--data PATH`` and the loading options, for every command that reads scenes (DESIGN 10.1).

:func:`add_data_arguments` adds ``--data`` (a file or folder in any format of
:func:`trajectories.datasets.load_path`, or a built-in name: ``synthetic``, ``lgap``,
``eth:<scene>``) with ``--format``, ``--dt``, ``--past``, ``--future``, ``--stride``, ``--agents``,
``--target-types``, ``--min-speed``, ``--group-by``, ``--columns x=...,y=...``, ``--frame-rate`` and
``--recording``; :func:`scenes_from_args` turns the parsed arguments into ``(train, test)`` split by
group (no group on both sides), seeded.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from trajcert.cli.argtypes import integer, number
from trajectories import Scenes
from trajectories.datasets import FORMATS, TRACK_COLUMNS, default_data, load_path, split_by_group
from trajectories.datasets.av2 import AV2_TARGETS
from trajectories.datasets.summary import inspect_path
from trajectories.datasets.tracks import GROUP_BY

__all__ = [
    "BUILTIN_DATA",
    "add_data_arguments",
    "data_error",
    "describe_loaded",
    "add_loading_arguments",
    "inspect_from_args",
    "load_from_args",
    "loading_options",
    "parse_columns",
    "parse_types",
    "describe_builtin",
    "scenes_from_args",
]

#: Names ``--data`` accepts besides paths (``eth:<scene>`` takes an ETH/UCY scene name).
BUILTIN_DATA = ("synthetic", "lgap", "eth:<scene>")
_LOADER_PREFIX = re.compile(r"^load_[a-z0-9_]+: ")
T = TypeVar("T")


def parse_columns(text: str) -> dict[str, str]:
    """``"x=xCenter,y=yCenter"`` -> ``{"x": "xCenter", "y": "yCenter"}`` (keys among TRACK_COLUMNS)."""
    out: dict[str, str] = {}
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        key, sep, value = part.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not key or not value:
            raise argparse.ArgumentTypeError(
                f"--columns: expected NAME=COLUMN pairs like x=xCenter,y=yCenter, got {part!r}"
            )
        if key not in TRACK_COLUMNS:
            raise argparse.ArgumentTypeError(
                f"--columns: unknown name {key!r} in {part!r}; expected NAME=COLUMN with NAME among "
                f"{', '.join(TRACK_COLUMNS)}"
            )
        if key in out:
            raise argparse.ArgumentTypeError(f"--columns: {key!r} given twice")
        out[key] = value
    if not out:
        raise argparse.ArgumentTypeError("--columns: expected NAME=COLUMN pairs like x=xCenter,y=yCenter")
    return out


def parse_types(text: str) -> list[str]:
    """``"car,truck"`` -> ``["car", "truck"]``."""
    types = [t.strip() for t in text.split(",") if t.strip()]
    if not types:
        raise argparse.ArgumentTypeError("--target-types: expected a comma-separated list like car,truck")
    return types


def add_loading_arguments(parser: argparse.ArgumentParser) -> None:
    """The loading options (everything but the path); each defaults to the format's own default."""
    g = parser.add_argument_group("data loading (defaults: the format's; see trajcert data inspect)")
    g.add_argument(
        "--format",
        choices=("auto", *FORMATS),
        default="auto",
        help="format of the data (default: detected from the file names and columns)",
    )
    g.add_argument(
        "--dt",
        type=number("--dt", strict=True),
        default=None,
        help="time step in seconds; tracks are resampled to it (default: the format's: 0.1 for Argoverse 2, "
        "inD/rounD/exiD and DUT, 0.4 for ETH/UCY; a generic table keeps its original step)",
    )
    g.add_argument("--past", type=integer(2, "--past"), default=None, help="observed steps H")
    g.add_argument("--future", type=integer(1, "--future"), default=None, help="predicted steps T")
    g.add_argument(
        "--stride", type=integer(1, "--stride"), default=None, help="keep every n-th window (default 1)"
    )
    g.add_argument(
        "--agents",
        type=integer(1, "--agents"),
        default=None,
        help="agents per scene: the target and its nearest neighbours (default 2)",
    )
    g.add_argument(
        "--target-types",
        type=parse_types,
        default=None,
        metavar="T1,T2",
        help="only targets of these agent types (e.g. car,truck or veh)",
    )
    g.add_argument(
        "--min-speed",
        type=number("--min-speed", strict=False),
        default=None,
        help="only targets at least this fast (m/s) over the observed past (slower than 0.5 is stationary)",
    )
    g.add_argument(
        "--group-by",
        choices=GROUP_BY,
        default=None,
        help="held-out groups: one per track or per scene/recording (default: the format's)",
    )
    g.add_argument(
        "--columns",
        default=None,  # parsed by loading_options: a bad mapping is a one-line error, not the usage
        metavar="x=COL,y=COL",
        help=f"generic tables: the table's names for {', '.join(TRACK_COLUMNS)} (speed, vx, vy, length, "
        "width: used only where mapped)",
    )
    g.add_argument(
        "--frame-rate",
        type=number("--frame-rate", strict=True),
        default=None,
        help="generic tables: the time column counts frames at this rate (default: seconds; a time column of "
        "whole numbers needs it)",
    )
    g.add_argument("--recording", default=None, help="inD/rounD/exiD: the recording number (default: all)")
    g.add_argument(
        "--ego",
        default=None,
        metavar="TRACK",
        help="generic tables: the ego's track id; agent 1 of every window of its scenes, never a target "
        "(Argoverse 2: the recorded AV always is)",
    )
    g.add_argument(
        "--targets",
        choices=AV2_TARGETS,
        default=None,
        help="Argoverse 2: the targets: the focal track (default), the scored tracks, or all tracks",
    )
    g.add_argument(
        "--anchor",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="Argoverse 2: one window per target ending at the last observed step (default), or "
        "--no-anchor: every window (with --stride)",
    )


def add_data_arguments(
    parser: argparse.ArgumentParser, *, default: str | None = None, required: bool = False
) -> None:
    """``--data PATH`` and the loading options (:func:`add_loading_arguments`)."""
    parser.add_argument(
        "--data",
        default=default,
        required=required and default is None,
        metavar="PATH",
        help="the data: a file or folder (Argoverse 2 parquet, inD/rounD/exiD folder or XX_tracks.csv, DUT "
        "folder or CSV, ETH/UCY .txt, any CSV/parquet track table with --columns) or a built-in name "
        f"({', '.join(BUILTIN_DATA)})" + (f"; default {default}" if default else ""),
    )
    add_loading_arguments(parser)


def loading_options(args: argparse.Namespace) -> dict[str, Any]:
    """The keyword options of :func:`trajectories.datasets.load_path` that were given."""
    from trajcert.studies.inputs import LOADING_KEYS

    names = [k for k in LOADING_KEYS if k != "format"]  # the format is load_path's own argument
    out = {n: getattr(args, n) for n in names if getattr(args, n, None) is not None}
    if isinstance(out.get("columns"), str):
        try:
            out["columns"] = parse_columns(out["columns"])
        except argparse.ArgumentTypeError as e:
            raise ValueError(str(e)) from None
    return out


def data_error(data: str | Path, err: BaseException | str) -> str:
    """A loading error about ``--data DATA`` for the command line: ``--data DATA: <what>``, without
    the library's function names (``load_tracks:``) or a config key, and the path said once."""
    text = str(err)
    for prefix in (f"config key 'data.name' {str(data)!r}: ", "config key 'data.name': "):
        if text.startswith(prefix):
            text = text[len(prefix) :]
    text = _LOADER_PREFIX.sub("", text, count=1)
    if text.startswith(f"{data}: "):
        text = text[len(str(data)) + 2 :]
    return text if text.startswith(f"--data {data}") else f"--data {data}: {text}"


def _call_loader(loader: Callable[..., T], args: argparse.Namespace, path: str | Path | None) -> T:
    """``loader(path, format=..., **options of args)``; the loaders' function names are removed from
    their messages (a command-line user never called ``load_tracks``)."""
    target = path if path is not None else getattr(args, "data", None)
    if target is None:
        raise ValueError("no data: pass --data PATH")
    fmt = getattr(args, "format", "auto")
    opts = loading_options(args)
    try:
        return loader(target, format=None if fmt == "auto" else fmt, **opts)
    except (ValueError, FileNotFoundError) as e:
        text = _LOADER_PREFIX.sub("", str(e), count=1)
        if text == str(e):
            raise
        raise type(e)(text) from None


def load_from_args(args: argparse.Namespace, path: str | Path | None = None) -> Scenes:
    """The scenes of ``path`` (default ``args.data``) with the options of ``args``."""
    return _call_loader(load_path, args, path)


def inspect_from_args(args: argparse.Namespace, path: str | Path | None = None) -> dict[str, Any]:
    """What ``path`` would load (:func:`trajectories.datasets.summary.inspect_path`), without holding
    the windows of a track table."""
    return _call_loader(inspect_path, args, path)


def describe_loaded(scenes: Scenes) -> str:
    """One line on what a table loaded into: windows, tracks, groups and the share of stationary
    targets (every command prints it, issue 20 item 5)."""
    meta = scenes.meta or {}
    c = meta.get("counts") or {}
    groups = int(scenes.group_id.unique().numel()) if scenes.group_id is not None else 0
    text = f"{scenes.B} windows (dt {scenes.dt:g} s)"
    if c:
        text += f" of {c.get('tracks', '?')} tracks"
    text += f", {groups} groups (by {meta.get('group_by', '?')})"
    if "stationary" in c and scenes.B:
        text += (
            f"; stationary targets (< {meta.get('stationary_speed', 0.5):g} m/s over the observed past): "
            f"{c['stationary']} ({c['stationary'] / scenes.B:.0%})"
        )
    return text


def describe_builtin(train: Scenes, test: Scenes) -> str:
    """One line on a built-in data set's split: its training and held-out scenes and the share of
    stationary targets over both (speed over the observed past,
    :func:`trajectories.datasets.summary.target_speed`; every command prints it, issue 20 item 5)."""
    import numpy as np

    from trajectories.datasets.summary import target_speed
    from trajectories.datasets.windows import STATIONARY_SPEED

    if train is test:  # split "none": one set
        speed = target_speed(train)
        text = f"{train.B} scenes (dt {train.dt:g} s, no held-out split)"
    else:
        speed = np.concatenate([target_speed(train), target_speed(test)])
        text = f"{train.B} training and {test.B} held-out scenes (dt {train.dt:g} s)"
    still = int(np.count_nonzero(speed < STATIONARY_SPEED))
    share = still / speed.size if speed.size else 0.0
    return (
        text
        + f"; stationary targets (< {STATIONARY_SPEED:g} m/s over the observed past): {still} ({share:.0%})"
    )


def scenes_from_args(
    args: argparse.Namespace, *, seed: int | None = None, n_test: int | None = None
) -> tuple[Scenes, Scenes]:
    """``(train, test)`` for ``args.data``.

    A built-in name goes through :func:`trajectories.datasets.default_data` (its own held-out
    split; ``args.split`` = ``"none"`` keeps it unsplit). A path is loaded by
    :func:`load_from_args` and split by :func:`trajectories.datasets.split_by_group`: ``n_test``
    groups (default a quarter, at least 1) held out, drawn with ``seed`` (default ``args.split_seed``,
    else ``args.seed``, else 0). Both parts record ``meta["holdout"]``.
    """
    if seed is None:
        seed = getattr(args, "split_seed", None)
        seed = getattr(args, "seed", 0) if seed is None else seed
    seed = int(seed or 0)
    data = getattr(args, "data", None)
    if data is None:
        raise ValueError("no data: pass --data PATH or a built-in name (" + ", ".join(BUILTIN_DATA) + ")")
    split: Any = getattr(args, "split", "group")  # group | none (argparse choices)
    from trajcert.studies.inputs import is_builtin_data

    if is_builtin_data(str(data)):
        if loading_options(args) or getattr(args, "format", "auto") != "auto":
            raise ValueError(
                f"--data {data}: the loading options (--dt, --past, ...) apply to files, not to "
                "built-in data sets"
            )
        train, test = default_data(str(data), seed=seed, split=split)
        print(f"data: {data}: {describe_builtin(train, test)}", file=sys.stderr)
        return train, test
    scenes = load_from_args(args)
    print(f"data: {data}: {describe_loaded(scenes)}", file=sys.stderr)
    if split == "none":
        return scenes, scenes
    from trajcert.studies.inputs import check_groups

    check_groups(scenes, f"--data {data}")
    return split_by_group(scenes, n_test=n_test, seed=seed)
