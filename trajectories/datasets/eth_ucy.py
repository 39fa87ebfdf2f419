"""ETH/UCY pedestrian scenes (DESIGN.md section 10), leave-one-scene-out.

The eight text files (as distributed with Trajectron++) are tab-separated ``frame ped_id x y``
in metres. Every file is annotated every 10 video frames = 0.4 s (checked per file: the step is
the greatest common divisor of the frame differences, and every one of the eight files has step
10 and no pedestrian with a missing annotation inside its track). Benchmark scenes and files:

* ``biwi_eth``: biwi_eth.txt (group 0)
* ``biwi_hotel``: biwi_hotel.txt (group 1)
* ``crowds_zara01``: crowds_zara01.txt (group 2)
* ``crowds_zara02``: crowds_zara02.txt (group 3)
* ``univ``: students001.txt (group 5) and students003.txt (group 6)
* extra training data, never a test scene: crowds_zara03.txt (group 4), uni_examples.txt (group 7)

(``group_id`` is the file's index in :data:`ETH_UCY_FILES`.) With H = 8, T = 12 and stride 1 the
test splits hold 364 (biwi_eth), 1197 (biwi_hotel), 2356 (crowds_zara01), 5910 (crowds_zara02)
and 24334 (univ) samples.

Leave-one-scene-out: ``split="test"`` is the named scene's files, ``split="train"`` every other
file (the other four benchmark scenes plus crowds_zara03 and uni_examples), ``split="all"`` all
eight files. Short aliases are accepted: ``eth``, ``hotel``, ``zara1``, ``zara2``.

A sample is one pedestrian window of H + T consecutive annotated frames in which the pedestrian
is present throughout; that pedestrian is the target (agent index 0). Coordinates are
scene-local: the target's last observed position is subtracted and kept in ``info["origin"]``. Its neighbours are the other
pedestrians present at the last observed frame, nearest first, at most ``max_agents - 1`` of
them; their positions are NaN at the frames where they are not annotated and the agent axis is
padded with NaN up to ``max_agents``.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd
import torch

from trajectories.datasets.lgap import default_data_root
from trajectories.datasets.tracks import tracks_to_scenes
from trajectories.scene import Scenes

__all__ = [
    "ETH_UCY_DT",
    "ETH_UCY_EXTRA",
    "ETH_UCY_FILES",
    "ETH_UCY_SCENES",
    "load_eth_files",
    "load_eth_ucy",
    "scene_files",
]

#: All files, in the order that defines ``group_id``.
ETH_UCY_FILES: tuple[str, ...] = (
    "biwi_eth",
    "biwi_hotel",
    "crowds_zara01",
    "crowds_zara02",
    "crowds_zara03",
    "students001",
    "students003",
    "uni_examples",
)
#: The five benchmark scenes and their files.
ETH_UCY_SCENES: dict[str, tuple[str, ...]] = {
    "biwi_eth": ("biwi_eth",),
    "biwi_hotel": ("biwi_hotel",),
    "crowds_zara01": ("crowds_zara01",),
    "crowds_zara02": ("crowds_zara02",),
    "univ": ("students001", "students003"),
}
#: Files used for training only.
ETH_UCY_EXTRA: tuple[str, ...] = ("crowds_zara03", "uni_examples")
_ALIASES = {"eth": "biwi_eth", "hotel": "biwi_hotel", "zara1": "crowds_zara01", "zara2": "crowds_zara02"}
#: Seconds between consecutive annotations (10 frames at 25 fps).
ETH_UCY_DT = 0.4
_FRAME_STEP = 10
#: Video frames per second (frame numbers count these).
ETH_UCY_FPS = 25.0


def scene_files(scene: str, split: Literal["test", "train", "all"] = "test") -> tuple[str, ...]:
    """The file stems of ``scene``'s leave-one-scene-out ``split`` (see the module doc)."""
    name = _ALIASES.get(scene, scene)
    if name not in ETH_UCY_SCENES:
        raise ValueError(
            f"load_eth_ucy: unknown scene {scene!r}; expected one of {sorted(ETH_UCY_SCENES)} "
            f"(or an alias {sorted(_ALIASES)})"
        )
    if split == "test":
        return ETH_UCY_SCENES[name]
    if split == "train":
        return tuple(f for f in ETH_UCY_FILES if f not in ETH_UCY_SCENES[name])
    if split == "all":
        return ETH_UCY_FILES
    raise ValueError(f"load_eth_ucy: split must be 'test', 'train' or 'all', got {split!r}")


