"""Anytime-valid versions of the three certificates (DESIGN.md 6.1-6.3 and 6.9).

Each function draws look by look (:func:`certify.sequential.run_looks`), recomputes its bounds
after every look from a time-uniform inequality (:mod:`certify.sequential_bounds`) and stops a
scene by the :class:`~certify.sequential.SequentialPlan`'s rule. They return the same
:class:`~certify.certificate.Certificate` as the fixed-n methods, with ``n`` = the plan's
``n_max`` (a setting, the same for every scene), the draws each scene used in
``per_scene["n"]``, what stopped it in ``per_scene["stopped_by"]`` (``"width"``,
``"tolerance"``, ``"out of reach"``, ``"n_max"``, ``"budget"``, or ``"rule"`` for a plan's own
rule; :func:`certify.sequential.decided`) and the scheme in ``params["sequential"]``.

Because the bounds hold at every look of the pre-declared schedule at once, each scene's boxes
are also intersected over its looks (still valid), and the guarantee holds at the stopping time
whatever stopped the scene.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch
from scipy import stats

from certify.alpha_trimming import _eps_array, check_trim, draws_needed, required_base_probability
from certify.bounded_mean import lipschitz_interval, output_range, range_params, warn_clipped
from certify.bounds import check_probability
from certify.certificate import Certificate, CertificateWarning, DrawSpec, check_radii, make_certificate
from certify.percentile import minimum_draws, shifted_levels
from certify.sequential import LookResult, SequentialPlan, Stops, box_size, next_doubling, run_looks
from certify.sequential_allocation import CrossSceneAllocation
from certify.sequential_bounds import (
    LookSchedule,
    Method,
    betting_bounds,
    sequential_order_statistic_indices,
    sequential_upper_counts,
    union_clopper_pearson_lower,
    union_mean_halfwidths,
)
from smoothing import median, trim_count
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = [
    "sequential_alpha_trimming_certificate",
    "sequential_bounded_mean_certificate",
    "sequential_percentile_certificate",
]


def _statement(spec: DrawSpec, alpha: float, T: int, claim: str, scheme: str) -> str:
    return (
        f"With probability >= {1 - alpha:g} over the noisy draws, at the scene's stopping time (its "
        f"per_scene n draws, whatever rule stopped it: the bounds are time-uniform, {scheme}), for every radius "
        f"rho in the grid and every perturbation delta of the target's past with {spec.norm_text('rho')}, "
        f"{claim} lies in [lower, upper], jointly over all T={T} steps, both coordinates and all radii."
    )


def _per_scene(stops: Stops) -> dict[str, np.ndarray]:
    return {"n": stops.n.copy(), "stopped_by": np.asarray(stops.reason, dtype=str)}


def _seq_params(plan: SequentialPlan, scheme: str) -> dict[str, object]:
    return {"sequential": scheme, "plan": plan.describe()}


def _allocation(plan: SequentialPlan, scenes: Scenes, R: int) -> CrossSceneAllocation | None:
    """The plan's cross-scene allocation against the scenes' ground truth (None: per scene)."""
    if plan.allocation == "scene":
        return None
    future = scenes.target_future.detach().double().cpu().numpy()
    return CrossSceneAllocation(plan.allocation, future, R, plan.threshold)  # type: ignore[arg-type]


def _per_scene_only(plan: SequentialPlan, where: str) -> None:
    if plan.allocation != "scene":
        raise ValueError(
            f"{where}: plan.allocation {plan.allocation!r} needs the percentile certificate's inside bounds; "
            "use allocation 'scene' here"
        )


# ---------------------------------------------------------------------------------------------
# percentile


def final_levels(
    schedule: LookSchedule, radii: np.ndarray, p: float, k_l: np.ndarray, k_u: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Quantile levels ``(q-, q+)`` [R] that the last look's order statistics ``k_l[-1] / n_max``,
    ``k_u[-1] / n_max`` estimate: the box a scene's bound tends to at ``n_max`` draws is
    ``[h_{q-}, h_{q+}]`` (wider than the ideal ``[h_{p-}, h_{p+}]`` by the statistical slack left at
    n_max). Where the last look cannot bound a radius, the ideal levels."""
    p_minus, p_plus = shifted_levels(radii, p)
    n = schedule.n_max
    q_minus = np.where(k_l[-1] >= 1, k_l[-1] / n, p_minus)
    q_plus = np.where(k_u[-1] <= n, k_u[-1] / n, p_plus)
    return np.minimum(q_minus, p_minus), np.maximum(q_plus, p_plus)


