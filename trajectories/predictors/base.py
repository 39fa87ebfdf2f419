"""The predictor interface shared by every base model and by the smoothed predictor.

A predictor is a ``torch.nn.Module`` whose :meth:`Predictor.sample` maps a batch of
:class:`~trajectories.scene.Scenes` to ``k`` future trajectories of each scene's target,
``[B, k, T, 2]`` in metres, differentiable with respect to ``scenes.past``. Predictors read
positions only (``scenes.past``) and derive velocities, headings, ... themselves.
"""

from __future__ import annotations

import contextlib
from typing import Any, ClassVar, Iterator

import torch
from torch import Tensor, nn

from trajectories.scene import Scenes

__all__ = ["REGISTRY", "Predictor", "build", "register"]

REGISTRY: dict[str, type[Predictor]] = {}


def register(cls: type[Predictor]) -> type[Predictor]:
    """Class decorator: make a predictor constructible by its ``name`` (checkpoints, CLI)."""
    REGISTRY[cls.name] = cls
    return cls


def build(name: str, **config: Any) -> Predictor:
    """Construct a registered predictor from its name and JSON config."""
    if name not in REGISTRY:
        raise ValueError(f"unknown predictor {name!r}; expected one of {sorted(REGISTRY)}")
    return REGISTRY[name](**config)


class Predictor(nn.Module):
    """Base class. Subclasses implement :meth:`sample` and, if trainable, :meth:`loss`.

    ``config()`` returns the JSON-serialisable constructor arguments (a checkpoint stores the
    state dict plus ``{"name": ..., "config": ...}``).
    """

    name: ClassVar[str] = "predictor"
    #: predicted steps, or None when the model follows ``scenes.T``
    horizon: int | None = None

    def sample(self, scenes: Scenes, k: int, generator: torch.Generator | None = None) -> Tensor:
        """k future trajectories of the target, [B, k, T, 2]; differentiable w.r.t. ``scenes.past``."""
        raise NotImplementedError

    def forward(self, scenes: Scenes, k: int = 1, generator: torch.Generator | None = None) -> Tensor:
        return self.sample(scenes, k, generator=generator)

    def loss(self, scenes: Scenes) -> Tensor:
        """Scalar training loss on a batch (with ``scenes.future`` as the target)."""
        raise NotImplementedError(f"{type(self).__name__} has no trainable loss")

    @property
    def trainable(self) -> bool:
        return any(p.requires_grad for p in self.parameters())

    def config(self) -> dict[str, Any]:
        return {}

    def horizon_for(self, scenes: Scenes) -> int:
        return self.horizon if self.horizon is not None else scenes.T


@contextlib.contextmanager
def evaluation_mode(model: Any) -> Iterator[Any]:
    """Put ``model`` in eval mode for the block (the deployed model is what is attacked and
    certified) and restore its training flag afterwards; objects without ``eval`` pass through."""
    was_training = bool(getattr(model, "training", False))
    if hasattr(model, "eval"):
        model.eval()
    try:
        yield model
    finally:
        if was_training:
            model.train()
