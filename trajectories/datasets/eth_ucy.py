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
is present throughout; that pedestrian is the target (agent index 0). Its neighbours are the other
pedestrians present at the last observed frame, nearest first, at most ``max_agents - 1`` of
them; their positions are NaN at the frames where they are not annotated and the agent axis is
padded with NaN up to ``max_agents``.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from trajectories.datasets.lgap import default_data_root
from trajectories.scene import Scenes

__all__ = ["ETH_UCY_DT", "ETH_UCY_EXTRA", "ETH_UCY_FILES", "ETH_UCY_SCENES", "load_eth_ucy", "scene_files"]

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
def _dense(path: str, mtime_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Positions [P, F, 2] (NaN where absent), pedestrian ids [P], frame numbers [F], step."""
    rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if rows.shape[1] != 4:
        raise ValueError(f"load_eth_ucy: {path}: expected 4 columns 'frame ped_id x y', got {rows.shape[1]}")
    if not np.isfinite(rows).all():
        raise ValueError(f"load_eth_ucy: {path}: non-finite values")
    frames = rows[:, 0].round().astype(np.int64)
    ufr = np.unique(frames)
    step = int(np.gcd.reduce(np.diff(ufr))) if len(ufr) > 1 else _FRAME_STEP
    if step != _FRAME_STEP:
        raise ValueError(
            f"load_eth_ucy: {path}: frames are {step} apart, expected {_FRAME_STEP} (= {ETH_UCY_DT} s)"
        )
    f0 = int(ufr[0])
    fi = (frames - f0) // step
    F = int(fi.max()) + 1
    peds, pi = np.unique(rows[:, 1].round().astype(np.int64), return_inverse=True)
    pos = np.full((len(peds) + 1, F, 2), np.nan)  # one extra all-NaN row for padding
    pos[pi, fi] = rows[:, 2:4]
    frame_numbers = f0 + step * np.arange(F)
    pos.setflags(write=False)
    return pos, peds, frame_numbers, step


def _windows(
    pos: np.ndarray, H: int, T: int, stride: int, max_agents: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All windows of one file: past [S, A, H, 2], future [S, A, T, 2], target ped [S], start [S]."""
    P = pos.shape[0] - 1  # last row is the NaN pad
    F = pos.shape[1]
    L = H + T
    if F < L:
        empty = np.zeros((0, max_agents, L, 2), np.float32)
        return empty[:, :, :H], empty[:, :, H:], np.zeros(0, np.int64), np.zeros(0, np.int64)
    present = np.isfinite(pos[:P, :, 0])  # [P, F]
    c = np.concatenate([np.zeros((P, 1), np.int64), np.cumsum(present, axis=1)], axis=1)
    full = (c[:, L:] - c[:, :-L]) == L  # [P, F - L + 1]: present throughout the window
    full[:, np.arange(full.shape[1]) % stride != 0] = False
    start, ped = np.nonzero(full.T)  # ordered by time, then pedestrian
    last = start + H - 1
    # pedestrians present per frame, padded with the NaN row P: [F, M]
    fr, who = np.nonzero(present.T)
    count = np.bincount(fr, minlength=F)
    rank = np.arange(len(fr)) - np.concatenate([[0], np.cumsum(count)[:-1]])[fr]
    here = np.full((F, max(int(count.max()), 1)), P)
    here[fr, rank] = who
    cand = here[last]  # [S, M] candidate neighbours (the target itself included)
    diff = pos[cand, last[:, None]] - pos[ped, last][:, None]
    dist = np.sqrt((diff * diff).sum(axis=-1))
    dist[~np.isfinite(dist) | (cand == ped[:, None])] = np.inf
    order = np.argsort(dist, axis=1, kind="stable")[:, : max_agents - 1]
    nb = np.where(
        np.isfinite(np.take_along_axis(dist, order, axis=1)), np.take_along_axis(cand, order, axis=1), P
    )
    agents = np.full((len(start), max_agents), P)
    agents[:, 0] = ped
    agents[:, 1 : 1 + nb.shape[1]] = nb
    flat = pos.astype(np.float32).reshape(-1, 2)  # row a * F + f
    index = (agents * F)[:, :, None] + (start[:, None] + np.arange(L))[:, None, :]  # [S, A, L]
    out = np.take(flat, index, axis=0)
    return out[:, :, :H], out[:, :, H:], ped, start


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
    Scenes with ``past [B, A, H, 2]``, ``future [B, A, T, 2]`` (neighbours NaN where not
    annotated, NaN padding), ``target = 0``, ``ego = None``, dt = 0.4, ``group_id`` = file index
    in :data:`ETH_UCY_FILES`, ``scene_id`` = running sample index, and ``info`` with ``ped_id``,
    ``frame`` (the frame number of the last observed step) and ``n_agents`` (observed agents at
    the last observed frame, target included), each [B] long.
    """
    if H < 2 or T < 1:
        raise ValueError(f"load_eth_ucy: expected H >= 2 and T >= 1, got H={H}, T={T}")
    if stride < 1 or max_agents < 1:
        raise ValueError(
            f"load_eth_ucy: expected stride >= 1 and max_agents >= 1, got {stride}, {max_agents}"
        )
    files = scene_files(scene, split)
    folder = _find_dir(root)
    pasts, futures, infos, groups = [], [], [], []
    for name in files:
        path = folder / f"{name}.txt"
        if not path.is_file():
            raise FileNotFoundError(f"load_eth_ucy: {path} not found (scene {scene!r}, split {split!r})")
        pos, peds, frame_numbers, _ = _dense(str(path), path.stat().st_mtime_ns)
        past, future, ped, start = _windows(pos, H, T, stride, max_agents)
        pasts.append(past)
        futures.append(future)
        groups.append(np.full(len(ped), ETH_UCY_FILES.index(name), np.int64))
        infos.append(
            {
                "ped_id": peds[ped],
                "frame": frame_numbers[start + H - 1],
                "n_agents": np.isfinite(past[:, :, -1, 0]).sum(axis=1),
            }
        )
    past = np.concatenate(pasts)
    if len(past) == 0:
        raise ValueError(f"load_eth_ucy: no window of H + T = {H + T} frames in {files}")
    info = {k: torch.from_numpy(np.concatenate([i[k] for i in infos]).astype(np.int64)) for k in infos[0]}
    return Scenes(
        past=torch.from_numpy(np.ascontiguousarray(past)),
        future=torch.from_numpy(np.ascontiguousarray(np.concatenate(futures))),
        dt=ETH_UCY_DT,
        target=0,
        ego=None,
        scene_id=torch.arange(len(past)),
        group_id=torch.from_numpy(np.concatenate(groups)),
        info=info,
        meta={"source": "eth_ucy", "scene": _ALIASES.get(scene, scene), "split": split, "files": files},
    )
