"""Track tables -> :class:`Scenes` (DESIGN.md section 10.1): the loader behind every named schema.

A track table has one row per (scene, track, time) with positions ``x, y`` in metres and,
optionally, an agent type. :func:`load_tracks` reads one from a pandas DataFrame, a CSV or a
parquet file (``columns`` maps the loader's names ``scene, track, time, x, y, type`` to the
table's) and turns it into windows:

1. **Resampling.** Every scene (recording) gets one time grid ``t0 + k dt`` (``t0`` its first time
   stamp). Each track is interpolated linearly in time onto the grid points inside its time span,
   never across a gap: a grid point between two consecutive samples more than 1.5 original steps
   apart (the original step is the median time difference within the scene's tracks) is missing.
   Grid points within 1e-6 steps of a sample take the sample itself.
2. **Windows.** For each track, every run of ``past + future`` consecutive grid points where it is
   present whose first grid index is a multiple of ``stride`` is a candidate window; the track is
   its target. Candidates are dropped, and counted, when a gap breaks them, when the target's type
   is not in ``target_types`` or when its speed at the last observed step,
   ``|p[H-1] - p[H-2]| / dt``, is below ``min_speed``.
3. **Neighbours.** The ``agents - 1`` other tracks of the scene nearest to the target at the last
   observed step, nearest first (ties in track order); their positions are NaN at the grid points
   where they are absent and the agent axis is NaN-padded up to ``agents``.
4. **Scene-local coordinates.** Everything is computed in float64; the target's last observed
   position is subtracted from every position of the window and kept in ``info["origin"]``
   ([B, 2] float64) before the conversion to float32, so float32 stays exact to about 1e-6 m at
   city or UTM scale. Add ``origin[:, None, None]`` to map results back.

The returned batch is ordered by scene, then last observed time, then track.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from trajectories.scene import Scenes

__all__ = ["GROUP_BY", "TRACK_COLUMNS", "load_tracks", "read_table"]

#: The loader's column names (``scene`` and ``type`` are optional).
TRACK_COLUMNS: tuple[str, ...] = ("scene", "track", "time", "x", "y", "type")
_REQUIRED = ("track", "time", "x", "y")
#: Accepted ``group_by`` values: one group per track, or per scene (``recording`` is an alias).
GROUP_BY: tuple[str, ...] = ("track", "scene", "recording")
#: A grid point between two samples more than this many original steps apart is a gap.
GAP_STEPS = 1.5
_SNAP = 1e-6  # grid points this close (in steps) to a sample take the sample
_CHUNK_VALUES = 1 << 22  # windows are cut in chunks of about this many (agent, step) positions


# ---------------------------------------------------------------------------------- reading
def read_table(source: str | os.PathLike) -> pd.DataFrame:
    """A CSV (``.csv``, ``.txt``: comma separated with a header) or parquet (``.parquet``, ``.pq``)
    file as a DataFrame; a clear error for anything else."""
    path = Path(source)
    if not path.is_file():
        raise FileNotFoundError(f"load_tracks: {path} not found (expected a CSV or parquet file)")
    suffix = path.suffix.lower()
    try:
        if suffix in (".parquet", ".pq"):
            return pd.read_parquet(path)
        if suffix in (".csv", ".txt"):
            return pd.read_csv(path)
    except (ValueError, OSError, pd.errors.ParserError) as e:
        raise ValueError(f"load_tracks: {path}: cannot be read as a {suffix[1:]} table: {e}") from None
    raise ValueError(f"load_tracks: {path}: unknown file type {suffix!r}; expected .csv or .parquet")


@dataclass
class _Options:
    """What :func:`_windows_from_table` needs besides the table (validated by :func:`_options`)."""

    dt: float | None
    past: int
    future: int
    stride: int
    agents: int
    target_types: frozenset[str] | None
    min_speed: float | None
    group_by: str
    time_scale: float = 1.0  # seconds per unit of the time column

    @property
    def length(self) -> int:
        return self.past + self.future


def _options(
    dt: Any,
    past: Any,
    future: Any,
    stride: Any,
    agents: Any,
    target_types: Any,
    min_speed: Any,
    group_by: Any,
    time_scale: float = 1.0,
    who: str = "load_tracks",
) -> _Options:
    def count(name: str, value: Any, low: int) -> int:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{who}: {name} must be an integer >= {low}, got {value!r}")
        return int(value)

    def positive(name: str, value: Any, allow_zero: bool = False) -> float | None:
        if value is None:
            return None
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{who}: {name} must be a number, got {value!r}") from None
        if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
            raise ValueError(
                f"{who}: {name} must be a finite number {'>=' if allow_zero else '>'} 0, got {value!r}"
            )
        return v

    if group_by not in GROUP_BY:
        raise ValueError(f"{who}: group_by must be one of {GROUP_BY}, got {group_by!r}")
    types = None
    if target_types is not None:
        if isinstance(target_types, str):
            target_types = [target_types]
        types = frozenset(str(t) for t in target_types)
        if not types:
            raise ValueError(f"{who}: target_types is empty; pass None to keep every type")
    return _Options(
        dt=positive("dt", dt),
        past=count("past", past, 2),
        future=count("future", future, 1),
        stride=count("stride", stride, 1),
        agents=count("agents", agents, 1),
        target_types=types,
        min_speed=positive("min_speed", min_speed, allow_zero=True),
        group_by="scene" if group_by == "recording" else group_by,
        time_scale=float(time_scale),
    )


# ---------------------------------------------------------------------------------- table checks
@dataclass
class _Table:
    """A validated table, rows sorted by (track, time); tracks numbered 0..M-1 by (scene, track)."""

    source: str
    time: np.ndarray  # [N] float64, the time column's unit
    xy: np.ndarray  # [N, 2] float64
    track: np.ndarray  # [N] int64, track of each row
    track_scene: np.ndarray  # [M] int64, scene of each track
    track_type: np.ndarray  # [M] int64 code into type_names, -1 without a type column
    track_names: list[str]
    scene_names: list[str]
    scene_values: np.ndarray  # [S] the scene ids (int64 where they are integers, else codes)
    type_names: list[str]
    target_ok: np.ndarray  # [M] bool, may be a target
    ego_track: np.ndarray  # [S] int64, the scene's ego track or -1
    anchor: np.ndarray | None  # [S] float64, the required last observed time, NaN for none
    extra: dict[str, Any] = field(default_factory=dict)


def _row_name(df: pd.DataFrame, i: int) -> str:
    where = f"{df['_file'].iloc[i]} " if "_file" in df.columns else ""
    if "_line" in df.columns:
        return f"{where}line {int(df['_line'].iloc[i])}"
    return f"{where}row {df.index[i]!r}"


def _column_map(df: pd.DataFrame, columns: Mapping[str, str] | None, source: str) -> dict[str, str]:
    columns = dict(columns or {})
    unknown = sorted(set(columns) - set(TRACK_COLUMNS))
    if unknown:
        raise ValueError(
            f"load_tracks: {source}: unknown loader name(s) {unknown} in columns; expected keys among "
            f"{list(TRACK_COLUMNS)} mapped to the table's column names"
        )
    found = {}
    for name in TRACK_COLUMNS:
        col = columns.get(name, name)
        if col in df.columns:
            found[name] = col
        elif name in _REQUIRED or name in columns:
            raise ValueError(
                f"load_tracks: {source}: column {col!r} (the {name!r} column) not found; the table has "
                f"columns {list(map(str, df.columns))}; map it with columns={{{name!r}: '<column>'}}"
            )
    return found


def _numeric(df: pd.DataFrame, col: str, name: str, source: str) -> np.ndarray:
    raw = df[col]
    values = pd.to_numeric(raw, errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
    bad = ~np.isfinite(values)
    if bad.any():
        i = int(np.argmax(bad))
        what = "a missing value" if pd.isna(raw.iloc[i]) else f"{raw.iloc[i]!r}"
        raise ValueError(
            f"load_tracks: {source}: column {col!r} (the {name!r} column) has {int(bad.sum())} non-numeric, "
            f"missing or infinite value(s); the first at {_row_name(df, i)}: {what}"
        )
    return values


def _ids(df: pd.DataFrame, col: str | None, name: str, source: str) -> pd.Series:
    if col is None:
        return pd.Series(np.zeros(len(df), np.int64), index=df.index)
    ids = df[col]
    missing = ids.isna().to_numpy()
    if missing.any():
        i = int(np.argmax(missing))
        raise ValueError(
            f"load_tracks: {source}: column {col!r} (the {name!r} column) has a missing value "
            f"at {_row_name(df, i)}"
        )
    return ids


def _plain(value: Any) -> Any:
    value = value.item() if isinstance(value, np.generic) else value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


def _check_duplicates(df: pd.DataFrame, keys: pd.DataFrame, source: str, names: dict[str, str]) -> None:
    dup = keys.duplicated(keep=False).to_numpy()
    if dup.any():
        first = int(np.argmax(dup))
        same = dup.copy()
        for col in keys.columns:
            same &= (keys[col] == keys[col].iloc[first]).to_numpy()
        where = " and ".join(_row_name(df, int(j)) for j in np.nonzero(same)[0][:3])
        what = ", ".join(f"{names[k]}={_plain(keys[k].iloc[first])!r}" for k in keys.columns if k in names)
        raise ValueError(
            f"load_tracks: {source}: {int(dup.sum())} duplicate rows for one (scene, track, time); "
            f"the first: {what} at {where}"
        )


def _codes(values: pd.Series) -> tuple[np.ndarray, list[Any]]:
    codes, uniques = pd.factorize(values, sort=True)
    return codes.astype(np.int64), list(uniques)


def _scene_values(uniques: list[Any]) -> np.ndarray:
    try:
        v = np.asarray(uniques, dtype=np.float64)
        if np.all(v == np.round(v)) and np.all(np.abs(v) < 2**62):
            return v.astype(np.int64)
    except (TypeError, ValueError):
        pass
    return np.arange(len(uniques), dtype=np.int64)


def _prepare(df: pd.DataFrame, columns: Mapping[str, str] | None, source: str) -> _Table:
    """Check the table and sort it; special columns ``_target``, ``_ego`` (bool per row, constant
    per track) and ``_observed`` (bool per row) come from the named schemas, ``_line`` gives file lines."""
    if not isinstance(df, pd.DataFrame):
        raise ValueError(
            f"load_tracks: expected a DataFrame, a CSV or a parquet path, got {type(df).__name__}"
        )
    if len(df) == 0:
        raise ValueError(f"load_tracks: {source}: the table has no rows")
    cols = _column_map(df, columns, source)
    time = _numeric(df, cols["time"], "time", source)
    xy = np.stack([_numeric(df, cols["x"], "x", source), _numeric(df, cols["y"], "y", source)], axis=1)
    scene = _ids(df, cols.get("scene"), "scene", source)
    track = _ids(df, cols["track"], "track", source)
    keys = pd.DataFrame({"scene": scene.to_numpy(), "track": track.to_numpy(), "time": time})
    names = {"track": cols["track"], "time": cols["time"]}
    if "scene" in cols:
        names["scene"] = cols["scene"]
    _check_duplicates(df, keys, source, names)
    scene_code, scene_uniques = _codes(scene)
    pairs = pd.DataFrame({"scene": scene_code, "track": track.to_numpy()})
    track_code = pairs.groupby(["scene", "track"], sort=True).ngroup().to_numpy(np.int64)
    order = np.lexsort((time, track_code))
    first = np.unique(track_code[order], return_index=True)[1]
    rows_first = order[first]  # one row per track, in track order
    if "type" in cols:
        type_code, type_names = _codes(df[cols["type"]].astype(str))
        track_type = type_code[rows_first]
    else:
        track_type, type_names = np.full(len(first), -1, np.int64), []
    n_scenes = len(scene_uniques)
    track_scene = scene_code[rows_first]
    target_ok = np.ones(len(first), bool)
    if "_target" in df.columns:
        target_ok = df["_target"].to_numpy(bool)[rows_first]
    ego = np.full(n_scenes, -1, np.int64)
    if "_ego" in df.columns:
        is_ego = df["_ego"].to_numpy(bool)[rows_first]
        ego[track_scene[is_ego]] = np.nonzero(is_ego)[0]
    anchor = None
    if "_observed" in df.columns:
        obs = df["_observed"].to_numpy(bool)
        anchor = np.full(n_scenes, np.nan)
        t_obs = pd.Series(np.where(obs, time, -np.inf)).groupby(scene_code).max().to_numpy()
        anchor[np.isfinite(t_obs)] = t_obs[np.isfinite(t_obs)]
    return _Table(
        source=source,
        time=time[order],
        xy=xy[order],
        track=track_code[order],
        track_scene=track_scene,
        track_type=track_type,
        track_names=[str(v) for v in track.to_numpy()[rows_first]],
        scene_names=[str(s) for s in scene_uniques],
        scene_values=_scene_values(scene_uniques),
        type_names=[str(t) for t in type_names],
        target_ok=target_ok,
        ego_track=ego,
        anchor=anchor,
        extra={"columns": cols},
    )


# ---------------------------------------------------------------------------------- resampling
def _native_steps(table: _Table) -> np.ndarray:
    """[S] the median time difference within each scene's tracks (NaN where no track has two rows)."""
    same = table.track[1:] == table.track[:-1]
    d = np.diff(table.time)[same]
    scene = table.track_scene[table.track[1:][same]]
    out = np.full(len(table.scene_names), np.nan)
    if len(d):
        med = pd.Series(d).groupby(scene).median()
        out[med.index.to_numpy()] = med.to_numpy()
    return out


