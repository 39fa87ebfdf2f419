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
from pathlib import Path

import numpy as np
import torch

from trajectories.scene import Scenes

__all__ = ["LGAP_RELATIVE", "default_data_root", "find_data_file", "load_lgap"]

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
    """
    file = find_data_file(LGAP_RELATIVE, path)
    with np.load(file, allow_pickle=False) as d:
        past = d["past"]
        future = d["future"]
        agents = tuple(str(a) for a in d["agents"])
        dt = round(float(d["dt"]), 6)  # stored as float32 0.1
        info_np = {k: d[k] for k in ("accepted", "path_id", "t0", "future_len")}
        subject = d["subject_id"]
    max_t = future.shape[2]
    if not 1 <= int(future_steps) <= max_t:
        raise ValueError(f"load_lgap: future_steps must be in [1, {max_t}], got {future_steps}")
    if agents != ("ego", "tar"):
        raise ValueError(f"load_lgap: {file} has agents {agents}, expected ('ego', 'tar')")
    future = future[:, :, : int(future_steps)]
    B = past.shape[0]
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
