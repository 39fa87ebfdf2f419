"""The L-GAP left-turn gap-acceptance data set (DESIGN.md section 10).

1024 samples from a driving-simulator study (Zgonnikov, Abbink and Markkula, Human Factors 2022),
16 subjects, agents ``[ego, tar]``: the ego drives straight along ``y = -1.75`` in +x at
15-37.5 m/s; the target (``tar``, the human driver) comes from the opposite direction, mostly
waits near ``x ~ 7.6, y ~ 1.6`` and turns left across the ego's lane when it accepts the gap.
dt = 0.1 s, 12 observed steps, 12 to 18 future steps (NaN padded).

The file is looked up at an explicit ``path``, else under ``$TRAJCERT_DATA`` if set
(a folder holding ``lgap/lgap_left_turns.npz``), else at ``../shared/data`` beside the checkout.
It is never unpickled (``allow_pickle=False``).
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np
import torch

from trajectories.scene import Scenes

__all__ = ["LGAP_KEYS", "LGAP_RELATIVE", "default_data_root", "find_data_file", "load_lgap"]

#: Location of the L-GAP file inside a data folder.
LGAP_RELATIVE = Path("lgap") / "lgap_left_turns.npz"

#: The checkout's root (parent of the ``trajectories`` package).
_REPO_ROOT = Path(__file__).resolve().parents[2]


def default_data_root() -> Path:
    """The data folder: ``$TRAJCERT_DATA`` if set, else ``../shared/data`` beside the checkout."""
    env = os.environ.get("TRAJCERT_DATA")
    if env:
        return Path(env)
    return _REPO_ROOT.parent / "shared" / "data"


def find_data_file(relative: Path | str, path: str | os.PathLike | None = None) -> Path:
    """Resolve a data file: ``path`` if given (a file, or a data folder holding ``relative``),
    else ``$TRAJCERT_DATA / relative`` if that variable is set, else
    ``<checkout>/../shared/data / relative``.

    Raises ``FileNotFoundError`` naming every place it looked.
    """
    relative = Path(relative)
    candidates: list[Path] = []
    if path is not None:
        p = Path(path)
        candidates.append(p / relative if p.is_dir() else p)
    else:
        candidates.append(default_data_root() / relative)
    for c in candidates:
        if c.is_file():
            return c
    looked = ", ".join(str(c) for c in candidates)
    raise FileNotFoundError(
        f"data file {relative} not found; looked at: {looked}. Pass an explicit path or set "
        f"TRAJCERT_DATA to a folder holding {relative}."
    )


#: The arrays ``load_lgap`` reads from the npz file.
LGAP_KEYS = ("past", "future", "agents", "dt", "accepted", "path_id", "t0", "future_len", "subject_id")


def _read_npz(file: Path, keys: tuple[str, ...], who: str = "load_lgap") -> dict[str, np.ndarray]:
    """The named arrays of an npz file (never unpickled); a ValueError naming the file and the
    problem if it is not an npz (zip) archive, misses a key or holds an unreadable array."""
    if not zipfile.is_zipfile(file):
        raise ValueError(f"{who}: {file}: not an npz file (not a zip archive); expected numpy's savez format")
    try:
        with np.load(file, allow_pickle=False) as d:
            missing = [k for k in keys if k not in d.files]
            arrays = {} if missing else {k: d[k] for k in keys}
            present = sorted(d.files)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise ValueError(f"{who}: {file}: unreadable npz file ({type(e).__name__}: {e})") from None
    if missing:
        raise ValueError(
            f"{who}: {file}: missing array(s) {missing}; the file holds {present}, expected {list(keys)}"
        )
    bad = [k for k, v in arrays.items() if not isinstance(v, np.ndarray)]
    if bad:
        raise ValueError(f"{who}: {file}: member(s) {bad} are not numpy arrays (no .npy header)")
    return arrays


def load_lgap(path: str | os.PathLike | None = None, future_steps: int = 12) -> Scenes:
    """Load L-GAP as :class:`Scenes` (float32, on the CPU).

    Parameters
    ----------
    path : the ``.npz`` file, or a data folder holding ``lgap/lgap_left_turns.npz``; by default
        found through ``$TRAJCERT_DATA`` or ``../shared/data`` (see :func:`find_data_file`).
    future_steps : T, the number of future steps kept (1..18; default 12, the L-GAP protocol).
        Steps beyond a sample's ``future_len`` are NaN.

    Returns
    -------
    Scenes with B = 1024, A = 2 (``agent_names = ("ego", "tar")``, ``ego = 0``, ``target = 1``),
    ``past [B, 2, 12, 2]``, ``future [B, 2, T, 2]``, dt = 0.1 s, ``group_id`` = subject id (16
    subjects), ``scene_id`` = row index, and ``info`` with ``accepted`` [B] bool (the target
    turned before the ego passed), ``path_id`` [B] (trial), ``t0`` [B] (prediction time, s) and
    ``future_len`` [B] (valid future steps of the source, 12..18).

    Raises
    ------
    FileNotFoundError where no file is found; ValueError naming the file and the problem where it
    is not an npz (zip) archive, misses one of :data:`LGAP_KEYS` or has the wrong shapes.
    """
    file = find_data_file(LGAP_RELATIVE, path)
    arrays = _read_npz(file, LGAP_KEYS)
    past, future = arrays["past"], arrays["future"]
    agents = tuple(str(a) for a in arrays["agents"])
    dt = round(float(arrays["dt"]), 6)  # stored as float32 0.1
    info_np = {k: arrays[k] for k in ("accepted", "path_id", "t0", "future_len")}
    subject = arrays["subject_id"]
    B = past.shape[0] if past.ndim == 4 else -1
    if past.ndim != 4 or past.shape[1:] != (2, 12, 2) or future.ndim != 4 or future.shape[:2] != (B, 2):
        raise ValueError(
            f"load_lgap: {file}: expected past [B, 2, 12, 2] and future [B, 2, T, 2], got "
            f"{tuple(past.shape)} and {tuple(future.shape)}"
        )
    max_t = future.shape[2]
    if not 1 <= int(future_steps) <= max_t:
        raise ValueError(f"load_lgap: future_steps must be in [1, {max_t}], got {future_steps}")
    if agents != ("ego", "tar"):
        raise ValueError(f"load_lgap: {file} has agents {agents}, expected ('ego', 'tar')")
    future = future[:, :, : int(future_steps)]
    info = {
        "accepted": torch.from_numpy(info_np["accepted"].astype(bool)),
        "path_id": torch.from_numpy(info_np["path_id"].astype(np.int64)),
        "t0": torch.from_numpy(info_np["t0"].astype(np.float32)),
        "future_len": torch.from_numpy(info_np["future_len"].astype(np.int64)),
    }
    return Scenes(
        past=torch.from_numpy(np.ascontiguousarray(past, dtype=np.float32)),
        future=torch.from_numpy(np.ascontiguousarray(future, dtype=np.float32)),
        dt=dt,
        target=agents.index("tar"),
        ego=agents.index("ego"),
        scene_id=torch.arange(B),
        group_id=torch.from_numpy(subject.astype(np.int64)),
        agent_names=agents,
        info=info,
        meta={"source": "lgap", "file": str(file)},
    )
