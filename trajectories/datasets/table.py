"""Reading and checking a track table (DESIGN.md section 10.1): the file, the column mapping, the
values, duplicates, and the table sorted by (track, time) with tracks numbered by (scene, track).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

__all__ = [
    "MAPPED_ONLY",
    "REQUIRED_COLUMNS",
    "TRACK_COLUMNS",
    "TrackTable",
    "columns_hint",
    "prepare_table",
    "read_table",
]

#: The loader's column names: ``track, time, x, y`` are required; ``scene`` and ``type`` optional (a
#: column of the table with that name is used without a mapping), as are the :data:`MAPPED_ONLY`
#: ones, used only where ``columns`` maps them (a table's own ``speed`` column may be in km/h).
TRACK_COLUMNS: tuple[str, ...] = (
    "scene",
    "track",
    "time",
    "x",
    "y",
    "type",
    "speed",
    "vx",
    "vy",
    "length",
    "width",
)
#: The recorded ``speed`` (m/s) or velocity ``vx, vy`` (m/s, both or neither) and the agent's
#: ``length, width`` (m).
MAPPED_ONLY = ("speed", "vx", "vy", "length", "width")
REQUIRED_COLUMNS = ("track", "time", "x", "y")


def columns_hint(pairs: Mapping[str, str]) -> str:
    """How to map loader names to table columns, in command-line and Python syntax:
    ``--columns track=COL,time=COL (Python: columns={'track': 'COL', 'time': 'COL'})``."""
    cli = ",".join(f"{k}={v}" for k, v in pairs.items())
    py = ", ".join(f"{k!r}: {v!r}" for k, v in pairs.items())
    return f"--columns {cli} (Python: columns={{{py}}})"


def read_table(source: str | os.PathLike, columns: Mapping[str, str] | None = None) -> pd.DataFrame:
    """A CSV (``.csv``, ``.txt``: comma separated with a header) or parquet (``.parquet``, ``.pq``)
    file as a DataFrame; a clear error for anything else. With ``columns`` (the loader's mapping,
    ``{}`` for none) only the columns the loader would use are read (a table's other columns cost
    no memory); where a required one is missing, only the header (the error names its columns)."""
    path = Path(source)
    if not path.is_file():
        raise FileNotFoundError(f"load_tracks: {path} not found (expected a CSV or parquet file)")
    suffix = path.suffix.lower()
    if suffix not in (".parquet", ".pq", ".csv", ".txt"):
        raise ValueError(f"load_tracks: {path}: unknown file type {suffix!r}; expected .csv or .parquet")
    parquet = suffix in (".parquet", ".pq")
    try:
        if columns is None:
            return pd.read_parquet(path) if parquet else pd.read_csv(path)
        header = pq.read_schema(path).names if parquet else list(pd.read_csv(path, nrows=0).columns)
        wanted = {columns.get(n, n) for n in TRACK_COLUMNS if n not in MAPPED_ONLY or n in columns}
        if any(columns.get(n, n) not in header for n in REQUIRED_COLUMNS):
            return pd.DataFrame(columns=header)  # the column check names what is missing
        use = [c for c in header if c in wanted]
        if parquet:
            return pd.read_parquet(path, columns=use)
        # id and type columns of text are read as categories: codes, not one string per row
        ids = {columns.get(n, n) for n in ("scene", "track", "type")}
        head = pd.read_csv(path, usecols=use, nrows=1000)
        text = {c: "category" for c in use if c in ids and not pd.api.types.is_numeric_dtype(head[c])}
        return pd.read_csv(path, usecols=use, dtype=text)
    except (ValueError, OSError, pd.errors.ParserError) as e:
        raise ValueError(f"load_tracks: {path}: cannot be read as a {suffix[1:]} table: {e}") from None


@dataclass
class TrackTable:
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
    speed: np.ndarray | None = None  # [N] float64 recorded speed (m/s; |(vx, vy)|), None without one
    track_size: np.ndarray | None = None  # [M, 2] float64 median (length, width) per track, NaN where absent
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
            f"{', '.join(TRACK_COLUMNS)} mapped to the table's column names"
        )
    found, missing = {}, {}
    for name in TRACK_COLUMNS:
        if name in MAPPED_ONLY and name not in columns:
            continue
        col = columns.get(name, name)
        if col in df.columns:
            found[name] = col
        elif name in REQUIRED_COLUMNS or name in columns:
            missing[name] = col
    if missing:
        listed = [
            f"{col!r}" if col == name else f"{col!r} (the {name!r} column)" for name, col in missing.items()
        ]
        what = listed[0] if len(listed) == 1 else ", ".join(listed[:-1]) + " and " + listed[-1]
        raise ValueError(
            f"load_tracks: {source}: column{'s' if len(listed) > 1 else ''} {what} not found; the table has columns "
            f"{', '.join(map(str, df.columns))}; map them with {columns_hint({n: 'COLUMN' for n in missing})}"
        )
    if ("vx" in found) != ("vy" in found):
        have, lack = ("vx", "vy") if "vx" in found else ("vy", "vx")
        raise ValueError(
            f"load_tracks: {source}: the velocity needs both vx and vy; {have} is column {found[have]!r} but "
            f"{lack} is not mapped; map it with {columns_hint({lack: 'COLUMN'})}"
        )
    return found


def _numeric(df: pd.DataFrame, col: str, name: str, source: str) -> np.ndarray:
    raw = df[col]
    if raw.dtype == np.float64:  # no copy: a large table's column is read in place
        values = raw.to_numpy()
    else:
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


def _check_duplicates(
    df: pd.DataFrame,
    time: np.ndarray,
    order: np.ndarray,
    sorted_track: np.ndarray,
    source: str,
    names: dict[str, str],
) -> None:
    """Refuse rows with one (scene, track, time): neighbours once the rows are sorted by (track,
    time) (``order``; ``sorted_track`` numbers the (scene, track) pairs of the sorted rows)."""
    ts = time[order]
    same_next = (sorted_track[1:] == sorted_track[:-1]) & (ts[1:] == ts[:-1])
    if not same_next.any():
        return
    track_code = np.empty_like(sorted_track)
    track_code[order] = sorted_track
    dup = np.zeros(len(order), bool)
    dup[order[1:][same_next]] = True
    dup[order[:-1][same_next]] = True
    first = int(np.argmax(dup))
    same = dup & (track_code == track_code[first]) & (time == time[first])
    where = " and ".join(_row_name(df, int(j)) for j in np.nonzero(same)[0][:3])
    values = {"scene": df[names["scene"]].iloc[first] if "scene" in names else None}
    values["track"] = df[names["track"]].iloc[first]
    values["time"] = time[first]
    what = ", ".join(f"{names[k]}={_plain(values[k])!r}" for k in ("scene", "track", "time") if k in names)
    raise ValueError(
        f"load_tracks: {source}: {int(dup.sum())} duplicate rows for one (scene, track, time); "
        f"the first: {what} at {where}"
    )


def _codes(values: pd.Series) -> tuple[np.ndarray, list[Any]]:
    """(int64 codes, sorted unique values) of ``values``."""
    codes, uniques = pd.factorize(values, sort=True)
    return codes.astype(np.int64), list(uniques)


def _text_codes(values: pd.Series) -> tuple[np.ndarray, list[str]]:
    """(int64 codes, sorted unique texts) of ``values`` as strings (``astype(str)`` of the uniques,
    not of every row: a 2e6-row column of types is not copied into 2e6 strings)."""
    codes, uniques = pd.factorize(values, sort=True)
    if (codes < 0).any():  # missing values: their text ("nan") as astype(str) gives it
        codes, uniques = pd.factorize(values.astype(str), sort=True)
    texts = np.array([str(u) for u in uniques], dtype=object)
    names, inverse = np.unique(texts.astype(str), return_inverse=True)
    return inverse.astype(np.int64)[codes], [str(n) for n in names]


def _scene_values(uniques: list[Any]) -> np.ndarray:
    try:
        v = np.asarray(uniques, dtype=np.float64)
        if np.all(v == np.round(v)) and np.all(np.abs(v) < 2**62):
            return v.astype(np.int64)
    except (TypeError, ValueError):
        pass
    return np.arange(len(uniques), dtype=np.int64)


def prepare_table(df: pd.DataFrame, columns: Mapping[str, str] | None, source: str) -> TrackTable:
    """Check the table and sort it; special columns ``_target``, ``_ego`` (bool per row, constant
    per track) and ``_observed`` (bool per row) come from the named schemas, ``_line`` gives file lines."""
    if not isinstance(df, pd.DataFrame):
        raise ValueError(
            f"load_tracks: expected a DataFrame, a CSV or a parquet path, got {type(df).__name__}"
        )
    cols = _column_map(df, columns, source)
    if len(df) == 0:
        raise ValueError(f"load_tracks: {source}: the table has no rows")
    # memory: the rows are gathered once into (track, time) order; the codes are freed as soon as
    # used, so that a 2e6-row table costs about its own float64 columns beyond the frame
    time = _numeric(df, cols["time"], "time", source)
    x, y = _numeric(df, cols["x"], "x", source), _numeric(df, cols["y"], "y", source)
    names = {"track": cols["track"], "time": cols["time"]}
    if "scene" in cols:
        names["scene"] = cols["scene"]
    scene_code, scene_uniques = _codes(_ids(df, cols.get("scene"), "scene", source))
    track_value, track_uniques = _codes(_ids(df, cols["track"], "track", source))
    # rows sorted by (scene, track value, time); tracks numbered by (scene, track value) in that order
    order = np.lexsort((time, track_value, scene_code))
    new = np.ones(len(order), bool)
    for code in (scene_code, track_value):
        c = code[order]
        new[1:] &= c[1:] == c[:-1]
    np.logical_not(new, out=new)
    new[0] = True
    sorted_track = np.cumsum(new) - 1
    first = np.flatnonzero(new)
    del new
    _check_duplicates(df, time, order, sorted_track, source, names)
    rows_first = order[first]  # one row per track, in track order
    track_names = [str(track_uniques[int(v)]) for v in track_value[rows_first]]
    del track_value, track_uniques
    if "type" in cols:
        type_code, type_names = _text_codes(df[cols["type"]])
        track_type = type_code[rows_first]
        del type_code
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
    del scene_code
    speed = None
    if "speed" in cols:
        speed = np.abs(_numeric(df, cols["speed"], "speed", source))[order]
    elif "vx" in cols:
        speed = np.hypot(_numeric(df, cols["vx"], "vx", source), _numeric(df, cols["vy"], "vy", source))[
            order
        ]
    size = None
    if "length" in cols or "width" in cols:
        size = np.full((len(first), 2), np.nan)
        for j, name in enumerate(("length", "width")):
            if name in cols:
                v = pd.to_numeric(df[cols[name]], errors="coerce").to_numpy(np.float64, na_value=np.nan)
                v = np.where(np.isfinite(v) & (v > 0), v, np.nan)
                size[:, j] = pd.Series(v[order]).groupby(sorted_track).median().to_numpy()
    xy = np.empty((len(order), 2))
    xy[:, 0] = x[order]
    xy[:, 1] = y[order]
    del x, y
    return TrackTable(
        source=source,
        time=time[order],
        xy=xy,
        track=sorted_track,
        track_scene=track_scene,
        track_type=track_type,
        track_names=track_names,
        scene_names=[str(s) for s in scene_uniques],
        scene_values=_scene_values(scene_uniques),
        type_names=[str(t) for t in type_names],
        target_ok=target_ok,
        ego_track=ego,
        anchor=anchor,
        speed=speed,
        track_size=size,
        extra={"columns": cols},
    )
