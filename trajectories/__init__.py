"""trajcert's world being defended: scenes, dynamics, metrics, datasets, base predictors, training."""

from trajectories.scene import Scenes

__all__ = ["Scenes"]
