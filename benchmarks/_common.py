"""Shared set-up of the benchmarks: the CVAE to time and the test scenes to time it on."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def load_model(checkpoint: str | Path, threads: int | None, seed: int) -> tuple[Any, str]:
    """(CVAE in eval mode, description): the trained checkpoint where present, else ``CVAE()``.
    ``threads``: torch's CPU threads (None: torch's default, one per core)."""
    import torch

    if threads is not None:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    from trajectories.predictors import CVAE

    ckpt = Path(checkpoint)
    if (ckpt / "model.pt").is_file():
        from trajectories.training import load_checkpoint

        model, _ = load_checkpoint(ckpt)
        description = f"trained CVAE ({ckpt})"
    else:
        model = CVAE()
        description = "untrained CVAE()"
    return model.eval(), description


def test_scenes(name: str) -> tuple[Any, str]:
    """(held-out scenes, data name): ``auto`` is L-GAP where the real data is present, else synthetic."""
    from trajectories import datasets

    if name == "auto":
        from trajectories.datasets.lgap import LGAP_RELATIVE, find_data_file

        try:
            find_data_file(LGAP_RELATIVE)
            name = "lgap"
        except (FileNotFoundError, ValueError, OSError):
            name = "synthetic"
    return datasets.default_data(name)[1], name


def status_kib(key: str) -> int:
    """A ``/proc/self/status`` field in KiB (Linux), e.g. ``VmRSS`` or ``VmHWM``; OSError where absent."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise OSError(f"{key} not in /proc/self/status")