@dataclass
class _Grid:
    """One scene's tracks on its time grid: flat rows per track, ``off[j] + (k - kf[j])`` for k in
    ``kf[j]..kl[j]``, NaN (and ``valid`` False) where the track is absent; row ``N`` is a NaN pad."""

    tracks: np.ndarray  # [m] global track indices of the scene
    kf: np.ndarray  # [m] first grid index
    kl: np.ndarray  # [m] last grid index (kl < kf: never on the grid)
    off: np.ndarray  # [m] offset of the track's first grid point
    k: np.ndarray  # [N] grid index of each flat row
    owner: np.ndarray  # [N] local track index of each flat row
    pos: np.ndarray  # [N + 1, 2] float64
    valid: np.ndarray  # [N + 1] bool
    gaps: int  # consecutive samples more than GAP_STEPS original steps apart

    def index(self, local: np.ndarray, k: np.ndarray) -> np.ndarray:
        """Flat rows of local tracks ``local`` (m = pad) at grid indices ``k`` (broadcast)."""
        lo = np.append(self.kf, 1)[local]  # the pad's range 1..0 is empty
        hi = np.append(self.kl, 0)[local]
        rows = np.append(self.off, 0)[local] + (k - lo)
        return np.where((k >= lo) & (k <= hi), rows, len(self.k))


