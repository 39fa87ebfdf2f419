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
* :class:`AlongTrack` (``"ahead"`` / ``"behind"``): how far the predicted target lies ahead of
  (``sign=+1``) or behind (``-1``) its last clean observed position along its clean direction of
  travel -- the attack that *hides braking* (a lead predicted to drive on while it stops), the
  danger for a planner that follows it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from trajectories.metrics import ade
from trajectories.scene import Scenes

__all__ = ["AdeToClean", "AdeToTruth", "AlongTrack", "AttackLoss", "OutputCoordinate", "make_loss"]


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


class AlongTrack(AttackLoss):
    """``sign * mean over samples and steps of <pred[:, k, t] - p, u>``, [B]: the prediction pushed
    ahead (+1) or back (-1) along the target's direction of travel. ``p`` [B, 2] is the target's
    last *clean* observed position and ``u`` [B, 2] the unit direction of its last clean observed
    step (of its whole observed past where that step is shorter than ``min_step`` metres; zero for
    a target that stands: there the objective is constant), both bound by :meth:`prepare` so that
    the attack cannot move the reference it is scored against."""

    name = "along_track"

    def __init__(
        self,
        sign: float = 1.0,
        origin: Tensor | None = None,
        direction: Tensor | None = None,
        min_step: float = 1e-3,
    ) -> None:
        if sign not in (1, -1, 1.0, -1.0):
            raise ValueError(f"AlongTrack: expected sign +1 or -1, got {sign}")
        self.sign, self.origin, self.direction, self.min_step = (
            float(sign),
            origin,
            direction,
            float(min_step),
        )

    def prepare(
        self, predictor: Any, clean: Scenes, k: int, generator: torch.Generator | None = None
    ) -> AlongTrack:
        past = clean.target_past.detach()
        last, prev, first = past[:, -1], past[:, -2], past[:, 0]
        step = last - prev
        long = last - first
        use_long = (step.norm(dim=-1) < self.min_step)[:, None]
        d = torch.where(use_long, long, step)
        n = d.norm(dim=-1, keepdim=True)
        u = torch.where(n >= self.min_step, d / n.clamp_min(1e-12), torch.zeros_like(d))
        return AlongTrack(self.sign, last.clone(), u, self.min_step)

    def __call__(self, pred: Tensor, scenes: Scenes) -> Tensor:
        if self.origin is None or self.direction is None:
            raise ValueError("AlongTrack: no reference; call prepare(predictor, clean, k) first")
        if self.origin.shape != (pred.shape[0], 2):
            raise ValueError(
                f"AlongTrack: reference has shape {tuple(self.origin.shape)}, expected [B={pred.shape[0]}, 2]"
            )
        rel = pred - self.origin.to(pred.dtype)[:, None, None, :]
        along = (rel * self.direction.to(pred.dtype)[:, None, None, :]).sum(-1)
        return self.sign * along.mean(dim=(1, 2))

    def config(self) -> dict[str, Any]:
        return {"name": self.name, "sign": self.sign}


_NAMED: dict[str, Callable[[], AttackLoss]] = {
    "ade_truth": AdeToTruth,
    "ade_clean": AdeToClean,
    "ahead": lambda: AlongTrack(1.0),
    "behind": lambda: AlongTrack(-1.0),
}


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
