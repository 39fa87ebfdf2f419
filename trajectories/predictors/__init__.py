"""Base predictors: one interface (:class:`Predictor`), ``sample(scenes, k) -> [B, k, T, 2]``."""

from trajectories.predictors.base import REGISTRY, Predictor, build, register
from trajectories.predictors.constant_velocity import ConstantVelocity
from trajectories.predictors.cvae import CVAE
from trajectories.predictors.multimodal import MultiModal

__all__ = ["CVAE", "REGISTRY", "ConstantVelocity", "MultiModal", "Predictor", "build", "register"]
