"""The predictor interface shared by every base model, users' adapted models and the smoothed predictor.

The ``Predictor`` protocol
--------------------------
Everything that smooths, attacks, certifies, trains or evaluates a model (``smoothing``,
``attacks``, ``certify``, :mod:`trajectories.training`, the CLI) relies on exactly this:

* it is a :class:`Predictor`, i.e. a ``torch.nn.Module`` (``eval()`` / ``train()`` switch the
  deployed behaviour, ``.to(device)``, ``parameters()`` and ``state_dict()`` work), with
* ``sample(scenes, k, generator=None) -> Tensor [B, k, T, 2]``: k future trajectories of each
  scene's target (``scenes.target_past [B, H, 2]`` is its observed past, metres, the scenes'
  own coordinates), T = :meth:`Predictor.horizon_for`; differentiable with respect to
  ``scenes.past`` where the attacks are to use gradients; any randomness drawn from
  ``generator`` (so a seeded generator reproduces the draws); safe to call from several
  threads at once when it only reads its parameters (the smoothed predictor's workers);
* ``horizon``: the number of future steps it predicts (an ``int``), or ``None`` for a model that
  predicts ``scenes.T`` steps for any data. A model whose horizon differs from the data's T is
  refused by :func:`check_horizon`, never truncated;
* ``name`` (a short string) and ``config()`` (JSON-serialisable constructor arguments; a
  registered class is rebuilt from them by :func:`build`);
* optionally ``loss(scenes) -> scalar`` (trainable models, used by ``training.train``).

A function or a ``torch.nn.Module`` of your own that maps target pasts [B, H, 2] (and
optionally neighbours and dt) to futures is adapted to this protocol by
:func:`trajectories.predictors.from_callable`. Predictors read positions only
(``scenes.past``) and derive velocities, headings, ... themselves.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from trajectories.scene import Scenes

__all__ = ["REGISTRY", "Predictor", "build", "check_horizon", "register"]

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
    """Base class of the protocol in the module docstring. Subclasses implement :meth:`sample`
    and, if trainable, :meth:`loss`; they set ``horizon`` (or leave it None to follow the data).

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
        """The number of steps :meth:`sample` returns for ``scenes`` (``horizon``, or ``scenes.T``)."""
        return self.horizon if self.horizon is not None else scenes.T


def check_horizon(predictor: Any, scenes: Scenes, where: str = "") -> int:
    """Refuse a model whose horizon differs from the data's future length; returns T = ``scenes.T``.

    ``predictor.horizon`` (``None``: the model follows ``scenes.T``) must equal ``scenes.T``,
    the number of future steps of ``scenes.future [B, A, T, 2]``: a 12-step model on 18-step data
    would otherwise be scored on 12 of the 18 steps, or break a certificate's shapes. Raises
    ``ValueError`` naming ``where`` (the caller: a function or a command), both horizons and the
    two ways out. Objects without a ``horizon`` attribute are treated as following the data.
    """
    horizon = getattr(predictor, "horizon", None)
    T = int(scenes.T)
    if horizon is not None and int(horizon) != T:
        prefix = f"{where}: " if where else ""
        name = getattr(predictor, "name", type(predictor).__name__)
        raise ValueError(
            f"{prefix}the model {name!r} predicts {int(horizon)} future steps but the data has T={T} "
            f"(scenes.future [B, A, {T}, 2]); train the model on this data (its horizon is then taken "
            f"from the data) or load the data with {int(horizon)} future steps"
        )
    return T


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
