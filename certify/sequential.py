"""Sequential (anytime-valid) certification: draws in batches, early stopping (DESIGN.md 6.9).

A :class:`SequentialPlan` fixes, before any draw, the looks (draws per scene after which the
bounds are recomputed, :class:`certify.sequential_bounds.LookSchedule`), how the failure
probability is spent over them, and the stopping rule. :func:`run_looks` draws every scene still
running up to the next look in one batched call per look, hands the new draws to a method (the
percentile, bounded-mean or alpha-trimming bounds of :mod:`certify.sequential_certificates`), and
stops a scene as soon as every requested radius is *decided*:

* its box is finite and the next doubling of n is predicted to shrink it by less than
  ``tolerance`` times the scene's largest finite box (:func:`decided`), or
* with a target ``width`` (metres, the box size of DESIGN 6.6: mean over the steps of the half
  diagonal): its box is at most ``width``, or predicted to stay above it even at ``n_max`` (then
  the larger radii too: the draws go to the scenes whose large radii can still be reached), or
* it abstains and no look up to ``n_max`` is expected to lift the abstention,

or when ``n_max`` draws are reached. With a ``budget`` (total draws of one call), when the next
look cannot be paid for every running scene, the scenes predicted to end with the smallest boxes
at ``n_max`` go on (as many as the budget pays for) and the others stop: the draws go where a
large radius can still be reached. The bounds hold at every look at once, so the guarantee holds at the stopping
time whatever stopped it (also a rule that looked at the draws, or at the ground truth).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from certify.bounds import check_count
from certify.certificate import DrawSpec
from certify.sequential_allocation import ALLOCATIONS, CrossSceneAllocation
from certify.sequential_bounds import LookSchedule, Method, Spending
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = ["SequentialPlan", "LookResult", "box_size", "next_doubling", "run_looks"]


@dataclass(frozen=True)
class SequentialPlan:
    """The sequential scheme and its stopping rule, fixed before sampling.

    Looks ``n_first * growth^j`` (rounded up) and ``n_max``; ``spending`` shares the failure
    probability over the looks (:meth:`LookSchedule.geometric`); ``method`` the percentile
    boundary (``"exact"`` group-sequential, ``"union"`` bound over looks; the bounded mean uses
    the betting confidence sequence and alpha-trimming the union of Clopper-Pearson bounds,
    :mod:`certify.sequential_bounds`). Stopping rule: ``width`` (metres; None: not used),
    ``tolerance`` (relative shrinkage per doubling below which a box is final), ``budget``
    (total draws over the scenes of one call, spent on the most promising scenes when it cannot
    pay for all, :func:`run_looks`; None: no budget), ``n_max``. ``rule``: replaces
    the stopping rule by ``rule(j, index, result) -> stop [A] bool`` (any function of what has
    been drawn, or of anything else: the bounds stay valid; the tests use an adversary).
    ``allocation``: ``"scene"`` (each scene on its own rule), ``"median"`` or ``"threshold"`` (with
    ``threshold``, metres, one or one per radius): a scene also stops once its further draws cannot change the median
    certified ADE bound over the call's scenes, or which side of ``threshold`` that median lies
    on (:mod:`certify.sequential_allocation`; percentile certificates).
    """

    n_max: int = 10_000
    n_first: int = 100
    growth: float = 2.0
    spending: Spending = "uniform"
    method: Method = "exact"
    width: float | None = None
    tolerance: float = 0.05
    budget: int | None = None
    rule: Callable[[int, np.ndarray, LookResult], np.ndarray] | None = field(default=None, compare=False)
    allocation: str = "scene"
    threshold: float | tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        where = "SequentialPlan: "
        object.__setattr__(self, "n_max", check_count(self.n_max, "n_max", where=where))
        object.__setattr__(self, "n_first", check_count(self.n_first, "n_first", where=where))
        if self.width is not None and not (math.isfinite(self.width) and self.width > 0):
            raise ValueError(f"{where}width: expected a box size > 0 in metres or None, got {self.width!r}")
        if not 0 <= self.tolerance < 1:
            raise ValueError(
                f"{where}tolerance: expected a relative shrinkage in [0, 1), got {self.tolerance!r}"
            )
        if self.budget is not None:
            object.__setattr__(self, "budget", check_count(self.budget, "budget", where=where))
        if self.method not in ("exact", "union"):
            raise ValueError(f"{where}method: expected 'exact' or 'union', got {self.method!r}")
        if self.allocation not in ALLOCATIONS:
            raise ValueError(
                f"{where}allocation: expected one of {list(ALLOCATIONS)}, got {self.allocation!r}"
            )
        if (self.allocation == "threshold") != (self.threshold is not None):
            raise ValueError(
                f"{where}threshold: expected a bound in metres with allocation 'threshold' and none otherwise, "
                f"got allocation {self.allocation!r}, threshold {self.threshold!r}"
            )
        if self.threshold is not None:
            thr = np.atleast_1d(np.asarray(self.threshold, dtype=np.float64))
            if thr.ndim != 1 or not (np.isfinite(thr).all() and (thr >= 0).all()):
                raise ValueError(
                    f"{where}threshold: expected finite bounds >= 0 in metres (one, or one per radius), "
                    f"got {self.threshold!r}"
                )
            value = float(thr[0]) if np.ndim(self.threshold) == 0 else tuple(float(v) for v in thr)
            object.__setattr__(self, "threshold", value)
        self.schedule()  # validates growth and spending

    def schedule(self) -> LookSchedule:
        return LookSchedule.geometric(self.n_max, self.n_first, self.growth, self.spending)

    def describe(self) -> dict[str, Any]:
        """JSON-ready settings (the same for every scene of a run)."""
        return {
            "n_max": self.n_max,
            "n_first": self.n_first,
            "growth": self.growth,
            "spending": self.spending,
            "method": self.method,
            "width": self.width,
            "tolerance": self.tolerance,
            "budget": self.budget,
            "looks": list(self.schedule().looks),
            "rule": None if self.rule is None else getattr(self.rule, "__name__", "custom"),
        } | (
            {} if self.allocation == "scene" else {"allocation": self.allocation, "threshold": self.threshold}
        )


def box_size(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Box size [...]: mean over the T steps of the half diagonal ``||(hi_t - lo_t) / 2||_2`` of
    boxes [..., T, 2] (inf where a box is infinite)."""
    with np.errstate(invalid="ignore"):
        half = (np.asarray(upper, dtype=np.float64) - np.asarray(lower, dtype=np.float64)) / 2.0
        size = np.sqrt((half**2).sum(axis=-1)).mean(axis=-1)
    return np.where(np.isnan(size), np.inf, size)


