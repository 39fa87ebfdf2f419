"""Expectation over transformation (EOT): attack objectives averaged over smoothing draws.

For a smoothed predictor (anything with ``draws(scenes, n, k, generator) -> [B, n, K, T, 2]``,
i.e. :class:`smoothing.SmoothedPredictor`) the objective of one attack step is the average of the
per-draw objective over ``n`` fresh noise draws, so its gradient is the average of the per-draw
gradients — an attack on the defense itself (Athalye et al. 2018). For a plain base predictor
it is the objective of one ``sample`` call (n = 1), the usual attack.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from trajectories.scene import Scenes

__all__ = ["expected_loss", "is_smoothed", "predict_draws"]


def is_smoothed(predictor: Any) -> bool:
    """True for predictors that expose smoothing draws (``draws(scenes, n, k, generator)``)."""
    return callable(getattr(predictor, "draws", None))


def predict_draws(
    predictor: Any, scenes: Scenes, k: int, n: int, generator: torch.Generator | None = None
) -> Tensor:
    """Predictions per draw, [B, n, K, T, 2] (n = 1 for a base predictor); differentiable."""
    if is_smoothed(predictor):
        if n < 1:
            raise ValueError(f"EOT: expected eot_draws >= 1, got {n}")
        return predictor.draws(scenes, n=n, k=k, generator=generator)
    return predictor.sample(scenes, k, generator=generator)[:, None]


def expected_loss(
    predictor: Any,
    scenes: Scenes,
    loss: Callable[[Tensor, Scenes], Tensor],
    k: int,
    n: int,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Mean over draws of ``loss(pred_i [B, K, T, 2], scenes)``, [B] (differentiable)."""
    preds = predict_draws(predictor, scenes, k, n, generator)
    per_draw = torch.stack([loss(preds[:, i], scenes) for i in range(preds.shape[1])], dim=1)  # [B, n]
    return per_draw.mean(dim=1)
