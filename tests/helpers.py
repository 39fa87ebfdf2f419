"""Test builders shared by the test modules (one copy each, instead of one per module).

* :func:`failure_limit` / :func:`coverage_floor` — the acceptance limits of statistical tests: a
  failure rate estimated from ``reps`` independent repetitions may exceed its nominal level by at
  most 3 standard errors (and a coverage fall short of it by at most 3).
* :func:`straight_line_scenes` — B copies of one straight-line scene (one agent, the target, moving
  at (3, 1) m/s from (1, -2)): the analytic test bed of the certificate tests.
"""

from __future__ import annotations

import math

import torch

from trajectories.scene import Scenes

#: the straight-line scene's start (m) and velocity (m/s)
START = (1.0, -2.0)
VELOCITY = (3.0, 1.0)


def failure_limit(alpha: float, reps: int) -> float:
    """The largest acceptable failure rate over ``reps`` repetitions of a statement that fails with
    probability at most ``alpha``: alpha + 3 standard errors."""
    return alpha + 3 * math.sqrt(alpha * (1 - alpha) / reps)


def coverage_floor(rate: float, reps: int) -> float:
    """The smallest acceptable rate over ``reps`` repetitions of an event of probability at least
    ``rate``: rate - 3 standard errors."""
    return rate - 3 * math.sqrt(rate * (1 - rate) / reps)


def straight_line_scenes(B: int, H: int = 8, T: int = 1, dt: float = 0.1, future: str = "zeros") -> Scenes:
    """B copies of one scene whose only agent (the target) moves along a straight line.

    past [B, 1, H, 2]: ``START + VELOCITY * t`` for t = 0, dt, ..., (H - 1) dt. ``future``:
    ``"zeros"`` ([B, 1, T, 2] zeros, for tests that only look at the boxes) or ``"cv+0.3"`` (the
    constant-velocity continuation shifted by 0.3 m in both coordinates, a known ground truth).
    """
    t = torch.arange(H, dtype=torch.float32) * dt
    past = torch.stack([START[0] + VELOCITY[0] * t, START[1] + VELOCITY[1] * t], dim=-1)
    past = past.expand(B, 1, H, 2).clone()
    if future == "zeros":
        fut = torch.zeros(B, 1, T, 2)
    elif future == "cv+0.3":
        steps = torch.arange(1, T + 1, dtype=torch.float32) * dt
        fut = past[:, :, -1:, :] + steps[None, None, :, None] * torch.tensor(VELOCITY) + 0.3
    else:
        raise ValueError(f"straight_line_scenes: future must be 'zeros' or 'cv+0.3', got {future!r}")
    return Scenes(past=past, future=fut, dt=dt, target=0, scene_id=torch.arange(B))
