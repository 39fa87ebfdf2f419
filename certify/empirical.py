"""Certified versus empirical (DESIGN.md section 9).

For each scene and each attack (transfer or adaptive, from :mod:`attacks`):

* ``rho_adv = ||delta||_w``, the attack's whitened norm under the certificate's noise model
  (computed in float64 from the stored perturbed past);
* whether the attack is *covered*: percentile and bounded mean certify a box at every grid
  radius, so the attack is covered when some grid radius is ``>= rho_adv`` (the smallest such
  radius is used, :func:`radius_indices`, with the relative tolerance :data:`RADIUS_RTOL` = 1e-3
  so that an attack at exactly a grid radius whose float32 storage rounds it a hair above is still
  checked there) and the certificate does not abstain there; alpha-trimming certifies one radius
  per scene, so the attack is covered when ``rho_adv <= per_scene["radius"] (1 + RADIUS_RTOL)``
  (and that radius is ``> 0``), and the box is the accepted box A. Attacks beyond the largest
  radius are not checked but counted (``EmpiricalCheck.beyond_grid``, the summary's
  ``n_beyond_grid``), as are abstentions (``n_abstained``);
* the smoothed output at ``x + delta`` re-estimated with fresh draws (the statistic the
  certificate is about: the p-percentile for percentile smoothing, the clipped mean for the
  bounded mean, one run of the deployment trimmed mean for alpha-trimming) and whether it lies
  inside that box;
* the empirical ADE of that re-estimated output against the ground truth, next to the certified
  ADE bound of the same box (the largest ADE of any trajectory in it, so ``empirical <=
  certified`` wherever the output is inside).

What rate to expect over covered scenes:

* percentile and bounded mean: the *population* statistic at ``x + delta`` lies in the box for all
  covered scenes at once with probability ``>= 1 - alpha`` per scene. The re-estimate has its own
  Monte Carlo error (order ``1 / sqrt(n_reestimate)``), which a point comparison would read as
  certificate failures whenever an attack sits near the edge of the box (a worst-case attack at
  exactly a grid radius does). Two defences, both on by default (DESIGN 9, issue 14 item 5 and
  issue 23 item 1): a violation is counted only where a confidence interval of the re-estimated
  statistic lies entirely outside the box in some coordinate (``rule="ci"``): for the percentile
  the distribution-free order-statistic interval ``[z_(l), z_(u)]`` of the p-quantile (binomial
  indices, :func:`certify.reestimate.statistic_interval`), for the clipped mean a CLT interval
  (default; ``"hoeffding"`` and ``"bernstein"`` are the finite-sample alternatives), each at level
  ``1 - ci_alpha / q`` per coordinate (Bonferroni over the q = 2T coordinates), so that with
  probability ``>= 1 - ci_alpha`` every coordinate's interval holds the population statistic; and
  the re-estimate uses up to ``10 n`` fresh draws (:data:`REESTIMATE_FACTOR`), in two stages: the
  first ``n`` draws (``screen_draws``) decide every scene whose interval lies inside the box in
  every coordinate ("inside"); the others get the remaining ``9 n`` fresh draws and are decided
  on the interval of all ``10 n``. A flag needs the 10 n-draw interval to miss the box, so a
  flagged violation is a real one except with probability ``ci_alpha`` (the screen cannot add
  false flags), and over covered scenes the flagged rate is at most ``alpha + ci_alpha``:
  :attr:`EmpiricalCheck.expected_inside_rate` is ``1 - alpha - ci_alpha`` (``rule="point"``, the
  plain comparison of the point estimate on all draws: ``1 - alpha``, with the caveat above). The
  screen costs at most ``ci_alpha / (2 q)`` of power (a truly violated scene is cleared only when
  its first interval misses the population statistic) and saves the 9 n draws wherever the attack
  leaves the statistic clearly inside. The power is reported with the result
  (:func:`certify.reestimate.detectable_violation`): ``detectable_level``, how far (in
  probability, percentile) and ``detectable_m``, how far in metres past a box edge the attacked
  statistic must lie to be flagged with probability >= 0.9. With n draws and no second stage a
  30%-too-small box is all but invisible (issue 23: flagged on 0 of 40 scenes).
* alpha-trimming: with probability ``>= 1 - beta`` the certificate is valid, and then one run of
  the deployment smoother lands in A with probability ``>= P``; the expected rate is
  ``(1 - beta) * P``. The certified output is itself one random run, so its point is compared
  (``rule`` does not apply).

:func:`tightness` measures how close the attacks come to the certified bound: per scene and grid
radius the worst deviation of the re-estimated statistic at the attacked inputs from the clean one,
over the certified deviation bound of the box (DESIGN 6.4), with per-radius medians and maxima.

:meth:`EmpiricalCheck.summary` reports the rates with two-sided Clopper-Pearson intervals.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from certify.bounds import clopper_pearson
from certify.certificate import Certificate, noise_description
from certify.reestimate import (
    DEFAULT_CI_ALPHA,
    DEFAULT_POWER,
    MEAN_INTERVALS,
    certificate_denoiser,
    detectable_violation,
    draw_summaries,
    reestimate_seed,
    smoothed_statistic,
    statistic_interval,
    statistic_of,
)
from trajectories.metrics import ade
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = [
    "CHECK_RULES",
    "DEFAULT_CI_ALPHA",
    "MEAN_INTERVALS",
    "RADIUS_RTOL",
    "REESTIMATE_FACTOR",
    "EmpiricalCheck",
    "Tightness",
    "certificate_denoiser",
    "compare_attack",
    "radius_indices",
    "reestimate_seed",
    "smoothed_statistic",
    "statistic_interval",
    "summarise",
    "tightness",
]

#: Default re-estimation size: this many times the certificate's n fresh draws.
REESTIMATE_FACTOR = 10
#: Relative tolerance of the comparison of an attack's whitened norm with a grid radius
#: (:func:`radius_indices`): ``rho <= r (1 + RADIUS_RTOL)`` is covered by grid radius r.
RADIUS_RTOL = 1e-3
#: How a violation is counted: ``"ci"`` (the statistic's confidence interval lies outside the box) or
#: ``"point"`` (the point estimate lies outside).
CHECK_RULES = ("ci", "point")
#: Offset between the seed of the first stage of the re-estimation draws and the second's.
_SECOND_STAGE_OFFSET = 0x5EED_0002


def radius_indices(
    radii: Sequence[float] | np.ndarray, rho: Sequence[float] | np.ndarray, rtol: float = RADIUS_RTOL
) -> np.ndarray:
    """Index into ``radii`` [R] of the smallest grid radius covering each rho [B] (int64 [B]).

    Grid radius ``r`` covers ``rho`` when ``rho <= r (1 + rtol)``: the relative tolerance
    (:data:`RADIUS_RTOL`, 1e-3) absorbs the rounding of a perturbation at exactly a grid radius
    that is stored in float32 (it moves rho by up to ~1e-4 relative for positions of a few
    hundred metres), so such an attack is checked against that radius's box instead of being
    dropped or moved to the next radius. -1 where ``rho`` is beyond every grid radius (so
    tolerated), is +inf (a noise-free coordinate moved) or NaN; :class:`EmpiricalCheck` counts
    those (``beyond_grid``). ``radii`` need not be sorted (ties: the first). ValueError for an
    empty or non-finite grid, a negative rho or a negative ``rtol``.
    """
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    x = np.asarray(rho, dtype=np.float64)
    if r.size == 0 or not np.isfinite(r).all():
        raise ValueError(f"radius_indices: expected a non-empty grid of finite radii, got {r.tolist()}")
    if np.any(x < 0):
        raise ValueError(f"radius_indices: expected whitened norms rho >= 0 (or inf / NaN), got {x.tolist()}")
    if not (math.isfinite(rtol) and rtol >= 0):
        raise ValueError(f"radius_indices: expected a relative tolerance rtol >= 0, got {rtol!r}")
    order = np.argsort(r, kind="stable")
    reach = r[order] * (1.0 + rtol)
    pos = np.searchsorted(reach, np.where(np.isnan(x), np.inf, x), side="left")
    ok = (pos < r.size) & np.isfinite(x)
    return np.where(ok, order[np.minimum(pos, r.size - 1)], -1).astype(np.int64)


def _expected_inside_rate(certificate: Certificate, ci_alpha: float) -> float:
    if certificate.method == "alpha-trimming":
        return (1.0 - certificate.alpha) * float(certificate.params["P"])
    return 1.0 - certificate.alpha - ci_alpha


@dataclass
class EmpiricalCheck:
    """Certified versus empirical for one attack on B scenes (arrays are [B]).

    Fields: ``label`` (e.g. ``"transfer d_max=0.5"``), ``rho_adv`` (whitened norm of each attack),
    ``radius_index`` (smallest grid radius covering ``rho_adv``, :func:`radius_indices`; -1 when
    beyond the grid), ``beyond_grid`` (the attack is farther than any radius the certificate
    states: the grid's largest, or alpha-trimming's per-scene radius; counted, not checked;
    default ``radius_index < 0``), ``covered``
    (a finite certified box covers the attack, see the module docstring), ``inside`` (the
    re-estimated smoothed output at ``x + delta`` lies in that box; False where not covered),
    ``empirical_ade`` (ADE of that output against the ground truth), ``certified_ade`` (the bound
    of that box; NaN where not covered), ``alpha`` (the certificate's; beta for alpha-trimming),
    ``expected_inside_rate`` (``1 - alpha - ci_alpha``, ``1 - alpha`` with the point rule, or
    ``(1 - beta) P`` for alpha-trimming), ``n_reestimate`` (the re-estimate's draws: 10 n by
    default), ``n_draws`` (draws each scene was decided on: ``screen_draws`` where the first stage
    cleared it, else ``n_reestimate``), ``screen_draws`` (the first stage's size; equal to
    ``n_reestimate`` without a screen), ``scene_id``.

    The check's power (:func:`certify.reestimate.detectable_violation`, rule "ci"; NaN otherwise):
    ``detectable_level`` (percentile: a box edge at least this far inside the attacked output's
    distribution, in probability, is flagged with probability >= ``power``) and ``detectable_m``
    [B] (the same margin in metres per scene, median over coordinates).

    How ``inside`` was decided (module docstring): ``rule`` (``"ci"``: False only where the
    confidence interval ``[stat_low, stat_high]`` of the re-estimated statistic lies entirely
    outside the box in some coordinate; ``"point"``: the point estimate ``statistic`` is in the
    box), ``ci_alpha`` (the intervals' joint failure probability; 0 for the point rule),
    ``point_inside`` (the point rule's answer, always computed), ``statistic`` / ``stat_low`` /
    ``stat_high`` [B, T, 2] (None where not computed).
    """

    label: str
    rho_adv: np.ndarray
    radius_index: np.ndarray
    covered: np.ndarray
    inside: np.ndarray
    empirical_ade: np.ndarray
    certified_ade: np.ndarray
    alpha: float
    scene_id: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    expected_inside_rate: float = math.nan
    n_reestimate: int = 0
    rule: str = "point"
    ci_alpha: float = 0.0
    point_inside: np.ndarray | None = None
    statistic: np.ndarray | None = None
    stat_low: np.ndarray | None = None
    stat_high: np.ndarray | None = None
    beyond_grid: np.ndarray | None = None
    n_draws: np.ndarray | None = None
    screen_draws: int = 0
    power: float = DEFAULT_POWER
    detectable_level: float = math.nan
    detectable_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.beyond_grid is None:
            self.beyond_grid = np.asarray(self.radius_index) < 0
        if self.n_draws is None:
            self.n_draws = np.full(self.B, int(self.n_reestimate), dtype=np.int64)
        if self.detectable_m is None:
            self.detectable_m = np.full(self.B, np.nan)
        if not self.screen_draws:
            self.screen_draws = int(self.n_reestimate)
        if math.isnan(self.expected_inside_rate):
            self.expected_inside_rate = 1.0 - float(self.alpha) - float(self.ci_alpha)
        if self.point_inside is None:
            self.point_inside = np.asarray(self.inside, dtype=bool).copy()

    @property
    def violations(self) -> np.ndarray:
        """[B] bool: covered scenes counted as violations (``covered & ~inside``)."""
        return self.covered & ~self.inside

    @property
    def B(self) -> int:
        return int(self.rho_adv.shape[0])

    def inside_rate(self, confidence: float = 0.95) -> tuple[float, float, float, int]:
        """(rate, lower, upper, n_covered): inside share over covered scenes, two-sided Clopper-Pearson CI."""
        n = int(self.covered.sum())
        if n == 0:
            return math.nan, math.nan, math.nan, 0
        k = int((self.inside & self.covered).sum())
        ci = clopper_pearson(k, n, 1.0 - confidence, side="two-sided")
        return k / n, float(ci.low), float(ci.high), n

    def covered_rate(self, confidence: float = 0.95) -> tuple[float, float, float]:
        """(rate, lower, upper): share of scenes the certificate covers, two-sided Clopper-Pearson CI."""
        if self.B == 0:
            return math.nan, math.nan, math.nan
        k = int(self.covered.sum())
        ci = clopper_pearson(k, self.B, 1.0 - confidence, side="two-sided")
        return k / self.B, float(ci.low), float(ci.high)

    def summary(self, confidence: float = 0.95) -> dict[str, Any]:
        """Rates with Clopper-Pearson error bars at ``confidence`` (a JSON-serialisable dict)."""
        rate, lo, hi, n_cov = self.inside_rate(confidence)
        cov_rate, cov_lo, cov_hi = self.covered_rate(confidence)
        both = self.covered & self.inside
        tight = self.empirical_ade[both] / self.certified_ade[both] if both.any() else np.array([])
        cov = self.covered
        return {
            "label": self.label,
            "n_scenes": self.B,
            "n_covered": n_cov,
            "n_beyond_grid": int(np.asarray(self.beyond_grid).sum()),
            "n_abstained": int((~cov & ~np.asarray(self.beyond_grid, dtype=bool)).sum()),
            "covered_rate": cov_rate,
            "covered_rate_ci": [cov_lo, cov_hi],
            "inside_rate": rate,
            "inside_rate_ci": [lo, hi],
            "ci_confidence": confidence,
            "expected_inside_rate": self.expected_inside_rate,
            "violations": int((cov & ~self.inside).sum()),
            "point_violations": int((cov & ~np.asarray(self.point_inside, dtype=bool)).sum()),
            "rule": self.rule,
            "ci_alpha": float(self.ci_alpha),
            "n_reestimate": int(self.n_reestimate),
            "screen_draws": int(self.screen_draws),
            "n_decided_on_all_draws": int((np.asarray(self.n_draws)[cov] >= self.n_reestimate).sum()),
            "power": float(self.power),
            "detectable_level": float(self.detectable_level),
            "detectable_m_median": float(np.nanmedian(np.asarray(self.detectable_m)[cov]))
            if cov.any() and not np.isnan(np.asarray(self.detectable_m)[cov]).all()
            else math.nan,
            "rho_adv_median": float(np.median(self.rho_adv)) if self.B else math.nan,
            "rho_adv_max": float(np.max(self.rho_adv)) if self.B else math.nan,
            "empirical_ade_mean": float(np.nanmean(self.empirical_ade)) if self.B else math.nan,
            "empirical_ade_median": float(np.nanmedian(self.empirical_ade)) if self.B else math.nan,
            "certified_ade_median_covered": float(np.median(self.certified_ade[cov]))
            if cov.any()
            else math.nan,
            "tightness_median": float(np.median(tight)) if tight.size else math.nan,
        }

    def records(self) -> list[dict[str, Any]]:
        """One plain dict per scene (for CSV/JSON)."""
        return [
            {
                "label": self.label,
                "scene_id": None if self.scene_id is None else int(self.scene_id[b]),
                "rho_adv": float(self.rho_adv[b]),
                "radius_index": int(self.radius_index[b]),
                "covered": bool(self.covered[b]),
                "beyond_grid": bool(np.asarray(self.beyond_grid)[b]),
                "inside": bool(self.inside[b]),
                "point_inside": bool(np.asarray(self.point_inside)[b]),
                "empirical_ade": float(self.empirical_ade[b]),
                "certified_ade": float(self.certified_ade[b]),
            }
            for b in range(self.B)
        ]


def _check_noise(certificate: Certificate, noise: object) -> None:
    name, sigma, _ = noise_description(noise)
    if name != certificate.noise or not math.isclose(sigma, certificate.sigma, rel_tol=1e-12, abs_tol=0.0):
        raise ValueError(
            f"compare_attack: the certificate was computed under "
            f"{certificate.noise}(sigma={certificate.sigma:g}), got noise {name}(sigma={sigma:g}); "
            f"the attack's whitened norm must be taken under the same noise"
        )


def _selected_boxes(
    certificate: Certificate, rho: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, Certificate]:
    """(radius_index [B], covered [B], beyond_grid [B], one-radius certificate holding each scene's
    covering box)."""
    B = certificate.B
    rows = np.arange(B)
    idx = radius_indices(certificate.radii, rho)
    if certificate.method == "alpha-trimming":
        radius = np.asarray(certificate.per_scene["radius"], dtype=np.float64)
        within = np.isfinite(rho) & (rho <= radius * (1.0 + RADIUS_RTOL))
        covered, beyond = within & (radius > 0), ~within & (radius > 0)
        eps = np.broadcast_to(
            np.asarray(certificate.params["eps_y"], dtype=np.float64).reshape((certificate.T, -1)),
            (certificate.T, 2),
        )
        lo, hi = certificate.center - eps, certificate.center + eps  # the accepted box A [B, T, 2]
    else:
        safe = np.maximum(idx, 0)
        covered, beyond = (idx >= 0) & ~certificate.abstain[rows, safe], idx < 0
        lo, hi = certificate.lower[rows, safe], certificate.upper[rows, safe]
    lo = np.where(covered[:, None, None], lo, -np.inf)
    hi = np.where(covered[:, None, None], hi, np.inf)
    one = dataclasses.replace(
        certificate,
        radii=np.zeros(1),
        radii_m=None,
        lower=lo[:, None],
        upper=hi[:, None],
        abstain=~covered[:, None],
        reasons=[[""] for _ in range(B)],
        n_needed=np.full((B, 1), np.nan),
        per_scene={},
    )
    return idx, covered, beyond, one


def _check_inputs(
    certificate: Certificate,
    clean: Scenes,
    attacked_past: Tensor,
    rule: str,
    ci_alpha: float,
    mean_interval: str,
) -> None:
    """compare_attack's argument checks (ValueError naming the scene or argument)."""
    if rule not in CHECK_RULES:
        raise ValueError(f"compare_attack: rule must be one of {CHECK_RULES}, got {rule!r}")
    if not 0 < ci_alpha < 1:
        raise ValueError(f"compare_attack: expected ci_alpha in (0, 1), got {ci_alpha!r}")
    if mean_interval not in MEAN_INTERVALS:
        raise ValueError(
            f"compare_attack: mean_interval must be one of {MEAN_INTERVALS}, got {mean_interval!r}"
        )
    if certificate.B != clean.B:
        raise ValueError(
            f"compare_attack: certificate has B={certificate.B} scenes, clean scenes B={clean.B}"
        )
    if tuple(attacked_past.shape) != (clean.B, clean.H, 2):
        raise ValueError(
            f"compare_attack: expected attacked_past [B={clean.B}, H={clean.H}, 2], "
            f"got {tuple(attacked_past.shape)}"
        )
    if certificate.scene_id is not None and clean.scene_id is not None:
        ids = clean.scene_id.cpu().numpy()
        mismatch = np.flatnonzero(ids != certificate.scene_id)
        if mismatch.size:
            b = int(mismatch[0])
            raise ValueError(
                f"compare_attack: scene {b} has scene_id {int(ids[b])}, the certificate's scene {b} has "
                f"scene_id {int(certificate.scene_id[b])}; pass the scenes the certificate was computed on"
            )
    nonfinite = ~torch.isfinite(attacked_past).flatten(1).all(dim=1)
    if bool(nonfinite.any()):
        raise ValueError(
            f"compare_attack: attacked_past of scene {int(nonfinite.nonzero()[0, 0])} is not finite"
        )


def compare_attack(
    certificate: Certificate,
    predictor: Predictor,
    noise: Any,
    clean: Scenes,
    attacked_past: Tensor,
    *,
    label: str = "attack",
    n_reestimate: int | None = None,
    seed: int | None = None,
    chunk_size: int | None = None,
    summaries: Tensor | None = None,
    rule: str = "ci",
    ci_alpha: float = DEFAULT_CI_ALPHA,
    mean_interval: str = "clt",
    denoiser: Any = None,
    screen_draws: int | None = None,
    sequential: bool = False,
    on_first_draws: Callable[[Tensor], None] | None = None,
) -> EmpiricalCheck:
    """Check one attack against a certificate computed on ``clean`` with the same noise model.

    ``certificate``: B scenes, computed on ``clean`` (B scenes, same order; scene ids are compared
    when both have them) under ``noise`` (same class and sigma, else ValueError).
    ``attacked_past`` [B, H, 2]: the target's perturbed past (``AttackResult.scenes.target_past``).
    ``n_reestimate`` fresh draws (default: ``REESTIMATE_FACTOR * n`` = 10 times the certificate's
    n; ignored for alpha-trimming, whose deployment smoother has its own n) re-estimate the
    smoothed output at the attacked input with a generator seeded by ``seed`` (default
    :func:`reestimate_seed`, never the certificate's seed), or come from ``summaries`` [B, n, T, 2]
    drawn beforehand at the attacked input (see :func:`smoothed_statistic`).

    ``rule="ci"`` (default) counts a violation only where the confidence interval of the
    re-estimated statistic (:func:`statistic_interval` at ``ci_alpha``, the clipped mean's with
    ``mean_interval``) lies entirely outside the box in some coordinate; ``rule="point"`` compares
    the point estimate. Alpha-trimming always uses the point rule (its certified output is one run).
    With the interval rule the draws come in two stages (module docstring): ``screen_draws``
    (default the certificate's n; 0 or ``>= n_reestimate``: one stage) decide the scenes whose
    interval lies inside the box; the rest get ``n_reestimate - screen_draws`` more fresh draws
    (seeded apart from the first stage's) and are decided on all of them. Drawn-beforehand
    ``summaries`` are used in one stage.
    The draws go through the certificate's denoiser (:func:`certificate_denoiser`: rebuilt from
    its description, or ``denoiser``, which must match it). ``sequential`` (percentile, interval
    rule): instead of the two stages, looks of ``screen_draws``, twice that, ... up to
    ``n_reestimate`` draws with time-uniform intervals, each scene stopped at the first look that
    puts its interval inside or outside the box (:mod:`certify.sequential_check`).
    ``on_first_draws`` (not with ``sequential``): called once with the first stage's fresh draws
    [B, n1, T, 2] at the attacked input (every scene, from the stream ``seed``), e.g. to certify
    that input on the same draws (:func:`certify.percentile.percentile_certificate` ``summaries``).
    """
    _check_inputs(certificate, clean, attacked_past, rule, ci_alpha, mean_interval)
    _check_noise(certificate, noise)
    attacked_past = attacked_past.detach()
    clean = clean.detach()
    clean64 = dataclasses.replace(clean, past=clean.past.double(), future=clean.future.double())
    rho = noise.whitened_norm(clean64, attacked_past.double()).detach().cpu().double().numpy()  # [B]
    idx, covered, beyond, boxes = _selected_boxes(certificate, rho)

    n_re = REESTIMATE_FACTOR * certificate.n if n_reestimate is None else int(n_reestimate)
    if certificate.method == "alpha-trimming":
        n_re = int(certificate.params["n_deploy"])
        rule = "point"
    elif summaries is not None:
        n_re = int(summaries.shape[1])
    n1 = certificate.n if screen_draws is None else int(screen_draws)
    if rule != "ci" or summaries is not None or not 0 < n1 < n_re:
        n1 = n_re
    seed = reestimate_seed(certificate) if seed is None else int(seed)
    attacked = clean.with_target_past(attacked_past.to(clean.past.dtype))

    def draws(rows: np.ndarray | None, n: int, stream: int) -> Tensor:
        with torch.no_grad():
            return draw_summaries(
                certificate,
                predictor,
                attacked if rows is None else attacked[torch.as_tensor(rows)],
                noise,
                n,
                stream,
                chunk_size,
                summaries,
                "compare_attack",
                denoiser,
            )

    def outside(low: np.ndarray, high: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """[len(rows)]: the interval misses the box (below its lower or above its upper edge) somewhere."""
        lo, hi = boxes.lower[rows, 0], boxes.upper[rows, 0]
        return ((high < lo) | (low > hi)).reshape(rows.size, -1).any(axis=1)

    every = np.arange(clean.B)
    level, detect = math.nan, np.full(clean.B, np.nan)
    low: np.ndarray | None
    high: np.ndarray | None
    if sequential and rule == "ci" and certificate.method == "percentile" and n1 < n_re:
        from certify.sequential_check import sequential_percentile_check

        sc = sequential_percentile_check(
            draws, boxes.lower[:, 0], boxes.upper[:, 0], covered, n_total=n_re, first=n1, ci_alpha=ci_alpha,
            p=float(certificate.params.get("p", 0.5)), seed=seed,
        )  # fmt: skip
        stat, low, high, n_draws, inside = sc.stat, sc.low, sc.high, sc.n_draws, ~sc.flagged & covered
        level, detect = detectable_violation(
            certificate,
            sc.first_draws,
            n_re,
            ci_alpha,
            mean_interval,
            screened=True,
            indices=sc.final_indices,
        )
    else:
        z = draws(None, n1, seed)
        if on_first_draws is not None and summaries is None:
            on_first_draws(z)
        stat = statistic_of(certificate, z)  # [B, T, 2]
        n_draws = np.full(clean.B, n1, dtype=np.int64)
        low = high = None
        if rule == "ci":
            low, high = statistic_interval(certificate, z, ci_alpha, mean_interval)
            flagged = outside(low, high, every)
            level, detect = detectable_violation(
                certificate, z, n_re, ci_alpha, mean_interval, screened=n1 < n_re
            )
            if n1 < n_re:
                lo, hi = boxes.lower[:, 0], boxes.upper[:, 0]
                cleared = ((low >= lo) & (high <= hi)).reshape(clean.B, -1).all(axis=1)
                rows = np.flatnonzero(covered & ~cleared)
                flagged[:] = False
                if rows.size:  # the second stage: decided on all n_re draws
                    extra = draws(rows, n_re - n1, (seed + _SECOND_STAGE_OFFSET) % (2**63 - 1))
                    zz = torch.cat([z[torch.as_tensor(rows)], extra], dim=1)
                    stat[rows] = statistic_of(certificate, zz, rows)
                    low[rows], high[rows] = statistic_interval(certificate, zz, ci_alpha, mean_interval, rows)
                    flagged[rows] = outside(low[rows], high[rows], rows)
                    _, detect[rows] = detectable_violation(
                        certificate, zz, n_re, ci_alpha, mean_interval, screened=True, rows=rows
                    )
                    n_draws[rows] = n_re
                    del zz, extra
            inside = ~flagged & covered
        del z
    point_inside = boxes.contains(stat, 0) & covered
    if rule != "ci":
        inside = point_inside
    truth = clean.target_future.detach().cpu().double()
    empirical = ade(torch.as_tensor(stat)[:, None], truth).numpy()  # [B], NaN-aware
    certified = np.where(covered, boxes.certified_ade(truth.numpy())[:, 0], np.nan)
    return EmpiricalCheck(
        label=label,
        rho_adv=rho,
        radius_index=idx,
        covered=covered,
        inside=inside,
        empirical_ade=empirical,
        certified_ade=certified,
        alpha=certificate.alpha,
        scene_id=certificate.scene_id,
        extra={"method": certificate.method, "noise": certificate.noise, "sigma": certificate.sigma},
        expected_inside_rate=_expected_inside_rate(certificate, ci_alpha if rule == "ci" else 0.0),
        n_reestimate=n_re,
        rule=rule,
        ci_alpha=ci_alpha if rule == "ci" else 0.0,
        point_inside=point_inside,
        statistic=stat,
        stat_low=low,
        stat_high=high,
        beyond_grid=beyond,
        n_draws=n_draws,
        screen_draws=n1,
        detectable_level=level,
        detectable_m=detect,
    )


def summarise(checks: Sequence[EmpiricalCheck], confidence: float = 0.95) -> list[dict[str, Any]]:
    """Summaries of several checks (one dict each)."""
    return [c.summary(confidence) for c in checks]


@dataclass
class Tightness:
    """How close attacks come to a certificate's bound, per scene and grid radius (DESIGN 9).

    Fields ([B, R'] arrays over the R' attacked grid radii ``radii``, at indices ``radius_index`` of
    the certificate's grid): ``deviation`` — the empirical worst deviation, over the attacks given
    at that radius and covered by it, of the statistic re-estimated at the attacked input from the
    clean statistic re-estimated with the same draws' seed (common random numbers: a zero attack
    gives 0), ``(1/T) sum_t ||h_t(x + delta) - h_t(x)||``; ``certified`` — the certified deviation
    bound of the box at that radius from the clean smoothed prediction (the certificate's
    ``center``, :meth:`Certificate.certified_deviation`; inf where it abstains); ``ratio`` —
    deviation / certified (NaN where no covered attack, an infinite or a zero bound). ``n_attacks``
    [R'] attacks given per radius, ``n_reestimate`` the draws of every re-estimate.
    """

    radii: np.ndarray
    radius_index: np.ndarray
    deviation: np.ndarray
    certified: np.ndarray
    ratio: np.ndarray
    n_attacks: np.ndarray
    n_reestimate: int
    method: str = ""

    def summary(self) -> list[dict[str, Any]]:
        """Per radius: the median and the maximum of the ratio over scenes with a finite ratio."""
        out = []
        for j, rho in enumerate(self.radii):
            r = self.ratio[:, j]
            r = r[np.isfinite(r)]
            out.append(
                {
                    "rho": float(rho),
                    "radius_index": int(self.radius_index[j]),
                    "n_scenes": int(r.size),
                    "n_attacks": int(self.n_attacks[j]),
                    "ratio_median": float(np.median(r)) if r.size else math.nan,
                    "ratio_max": float(np.max(r)) if r.size else math.nan,
                    "deviation_median": float(np.nanmedian(self.deviation[:, j]))
                    if np.isfinite(self.deviation[:, j]).any()
                    else math.nan,
                    "certified_median": float(np.median(self.certified[:, j])),
                    "n_reestimate": int(self.n_reestimate),
                    "method": self.method,
                }
            )
        return out


def tightness(
    certificate: Certificate,
    predictor: Predictor,
    noise: Any,
    clean: Scenes,
    attacks: dict[int, Sequence[Tensor]],
    *,
    n_reestimate: int | None = None,
    seed: int | None = None,
    chunk_size: int | None = None,
    denoiser: Any = None,
) -> Tightness:
    """Tightness ratio of a percentile or bounded-mean certificate against attacks, per grid radius.

    ``attacks`` maps a grid radius index r to the attacked target pasts [B, H, 2] of one or more
    attacks at that radius (e.g. :class:`attacks.StatisticPGD` runs at ``certificate.radii[r]``,
    or any attack within it). An attack counts at r only where its whitened norm under ``noise``
    is at most ``radii[r] (1 + RADIUS_RTOL)`` (others are left out for that scene). Each re-estimate uses
    ``n_reestimate`` draws (default ``REESTIMATE_FACTOR * n``) from a generator seeded with
    ``seed`` (default :func:`reestimate_seed`), the same seed at the clean input (common random
    numbers), through the certificate's denoiser (:func:`certificate_denoiser`). Returns a
    :class:`Tightness`. The ratio is not a looseness factor: its denominator puts every
    coordinate of every step at its box edge at once, which no single perturbation does, so even
    an exact certificate of a linear model stays well below 1 (for a model that moves both axes alike at most
    1/sqrt(2) ~ 0.71, the box corner, even with infinitely many draws; 0.61 measured for the exact smoothed median of
    constant velocity at n = 2000, docs/threat.md). For a ratio that an exact certificate
    brings to 1, per coordinate, and a verdict (loose bound or weak attack), see
    :func:`certify.coordinate_tightness.coordinate_tightness`.
    """
    if certificate.method not in ("percentile", "bounded-mean"):
        raise ValueError(
            f"tightness: expected a percentile or bounded-mean certificate, got {certificate.method!r}"
        )
    if certificate.B != clean.B:
        raise ValueError(f"tightness: certificate has B={certificate.B} scenes, clean scenes B={clean.B}")
    _check_noise(certificate, noise)
    if not attacks:
        raise ValueError("tightness: expected attacks as {radius_index: [attacked past [B, H, 2], ...]}")
    n_re = REESTIMATE_FACTOR * certificate.n if n_reestimate is None else int(n_reestimate)
    seed = reestimate_seed(certificate) if seed is None else int(seed)
    clean = clean.detach()
    clean64 = dataclasses.replace(clean, past=clean.past.double(), future=clean.future.double())
    denoiser = certificate_denoiser(certificate, noise, denoiser, "tightness")

    def stat_at(past: Tensor) -> np.ndarray:
        sc = clean.with_target_past(past.to(clean.past.dtype))
        with torch.no_grad():
            z = draw_summaries(
                certificate, predictor, sc, noise, n_re, seed, chunk_size, None, "tightness", denoiser
            )
        return statistic_of(certificate, z)

    reference = stat_at(clean.target_past)
    indices = sorted(int(r) for r in attacks)
    for r in indices:
        if not -certificate.R <= r < certificate.R:
            raise ValueError(
                f"tightness: radius index {r} out of range for the grid of R={certificate.R} radii"
            )
    certified_all = certificate.certified_deviation()  # [B, R]
    B, R2 = clean.B, len(indices)
    dev = np.full((B, R2), np.nan)
    n_att = np.zeros(R2, dtype=np.int64)
    for j, r in enumerate(indices):
        for past in attacks[r]:
            past = torch.as_tensor(past).detach()
            if tuple(past.shape) != (clean.B, clean.H, 2):
                raise ValueError(
                    f"tightness: expected attacked pasts [B={clean.B}, H={clean.H}, 2] at radius index {r}, "
                    f"got {tuple(past.shape)}"
                )
            rho = noise.whitened_norm(clean64, past.double()).detach().cpu().double().numpy()
            within = np.isfinite(rho) & (rho <= certificate.radii[r] * (1 + RADIUS_RTOL))
            d = np.linalg.norm(stat_at(past) - reference, axis=-1).mean(axis=-1)  # [B]
            dev[:, j] = np.where(within, np.fmax(dev[:, j], d), dev[:, j])
            n_att[j] += 1
    certified = certified_all[:, indices]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(np.isfinite(certified) & (certified > 0), dev / certified, np.nan)
    return Tightness(
        radii=certificate.radii[indices],
        radius_index=np.asarray(indices, dtype=np.int64),
        deviation=dev,
        certified=certified,
        ratio=ratio,
        n_attacks=n_att,
        n_reestimate=n_re,
        method=certificate.method,
    )
