"""PGD aimed at the certified statistic itself (DESIGN 9; issue 14 item 4).

A certificate bounds one statistic of the summaries ``z_i = S(f(x + eps_i))`` (i.i.d. smoothing
draws, ``S`` the mean of k base samples or the single sample): the per-coordinate p-percentile
(percentile smoothing, DESIGN 6.1) or the mean of ``clip(z, a, b)`` (bounded mean, 6.2). Given the
certificate's box ``[lower, upper]`` at a radius rho, this attack searches ``||delta||_w <= rho``
for a perturbation that pushes that statistic towards and past the box edge. Per coordinate j the
*normalised excursion* is

    e_j = max(h_j - upper_j, lower_j - h_j) / w_j,     w_j = (upper_j - lower_j) / 2,

-1 at the box centre, 0 on its edge, > 0 outside; the objective is ``max_j e_j`` (``loss="max"``),
its smooth version ``tau * logsumexp_j(e_j / tau)`` (``"logsumexp"``, the default) or the mean
deviation of the statistic from the clean one, ``(1/T) sum_t ||h_t - c_t||`` (``"deviation"``, the
numerator of the tightness ratio, :func:`certify.empirical.tightness`).

Each PGD step estimates the statistic from ``eot_draws`` fresh draws at the current input (EOT):
the percentile through the Harrell-Davis estimator (a Beta-weighted average of all order
statistics, :func:`harrell_davis_weights`; smooth in the draws, so every draw gets a gradient,
unlike the single order statistic), the clipped mean as it is. The iterate kept per scene is the
one whose statistic, re-estimated from ``select_draws`` draws with the same random numbers for
every iterate (common random numbers), scores highest: the exact statistic the check re-estimates
(order statistic ``ceil(p n)``, or the clipped mean) and the exact objective (``max_j e_j``, or the
deviation). The PGD core is :func:`attacks.pgd.pgd`; the geometry (whitened coordinates, final
feasibility check, the optional realistic per-step bound) is :class:`attacks.pgd.WhitenedGeometry`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from functools import lru_cache
from typing import Any

import numpy as np
import torch
from scipy import stats
from torch import Tensor

from attacks.checks import check_count, check_finite_positive
from attacks.eot import is_smoothed
from attacks.pgd import PGDOutput, WhitenedGeometry, WhitenedL2PGD, pgd
from smoothing import describe_denoiser
from trajectories.scene import Scenes

__all__ = [
    "LOSSES",
    "STATISTICS",
    "StatisticPGD",
    "deviation",
    "harrell_davis_weights",
    "normalised_excursion",
    "order_quantile",
    "soft_quantile",
]

STATISTICS = ("percentile", "mean")
LOSSES = ("logsumexp", "max", "deviation")
#: Stand-in for the excursion of a coordinate whose box is infinite (abstention): never the maximum.
_EXCLUDED = -1e4


@lru_cache(maxsize=64)
def _hd_weights(n: int, p: float) -> np.ndarray:
    edges = stats.beta.cdf(np.arange(n + 1) / n, (n + 1) * p, (n + 1) * (1 - p))
    return np.diff(edges)


def harrell_davis_weights(
    n: int, p: float, dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu"
) -> Tensor:
    """Harrell-Davis weights [n] of the sorted sample for the p-quantile (Harrell & Davis 1982).

    ``w_i = I_{i/n}(a, b) - I_{(i-1)/n}(a, b)`` with ``I`` the regularised incomplete beta function
    (scipy's Beta CDF), ``a = (n + 1) p``, ``b = (n + 1)(1 - p)``; they sum to 1 and concentrate on
    the order statistics near ``p n`` (width about ``sqrt(p (1 - p) / n)`` in rank / n).
    """
    n = check_count(n, "n", "harrell_davis_weights", 1)
    if not 0 < p < 1:
        raise ValueError(f"harrell_davis_weights: expected p in (0, 1), got {p!r}")
    return torch.as_tensor(_hd_weights(n, float(p)), dtype=dtype, device=device)


def soft_quantile(z: Tensor, p: float, dim: int = 1) -> Tensor:
    """Harrell-Davis p-quantile of ``z`` along ``dim`` (differentiable in every value of ``z``)."""
    n = z.shape[dim]
    w = harrell_davis_weights(n, p, z.dtype, z.device)
    shape = [1] * z.dim()
    shape[dim] = n
    return (torch.sort(z, dim=dim).values * w.view(shape)).sum(dim=dim)


def order_quantile(z: Tensor, p: float, dim: int = 1) -> Tensor:
    """The sample p-quantile as the certificates and the empirical check take it: order statistic
    ``ceil(p n)`` along ``dim``."""
    n = z.shape[dim]
    return torch.kthvalue(z, max(1, math.ceil(p * n)), dim=dim).values


def normalised_excursion(stat: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    """``max(stat - upper, lower - stat) / ((upper - lower) / 2)``, like ``stat`` [B, T, 2].

    -1 at the box centre, 0 on its edge, > 0 outside. Coordinates whose box is infinite (the
    certificate abstains) or empty of width are set to ``-1e4`` (never the worst coordinate).
    """
    half = (upper - lower) / 2
    ok = torch.isfinite(lower) & torch.isfinite(upper) & (half > 0)
    safe_half = torch.where(ok, half, torch.ones_like(half))
    lo = torch.where(ok, lower, torch.zeros_like(lower))
    hi = torch.where(ok, upper, torch.zeros_like(upper))
    e = torch.maximum(stat - hi, lo - stat) / safe_half
    return torch.where(ok, e, torch.full_like(e, _EXCLUDED))


def deviation(stat: Tensor, center: Tensor) -> Tensor:
    """Mean over steps of ``||stat_t - center_t||_2``, [B] (``stat``, ``center`` [B, T, 2])."""
    return torch.linalg.vector_norm(stat - center, dim=-1).mean(dim=-1)


def _as_box(value: Any, name: str, owner: str) -> Tensor:
    try:
        t = torch.as_tensor(np.asarray(value, dtype=np.float64))
    except (TypeError, ValueError):
        raise ValueError(f"{owner}: expected {name} as an array [B, T, 2] (metres)") from None
    if t.dim() != 3 or t.shape[-1] != 2:
        raise ValueError(f"{owner}: expected {name} of shape [B, T, 2], got {tuple(t.shape)}")
    if bool(torch.isnan(t).any()):
        raise ValueError(f"{owner}: {name} has NaN entries (scene {int(torch.isnan(t).nonzero()[0, 0])})")
    return t


class StatisticPGD(WhitenedL2PGD):
    """Whitened-L2 PGD (EOT) that pushes the smoothed certified statistic out of a certificate's box.

    Parameters
    ----------
    predictor : SmoothedPredictor (anything with ``draws(scenes, n, k, generator)`` and ``noise``)
        The smoothed predictor whose statistic the certificate bounds; a denoiser inside it is
        part of ``draws``.
    rho : float or Tensor [B]
        Whitened radius of the box (the certificate's grid radius being attacked).
    lower, upper : array [B, T, 2]
        The certified box at ``rho`` (infinite where the certificate abstains).
    noise : noise model or None
        The noise the radius is stated in (default ``predictor.noise``).
    statistic : "percentile" | "mean"
        What the certificate bounds: the p-percentile of each coordinate, or the clipped mean
        (``clip=(a, b)``, each [B, T, 2], the bounded mean's output range; required).
    p : float
        Percentile level (0 < p < 1).
    center : array [B, T, 2] or None
        The clean smoothed statistic (the certificate's ``center``); needed for ``loss="deviation"``
        and reported; None estimates it with ``select_draws`` draws at the clean input.
    summary, k : "mean" | "sample", int
        The summary ``S`` of the certificate (``"mean"`` of k base samples, or the single sample,
        k = 1). Default k: 20 for ``"mean"``, 1 for ``"sample"``.
    steps, step_size, restarts, random_start : see :func:`attacks.pgd.pgd` (whitened units).
    eot_draws : int
        Fresh smoothing draws per step (the statistic's estimate the gradient flows through).
    loss : "logsumexp" | "max" | "deviation"; temperature : float
        Objective (module docstring) and the log-sum-exp temperature tau (excursion units).
    select_draws, select_every : int
        Draws of the re-estimate that selects the kept iterate, and its period in steps (0: the final
        iterate of each restart only).
    targets : int or None
        Maximising a maximum over coordinates is a non-concave problem whose gradient ascent
        follows whichever coordinate leads at the start. With ``targets = m`` (default 3) the attack
        first ranks the 2q coordinate-sides by their first-order reach ``e_j(x) + rho ||grad e_j||``
        at the clean input (``e_j`` from ``rank_draws`` draws, q gradients of one EOT estimate), then runs m targeted PGDs per scene
        in one batch, each pushing one coordinate past one edge (the objective ``e_j`` of that side),
        keeping each one's best iterate; the m candidates of a scene are then scored with the same
        draws and the best is kept. None: one PGD on the joint objective ``loss``. (``loss="deviation"`` is always joint.)
    rank_draws : int or None
        Draws of the exact statistic at the clean input that the ranking of the targets uses
        (default ``4 * select_draws``; the ranking is only as good as this estimate).
    realistic_d_max : float or None
        Also ``||delta_t|| <= realistic_d_max`` metres per step, first two points fixed (position
        noise; exact projection, :mod:`attacks.projection`).
    seed : int
        Seeds the random start, the EOT draws and (offset) the selection draws.
    """

    method = "statistic_pgd"

    def __init__(
        self,
        predictor: Any,
        rho: float | Tensor,
        lower: Any,
        upper: Any,
        *,
        noise: Any = None,
        statistic: str = "percentile",
        p: float = 0.5,
        clip: tuple[Any, Any] | None = None,
        center: Any = None,
        summary: str = "mean",
        k: int | None = None,
        steps: int = 40,
        step_size: float | None = None,
        restarts: int = 1,
        random_start: bool = True,
        eot_draws: int = 64,
        loss: str = "logsumexp",
        temperature: float = 0.1,
        select_draws: int = 256,
        select_every: int = 1,
        targets: int | None = 3,
        rank_draws: int | None = None,
        realistic_d_max: float | None = None,
        seed: int = 0,
    ) -> None:
        owner = "StatisticPGD"
        if not is_smoothed(predictor):
            raise ValueError(
                f"{owner}: expected a smoothed predictor (with draws(scenes, n, k, generator)), got "
                f"{type(predictor).__name__}"
            )
        noise = getattr(predictor, "noise", None) if noise is None else noise
        if noise is None:
            raise ValueError(f"{owner}: no noise model: pass noise= or a predictor with .noise")
        if statistic not in STATISTICS:
            raise ValueError(f"{owner}: statistic must be one of {STATISTICS}, got {statistic!r}")
        if loss not in LOSSES:
            raise ValueError(f"{owner}: loss must be one of {LOSSES}, got {loss!r}")
        if summary not in ("mean", "sample"):
            raise ValueError(f"{owner}: summary must be 'mean' or 'sample', got {summary!r}")
        k = (20 if summary == "mean" else 1) if k is None else check_count(k, "k", owner, 1)
        if summary == "sample" and k != 1:
            raise ValueError(f"{owner}: summary='sample' uses one base sample per draw (k=1), got k={k}")
        if not 0 < float(p) < 1:
            raise ValueError(f"{owner}: expected p in (0, 1), got {p!r}")
        super().__init__(
            predictor,
            noise,
            rho,
            steps=steps,
            step_size=step_size,
            restarts=restarts,
            random_start=random_start,
            eot_draws=eot_draws,
            seed=seed,
            k=k,
            realistic_d_max=realistic_d_max,
        )
        self.lower, self.upper = _as_box(lower, "lower", owner), _as_box(upper, "upper", owner)
        if self.lower.shape != self.upper.shape or bool((self.lower > self.upper).any()):
            raise ValueError(
                f"{owner}: expected lower <= upper of one shape [B, T, 2], got "
                f"{tuple(self.lower.shape)} and {tuple(self.upper.shape)}"
            )
        self.statistic, self.p, self.summary = statistic, float(p), summary
        self.clip = None
        if statistic == "mean":
            if clip is None:
                raise ValueError(
                    f"{owner}: statistic='mean' needs clip=(a, b), the bounded mean's output range"
                )
            a, b = _as_box(clip[0], "clip[0]", owner), _as_box(clip[1], "clip[1]", owner)
            if a.shape != self.lower.shape or b.shape != self.lower.shape or bool((a >= b).any()):
                raise ValueError(
                    f"{owner}: expected clip=(a, b) with a < b, each of shape {tuple(self.lower.shape)}"
                )
            self.clip = (a, b)
        self.center = None if center is None else _as_box(center, "center", owner)
        if self.center is not None and self.center.shape != self.lower.shape:
            raise ValueError(
                f"{owner}: expected center of shape {tuple(self.lower.shape)}, got {tuple(self.center.shape)}"
            )
        self.loss_name = loss
        self.temperature = check_finite_positive(temperature, "temperature", owner)
        self.select_draws = check_count(select_draws, "select_draws", owner, 1)
        self.select_every = check_count(select_every, "select_every", owner, 0)
        self.targets = None if targets is None else check_count(targets, "targets", owner, 1)
        self.rank_draws = (
            4 * self.select_draws if rank_draws is None else check_count(rank_draws, "rank_draws", owner, 1)
        )

    @classmethod
    def from_certificate(
        cls, predictor: Any, certificate: Any, radius_index: int, **kwargs: Any
    ) -> StatisticPGD:
        """The attack on ``certificate``'s box at ``certificate.radii[radius_index]``.

        Reads the method (``"percentile"``: its ``p``; ``"bounded-mean"``: the clipped mean with
        its output range ``per_scene["box_lower" / "box_upper"]``), the summary and k, the box and
        the clean statistic ``center``; ``kwargs`` go to the constructor. Alpha-trimming certifies
        a trimmed mean of the deployment smoother in one accepted box: not supported (ValueError).
        """
        method = certificate.method
        params = dict(certificate.params)
        noise = kwargs.get("noise", getattr(predictor, "noise", None))
        name, sigma = type(noise).__name__, float(getattr(noise, "sigma", math.nan))
        if name != certificate.noise or not math.isclose(sigma, float(certificate.sigma), rel_tol=1e-12):
            raise ValueError(
                f"StatisticPGD.from_certificate: the certificate was computed under {certificate.noise}"
                f"(sigma={certificate.sigma:g}), the attack's noise is {name}(sigma={sigma:g}); the radius "
                f"must be taken under the same noise"
            )
        have, want = (
            describe_denoiser(getattr(predictor, "denoiser", None)),
            getattr(certificate, "denoiser", None),
        )
        if json.dumps(have, sort_keys=True, default=str) != json.dumps(want, sort_keys=True, default=str):
            raise ValueError(
                f"StatisticPGD.from_certificate: the certificate's draws went through denoiser {want!r}, the "
                f"predictor's through {have!r}; attack the smoothed predictor the certificate is about"
            )
        lo, hi = certificate.box(radius_index)
        opts: dict[str, Any] = {
            "summary": params.get("summary", "mean"),
            "k": int(params.get("k", 20)),
            "center": certificate.center,
        }
        if method == "percentile":
            opts.update(statistic="percentile", p=float(params.get("p", 0.5)))
        elif method == "bounded-mean":
            opts.update(
                statistic="mean",
                clip=(certificate.per_scene["box_lower"], certificate.per_scene["box_upper"]),
            )
        else:
            raise ValueError(
                f"StatisticPGD.from_certificate: method {method!r} is not supported "
                f"(percentile and bounded-mean are)"
            )
        opts.update(kwargs)
        return cls(predictor, float(certificate.radii[radius_index]), lo, hi, **opts)

    def config(self) -> dict[str, Any]:
        out = super().config()
        out.pop("loss", None)
        out.pop("eot_mode", None)
        out.update(
            statistic=self.statistic,
            p=self.p,
            summary=self.summary,
            loss=self.loss_name,
            temperature=self.temperature,
            select_draws=self.select_draws,
            select_every=self.select_every,
            targets=self.targets,
        )
        return out

    # ------------------------------------------------------------------ the statistic
    def summaries(self, scenes: Scenes, n: int, generator: torch.Generator) -> Tensor:
        """``z_i = S(f(x + eps_i))`` [B, n, T, 2] from n fresh draws (differentiable)."""
        draws = self.predictor.draws(scenes, n=n, k=self.k, generator=generator)  # [B, n, K, T, 2]
        return draws.mean(dim=2) if self.summary == "mean" else draws[:, :, 0]

    def statistic_of(self, z: Tensor, exact: bool, rows: Tensor | None = None) -> Tensor:
        """The certified statistic [N, T, 2] of summaries ``z [N, n, T, 2]``: the exact estimate
        (order statistic ``ceil(p n)``, clipped mean) or the smooth surrogate (Harrell-Davis).
        ``rows`` [N]: the attacked scene of each row (default: row b is scene b), for the clip range."""
        if self.statistic == "percentile":
            return order_quantile(z, self.p) if exact else soft_quantile(z, self.p)
        a, b = (v.to(z.dtype).to(z.device) for v in self.clip)  # type: ignore[union-attr]
        if rows is not None:
            a, b = a[rows], b[rows]
        return torch.minimum(torch.maximum(z, a[:, None]), b[:, None]).mean(dim=1)

    def _boxes(self, clean: Scenes, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        if self.lower.shape[0] != clean.B:
            raise ValueError(f"StatisticPGD.run: the box has B={self.lower.shape[0]} scenes, got B={clean.B}")
        return self.lower.to(dtype).to(clean.device), self.upper.to(dtype).to(clean.device)

    def eot_objective(
        self, clean: Scenes, geo: WhitenedGeometry, gen: torch.Generator, center: Tensor
    ) -> Callable[[Tensor], Tensor]:
        """The objective ``u -> [B]`` the gradient steps follow: the surrogate statistic of
        ``eot_draws`` fresh draws (from ``gen``) at each call."""
        lo, hi = self._boxes(clean, torch.float64)
        tau = self.temperature

        def objective(u: Tensor) -> Tensor:
            sc = clean.with_target_past(geo.past_of(u).to(clean.past.dtype))
            h = self.statistic_of(self.summaries(sc, self.eot_draws, gen), exact=False).double()
            if h.shape != lo.shape:
                raise ValueError(
                    f"StatisticPGD: the statistic has shape {tuple(h.shape)}, the box {tuple(lo.shape)}"
                )
            if self.loss_name == "deviation":
                return deviation(h, center)
            e = normalised_excursion(h, lo, hi).flatten(1)
            if self.loss_name == "max":
                return e.max(dim=1).values
            return tau * torch.logsumexp(e / tau, dim=1)

        return objective

    def clean_statistic(self, clean: Scenes) -> Tensor:
        """The clean statistic [B, T, 2]: ``center`` if given, else re-estimated from ``select_draws``
        draws at the clean input."""
        if self.center is not None:
            return self.center.double().to(clean.device)
        gen = torch.Generator().manual_seed(self.seed + 3)
        with torch.no_grad():
            return self.statistic_of(self.summaries(clean, self.select_draws, gen), exact=True).double()

    def score(
        self,
        clean: Scenes,
        geo: WhitenedGeometry,
        center: Tensor,
        box: tuple[Tensor, Tensor] | None = None,
        rows: Tensor | None = None,
    ) -> Callable[[Tensor], Tensor]:
        """Selection score ``u -> [B]``: the exact objective of the statistic re-estimated from
        ``select_draws`` draws, the same random numbers for every call (``-inf`` for a scene whose
        whole box is infinite). ``box`` defaults to the attack's box (for ``clean``'s B scenes);
        ``rows`` as in :meth:`statistic_of` for a replicated batch."""
        lo, hi = self._boxes(clean, torch.float64) if box is None else box
        attackable = (torch.isfinite(lo) & torch.isfinite(hi)).flatten(1).any(dim=1)
        gen = torch.Generator().manual_seed(self.seed + 2)

        def score(u: Tensor) -> Tensor:
            gen.manual_seed(self.seed + 2)
            sc = clean.with_target_past(geo.past_of(u.detach()).to(clean.past.dtype))
            with torch.no_grad():
                h = self.statistic_of(
                    self.summaries(sc, self.select_draws, gen), exact=True, rows=rows
                ).double()
            if self.loss_name == "deviation":
                return deviation(h, center)
            e = normalised_excursion(h, lo, hi).flatten(1).max(dim=1).values
            return torch.where(attackable, e, torch.full_like(e, -math.inf))

        return score

    def target_reach(self, clean: Scenes, geo: WhitenedGeometry, gen: torch.Generator) -> Tensor:
        """First-order reach [B, 2q] of each coordinate-side at the clean input: ``e_j + rho ||grad_u e_j||``
        (upper sides first, then lower; ``-inf`` where the box is infinite). ``e_j`` from the exact
        statistic of ``rank_draws`` draws, the gradients (q = 2T of them) from the surrogate
        statistic of ``eot_draws`` draws."""
        lo, hi = (v.flatten(1) for v in self._boxes(clean, torch.float64))
        sel = torch.Generator().manual_seed(self.seed + 4)
        with torch.no_grad():
            h = self.statistic_of(self.summaries(clean, self.rank_draws, sel), exact=True).double().flatten(1)
        u = torch.zeros((clean.B, clean.H, 2), dtype=torch.float64, device=clean.device, requires_grad=True)
        sc = clean.with_target_past(geo.past_of(u).to(clean.past.dtype))
        hs = (
            self.statistic_of(self.summaries(sc, self.eot_draws, gen), exact=False).double().flatten(1)
        )  # [B, q]
        q = hs.shape[1]
        norms = []
        for j in range(q):
            (g,) = torch.autograd.grad(hs[:, j].sum(), u, retain_graph=j < q - 1, allow_unused=True)
            g = torch.zeros_like(u) if g is None else torch.where(geo.mask, g, torch.zeros_like(g))
            norms.append(torch.linalg.vector_norm(g.flatten(1), dim=1))
        gn = torch.stack(norms, dim=1).detach()  # [B, q]
        half = (hi - lo) / 2
        ok = torch.isfinite(lo) & torch.isfinite(hi) & (half > 0)
        half = torch.where(ok, half, torch.ones_like(half))
        reach = geo.rho[:, None] * gn / half
        up = torch.where(ok, (h - torch.where(ok, hi, 0)) / half + reach, -math.inf)
        down = torch.where(ok, (torch.where(ok, lo, 0) - h) / half + reach, -math.inf)
        return torch.cat([up, down], dim=1)

    def _search(self, clean: Scenes, geo: WhitenedGeometry, gen: torch.Generator) -> PGDOutput:
        center = self.clean_statistic(clean)
        common: dict[str, Any] = {
            "steps": self.steps,
            "step_size": self.step_size,
            "restarts": self.restarts,
            "random_start": self.random_start,
            "generator": gen,
            "device": clean.device,
            "score_every": self.select_every,
        }
        if self.targets is None or self.loss_name == "deviation":
            return pgd(
                self.eot_objective(clean, geo, gen, center),
                (clean.B, clean.H, 2),
                geo.rho,
                mask=geo.mask,
                project=geo.project,
                score_fn=self.score(clean, geo, center),
                **common,
            )
        B, H, m = clean.B, clean.H, self.targets
        with torch.enable_grad():
            reach = self.target_reach(clean, geo, gen)
        m = min(m, reach.shape[1])
        picked = torch.topk(reach, m, dim=1).indices.reshape(-1)  # [B * m], scene-major
        rep = clean.repeat(m)
        geo_r = WhitenedGeometry(
            self.noise, rep, geo.rho.repeat_interleave(m), self.realistic_d_max, type(self).__name__
        )
        lo, hi = (v.repeat_interleave(m, dim=0) for v in self._boxes(clean, torch.float64))
        center_r = center.repeat_interleave(m, dim=0)
        q = lo[0].numel()
        side, coord = picked // q, picked % q
        rows = torch.arange(B * m, device=clean.device)
        scene_of = torch.arange(B, device=clean.device).repeat_interleave(m)

        def targeted(u: Tensor) -> Tensor:
            sc = rep.with_target_past(geo_r.past_of(u).to(rep.past.dtype))
            h = self.statistic_of(
                self.summaries(sc, self.eot_draws, gen), exact=False, rows=scene_of
            ).double()
            hj = h.flatten(1)[rows, coord]
            loj, hij = lo.flatten(1)[rows, coord], hi.flatten(1)[rows, coord]
            half = (hij - loj) / 2
            ok = torch.isfinite(loj) & torch.isfinite(hij) & (half > 0)
            half = torch.where(ok, half, torch.ones_like(half))
            e = torch.where(side == 0, hj - torch.where(ok, hij, 0), torch.where(ok, loj, 0) - hj) / half
            return torch.where(ok, e, torch.full_like(e, _EXCLUDED))

        out = pgd(
            targeted,
            (B * m, H, 2),
            geo_r.rho,
            mask=geo_r.mask,
            project=geo_r.project,
            score_fn=self.score(rep, geo_r, center_r, (lo, hi), rows=scene_of),
            **common,
        )
        # the m candidates of each scene compared with the same draws (the B-scene scorer, one call
        # per candidate): rows of the replicated batch saw different noise, so their own scores
        # would favour the luckiest row rather than the best one
        us = out.u.view(B, m, H, 2)
        final = self.score(clean, geo, center)
        score = torch.stack([final(us[:, i]) for i in range(m)], dim=1)  # [B, m]
        best = score.argmax(dim=1)  # ties: the first (the highest reach)
        b = torch.arange(B, device=clean.device)
        hist = out.history.view(-1, B, m)[:, b.cpu(), best.cpu()]
        return PGDOutput(
            us[b, best], score[b, best], hist, out.best_iteration.view(B, m)[b.cpu(), best.cpu()]
        )