class _PercentileLooks:
    """Order-statistic boxes at every look (intersected over the looks), per scene."""

    def __init__(
        self,
        schedule: LookSchedule,
        radii: np.ndarray,
        a: float,
        p: float,
        method: Method,
        B: int,
        T: int,
        inner: float | None = None,
    ):
        self.schedule, self.radii, self.p, self.T = schedule, radii, p, T
        self.k_l, self.k_u = sequential_order_statistic_indices(schedule, radii, a, p, method)
        R = radii.shape[0]
        self.lower = np.full((B, R, T, 2), -np.inf)
        self.upper = np.full((B, R, T, 2), np.inf)
        self.inner: tuple[np.ndarray, np.ndarray] | None = None
        if inner is not None:  # allocation only: inside bounds, at level `inner` each, on the box the
            # last look's order statistics estimate (they steer the draws; the boxes do not use them)
            p_minus, p_plus = final_levels(schedule, radii, p, self.k_l, self.k_u)
            t = np.asarray(schedule.looks, dtype=np.int64)[:, None]
            i_lo = sequential_upper_counts(schedule, p_minus, inner, method).T  # [K, R]: >= h_{p-}
            u_hi = sequential_upper_counts(schedule, 1.0 - p_plus, inner, method).T
            i_hi = np.where(u_hi > t, 0, t + 1 - u_hi)  # <= h_{p+}
            self.inner = (np.minimum(i_lo, t + 1), i_hi)
            self.inner_lower = np.full((B, R, T, 2), np.inf)
            self.inner_upper = np.full((B, R, T, 2), -np.inf)
        self.center = np.zeros((B, T, 2))
        looks = np.asarray(schedule.looks)[:, None]
        self.finite = (self.k_l >= 1) & (self.k_u <= looks)  # [K, R]: the look gives a finite box

    def _pick(self, padded: np.ndarray, idx: np.ndarray) -> np.ndarray:  # [A, t + 2, q], [R] -> [A, R, T, 2]
        A = padded.shape[0]
        return padded[:, idx].reshape(A, idx.shape[0], self.T, 2)

    def update(self, j: int, index: np.ndarray, z: list[np.ndarray]) -> LookResult:
        Z = np.stack(z)  # [A, t, T, 2]
        A, t = Z.shape[:2]
        zs = np.sort(Z.reshape(A, t, -1), axis=1)
        inf = np.full((A, 1, zs.shape[2]), np.inf)
        padded = np.concatenate([-inf, zs, inf], axis=1)  # order statistic 0 = -inf, t + 1 = +inf
        lo = self._pick(padded, self.k_l[j])
        hi = self._pick(padded, self.k_u[j])
        self.lower[index] = np.maximum(self.lower[index], lo)
        self.upper[index] = np.minimum(self.upper[index], hi)
        self.center[index] = padded[:, max(1, math.ceil(self.p * t))].reshape(A, self.T, 2)
        inner_lo = inner_hi = None
        if self.inner is not None:
            self.inner_lower[index] = np.minimum(
                self.inner_lower[index], self._pick(padded, self.inner[0][j])
            )
            self.inner_upper[index] = np.maximum(
                self.inner_upper[index], self._pick(padded, self.inner[1][j])
            )
            inner_lo, inner_hi = self.inner_lower[index], self.inner_upper[index]
        size = box_size(self.lower[index], self.upper[index])
        size_next = self._predicted(padded, index, t, next_doubling(self.schedule, j))
        size_final = self._predicted(padded, index, t, self.schedule.K - 1)
        reachable = (
            np.broadcast_to(self.finite[j + 1 :].any(axis=0), size.shape)
            if j + 1 < self.schedule.K
            else (np.zeros(size.shape, dtype=bool))
        )
        return LookResult(
            size,
            size_next,
            size_final,
            np.asarray(reachable),
            self.lower[index],
            self.upper[index],
            inner_lower=inner_lo,
            inner_upper=inner_hi,
        )

    def _predicted(self, padded: np.ndarray, index: np.ndarray, t: int, j2: int) -> np.ndarray:
        """Box sizes [A, R] at look j2 if the first t draws were the distribution: the order
        statistics of look j2 at the same levels ``k / t_j2`` of the current sample."""
        t2 = self.schedule.looks[j2]

        def scale(k: np.ndarray) -> np.ndarray:
            return np.where(k > t2, t + 1, np.clip(np.round(k * t / t2), 1, t)).astype(np.int64)

        lo2 = np.where(self.k_l[j2] < 1, 0, scale(self.k_l[j2]))
        return box_size(
            np.maximum(self.lower[index], self._pick(padded, lo2)),
            np.minimum(self.upper[index], self._pick(padded, scale(self.k_u[j2]))),
        )


