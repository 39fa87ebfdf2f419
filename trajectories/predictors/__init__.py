"""Base predictors: one interface (:class:`Predictor`), ``sample(scenes, k) -> [B, k, T, 2]``."""

from trajectories.predictors.base import REGISTRY, Predictor, build, register
from trajectories.predictors.constant_velocity import ConstantVelocity

__all__ = ["Predictor", "ConstantVelocity", "REGISTRY", "build", "register"]

try:  # filled in by the model modules
    from trajectories.predictors.cvae import CVAE  # noqa: F401

    __all__.append("CVAE")
except ImportError:  # pragma: no cover - during bootstrap only
    pass
try:
    from trajectories.predictors.multimodal import MultiModal  # noqa: F401

    __all__.append("MultiModal")
except ImportError:  # pragma: no cover
    pass
