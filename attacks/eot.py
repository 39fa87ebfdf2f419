"""Expectation over transformation (EOT): attack objectives over smoothing draws.

For a smoothed predictor (anything with ``draws(scenes, n, k, generator) -> [B, n, K, T, 2]``,
i.e. :class:`smoothing.SmoothedPredictor`) every attack step draws ``n = eot_draws`` fresh noisy
copies and differentiates one of two objectives:

* ``mode="aggregate"`` (default): the loss of the smoothed predictor's own aggregate of those n
  draws, ``loss(predictor.aggregate_draws(draws, k))`` — the smoothed prediction estimated from n
  draws, i.e. the quantity that is evaluated (the SmoothAdv-style objective of Salman et al. 2019,
  who attack the averaged prediction rather than the averaged loss).
* ``mode="per_draw"``: the average over the n draws of the per-draw loss,
  ``mean_i loss(draws[:, i])``, whose gradient is the average of the per-draw gradients (the EOT of
  Athalye et al. 2018). For a loss that is linear in the prediction (e.g.
  :class:`attacks.losses.OutputCoordinate`) and ``index_mean`` aggregation both coincide; for ADE
  under noise that moves every draw's prediction in a different direction the per-draw gradients
  largely cancel, and this objective is the weaker attack (see the issue 4 report).

For a plain base predictor both are the objective of one ``sample`` call, the usual attack.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from trajectories.scene import Scenes

__all__ = ["EOT_MODES", "check_mode", "expected_loss", "is_smoothed", "predict_draws"]

EOT_MODES = ("aggregate", "per_draw")


def is_smoothed(predictor: Any) -> bool:
    """True for predictors that expose smoothing draws (``draws(scenes, n, k, generator)``)."""
    return callable(getattr(predictor, "draws", None))


def check_mode(mode: str) -> str:
    if mode not in EOT_MODES:
        raise ValueError(f"EOT: expected eot_mode in {EOT_MODES}, got {mode!r}")
    return mode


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
    mode: str = "aggregate",
) -> Tensor:
    """The attack objective [B] over n smoothing draws (see the module docstring); differentiable."""
    check_mode(mode)
    preds = predict_draws(predictor, scenes, k, n, generator)  # [B, n, K, T, 2]
    if not is_smoothed(predictor):
        return loss(preds[:, 0], scenes)
    if mode == "aggregate":
        aggregate = getattr(predictor, "aggregate_draws", None)
        agg = aggregate(preds, k, generator) if callable(aggregate) else preds.mean(dim=1)
        return loss(agg, scenes)
    per_draw = torch.stack([loss(preds[:, i], scenes) for i in range(preds.shape[1])], dim=1)  # [B, n]
    return per_draw.mean(dim=1)