def sequential_percentile_certificate(
    predictor: Predictor,
    scenes: Scenes,
    noise: object,
    radii: Sequence[float] | np.ndarray,
    alpha: float,
    plan: SequentialPlan | None = None,
    p: float = 0.5,
    summary: Literal["mean", "sample"] = "mean",
    seed: int = 0,
    chunk_size: int | None = None,
    k: int | None = None,
    denoiser: object = None,
) -> Certificate:
    """Anytime-valid percentile-smoothing boxes (the sequential version of
    :func:`certify.percentile.percentile_certificate`, same draws ``z_i = S(f(D(x + eps_i)))``).

    Looks and stopping rule: ``plan`` (default :class:`SequentialPlan`). At look j (``t_j``
    draws) each coordinate's box at radius rho is ``[z_(k_lower), z_(k_upper)]`` of its first t_j
    draws with the order statistics of
    :func:`certify.sequential_bounds.sequential_order_statistic_indices` at the per-bound level
    ``a = alpha / (2 q R)`` (q = 2T coordinates, R radii, both sides), intersected with the boxes
    of the earlier looks.

    Guarantee, per scene: with probability >= 1 - alpha over the draws, at the scene's stopping
    time - whatever rule stopped it, also one that looked at the draws - for every radius rho in
    ``radii`` and every perturbation delta of the target's past with ``||delta||_w <= rho``, the
    smoothed p-th percentile of every coordinate of ``S(f(D(x + delta + eps)))`` lies in
    ``[lower, upper]`` (all steps, coordinates, sides and radii jointly). It holds because every
    bound holds at all looks at once: ``P(exists j: z^(t_j)_(k_upper) < h_{p+}) <= a`` and
    likewise below, and a union bound over the 2 q R bounds.

    ``plan.allocation = "median"`` / ``"threshold"`` stops scenes by a rule that also looks at the
    other scenes' boxes (:mod:`certify.sequential_allocation`; the ground truth is
    ``scenes.target_future``): each scene's stopping look is then a stopping time of the filtration
    of every scene's draws, and the guarantee above holds at it unchanged (the bounds hold at every
    look of the pre-declared schedule at once). Its inside bounds (at level ``alpha`` each) only
    steer the draws.

    A radius no look up to ``n_max`` can bound abstains (infinite box, reason, ``n_needed``: at
    least the fixed-n minimum :func:`certify.percentile.minimum_draws` at level a, a lower bound
    for any scheme; a radius a later look would bound gives that look's n). ``center``: the
    sample p-quantile of the scene's draws. Returns boxes [B, R, T, 2].
    """
    where = "sequential_percentile_certificate"
    plan = SequentialPlan() if plan is None else plan
    spec = DrawSpec.for_certificate(noise, plan.n_first, summary, k, chunk_size, denoiser, where)
    alpha = check_probability(alpha, "alpha", where=f"{where}: ")
    p = check_probability(p, "p", where=f"{where}: ")
    radii_arr = check_radii(radii, where)
    T = predictor.horizon_for(scenes)
    spec.check_memory(scenes.B, T, "percentile", draws=plan.n_max)
    B, R, q = scenes.B, radii_arr.shape[0], 2 * T
    a = alpha / (2 * q * R)
    schedule = plan.schedule()
    cross = _allocation(plan, scenes, R)
    looks = _PercentileLooks(schedule, radii_arr, a, p, plan.method, B, T, None if cross is None else alpha)
    generator = torch.Generator().manual_seed(int(seed))
    _, stops = run_looks(predictor, scenes, spec, plan, looks, generator, cross)

    abstain = ~(np.isfinite(looks.lower).all(axis=(2, 3)) & np.isfinite(looks.upper).all(axis=(2, 3)))
    n_needed = np.full((B, R), np.nan)
    reasons = [[""] * R for _ in range(B)]
    for b, r in zip(*np.nonzero(abstain)):
        later = [i for i in range(stops.look[b] + 1, schedule.K) if looks.finite[i, r]]
        p_minus, p_plus = (float(v) for v in shifted_levels(radii_arr[r], p))
        head = (
            f"n={stops.n[b]} draws ({stops.reason[b]}) cannot bound the percentiles p-={p_minus:.4g} / "
            f"p+={p_plus:.4g} at radius rho={radii_arr[r]:g} (per-bound level a={a:.3g}, alpha={alpha:g}, "
            f"sequential {plan.method} bounds)"
        )
        if later:
            n_needed[b, r] = schedule.looks[later[0]]
            reasons[b][r] = f"{head}; the look at n={schedule.looks[later[0]]} would"
        else:
            need = minimum_draws(float(radii_arr[r]), a, p, "binomial")
            n_needed[b, r] = need
            reasons[b][r] = (
                f"{head}; no look up to n_max={plan.n_max} can: even a fixed n needs n >= {need:g} at this level "
                "(raise n_max beyond it)"
            )
    if abstain.any():
        warnings.warn(
            f"{where}: {int(abstain.sum())} of {B * R} scene/radius pairs abstain (see Certificate.reasons)",
            CertificateWarning,
            stacklevel=2,
        )
    scheme = (
        f"{'exact group-sequential' if plan.method == 'exact' else 'union-bound'} binomial order statistics "
        f"at looks {list(schedule.looks)}, alpha spent {plan.spending}"
    )
    statement = _statement(
        spec, alpha, T, f"the {p:g}-th percentile of every coordinate of {spec.summary_text()}", scheme
    )
    return make_certificate(
        "percentile",
        spec.with_n(plan.n_max),
        scenes,
        alpha=alpha,
        seed=seed,
        radii=radii_arr,
        lower=looks.lower,
        upper=looks.upper,
        center=looks.center,
        statement=statement,
        abstain=abstain,
        reasons=reasons,
        n_needed=n_needed,
        params={"p": p, "band": "sequential-binomial", "a": a, **_seq_params(plan, scheme)},
        per_scene=_per_scene(stops),
    )


