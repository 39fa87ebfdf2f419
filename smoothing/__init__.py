"""Randomized smoothing: noise models (position, control) and the smoothed predictor."""