def _grid(
    t: np.ndarray,
    xy: np.ndarray,
    local: np.ndarray,
    tracks: np.ndarray,
    step: float,
    t0: float,
    native: float,
) -> _Grid:
    """Resample one scene's rows (sorted by local track, then time) onto ``t0 + k step``."""
    u = (t - t0) / step
    r = np.round(u)
    u = np.where(np.abs(u - r) < _SNAP * max(native / step, 1.0), r, u)
    m = len(tracks)
    start = np.searchsorted(local, np.arange(m))
    end = np.append(start[1:], len(local))
    first, last = u[start], u[end - 1]
    kf = np.ceil(first).astype(np.int64)
    kl = np.floor(last).astype(np.int64)
    n = np.maximum(kl - kf + 1, 0)
    off = np.concatenate([[0], np.cumsum(n)[:-1]]).astype(np.int64)
    owner = np.repeat(np.arange(m), n)
    k = kf[owner] + (np.arange(int(n.sum())) - off[owner])
    width = float(np.max(last - first)) + 2.0
    key_rows = (u - first[local]) + local * width
    key_grid = (k - first[owner]) + owner * width
    i = np.clip(np.searchsorted(key_rows, key_grid, side="right") - 1, start[owner], end[owner] - 1)
    j = np.minimum(i + 1, end[owner] - 1)
    exact = u[i] == k
    du = u[j] - u[i]
    gap_u = GAP_STEPS * native / step
    valid = exact | ((du > 0) & (du <= gap_u))
    w = np.where(exact, 0.0, np.clip((k - u[i]) / np.where(du > 0, du, 1.0), 0.0, 1.0))
    pos = xy[i] + w[:, None] * (xy[j] - xy[i])
    pos[~valid] = np.nan
    same = local[1:] == local[:-1]
    gaps = int(((np.diff(t) > GAP_STEPS * native) & same).sum())
    return _Grid(
        tracks=tracks,
        kf=kf,
        kl=kl,
        off=off,
        k=k,
        owner=owner,
        pos=np.vstack([pos, [[np.nan, np.nan]]]),
        valid=np.append(valid, False),
        gaps=gaps,
    )


