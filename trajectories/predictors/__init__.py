"""Base predictors: one interface (:class:`Predictor`), ``sample(scenes, k) -> [B, k, T, 2]``.

Users' own models (a function or a ``torch.nn.Module`` on target pasts) become predictors
through :func:`from_callable`; :func:`check_horizon` refuses a model whose horizon differs from
the data's.
"""

from trajectories.predictors.adapters import (
    CallablePredictor,
    as_predictor,
    from_callable,
    winner_takes_all_loss,
)
from trajectories.predictors.base import REGISTRY, Predictor, build, check_horizon, register
from trajectories.predictors.constant_velocity import ConstantVelocity
from trajectories.predictors.cvae import CVAE
from trajectories.predictors.multimodal import MultiModal

__all__ = [
    "CVAE",
    "REGISTRY",
    "CallablePredictor",
    "ConstantVelocity",
    "MultiModal",
    "Predictor",
    "as_predictor",
    "build",
    "check_horizon",
    "from_callable",
    "register",
    "winner_takes_all_loss",
]
