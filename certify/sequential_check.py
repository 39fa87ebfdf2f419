"""The anytime-valid inside-the-box check of an attack (issue 22; DESIGN 9).

:func:`certify.empirical.compare_attack` re-estimates the certified percentile at an attacked input
and flags a violation only where a confidence interval of it lies outside the certificate's box.
With ``sequential=True`` the re-estimate draws come in looks (``first``, ``2 first``, ... up to
``n_total`` draws per scene) and each scene stops at the first look that decides it:

* *inside*: the interval lies inside the box in every coordinate;
* *violation*: the interval lies outside the box in some coordinate;
* neither after ``n_total`` draws: not flagged (as a fixed-n check would do with its interval).

The intervals are time-uniform (:func:`certify.sequential_bounds.sequential_order_statistic_indices`
at rho = 0: exact group-sequential order statistics for the p-quantile, each side at level
``ci_alpha / (4 T)``, the fixed-n check's per-side level), so with probability ``>= 1 - ci_alpha``
every coordinate's interval holds the population percentile at every look at once. Hence a flag
is a real violation except with probability ``ci_alpha`` whatever look raised it, and a scene
whose statistic truly lies outside the box is cleared (wrongly) only if the interval on that side
fails, which costs at most that one-sided level of power (the same argument as the two-stage
screen's). Scenes clearly inside or clearly outside stop after ``first`` draws.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from torch import Tensor

from certify.sequential_bounds import LookSchedule, sequential_order_statistic_indices

__all__ = ["SequentialCheck", "sequential_percentile_check"]

#: Offset between the seed streams of consecutive looks (the first look uses the check's seed).
LOOK_STREAM_OFFSET = 0x5EED_0003


@dataclass
class SequentialCheck:
    """Per scene [B, ...]: the re-estimated percentile ``stat`` [B, T, 2] from all the scene's
    draws, its interval ``low`` / ``high`` [B, T, 2] at the scene's last look, ``flagged`` [B],
    ``n_draws`` [B]; ``final_indices``: the order statistics ``(l, u)`` of the last look
    (``n_total`` draws), for the check's power."""

    stat: np.ndarray
    low: np.ndarray
    high: np.ndarray
    flagged: np.ndarray
    n_draws: np.ndarray
    final_indices: tuple[int, int]
    first_draws: Tensor


def sequential_percentile_check(
    draw: Callable[[np.ndarray, int, int], Tensor],
    lower: np.ndarray,
    upper: np.ndarray,
    covered: np.ndarray,
    *,
    n_total: int,
    first: int,
    ci_alpha: float,
    p: float,
    seed: int,
) -> SequentialCheck:
    """Run the sequential check (module docstring) on B scenes.

    ``draw(rows, m, seed)``: m fresh summaries [len(rows), m, T, 2] at the attacked inputs of the
    scenes ``rows`` from a generator seeded with ``seed``; ``lower`` / ``upper`` [B, T, 2]: the
    boxes checked against; ``covered`` [B]: the scenes that are checked (the others get the first
    look only, for their statistic). Looks ``first * 2^j`` and ``n_total``
    (:meth:`LookSchedule.geometric`); look j's draws are seeded ``seed + j * LOOK_STREAM_OFFSET``.
    """
    schedule = LookSchedule.geometric(n_total, min(first, n_total), 2.0)
    T = lower.shape[1]
    side = ci_alpha / (2 * T) / 2
    k_l, k_u = sequential_order_statistic_indices(schedule, [0.0], side, p)  # [K, 1]
    B = lower.shape[0]
    z: list[np.ndarray | None] = [None] * B
    stat, low, high = np.zeros((B, T, 2)), np.full((B, T, 2), -np.inf), np.full((B, T, 2), np.inf)
    flagged, n_draws = np.zeros(B, dtype=bool), np.zeros(B, dtype=np.int64)
    active, t_prev = np.arange(B), 0
    first_draws: Tensor | None = None
    for j, t in enumerate(schedule.looks):
        new = draw(active, t - t_prev, (seed + j * LOOK_STREAM_OFFSET) % (2**63 - 1))
        first_draws = new.detach().cpu() if first_draws is None else first_draws
        new_np = new.detach().double().cpu().numpy()
        for i, b in enumerate(active):
            prev = z[b]
            z[b] = new_np[i] if prev is None else np.concatenate([prev, new_np[i]], axis=0)
        zs = np.sort(np.stack([z[b] for b in active]), axis=1)  # type: ignore[misc]  # [A, t, T, 2]
        pad = np.concatenate([np.full_like(zs[:, :1], -np.inf), zs, np.full_like(zs[:, :1], np.inf)], axis=1)
        stat[active] = zs[:, max(1, int(np.ceil(p * t))) - 1]  # the fixed-n check's order statistic
        low[active], high[active] = pad[:, int(k_l[j, 0])], pad[:, int(k_u[j, 0])]
        n_draws[active], t_prev = t, t
        lo, hi = lower[active], upper[active]
        inside = ((low[active] >= lo) & (high[active] <= hi)).reshape(active.size, -1).all(axis=1)
        out = ((high[active] < lo) | (low[active] > hi)).reshape(active.size, -1).any(axis=1)
        flagged[active] = out & covered[active]
        go_on = covered[active] & ~inside & ~out
        active = active[go_on]
        if active.size == 0:
            break
    assert first_draws is not None  # at least one look
    return SequentialCheck(stat, low, high, flagged, n_draws, (int(k_l[-1, 0]), int(k_u[-1, 0])), first_draws)
