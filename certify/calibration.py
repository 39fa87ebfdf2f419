"""Data-driven settings that a certificate needs fixed *before* it samples (DESIGN 6.2, 6.3).

* :func:`speed_limit_from_data` — the speed ``v_max`` of the bounded mean's output box
  ``p_0 +- v_max t dt`` (:func:`certify.bounded_mean.default_output_box`), from scenes that are
  not certified (the training split);
* :func:`calibrate_box` / :func:`box_from_summaries` — the half-widths ``eps_y[t]`` of the
  alpha-trimming accepted box, as a quantile of how far single noisy draws fall from their median
  on calibration scenes.

Both only choose constants: the certificates' guarantees hold for any box fixed independently of
the certification draws, so calibrating on other scenes (or other draws) keeps them valid; a badly
chosen box makes the bounded mean loose (clipping) or alpha-trimming abstain, never wrong.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from certify.certificate import sample_summaries
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = ["box_from_summaries", "calibrate_box", "speed_limit_from_data", "target_speeds"]


def _check_quantile(q: float, name: str, where: str) -> float:
    if isinstance(q, bool) or not isinstance(q, (int, float)) or not 0.0 < float(q) <= 1.0:
        raise ValueError(f"{where}: {name} must be a number in (0, 1], got {q!r}")
    return float(q)


def target_speeds(scenes: Scenes) -> Tensor:
    """Per-step speeds (m/s) of every scene's target over its observed past and future, flattened
    (steps next to a missing, non-finite position are left out), float64 [N]."""
    p = torch.cat([scenes.target_past, scenes.target_future], dim=1).double()  # [B, H + T, 2]
    v = (p[:, 1:] - p[:, :-1]).norm(dim=-1) / float(scenes.dt)  # [B, H + T - 1]
    return v[torch.isfinite(v)]


def speed_limit_from_data(scenes: Scenes, quantile: float = 1.0, margin: float = 0.0, step: float = 1.0) -> float:
    """A speed limit (m/s) for the bounded mean's output box, from the targets of ``scenes``.

    The ``quantile`` (default 1: the fastest) of the per-step target speeds over the past and future
    of ``scenes`` (:func:`target_speeds`), plus ``margin`` (m/s), rounded up to a multiple of
    ``step`` (m/s; 0: not rounded; within a relative 1e-6 of a multiple, the float32 error of the
positions, counts as that multiple). Use scenes that are not certified (the training split), so that
    the box is fixed before and independently of the certification draws. ValueError when no
    finite speed exists or an argument is out of range.
    """
    where = "speed_limit_from_data"
    q = _check_quantile(quantile, "quantile", where)
    for name, value in (("margin", margin), ("step", step)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
            raise ValueError(f"{where}: {name} must be a finite number >= 0 (m/s), got {value!r}")
    v = target_speeds(scenes)
    if v.numel() == 0:
        raise ValueError(f"{where}: the {scenes.B} scenes have no two consecutive finite target positions")
    limit = float(torch.quantile(v, q)) + float(margin)
    if step > 0:
        ratio = limit / step
        limit = math.ceil(ratio - 1e-6 * max(1.0, ratio)) * step  # float32 positions: 2.0000005 is 2
    if limit <= 0:
        raise ValueError(f"{where}: the targets of the {scenes.B} scenes do not move (speed limit {limit:g} m/s); "
                         "give a margin > 0")
    return float(limit)


def box_from_summaries(z: Tensor | np.ndarray, quantile: float) -> tuple[np.ndarray, float]:
    """Box half-widths ``eps_y`` [T] from draws ``z`` [B, n, T, 2], and the share of draws inside.

    ``eps_y[t]`` is the ``quantile`` over scenes and draws of ``max(|z - m|)`` over the two axes at
    step t, where ``m`` [B, T, 2] is each scene's coordinate-wise median of its n draws. The share is
    the fraction of draws with every step and axis inside ``m +- eps_y`` (lower than ``quantile``:
    a draw must be inside at all T steps at once).
    """
    where = "box_from_summaries"
    q = _check_quantile(quantile, "quantile", where)
    z = torch.as_tensor(z).double()
    if z.ndim != 4 or z.shape[-1] != 2 or z.shape[1] < 2:
        raise ValueError(f"{where}: expected draws z [B, n >= 2, T, 2], got shape {tuple(z.shape)}")
    if not bool(torch.isfinite(z).all()):
        raise ValueError(f"{where}: the draws hold non-finite values")
    med = z.median(dim=1, keepdim=True).values
    dev = (z - med).abs()  # [B, n, T, 2]
    per_step = dev.amax(-1).permute(2, 0, 1).reshape(z.shape[2], -1)  # [T, B * n]
    eps = torch.quantile(per_step, q, dim=1)  # [T]
    inside = (dev <= eps[None, None, :, None]).flatten(2).all(-1).double().mean()
    return eps.numpy(), float(inside)


def calibrate_box(
    predictor: Predictor,
    scenes: Scenes,
    noise: Any,
    quantile: float,
    *,
    n: int = 400,
    k: int = 1,
    generator: torch.Generator | None = None,
) -> np.ndarray:
    """Half-widths ``eps_y`` [T] (metres) of the alpha-trimming accepted box.

    Draws n noisy predictions per calibration scene (``sample_summaries`` with ``k`` base samples
    per draw: one sample, ``summary="sample"``, for k = 1, else their mean) and returns
    :func:`box_from_summaries`' ``eps_y``: per future step, the ``quantile`` of the distance of a
    draw from its scene's median. Calibrate on scenes (or draws) other than the certified ones, so
    that the box is fixed before the certification draws.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 2:
        raise ValueError(f"calibrate_box: n must be an integer >= 2 draws per scene, got {n!r}")
    z = sample_summaries(predictor, scenes, noise, n, k=k, summary="sample" if k == 1 else "mean",
                         generator=generator, where="calibrate_box")
    eps, _ = box_from_summaries(z, quantile)
    return eps