def _find_dir(root: str | os.PathLike | None) -> Path:
    if root is None:
        candidates = [default_data_root() / "eth_ucy"]
    else:
        root = Path(root)
        candidates = [root / "eth_ucy", root]
    for c in candidates:
        if c.is_dir() and any((c / f"{f}.txt").is_file() for f in ETH_UCY_FILES):
            return c
    raise FileNotFoundError(
        "ETH/UCY files not found; looked in: "
        + ", ".join(str(c) for c in candidates)
        + ". Pass root= (a folder holding the .txt files or an eth_ucy/ folder) or set TRAJCERT_DATA."
    )


@functools.lru_cache(maxsize=16)
def _read(path: str, mtime_ns: int) -> pd.DataFrame:
    """One file as a table ``frame, ped_id, x, y`` (+ ``_line``, the file's line numbers); a
    ValueError naming the file, line and problem for a line that is not four numbers."""
    rows, lines = [], []
    with open(path, encoding="utf-8", errors="replace") as f:
        for number, line in enumerate(f, start=1):
            fields = line.split()
            if not fields:
                continue
            if len(fields) != 4:
                raise ValueError(
                    f"load_eth_ucy: {path}: line {number}: expected 4 fields 'frame ped_id x y', "
                    f"got {len(fields)}: {line.strip()[:60]!r}"
                )
            try:
                values = [float(v) for v in fields]
            except ValueError:
                raise ValueError(
                    f"load_eth_ucy: {path}: line {number}: non-numeric value in {line.strip()[:60]!r}"
                ) from None
            if not all(np.isfinite(values)):
                raise ValueError(
                    f"load_eth_ucy: {path}: line {number}: non-finite value in {line.strip()[:60]!r}"
                )
            if values[0] != round(values[0]) or values[1] != round(values[1]):
                raise ValueError(
                    f"load_eth_ucy: {path}: line {number}: frame and ped_id must be integers, got {fields[:2]}"
                )
            rows.append(values)
            lines.append(number)
    if not rows:
        raise ValueError(f"load_eth_ucy: {path}: no rows")
    a = np.asarray(rows, dtype=np.float64)
    frames = a[:, 0].astype(np.int64)
    ufr = np.unique(frames)
    step = int(np.gcd.reduce(np.diff(ufr))) if len(ufr) > 1 else _FRAME_STEP
    if step != _FRAME_STEP:
        raise ValueError(
            f"load_eth_ucy: {path}: frames are {step} apart, expected {_FRAME_STEP} (= {ETH_UCY_DT} s)"
        )
    return pd.DataFrame(
        {"frame": frames, "ped_id": a[:, 1].astype(np.int64), "x": a[:, 2], "y": a[:, 3], "_line": lines}
    )


