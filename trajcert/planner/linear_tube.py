"""The certified tube of a linear smoothed model, exact and per step (no sampling, no single radius).

The percentile certificate (:func:`certify.percentile.percentile_certificate`) bounds the smoothed
model's median at every input of the threat set through one whitened radius ``rho`` covering the
whole set: at output coordinate (t, c) its box is the median +- ``rho`` times that coordinate's
noise-induced standard deviation, plus a Monte Carlo band. Where the base model and the denoiser are
both linear -- the constant-velocity model through a projection denoiser -- the smoothed median is
known exactly: with Gaussian position noise the prediction at coordinate (t, c) is Gaussian with
mean ``(A x)_{t,c}`` (A [T, H]: the base model after the denoiser, per coordinate), so its median is
``A x``. Over the realistic disc set (every observed position moved by at most ``d_max`` metres, the
first ``fixed`` pinned) the median moves by at most ``d_max * sum_{k >= fixed} |A_{t,k}|`` per
coordinate, and that bound is attained. The tube ``A x +- d_max * sum_k |A_{t,k}|`` therefore holds
**with certainty** (not only with probability >= 1 - alpha) for every input of the threat set: it
is the set of the percentile certificate's statement without its sampling error and without the
Cauchy-Schwarz step of the single radius. It applies only to linear models: :func:`linear_tube`
checks linearity on the very windows it bounds and refuses otherwise.

Shapes: ``past`` [K, H, 2] (scene-local metres), boxes [K, T, 2].
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from trajectories.predictors.base import evaluation_mode
from trajectories.scene import Scenes

__all__ = ["linear_map", "linear_tube"]


def _predict(model: Any, past: np.ndarray, T: int, dt: float) -> np.ndarray:
    """The model's (first sample's) prediction [K, T, 2] for target pasts ``past`` [K, H, 2]."""
    p = torch.as_tensor(past, dtype=torch.float64)
    both = torch.stack([p, p], dim=1)  # [K, 2 agents, H, 2]; agent 1 is the target
    scenes = Scenes(
        past=both, future=torch.zeros(len(p), 2, T, 2, dtype=torch.float64), dt=dt, target=1, ego=0
    )
    with torch.no_grad(), evaluation_mode(model):
        out = model.sample(scenes, 1, generator=torch.Generator().manual_seed(0))
    return out[:, 0].double().numpy()


def linear_map(model: Any, denoiser: Any, H: int, T: int, dt: float) -> np.ndarray:
    """A [T, H]: the noise-free smoothed prediction per coordinate, ``model(D(x))_{t,c} = sum_k A_{t,k}
    x_{k,c}``, probed with unit impulses (``denoiser`` None: the model alone). Raises ValueError
    where the probes show coupling between the two coordinates."""
    m = np.eye(H) if denoiser is None else np.asarray(denoiser.matrix(H, dt).numpy(), dtype=np.float64)
    probes = np.zeros((H + 1, H, 2))
    for k in range(H):
        probes[k + 1, k, 0] = 1.0
    out = _predict(model, np.einsum("hk,bkc->bhc", m, probes), T, dt)
    A = (out[1:, :, 0] - out[0, None, :, 0]).T  # [T, H]
    if np.abs(out[1:, :, 1] - out[0, None, :, 1]).max() > 1e-9:
        raise ValueError(
            "linear_map: the model couples the x and y coordinates; expected a per-coordinate linear model"
        )
    return A


def linear_tube(
    model: Any, denoiser: Any, past: np.ndarray, T: int, dt: float, d_max: float, fixed: int
) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) [K, T, 2]: the smoothed median's exact range over the realistic disc set of
    budget ``d_max`` about each window ``past`` [K, H, 2] (module docstring). Raises ValueError
    unless the model is linear on these windows (its prediction equals ``A x`` to 1e-6 m)."""
    past = np.asarray(past, dtype=np.float64)
    K, H, _ = past.shape
    if not 0 <= fixed <= H:
        raise ValueError(f"linear_tube: fixed must be in 0..H={H}, got {fixed}")
    A = linear_map(model, denoiser, H, T, dt)
    m = np.eye(H) if denoiser is None else np.asarray(denoiser.matrix(H, dt).numpy(), dtype=np.float64)
    centre = np.einsum("th,khc->ktc", A, past)
    direct = _predict(model, np.einsum("hk,bkc->bhc", m, past), T, dt)
    scale = 1.0 + np.abs(past).max()
    if np.abs(direct - centre).max() > 1e-6 * scale:
        raise ValueError(
            "linear_tube: the smoothed model is not linear on these windows (prediction differs from A x by "
            f"{np.abs(direct - centre).max():.3g} m); use the percentile certificate"
        )
    shift = float(d_max) * np.abs(A[:, fixed:]).sum(axis=1)  # [T]
    return centre - shift[None, :, None], centre + shift[None, :, None]
