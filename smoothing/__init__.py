"""Randomized smoothing: noise models (position, control) and the smoothed predictor."""

from smoothing.noise import (
    DEFAULT_REFERENCE_SPEED,
    ControlNoise,
    Noise,
    PositionNoise,
    noise_from_config,
    noise_from_name,
    unicycle_last_position_std,
)
from smoothing.smoothed import (
    AGGREGATES,
    DEFAULT_CHUNK_SIZE,
    DEFAULT_CPU_CHUNK_ROWS,
    SmoothedPredictor,
    default_chunk_size,
    default_workers,
    median,
    trim_count,
    trimmed_mean,
)

__all__ = [
    "AGGREGATES",
    "DEFAULT_CHUNK_SIZE",
    "DEFAULT_CPU_CHUNK_ROWS",
    "DEFAULT_REFERENCE_SPEED",
    "ControlNoise",
    "Noise",
    "PositionNoise",
    "SmoothedPredictor",
    "default_chunk_size",
    "default_workers",
    "median",
    "noise_from_config",
    "noise_from_name",
    "trim_count",
    "trimmed_mean",
    "unicycle_last_position_std",
]