def load_eth_ucy(
    scene: str,
    root: str | os.PathLike | None = None,
    split: Literal["test", "train", "all"] = "test",
    H: int = 8,
    T: int = 12,
    stride: int = 1,
    max_agents: int = 16,
) -> Scenes:
    """ETH/UCY samples of a leave-one-scene-out split as :class:`Scenes` (float32).

    Parameters
    ----------
    scene : ``biwi_eth``, ``biwi_hotel``, ``crowds_zara01``, ``crowds_zara02`` or ``univ``
        (aliases ``eth``, ``hotel``, ``zara1``, ``zara2``).
    root : a folder holding the ``.txt`` files or an ``eth_ucy/`` folder; default
        ``$TRAJCERT_DATA/eth_ucy`` or ``../shared/data/eth_ucy`` beside the checkout.
    split : ``"test"`` (the scene's files), ``"train"`` (all other files), ``"all"``.
    H, T : observed and predicted steps (standard protocol: 8 and 12, at dt = 0.4 s).
    stride : keep windows whose first frame index (in the file's frame grid) is a multiple of
        ``stride``; 1 keeps every window.
    max_agents : A, the target plus at most ``A - 1`` nearest neighbours at the last observed
        frame (the densest frames of students001 hold 75 pedestrians; default 16).

    Returns
    -------
    Scenes with ``past [B, A, H, 2]``, ``future [B, A, T, 2]`` in scene-local coordinates (the
    target's last observed position subtracted, kept in ``info["origin"]`` [B, 2] float64;
    neighbours NaN where not annotated, NaN padding), ``target = 0``, ``ego = None``, dt = 0.4,
    ``group_id`` = file index in :data:`ETH_UCY_FILES`, ``scene_id`` = running sample index, and
    ``info`` with ``ped_id``, ``frame`` (the frame number of the last observed step) and
    ``n_agents`` (observed agents at the last observed frame, target included), each [B] long,
    plus the labels of :func:`trajectories.datasets.load_tracks` (``time``, ``agent_type``, ...).
    Built by :func:`trajectories.datasets.tracks.tracks_to_scenes` (no resampling: dt is the
    annotation step).

    Raises
    ------
    ValueError naming the file and line of a line that is not four numbers, of duplicate
    (frame, ped_id) rows, or frames not 10 apart.
    """
    if H < 2 or T < 1:
        raise ValueError(f"load_eth_ucy: expected H >= 2 and T >= 1, got H={H}, T={T}")
    if stride < 1 or max_agents < 1:
        raise ValueError(
            f"load_eth_ucy: expected stride >= 1 and max_agents >= 1, got {stride}, {max_agents}"
        )
    files = scene_files(scene, split)
    folder = _find_dir(root)
    paths = []
    for name in files:
        path = folder / f"{name}.txt"
        if not path.is_file():
            raise FileNotFoundError(f"load_eth_ucy: {path} not found (scene {scene!r}, split {split!r})")
        paths.append(path)
    s = load_eth_files(paths, H=H, T=T, stride=stride, max_agents=max_agents)
    s.meta.update({"scene": _ALIASES.get(scene, scene), "split": split, "files": files})
    return s


def load_eth_files(
    paths: Sequence[str | os.PathLike],
    H: int = 8,
    T: int = 12,
    stride: int = 1,
    max_agents: int = 16,
    dt: float = ETH_UCY_DT,
) -> Scenes:
    """Any files in the ETH/UCY layout (``frame ped_id x y``, frames 10 apart at 25 fps) as
    :class:`Scenes`, one scene per file, laid out as :func:`load_eth_ucy` (which calls this).

    ``group_id`` is the file's index in :data:`ETH_UCY_FILES` for the eight known names, else
    ``len(ETH_UCY_FILES) +`` its position in ``paths``. ``dt`` other than 0.4 s resamples.
    """
    if H < 2 or T < 1:
        raise ValueError(f"load_eth_ucy: expected H >= 2 and T >= 1, got H={H}, T={T}")
    if stride < 1 or max_agents < 1:
        raise ValueError(
            f"load_eth_ucy: expected stride >= 1 and max_agents >= 1, got {stride}, {max_agents}"
        )
    if not paths:
        raise ValueError("load_eth_ucy: no file given")
    tables = []
    for i, p in enumerate(paths):
        path = Path(p)
        if not path.is_file():
            raise FileNotFoundError(f"load_eth_ucy: {path} not found")
        table = _read(str(path), path.stat().st_mtime_ns).copy()
        stem = path.stem
        table["scene"] = ETH_UCY_FILES.index(stem) if stem in ETH_UCY_FILES else len(ETH_UCY_FILES) + i
        table["_file"] = str(path)
        tables.append(table)
    source = str(paths[0]) if len(paths) == 1 else str(Path(paths[0]).parent)
    s = tracks_to_scenes(
        pd.concat(tables, ignore_index=True),
        source,
        columns={"scene": "scene", "track": "ped_id", "time": "frame"},
        time_scale=1.0 / ETH_UCY_FPS,
        dt=dt,
        past=H,
        future=T,
        stride=stride,
        agents=max_agents,
        group_by="scene",
        who="load_eth_ucy",
    )
    info = s.info
    assert info is not None  # tracks_to_scenes always labels its windows
    frame = torch.round(info["time"] * ETH_UCY_FPS).long()
    ped = torch.tensor([int(n) for n in s.meta["track_names"]], dtype=torch.long)[info["track"]]
    info.update({"ped_id": ped, "frame": frame})
    s.agent_names = None
    s.meta.update({"source": "eth_ucy", "files": tuple(Path(p).stem for p in paths)})
    return s