# ---------------------------------------------------------------------------------------------
# bounded mean

MeanConfidence = Literal["betting", "hoeffding", "bernstein"]


class _BoundedMeanLooks:
    """Confidence intervals on the clipped means at every look (intersected), per scene."""

    def __init__(
        self,
        schedule: LookSchedule,
        radii: np.ndarray,
        alpha: float,
        a_box: np.ndarray,
        b_box: np.ndarray,
        confidence: MeanConfidence,
    ):
        self.schedule, self.radii, self.confidence = schedule, radii, confidence
        self.a_box, self.b_box = a_box, b_box
        B, T, _ = a_box.shape
        self.level = alpha / (2 * T)  # per coordinate, two-sided
        self.g_low, self.g_high = a_box.copy(), b_box.copy()
        self.mean = np.zeros_like(a_box)
        self.clip_fraction = np.zeros(B)
        self.clip_max = np.zeros(B)

    def update(self, j: int, index: np.ndarray, z: list[np.ndarray]) -> LookResult:
        Z = np.stack(z)  # [A, t, T, 2]
        A, t, T, _ = Z.shape
        a, b = self.a_box[index][:, None], self.b_box[index][:, None]
        zc = np.clip(Z, a, b)
        clipped = (a > Z) | (b < Z)
        self.clip_fraction[index] = clipped.mean(axis=(1, 2, 3))
        self.clip_max[index] = clipped.mean(axis=1).reshape(A, -1).max(axis=1)
        mean = zc.mean(axis=1)  # [A, T, 2]
        self.mean[index] = mean
        width = (b - a)[:, 0]
        t_next, t_final = self.schedule.looks[next_doubling(self.schedule, j)], self.schedule.n_max
        if self.confidence == "betting":
            x = ((zc - a) / (b - a)).transpose(0, 2, 3, 1).reshape(A * T * 2, t)
            lo, hi = betting_bounds(x, self.level)
            low, high = a[:, 0] + width * lo.reshape(A, T, 2), a[:, 0] + width * hi.reshape(A, T, 2)

            def shrink(t2: int) -> float:  # the betting interval narrows about like sqrt(log t / t)
                return math.sqrt(t * math.log1p(t2) / (t2 * math.log1p(t)))
        else:
            var = None if self.confidence == "hoeffding" else zc.var(axis=1, ddof=1)
            h = union_mean_halfwidths(t, j, self.schedule, width, self.level, var)
            low, high = mean - h, mean + h

            def shrink(t2: int) -> float:
                return math.sqrt(t / t2)

        self.g_low[index] = np.maximum(self.g_low[index], low)
        self.g_high[index] = np.minimum(self.g_high[index], high)
        g_lo, g_hi = self.g_low[index], self.g_high[index]
        lower, upper = lipschitz_interval(g_lo, g_hi, a[:, 0], b[:, 0], self.radii)
        size = box_size(lower, upper)
        mid = np.clip(mean, g_lo, g_hi)

        def predicted(t2: int) -> np.ndarray:
            f = shrink(t2)
            lo2, hi2 = np.maximum(g_lo, mid - (mid - g_lo) * f), np.minimum(g_hi, mid + (g_hi - mid) * f)
            return box_size(*lipschitz_interval(lo2, hi2, a[:, 0], b[:, 0], self.radii))

        no = np.zeros(size.shape, dtype=bool)
        return LookResult(size, predicted(t_next), predicted(t_final), no, lower, upper)


