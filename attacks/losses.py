"""Pluggable attack objectives (to be *maximised*), shared by every attack.

An objective maps the predictions of one draw ``pred [B, K, T, 2]`` and the (perturbed) scenes to
one value per scene, ``[B]``. Objectives that need a reference computed on the clean scenes
(e.g. the clean prediction) implement :meth:`AttackLoss.prepare`, which returns a bound copy.

* :class:`AdeToTruth` (``"ade_truth"``): ADE against ``scenes.target_future`` — the ground truth,
  or the perturbed future when an attack perturbs it.
* :class:`AdeToClean` (``"ade_clean"``): ADE against the mean clean prediction of the attacked
  predictor (deviation from what the model said before the attack).
* :class:`OutputCoordinate`: one coordinate of the summary ``S = mean over the K samples``
  (DESIGN 6), maximised (``sign=+1``) or minimised (``sign=-1``) — averaged over smoothing draws
  this is the smoothed mean's coordinate, the quantity a bounded-mean certificate bounds.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from trajectories.metrics import ade
from trajectories.scene import Scenes

__all__ = ["AdeToClean", "AdeToTruth", "AttackLoss", "OutputCoordinate", "make_loss"]


class AttackLoss:
    """Base objective: ``__call__(pred [B, K, T, 2], scenes) -> [B]``, larger = stronger attack."""

    name = "loss"

    def prepare(
        self, predictor: Any, clean: Scenes, k: int, generator: torch.Generator | None = None
    ) -> AttackLoss:
        """Bind references computed on the clean scenes; returns the objective to use."""
        return self

    def __call__(self, pred: Tensor, scenes: Scenes) -> Tensor:
        raise NotImplementedError

    def config(self) -> dict[str, Any]:
        return {"name": self.name}


class AdeToTruth(AttackLoss):
    """ADE (mean over samples and observed steps) against ``scenes.target_future``, [B]."""

    name = "ade_truth"

    def __call__(self, pred: Tensor, scenes: Scenes) -> Tensor:
        return ade(pred, scenes.target_future.to(pred.dtype))


class AdeToClean(AttackLoss):
    """ADE against the clean mean prediction ``reference [B, T, 2]`` (bound by :meth:`prepare`)."""

    name = "ade_clean"

    def __init__(self, reference: Tensor | None = None) -> None:
        self.reference = reference

    def prepare(
        self, predictor: Any, clean: Scenes, k: int, generator: torch.Generator | None = None
    ) -> AdeToClean:
        with torch.no_grad():
            ref = predictor.sample(clean, k, generator=generator).mean(dim=1)
        return AdeToClean(ref.detach())

    def __call__(self, pred: Tensor, scenes: Scenes) -> Tensor:
        if self.reference is None:
            raise ValueError("AdeToClean: no reference prediction; call prepare(predictor, clean, k) first")
        if self.reference.shape != (pred.shape[0], pred.shape[2], 2):
            raise ValueError(
                f"AdeToClean: reference has shape {tuple(self.reference.shape)}, expected "
                f"[B={pred.shape[0]}, T={pred.shape[2]}, 2] like pred {tuple(pred.shape)}"
            )
        return ade(pred, self.reference.to(pred.dtype))


class OutputCoordinate(AttackLoss):
    """``sign * mean_k pred[:, k, step, dim]``, [B]: push one output coordinate up (+1) or down (-1)."""

    name = "output_coordinate"

    def __init__(self, step: int, dim: int, sign: float = 1.0) -> None:
        if dim not in (0, 1):
            raise ValueError(f"OutputCoordinate: expected dim 0 (x) or 1 (y), got {dim}")
        if sign not in (1, -1, 1.0, -1.0):
            raise ValueError(f"OutputCoordinate: expected sign +1 or -1, got {sign}")
        self.step, self.dim, self.sign = int(step), int(dim), float(sign)

    def __call__(self, pred: Tensor, scenes: Scenes) -> Tensor:
        T = pred.shape[2]
        if not -T <= self.step < T:
            raise ValueError(f"OutputCoordinate: step {self.step} out of range for T={T}")
        return self.sign * pred[:, :, self.step, self.dim].mean(dim=1)

    def config(self) -> dict[str, Any]:
        return {"name": self.name, "step": self.step, "dim": self.dim, "sign": self.sign}


_NAMED: dict[str, Callable[[], AttackLoss]] = {"ade_truth": AdeToTruth, "ade_clean": AdeToClean}


def make_loss(loss: AttackLoss | str | None, default: str = "ade_truth") -> AttackLoss:
    """An objective from an instance, a name (``"ade_truth"``, ``"ade_clean"``) or None (default)."""
    if loss is None:
        loss = default
    if isinstance(loss, str):
        if loss not in _NAMED:
            raise ValueError(
                f"unknown attack loss {loss!r}; expected one of {sorted(_NAMED)} or an AttackLoss"
            )
        return _NAMED[loss]()
    if isinstance(loss, AttackLoss):
        return loss
    if not callable(loss):
        raise ValueError(f"attack loss: expected an AttackLoss, a name or None, got {type(loss).__name__}")
    return _FunctionLoss(loss)


class _FunctionLoss(AttackLoss):
    """A plain callable ``f(pred [B, K, T, 2], scenes) -> [B]`` used as an objective."""

    name = "function"

    def __init__(self, fn: Callable[[Tensor, Scenes], Tensor]) -> None:
        self.fn = fn

    def __call__(self, pred: Tensor, scenes: Scenes) -> Tensor:
        return self.fn(pred, scenes)

    def config(self) -> dict[str, Any]:
        return {"name": getattr(self.fn, "__name__", self.name)}