# ---------------------------------------------------------------------------------- windows
@dataclass
class _Counts:
    """Why candidate windows were dropped (reported in ``meta["counts"]`` and in errors)."""

    tracks: int = 0
    gaps: int = 0
    short_tracks: int = 0
    candidates: int = 0
    gap_windows: int = 0
    type_filtered: int = 0
    slow_filtered: int = 0
    kept: int = 0

    def describe(self, opts: _Options) -> str:
        parts = [
            f"{self.tracks} tracks ({self.gaps} gaps of more than {GAP_STEPS} original steps)",
            f"{self.short_tracks} tracks shorter than past + future = {opts.length} steps",
            f"{self.candidates} candidate windows",
            f"{self.gap_windows} broken by a gap",
        ]
        if opts.target_types is not None:
            parts.append(f"{self.type_filtered} with a target type not in {sorted(opts.target_types)}")
        if opts.min_speed is not None:
            parts.append(f"{self.slow_filtered} slower than min_speed = {opts.min_speed} m/s")
        return ", ".join(parts)


def _starts(table: _Table, g: _Grid, k_anchor: int | None, opts: _Options, counts: _Counts) -> np.ndarray:
    """Flat rows of the first grid point of every complete window of the scene's targets (only the
    window whose last observed grid index is ``k_anchor`` if given)."""
    L, H = opts.length, opts.past
    ok = table.target_ok[g.tracks]
    long_enough = (g.kl - g.kf + 1) >= L
    if k_anchor is not None:
        s = np.full(len(g.tracks), k_anchor - (H - 1), np.int64)
        fits = ok & (s >= g.kf) & (s + L - 1 <= g.kl)
        counts.short_tracks += int((ok & ~fits).sum())
        p = (g.off + (s - g.kf))[fits]
    else:
        counts.short_tracks += int((ok & ~long_enough).sum())
        cand = ok[g.owner] & (g.k % opts.stride == 0) & (g.k + L - 1 <= g.kl[g.owner])
        p = np.nonzero(cand)[0]
    counts.candidates += len(p)
    cs = np.concatenate([[0], np.cumsum(g.valid[:-1])])
    full = (cs[p + L] - cs[p]) == L
    counts.gap_windows += int((~full).sum())
    return p[full]