def sequential_bounded_mean_certificate(
    predictor: Predictor,
    scenes: Scenes,
    noise: object,
    radii: Sequence[float] | np.ndarray,
    alpha: float,
    plan: SequentialPlan | None = None,
    box: tuple | None = None,
    v_max: float | None = None,
    margin: float = 0.0,
    confidence: MeanConfidence = "betting",
    summary: Literal["mean", "sample"] = "mean",
    seed: int = 0,
    chunk_size: int | None = None,
    k: int | None = None,
    denoiser: object = None,
) -> Certificate:
    """Anytime-valid bounded-mean boxes (the sequential version of
    :func:`certify.bounded_mean.bounded_mean_certificate`: same draws, clipping range and
    Lipschitz step).

    After each look the clipped mean ``g_j`` of every coordinate gets a time-uniform interval at
    level ``alpha / q`` (q = 2T): ``confidence="betting"`` (default) the betting confidence
    sequence of :func:`certify.sequential_bounds.betting_bounds` on the values rescaled to
    ``[0, 1]`` by the range; ``"hoeffding"`` / ``"bernstein"`` the fixed-n half-widths at the
    look's share of the level (union bound over the looks). Intervals are intersected over the
    looks, then mapped to boxes at every radius.

    Guarantee, per scene: with probability >= 1 - alpha over the draws, at the scene's stopping
    time whatever stopped it, for every radius rho in ``radii`` and every perturbation delta of
    the target's past with ``||delta||_w <= rho``, the clipped smoothed mean
    ``E_eps clip(S(f(D(x + delta + eps))), a, b)`` lies in ``[lower, upper]`` at every step and
    coordinate. Never abstains; ``per_scene`` also holds the clip statistics of the fixed-n method.
    """
    where = "sequential_bounded_mean_certificate"
    plan = SequentialPlan() if plan is None else plan
    _per_scene_only(plan, where)
    if confidence not in ("betting", "hoeffding", "bernstein"):
        raise ValueError(
            f"{where}: confidence must be 'betting', 'hoeffding' or 'bernstein', got {confidence!r}"
        )
    spec = DrawSpec.for_certificate(
        noise,
        plan.n_first,
        summary,
        k,
        chunk_size,
        denoiser,
        where,
        n_minimum=2 if confidence == "bernstein" else 1,
    )
    alpha = check_probability(alpha, "alpha", where=f"{where}: ")
    radii_arr = check_radii(radii, where)
    T = predictor.horizon_for(scenes)
    a_box, b_box, v_scene = output_range(scenes, T, box, v_max, margin)
    spec.check_memory(scenes.B, T, "bounded-mean", draws=plan.n_max)
    schedule = plan.schedule()
    looks = _BoundedMeanLooks(schedule, radii_arr, alpha, a_box, b_box, confidence)
    _, stops = run_looks(predictor, scenes, spec, plan, looks, torch.Generator().manual_seed(int(seed)))
    lower, upper = lipschitz_interval(looks.g_low, looks.g_high, a_box, b_box, radii_arr)
    heavy = warn_clipped(where, looks.clip_max, "sequential")
    scheme = (
        "betting confidence sequence (predictable plug-in bets, Ville's inequality)"
        if confidence == "betting"
        else f"{confidence} bounds at each look's share of alpha (union over looks {list(schedule.looks)}, "
        f"spent {plan.spending})"
    )
    claim = f"the clipped smoothed mean E_eps clip({spec.summary_text()}, a, b)"
    return make_certificate(
        "bounded-mean",
        spec.with_n(plan.n_max),
        scenes,
        alpha=alpha,
        seed=seed,
        radii=radii_arr,
        lower=lower,
        upper=upper,
        center=looks.mean,
        statement=_statement(spec, alpha, T, claim, scheme),
        params={"confidence": confidence, **range_params(box, v_max, margin), **_seq_params(plan, scheme)},
        per_scene={
            **_per_scene(stops),
            "box_lower": a_box,
            "box_upper": b_box,
            "v_max": v_scene,
            "g_low": looks.g_low,
            "g_high": looks.g_high,
            "clip_fraction": looks.clip_fraction,
            "clip_fraction_max": looks.clip_max,
            "clipped": heavy,
        },
    )


