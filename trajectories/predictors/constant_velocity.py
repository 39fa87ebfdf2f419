"""Constant-velocity extrapolation: the simplest base predictor and the analytic reference."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from trajectories.predictors.base import Predictor, register
from trajectories.scene import Scenes

__all__ = ["ConstantVelocity"]


@register
class ConstantVelocity(Predictor):
    """Linear extrapolation of the last observed velocity.

    With ``p = scenes.target_past`` ([B, H, 2]) and ``v = (p[H-1] - p[H-2]) / dt``, the mean
    prediction at future step t = 1..T is ``p[H-1] + t * dt * v = (1 + t) p[H-1] - t p[H-2]``,
    a linear map of the past (row norm ``sqrt((1 + t)^2 + t^2)`` per coordinate), which makes it
    the analytic reference for the certificate tests.

    ``spread > 0`` adds i.i.d. Gaussian noise of std ``spread * t * dt`` (metres; a velocity
    uncertainty of ``spread`` m/s) per coordinate to each of the k samples. ``horizon=None``
    predicts ``scenes.T`` steps.
    """

    name = "cv"

    def __init__(self, spread: float = 0.0, horizon: int | None = None) -> None:
        super().__init__()
        if spread < 0:
            raise ValueError(f"ConstantVelocity: expected spread >= 0, got {spread}")
        self.spread = float(spread)
        self.horizon = horizon

    def config(self) -> dict[str, Any]:
        return {"spread": self.spread, "horizon": self.horizon}

    def sample(self, scenes: Scenes, k: int, generator: torch.Generator | None = None) -> Tensor:
        p = scenes.target_past
        T = self.horizon_for(scenes)
        v = (p[:, -1] - p[:, -2]) / scenes.dt  # [B, 2]
        steps = torch.arange(1, T + 1, device=p.device, dtype=p.dtype) * scenes.dt  # [T]
        mean = p[:, -1, None, :] + steps[None, :, None] * v[:, None, :]  # [B, T, 2]
        out = mean[:, None].expand(-1, k, -1, -1)
        if self.spread > 0:
            noise = torch.randn(out.shape, generator=generator, dtype=p.dtype, device="cpu").to(p.device)
            out = out + noise * (self.spread * steps)[None, None, :, None]
        return out