def _filter(table: _Table, g: _Grid, p: np.ndarray, opts: _Options, dt: float, counts: _Counts) -> np.ndarray:
    if opts.target_types is not None:
        names = np.array(table.type_names + ["<none>"], dtype=object)
        types = names[table.track_type[g.tracks[g.owner[p]]]]
        keep = np.isin(types.astype(str), list(opts.target_types))
        counts.type_filtered += int((~keep).sum())
        p = p[keep]
    if opts.min_speed is not None:
        q = p + opts.past - 1
        speed = np.linalg.norm(g.pos[q] - g.pos[q - 1], axis=1) / dt
        keep = speed >= opts.min_speed
        counts.slow_filtered += int((~keep).sum())
        p = p[keep]
    return p


def _present(g: _Grid) -> tuple[np.ndarray, np.ndarray]:
    """Local tracks present at each grid index, [K, M] (pad m), and their positions [K, M, 2]
    (NaN for the pad), K = max grid index + 1; in track order within a grid index."""
    m = len(g.tracks)
    rows = np.nonzero(g.valid[:-1])[0]
    kk = g.k[rows]
    order = np.argsort(kk, kind="stable")  # rows are in track order, so ties stay in track order
    rows, kk = rows[order], kk[order]
    size = int(g.k.max()) + 1 if len(g.k) else 1
    count = np.bincount(kk, minlength=size)
    rank = np.arange(len(kk)) - np.concatenate([[0], np.cumsum(count)[:-1]])[kk]
    width = max(int(count.max()) if len(count) else 1, 1)
    here = np.full((size, width), m)
    here[kk, rank] = g.owner[rows]
    where = np.full((size, width, 2), np.nan)
    where[kk, rank] = g.pos[rows]
    return here, where


