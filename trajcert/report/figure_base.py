"""What every figure module of the report shares: the colours, array conversion and checks, and a
fresh Agg figure (never through ``pyplot``: nothing is registered globally or shown)."""

from __future__ import annotations

from typing import Any, cast

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = [
    "ATTACK_COLOR",
    "BASE_COLOR",
    "OTHER_COLOR",
    "SMOOTH_COLOR",
    "TARGET_COLOR",
    "TRUTH_COLOR",
    "TUBE_COLOR",
]

TARGET_COLOR = "tab:blue"
TRUTH_COLOR = "black"
BASE_COLOR = "tab:orange"
SMOOTH_COLOR = "tab:green"
ATTACK_COLOR = "tab:red"
TUBE_COLOR = "tab:purple"
OTHER_COLOR = "0.55"


def _np(x: Any, name: str) -> np.ndarray:
    """A float numpy copy of a tensor / array / sequence (detached, on the CPU)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(
            f"plots: {name}: expected a numeric array or tensor, got {type(x).__name__}"
        ) from None


def _shape(x: np.ndarray, name: str, expected: str, ndim: int, last: int | None = None) -> np.ndarray:
    if x.ndim != ndim or (last is not None and x.shape[-1] != last):
        raise ValueError(f"plots: {name}: expected shape {expected}, got {tuple(x.shape)}")
    return x


def _new_axes(ax: Axes | None, figsize: tuple[float, float] = (6.4, 4.8)) -> tuple[Figure, Axes]:
    if ax is not None:
        return cast(Figure, ax.figure), ax
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot(1, 1, 1)