def next_doubling(schedule: LookSchedule, j: int) -> int:
    """The first look index with at least twice the draws of look ``j`` (the last look if none)."""
    t = schedule.looks[j]
    for i in range(j + 1, schedule.K):
        if schedule.looks[i] >= 2 * t:
            return i
    return schedule.K - 1


@dataclass
class LookResult:
    """What a method reports for the scenes still running after a look, each array [A, R]:
    ``size`` of the box at every requested radius (inf: abstaining), ``size_next`` and
    ``size_final`` predicted at the next doubling and at ``n_max`` (the draws seen so far taken
    as the distribution), and ``reachable``: an abstaining radius expected to get a finite box by
    ``n_max``; ``lower`` / ``upper`` [A, R, T, 2]: the boxes so far; ``stat``: a method's own
    running statistic, if any (alpha-trimming: the lower bound on p_A [A]); ``inner_lower`` /
    ``inner_upper`` [A, R, T, 2]: time-uniform bounds from the inside on the ideal box's edges (an
    upper bound on its lower edge, a lower bound on its upper edge), for a cross-scene allocation."""

    size: np.ndarray
    size_next: np.ndarray
    size_final: np.ndarray
    reachable: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    stat: np.ndarray | None = None
    inner_lower: np.ndarray | None = None
    inner_upper: np.ndarray | None = None


class SequentialMethod(Protocol):
    radii: np.ndarray

    def update(self, j: int, index: np.ndarray, z: list[np.ndarray]) -> LookResult: ...


@dataclass
class Stops:
    """Per scene [B]: draws used ``n``, the look index it stopped at, and what stopped it."""

    n: np.ndarray
    look: np.ndarray
    reason: list[str] = field(default_factory=list)