# ---------------------------------------------------------------------------------------------
# alpha-trimming

ProportionConfidence = Literal["clopper-pearson", "betting"]


class _TrimmingLooks:
    """Time-uniform lower bounds on the in-box probability p_A at every look (running maximum)."""

    def __init__(
        self,
        schedule: LookSchedule,
        radii: np.ndarray,
        beta: float,
        centre: np.ndarray,
        eps: np.ndarray,
        q_star: float,
        confidence: ProportionConfidence,
    ):
        self.schedule, self.radii, self.beta, self.confidence = schedule, radii, beta, confidence
        self.centre, self.eps, self.q_star = centre, eps, q_star
        B = centre.shape[0]
        self.p_A = np.zeros(B)
        self.k_A = np.zeros(B, dtype=np.int64)
        self.size_A = box_size(centre - eps, centre + eps)  # [B]
        self.target = stats.norm.cdf(radii + stats.norm.ppf(q_star))  # p_A needed per radius [R]
        self.target = np.maximum(self.target, np.nextafter(q_star, 1.0))

    def bound(self, k: np.ndarray, t: int, j: int, inside: np.ndarray | None = None) -> np.ndarray:
        if self.confidence == "clopper-pearson":
            return union_clopper_pearson_lower(k, t, j, self.schedule, self.beta)
        assert inside is not None
        return betting_bounds(inside.astype(np.float64), 2.0 * self.beta)[0]  # one side at level beta

    def update(self, j: int, index: np.ndarray, z: list[np.ndarray]) -> LookResult:
        Z = np.stack(z)  # [A, t, T, 2]
        t = Z.shape[1]
        inside = (np.abs(Z - self.centre[index][:, None]) <= self.eps[None, None]).all(axis=(2, 3))  # [A, t]
        k = inside.sum(axis=1)
        self.k_A[index] = k
        self.p_A[index] = np.maximum(self.p_A[index], self.bound(k, t, j, inside))
        certified = self.p_A[index][:, None] >= self.target[None, :]  # [A, R]
        size = np.where(certified, self.size_A[index][:, None], np.inf)
        # an abstaining radius is reachable if, at the observed in-box fraction, the last look's
        # Clopper-Pearson bound would reach its target by n_max
        beta_last = float(self.schedule.increments(self.beta)[-1])
        frac = np.broadcast_to((k / t)[:, None], size.shape)
        need = draws_needed(frac, np.broadcast_to(self.target, size.shape), beta_last)
        reachable = ~certified & (need <= self.schedule.n_max)
        c, e = self.centre[index][:, None], self.eps[None, None]
        lower = np.where(certified[..., None, None], c - e, -np.inf)
        upper = np.where(certified[..., None, None], c + e, np.inf)
        return LookResult(size, size.copy(), size.copy(), reachable, lower, upper, self.p_A[index].copy())

    def radius(self) -> tuple[np.ndarray, np.ndarray]:
        with np.errstate(divide="ignore"):
            return stats.norm.ppf(self.p_A) - stats.norm.ppf(self.q_star), self.p_A