def _agents(g: _Grid, p: np.ndarray, ego: int, opts: _Options) -> np.ndarray:
    """[S, A] local track indices (m = pad): target, the ego if any, then the nearest others."""
    A, pad = opts.agents, len(g.tracks)
    target = g.owner[p]
    out = np.full((len(p), A), pad)
    out[:, 0] = target
    first = 1
    if ego >= 0 and A >= 2:
        out[:, 1] = ego
        first = 2
    if first < A:
        here, where = _present(g)
        k_last = g.k[p] + opts.past - 1
        cand = here[k_last]  # [S, M]
        diff = where[k_last] - g.pos[p + opts.past - 1][:, None]  # [S, M, 2]
        d = np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2)
        d[~np.isfinite(d) | (cand == target[:, None]) | (cand == ego)] = np.inf
        order = np.argsort(d, axis=1, kind="stable")[:, : A - first]
        near = np.take_along_axis(cand, order, axis=1)
        near[~np.isfinite(np.take_along_axis(d, order, axis=1))] = pad
        out[:, first : first + near.shape[1]] = near
    return out


def _scene_windows(
    table: _Table,
    scene: int,
    rows: slice,
    step: float,
    native: float,
    opts: _Options,
    dt: float,
    counts: _Counts,
) -> dict[str, np.ndarray] | None:
    tracks = np.unique(table.track[rows])
    local = np.searchsorted(tracks, table.track[rows])
    t = table.time[rows]
    t0 = float(t.min())
    anchor = None if table.anchor is None else float(table.anchor[scene])
    k_anchor = None
    if anchor is not None and np.isfinite(anchor):  # put the anchor on the grid
        k_anchor = int(np.floor((anchor - t0) / step + _SNAP))
        t0 = anchor - k_anchor * step
    g = _grid(t, table.xy[rows], local, tracks, step, t0, native)
    counts.tracks += len(tracks)
    counts.gaps += g.gaps
    p = _filter(table, g, _starts(table, g, k_anchor, opts, counts), opts, dt, counts)
    counts.kept += len(p)
    if len(p) == 0:
        return None
    p = p[np.lexsort((g.owner[p], g.k[p]))]  # by last observed time, then track
    ego = table.ego_track[scene]
    ego_local = int(np.searchsorted(tracks, ego)) if ego >= 0 and ego in tracks else -1
    agents = _agents(g, p, ego_local, opts)
    chunk = max(1, _CHUNK_VALUES // (opts.agents * opts.length))  # bounds the float64 temporaries
    windows, origins = [], []
    for c in range(0, len(p), chunk):
        pc, ac = p[c : c + chunk], agents[c : c + chunk]
        steps = g.k[pc][:, None] + np.arange(opts.length)  # [S, L]
        window = g.pos[g.index(ac[:, :, None], steps[:, None, :])]  # [S, A, L, 2] float64
        origin = window[:, 0, opts.past - 1].copy()
        window -= origin[:, None, None]
        windows.append(window.astype(np.float32))
        origins.append(origin)
    window32 = np.concatenate(windows)
    return {
        "window": window32,
        "origin": np.concatenate(origins),
        "track": tracks[g.owner[p]],
        "k_last": g.k[p] + opts.past - 1,
        "t0": np.full(len(p), t0),
        "agent_type": np.append(table.track_type[tracks], -1)[agents],
        "agent_track": np.append(tracks, -1)[agents],
        "n_agents": np.isfinite(window32[:, :, opts.past - 1, 0]).sum(axis=1),
        "has_ego": np.full(len(p), ego_local >= 0),
        "scene": np.full(len(p), scene),
    }


def _resolve_dt(table: _Table, opts: _Options) -> tuple[float, np.ndarray, float]:
    """(dt in seconds, per-scene original step in table units, the typical original step in seconds)."""
    native = _native_steps(table)
    if not np.isfinite(native).any():
        raise ValueError(
            f"load_tracks: {table.source}: no track has two time stamps; cannot tell the original time step"
        )
    typical = float(np.nanmedian(native))
    native = np.where(np.isfinite(native), native, typical)
    if opts.dt is not None:
        return opts.dt, native, float(f"{typical * opts.time_scale:.12g}")
    spread = np.abs(native - typical) > 1e-6 * typical
    if spread.any():
        i = int(np.argmax(spread))
        raise ValueError(
            f"load_tracks: {table.source}: scenes have different time steps ({native[i] * opts.time_scale:g} s "
            f"in scene {table.scene_names[i]!r}, {typical * opts.time_scale:g} s typically); pass dt= to "
            "resample them to one"
        )
    dt = float(f"{typical * opts.time_scale:.9g}")
    return dt, native, dt


def _windows_from_table(table: _Table, opts: _Options, meta: dict[str, Any] | None = None) -> Scenes:
    if opts.target_types is not None and not table.type_names:
        raise ValueError(
            f"load_tracks: {table.source}: target_types {sorted(opts.target_types)} given but the "
            "table has no type column; map one with columns={'type': '<column>'}"
        )
    dt, native, native_dt = _resolve_dt(table, opts)
    step = dt / opts.time_scale
    counts = _Counts()
    scene_of_row = table.track_scene[table.track]
    bounds = np.searchsorted(scene_of_row, np.arange(len(table.scene_names) + 1))
    if not np.all(np.diff(scene_of_row) >= 0):  # tracks are numbered scene-major
        raise AssertionError("tracks must be numbered scene by scene")
    parts = []
    for s in range(len(table.scene_names)):
        part = _scene_windows(
            table, s, slice(bounds[s], bounds[s + 1]), step, float(native[s]), opts, dt, counts
        )
        if part is not None:
            parts.append(part)
    if not parts:
        raise ValueError(
            f"load_tracks: {table.source}: no window found at dt = {dt:g} s: {counts.describe(opts)}"
        )
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return _to_scenes(table, cat, opts, dt, native_dt, counts, meta or {})


def _to_scenes(
    table: _Table,
    cat: dict[str, np.ndarray],
    opts: _Options,
    dt: float,
    native_dt: float,
    counts: _Counts,
    meta: dict[str, Any],
) -> Scenes:
    window = cat["window"]
    B, A = window.shape[:2]
    group = table.scene_values[cat["scene"]] if opts.group_by == "scene" else cat["track"]
    time_s = (cat["t0"] + cat["k_last"] * (dt / opts.time_scale)) * opts.time_scale
    has_ego = bool(cat["has_ego"].any())
    names = (
        ("target",)
        + (("ego",) if has_ego and A >= 2 else ())
        + tuple(f"neighbour{i}" for i in range(1, A - (1 if has_ego and A >= 2 else 0)))
    )
    info = {
        "origin": torch.from_numpy(cat["origin"].astype(np.float64)),
        "scene": torch.from_numpy(cat["scene"].astype(np.int64)),
        "track": torch.from_numpy(cat["track"].astype(np.int64)),
        "time": torch.from_numpy(time_s.astype(np.float64)),
        "n_agents": torch.from_numpy(cat["n_agents"].astype(np.int64)),
        "agent_type": torch.from_numpy(cat["agent_type"].astype(np.int64)),
        "agent_track": torch.from_numpy(cat["agent_track"].astype(np.int64)),
    }
    out_meta = {
        "source": "tracks",
        "table": table.source,
        "columns": table.extra.get("columns", {}),
        "dt": dt,
        "native_dt": native_dt,
        "frame_rate": float(f"{1.0 / native_dt:.9g}"),
        "past": opts.past,
        "future": opts.future,
        "stride": opts.stride,
        "agents": opts.agents,
        "target_types": sorted(opts.target_types) if opts.target_types else None,
        "min_speed": opts.min_speed,
        "group_by": opts.group_by,
        "scene_names": table.scene_names,
        "track_names": table.track_names,
        "type_names": table.type_names,
        "counts": _counts_dict(counts),
    }
    out_meta.update(meta)
    return Scenes(
        past=torch.from_numpy(np.ascontiguousarray(window[:, :, : opts.past])),
        future=torch.from_numpy(np.ascontiguousarray(window[:, :, opts.past :])),
        dt=dt,
        target=0,
        ego=1 if has_ego and A >= 2 else None,
        scene_id=torch.arange(B),
        group_id=torch.from_numpy(np.asarray(group, dtype=np.int64)),
        agent_names=names,
        info=info,
        meta=out_meta,
    )


def _counts_dict(counts: _Counts) -> dict[str, int]:
    return {k: int(v) for k, v in vars(counts).items()}


def tracks_to_scenes(
    df: pd.DataFrame,
    source: str,
    *,
    columns: Mapping[str, str] | None = None,
    time_scale: float = 1.0,
    dt: float | None = None,
    past: int = 12,
    future: int = 18,
    stride: int = 1,
    agents: int = 2,
    target_types: Iterable[str] | str | None = None,
    min_speed: float | None = None,
    group_by: str = "track",
    meta: dict[str, Any] | None = None,
    who: str = "load_tracks",
) -> Scenes:
    """:func:`load_tracks` on a DataFrame whose time column counts units of ``time_scale`` seconds
    (the named schemas' entry point; ``source`` names the table in messages)."""
    opts = _options(dt, past, future, stride, agents, target_types, min_speed, group_by, time_scale, who)
    try:
        return _windows_from_table(_prepare(df, columns, source), opts, meta)
    except ValueError as e:  # the table's messages name the loader the user called
        if who == "load_tracks":
            raise
        raise ValueError(str(e).replace("load_tracks:", f"{who}:", 1)) from None


def load_tracks(
    source: pd.DataFrame | str | os.PathLike,
    *,
    columns: Mapping[str, str] | None = None,
    dt: float | None = None,
    past: int = 12,
    future: int = 18,
    stride: int = 1,
    agents: int = 2,
    target_types: Iterable[str] | str | None = None,
    min_speed: float | None = None,
    group_by: str = "track",
    frame_rate: float | None = None,
) -> Scenes:
    """Windows of a track table as :class:`Scenes` in scene-local coordinates (see the module doc).

    Parameters
    ----------
    source : a DataFrame, or a CSV / parquet file path.
    columns : the table's names for the loader's ``scene, track, time, x, y, type`` (missing keys
        keep the loader's name; ``scene`` and ``type`` are optional: one scene, no types).
    dt : time step of the windows in seconds; None keeps the original step (which must then be the
        same in every scene).
    past, future : H >= 2 observed and T >= 1 predicted steps.
    stride : keep windows whose first grid index (from the scene's first time stamp) is a
        multiple of ``stride``.
    agents : A, the target plus at most ``A - 1`` nearest neighbours.
    target_types : keep only targets whose ``type`` (as a string) is one of these.
    min_speed : keep only targets at least this fast (m/s) at the last observed step.
    group_by : ``"track"`` (one group per track) or ``"scene"`` / ``"recording"`` (one per scene,
        the scene id itself where it is an integer).
    frame_rate : if given, the time column counts frames at this rate (frames per second);
        otherwise it is in seconds.

    Returns
    -------
    Scenes with ``past [B, A, H, 2]``, ``future [B, A, T, 2]`` (float32, scene-local, NaN where an
    agent is absent), ``target = 0``, ``ego = None``, ``dt``, ``scene_id`` = running index,
    ``group_id`` [B], and ``info``: ``origin`` [B, 2] float64 (the removed offset: the target's last
    observed position), ``scene`` [B] (index into ``meta["scene_names"]``), ``track`` [B] (index
    into ``meta["track_names"]``), ``time`` [B] float64 (seconds, of the last observed step),
    ``n_agents`` [B] (agents of the window observed at the last step, target included) and
    ``agent_type`` [B, A] (index into ``meta["type_names"]``, -1 where absent or untyped) and
    ``agent_track`` [B, A] (index into ``meta["track_names"]``, -1 for padding).
    ``meta`` holds ``dt``, ``native_dt`` (the original step, s), ``frame_rate`` and ``counts``
    (tracks, gaps, short tracks, candidate and dropped windows by reason).

    Raises
    ------
    ValueError naming the file, column and problem: a missing column, non-numeric or missing
    values, duplicate (scene, track, time) rows, or no window (with the counts of each reason).
    """
    if isinstance(source, pd.DataFrame):
        df, name = source, "DataFrame"
    else:
        df, name = read_table(source), str(source)
    scale = 1.0
    if frame_rate is not None:
        fr = float(frame_rate)
        if not np.isfinite(fr) or fr <= 0:
            raise ValueError(
                f"load_tracks: frame_rate must be a positive number of frames per second, got {frame_rate!r}"
            )
        scale = 1.0 / fr
    return tracks_to_scenes(
        df,
        name,
        columns=columns,
        time_scale=scale,
        dt=dt,
        past=past,
        future=future,
        stride=stride,
        agents=agents,
        target_types=target_types,
        min_speed=min_speed,
        group_by=group_by,
    )