def decided(result: LookResult, plan: SequentialPlan, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(decided [A, R], why [A])`` under the plan's stopping rule; ``why`` is what would stop
    each scene: ``"width"`` (every box met the width), ``"out of reach"`` (some radius cannot be
    reached by ``n_max``) or ``"tolerance"``.

    A finite box is decided when the next doubling of n is predicted to shrink it by less than
    ``tolerance`` times the scene's largest finite box over the requested radii (a scale without
    units: a radius-0 box, which keeps shrinking towards a point, is judged against the boxes the
    grid is about); with a ``width``, also when its size is at most ``width`` (met) or when even
    ``n_max`` draws are predicted to leave it above ``width`` (out of reach; then every larger
    radius of the grid is out of reach too, the boxes grow with the radius). An infinite box is
    decided (out of reach) when no look up to ``n_max`` is expected to make it finite.
    """
    finite = np.isfinite(result.size)
    scale = np.where(finite, result.size, 0.0).max(axis=1, keepdims=True)  # [A, 1]
    with np.errstate(invalid="ignore"):
        flat = finite & (result.size - result.size_next <= plan.tolerance * scale)
    out = ~finite & ~result.reachable
    met = np.zeros_like(finite)
    if plan.width is not None:
        met = finite & (result.size <= plan.width)
        hopeless = finite & ~met & (result.size_final > plan.width)  # [A, R]
        order = np.argsort(radii, kind="stable")
        beyond = np.maximum.accumulate(hopeless[:, order], axis=1)  # a smaller radius is out of reach
        out = out.copy()
        out[:, order] |= beyond
    why = np.where(met.all(axis=1), "width", np.where(out.any(axis=1), "out of reach", "tolerance"))
    return np.asarray(flat | out | met, dtype=bool), why


def run_looks(
    predictor: Predictor,
    scenes: Scenes,
    spec: DrawSpec,
    plan: SequentialPlan,
    method: SequentialMethod,
    generator: torch.Generator,
    allocation: CrossSceneAllocation | None = None,
) -> tuple[list[np.ndarray], Stops]:
    """Draw look by look until every scene has stopped; returns the draws per scene (each
    ``[n_b, T, 2]`` float64, in the order drawn) and the :class:`Stops`.

    At look j every running scene gets ``looks[j] - looks[j - 1]`` new draws (one batched
    ``spec.draw`` call for all of them: the base model's calls stay at their chunked size),
    then ``method.update(j, index, z)`` sees the draws of the running scenes ``index``. With an
    ``allocation`` (:class:`certify.sequential_allocation.CrossSceneAllocation`), a radius is also
    decided where the scene's further draws cannot change the cross-scene decision (its stopping
    reason is then the allocation's name).
    """
    schedule = plan.schedule()
    B = scenes.B
    z: list[np.ndarray] = [np.empty((0, 0, 2))] * B
    stops = Stops(n=np.zeros(B, dtype=np.int64), look=np.full(B, -1, dtype=np.int64), reason=[""] * B)
    active = np.arange(B)
    priority = np.zeros(B)  # smaller first when the budget cannot continue every scene
    used, t_prev = 0, 0
    for j, t in enumerate(schedule.looks):
        m = t - t_prev
        if plan.budget is not None and used + m * active.size > plan.budget and j > 0:
            keep = (plan.budget - used) // m
            order = active[np.argsort(priority[active], kind="stable")]
            for b in order[keep:]:
                stops.reason[b] = "budget"
            active = np.sort(order[:keep])
            if active.size == 0:
                break
        sub = scenes if active.size == B else scenes[torch.as_tensor(active, device=scenes.device)]
        new = spec.with_n(m).draw(predictor, sub, generator)
        new_np = new.detach().double().cpu().numpy()
        for i, b in enumerate(active):
            z[b] = new_np[i] if t_prev == 0 else np.concatenate([z[b], new_np[i]], axis=0)
        used += m * active.size
        stops.n[active], stops.look[active] = t, j
        t_prev = t
        result = method.update(j, active, [z[b] for b in active])
        priority[active] = np.where(np.isfinite(result.size_final), result.size_final, np.inf).max(axis=1)
        done, why = decided(result, plan, method.radii)
        if allocation is not None:
            if result.inner_lower is None or result.inner_upper is None:
                raise ValueError(
                    f"run_looks: allocation {allocation.allocation!r} needs the method's inside bounds"
                )
            away = allocation.update(
                active, result.lower, result.upper, result.inner_lower, result.inner_upper
            )
            why = np.where(done.all(axis=1), why, allocation.allocation)
            done = done | away
        if plan.rule is None:
            stop = np.asarray(done.all(axis=1), dtype=bool)
        else:
            stop = np.asarray(plan.rule(j, active, result), dtype=bool)
            why = np.full(active.size, "rule")
        last = j == schedule.K - 1
        for r, b in enumerate(active):
            if stop[r] or last:
                stops.reason[b] = str(why[r]) if stop[r] else "n_max"
        if last:
            break
        active = active[~stop]
        if active.size == 0:
            break
    return z, stops