def sequential_alpha_trimming_certificate(
    predictor: Predictor,
    scenes: Scenes,
    noise: object,
    n0: int,
    beta: float,
    eps_y: float | Sequence[float] | np.ndarray,
    trim: float,
    n_deploy: int,
    P: float,
    plan: SequentialPlan | None = None,
    seed: int = 0,
    radii: Sequence[float] | np.ndarray | None = None,
    confidence: ProportionConfidence = "clopper-pearson",
    summary: Literal["mean", "sample"] = "sample",
    k: int | None = None,
    chunk_size: int | None = None,
    denoiser: object = None,
) -> Certificate:
    """Anytime-valid alpha-trimming certificate (the sequential version of
    :func:`certify.alpha_trimming.alpha_trimming_certificate`): ``n0`` selection draws fix the
    box ``A``, then estimation draws arrive look by look and the in-box probability ``p_A`` gets a
    time-uniform lower bound at level beta - ``confidence="clopper-pearson"`` (default): the
    one-sided Clopper-Pearson bound at each look's share of beta (union over the looks);
    ``"betting"``: the betting confidence sequence on the in-box indicators - kept as a running
    maximum. The certified radius is ``rho = Phi^-1(p_A) - Phi^-1(q*)`` (``per_scene["radius"]``).

    A scene stops when every query radius in ``radii`` (default ``[0]``) is certified, when no
    look up to ``n_max`` is expected to certify the rest at the observed in-box fraction, or at
    ``n_max`` / the budget.

    Guarantee, per scene: with probability >= 1 - beta over the n0 selection draws and the
    estimation draws, at the scene's stopping time whatever stopped it, for every perturbation
    delta of the target's past with ``||delta||_w <= rho``, the deployment smoother (the
    trimmed mean of n_deploy fresh summaries, trimming ``floor(trim n_deploy)`` per tail) lies in
    A with probability >= P.
    """
    where = "sequential_alpha_trimming_certificate"
    plan = SequentialPlan() if plan is None else plan
    _per_scene_only(plan, where)
    if confidence not in ("clopper-pearson", "betting"):
        raise ValueError(f"{where}: confidence must be 'clopper-pearson' or 'betting', got {confidence!r}")
    selection = DrawSpec.for_certificate(noise, n0, summary, k, chunk_size, denoiser, where, n_name="n0")
    beta = check_probability(beta, "beta", where=f"{where}: ")
    P = check_probability(P, "P", where=f"{where}: ")
    trim = check_trim(trim, where)
    radii_arr = check_radii([0.0] if radii is None else radii, where)
    T = predictor.horizon_for(scenes)
    eps = _eps_array(eps_y, T)
    q_star = required_base_probability(n_deploy, trim, P)
    selection.check_memory(scenes.B, T, "alpha-trimming", draws=selection.n + plan.n_max)
    generator = torch.Generator().manual_seed(int(seed))
    z0 = selection.draw(predictor, scenes, generator)
    centre = median(z0.double(), dim=1).cpu().numpy()  # [B, T, 2]
    schedule = plan.schedule()
    looks = _TrimmingLooks(schedule, radii_arr, beta, centre, eps, q_star, confidence)
    _, stops = run_looks(predictor, scenes, selection, plan, looks, generator)
    rho, p_A = looks.radius()
    with np.errstate(divide="ignore"):
        rho_f = stats.norm.ppf(p_A) - stats.norm.ppf(P)
    certified = (rho > 0)[:, None] & (radii_arr[None, :] <= rho[:, None])
    B, R = certified.shape
    lower = np.where(certified[..., None, None], (centre - eps)[:, None], -np.inf)
    upper = np.where(certified[..., None, None], (centre + eps)[:, None], np.inf)
    abstain = ~certified
    reasons = [[""] * R for _ in range(B)]
    n_needed = np.full((B, R), np.nan)
    for b, r in zip(*np.nonzero(abstain)):
        reasons[b][r] = (
            f"radius {radii_arr[r]:g} not certified after n={stops.n[b]} estimation draws ({stops.reason[b]}): "
            f"p_A >= {p_A[b]:.4g} from k_A={looks.k_A[b]} in the box, q*={q_star:.4g}, certified radius {rho[b]:.4g}"
        )
    if abstain.any():
        warnings.warn(
            f"{where}: {int(abstain.sum())} of {B * R} scene/radius pairs abstain (see Certificate.reasons)",
            CertificateWarning,
            stacklevel=2,
        )
    k_trim = trim_count(trim, n_deploy)
    scheme = (
        f"one-sided Clopper-Pearson at each look's share of beta (union over looks {list(schedule.looks)}, "
        f"spent {plan.spending})"
        if confidence == "clopper-pearson"
        else "betting confidence sequence on the in-box indicators"
    )
    statement = (
        f"With probability >= {1 - beta:g} over the n0={selection.n} selection draws and the estimation draws, at the "
        f"scene's stopping time (per_scene n, whatever rule stopped it: {scheme}), for every perturbation delta of "
        f"the target's past with {selection.norm_text('rho')} (rho the scene's certified radius), the deployment "
        f"smoother g(x + delta) - the coordinate-wise trimmed mean of n_deploy={n_deploy} fresh summaries "
        f"{selection.summary_text()}, trimming k={k_trim} from each tail - lies in the box A = [lower, upper] with "
        f"probability >= {P:g} over its own draws."
    )
    return make_certificate(
        "alpha-trimming",
        selection.with_n(plan.n_max),
        scenes,
        alpha=beta,
        seed=seed,
        radii=radii_arr,
        lower=lower,
        upper=upper,
        center=centre,
        statement=statement,
        abstain=abstain,
        reasons=reasons,
        n_needed=n_needed,
        params={
            "n0": selection.n,
            "beta": beta,
            "eps_y": eps.tolist(),
            "trim": trim,
            "k_trim": k_trim,
            "n_deploy": n_deploy,
            "P": P,
            "q_star": q_star,
            "confidence": confidence,
            **_seq_params(plan, scheme),
        },
        per_scene={**_per_scene(stops), "radius": rho, "radius_base": rho_f, "p_A": p_A, "k_A": looks.k_A},
    )
