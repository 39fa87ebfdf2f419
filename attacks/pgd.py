"""Projected gradient ascent in the whitened L2 ball of a noise model (DESIGN 5 and 8).

The attack that matches a certificate's radius: it searches perturbations ``delta`` of the
target's past with ``||delta||_w <= rho`` for the noise model that defines the certificate.

Coordinates. A noise model ``noise`` maps a past to its own coordinates
(``noise.to_coords(scenes, past) -> [B, H, 2]``: positions for position noise; initial state and
controls for control noise) and back (``noise.from_coords``), with per-coordinate noise stds
``s = noise.stds(scenes)``. The attack optimises whitened coordinates ``u [B, H, 2]``:

    past(u) = x + from_coords(c + s * u) - from_coords(c),   c = to_coords(x),

so ``||delta||_w = ||u||_2`` exactly (position noise: ``delta = sigma * u``, a Euclidean ball of
radius ``rho * sigma`` metres) and the ball is Euclidean in ``u``; coordinates with ``s = 0``
carry no noise, any change there has infinite whitened norm, so they are held at 0. Zero ``u``
returns ``x`` exactly.

Functional core (advertorch's ``perturb_iterative`` shape): :func:`perturb_iterative` runs
normalised-L2 gradient ascent steps ``u <- P(u + eta g / ||g||)`` on any per-scene objective
``loss_fn(u) -> [B]``; :func:`project_l2_ball` is the exact projection ``P``; :func:`pgd` adds a
uniform random start in the ball and restarts, keeping the per-scene best.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import torch
from torch import Tensor

from attacks.checks import check_count, check_finite_positive
from attacks.eot import check_mode, expected_loss, is_smoothed
from attacks.losses import AttackLoss, make_loss
from attacks.projection import project_realistic
from attacks.result import AttackResult, Feasibility, attack_norms
from smoothing.noise import PositionNoise
from trajectories.metrics import ade
from trajectories.predictors.base import evaluation_mode
from trajectories.scene import Scenes

__all__ = [
    "PGDOutput",
    "WhitenedGeometry",
    "WhitenedL2PGD",
    "perturb_iterative",
    "pgd",
    "project_l2_ball",
    "random_in_ball",
]


def _per_scene(value: float | Tensor, B: int, like: Tensor) -> Tensor:
    r = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    if r.dim() == 0:
        r = r.expand(B)
    if r.shape != (B,):
        raise ValueError(f"expected a scalar or a tensor of shape [B={B}], got {tuple(r.shape)}")
    return r


def _norm(u: Tensor) -> Tensor:
    return torch.linalg.vector_norm(u.flatten(1), dim=1)


def project_l2_ball(u: Tensor, rho: float | Tensor, mask: Tensor | None = None) -> Tensor:
    """Exact Euclidean projection of each ``u[b]`` onto ``{v : ||v||_2 <= rho_b, v = 0 off mask}``.

    ``u [B, ...]``, ``rho`` scalar or [B] (>= 0), ``mask`` bool like ``u`` (True = free coordinate).
    A point already inside the ball (with zeros off the mask) is returned unchanged (bitwise).
    """
    if mask is not None:
        u = torch.where(mask, u, torch.zeros_like(u))
    r = _per_scene(rho, u.shape[0], u)
    if bool((r < 0).any()):
        raise ValueError(f"project_l2_ball: expected rho >= 0, got min {float(r.min())}")
    n = _norm(u)
    shape = (-1,) + (1,) * (u.dim() - 1)
    scaled = u * (r / torch.where(n > 0, n, torch.ones_like(n))).view(shape)
    return torch.where((n <= r).view(shape), u, scaled)


def random_in_ball(
    shape: tuple[int, ...],
    rho: float | Tensor,
    mask: Tensor | None = None,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """Uniform samples in the ball ``||v||_2 <= rho_b`` over the free coordinates, [B, ...]."""
    z = torch.randn(shape, generator=generator, dtype=dtype)
    if mask is not None:
        mask = mask.cpu()
        z = torch.where(mask, z, torch.zeros_like(z))
        dims = mask.flatten(1).sum(dim=1).to(dtype)
    else:
        dims = torch.full((shape[0],), float(math.prod(shape[1:])), dtype=dtype)
    r = _per_scene(rho, shape[0], z.new_zeros(())).to(dtype).cpu()
    radius = r * torch.rand(shape[0], generator=generator, dtype=dtype) ** (1.0 / dims.clamp(min=1))
    n = _norm(z)
    out = z * (radius / torch.where(n > 0, n, torch.ones_like(n))).view((-1,) + (1,) * (len(shape) - 1))
    return project_l2_ball(out, r, mask)


def perturb_iterative(
    u0: Tensor,
    loss_fn: Callable[[Tensor], Tensor],
    steps: int,
    step_size: float | Tensor,
    rho: float | Tensor,
    mask: Tensor | None = None,
    project: Callable[[Tensor], Tensor] | None = None,
    on_step: Callable[[int, Tensor], None] | None = None,
) -> tuple[Tensor, Tensor]:
    """Normalised-L2 projected gradient ascent from ``u0 [B, ...]`` on ``loss_fn(u) -> [B]``.

    Each step: ``u <- P(u + step_size * g / ||g||)`` with ``g`` the gradient of
    ``sum_b loss_fn(u)_b`` (scenes are independent) and ``P`` = ``project`` (a map ``[B, ...] ->
    [B, ...]`` onto the feasible set, e.g. :func:`attacks.projection.project_realistic`), by default
    :func:`project_l2_ball` with ``rho`` and ``mask``. Scenes whose loss or gradient is non-finite
    do not move in that step. ``on_step(m, u)``, if given, is called with each new iterate (m = 1 ..
    steps; e.g. to keep the best iterate). Returns the final ``u`` and the loss history [steps, B]
    (the loss at the iterate each step started from).
    """
    B = u0.shape[0]
    eta = _per_scene(step_size, B, u0)
    shape = (-1,) + (1,) * (u0.dim() - 1)
    proj = project if project is not None else (lambda v: project_l2_ball(v, rho, mask))
    u = proj(u0.detach())
    history = torch.full((steps, B), math.nan, dtype=u0.dtype)
    for m in range(steps):
        v = u.clone().requires_grad_(True)
        loss = loss_fn(v)
        finite = torch.isfinite(loss)
        total = torch.where(finite, loss, torch.zeros_like(loss)).sum()
        (g,) = torch.autograd.grad(total, v, allow_unused=True)
        if g is None:
            g = torch.zeros_like(v)
        if mask is not None:
            g = torch.where(mask, g, torch.zeros_like(g))
        ok = finite & torch.isfinite(g).flatten(1).all(dim=1)
        g = torch.where(ok.view(shape), g, torch.zeros_like(g))
        n = _norm(g)
        step = g * (eta / torch.where(n > 0, n, torch.ones_like(n))).view(shape)
        history[m] = loss.detach().to(history.dtype).cpu()
        u = proj(u + step).detach()
        if on_step is not None:
            on_step(m + 1, u)
    return u, history


class PGDOutput(NamedTuple):
    """What :func:`pgd` returns: the kept iterate ``u [B, ...]``, its ``score [B]``, the loss history
    [steps, B] of the restart it came from and ``best_iteration [B]`` (the step it was reached at)."""

    u: Tensor
    score: Tensor
    history: Tensor
    best_iteration: Tensor


def pgd(
    loss_fn: Callable[[Tensor], Tensor],
    shape: tuple[int, ...],
    rho: float | Tensor,
    steps: int = 40,
    step_size: float | Tensor | None = None,
    restarts: int = 1,
    random_start: bool = True,
    mask: Tensor | None = None,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str = "cpu",
    project: Callable[[Tensor], Tensor] | None = None,
    score_fn: Callable[[Tensor], Tensor] | None = None,
    score_every: int = 0,
) -> PGDOutput:
    """PGD with restarts in the ball ``||u||_2 <= rho`` (free coordinates ``mask``), maximising ``loss_fn``.

    ``step_size=None`` uses ``2.5 * rho / steps`` (Madry et al.). Each restart starts uniformly in
    the ball (``random_start``; otherwise at 0; then ``project``-ed when given), runs
    :func:`perturb_iterative` (with ``project``) and is scored by ``score_fn`` (default
    ``loss_fn``, evaluated without gradients): ``score_every = 0`` scores the final iterate of each
    restart only; ``score_every = s > 0`` scores the starting point, every s-th iterate and the
    last one. Per scene the best-scoring iterate over all restarts is kept (ties: the earlier).
    Returns a :class:`PGDOutput`.
    """
    if steps < 0 or restarts < 1 or score_every < 0:
        raise ValueError(
            f"pgd: expected steps >= 0, restarts >= 1 and score_every >= 0, got steps={steps}, "
            f"restarts={restarts}, score_every={score_every}"
        )
    B = shape[0]
    view = (-1,) + (1,) * (len(shape) - 1)
    r = _per_scene(rho, B, torch.zeros((), dtype=dtype, device=device))
    eta = 2.5 * r / max(steps, 1) if step_size is None else _per_scene(step_size, B, r)
    score_of = score_fn if score_fn is not None else loss_fn
    best_u = torch.zeros(shape, dtype=dtype, device=device)
    best = torch.full((B,), -math.inf, dtype=dtype, device=device)
    best_it = torch.zeros(B, dtype=torch.long)
    best_hist = torch.full((steps, B), math.nan, dtype=dtype)

    def consider(m: int, u: Tensor) -> Tensor:
        nonlocal best_u, best, best_it
        with torch.no_grad():
            sc = score_of(u).detach().to(dtype)
        sc = torch.where(torch.isfinite(sc), sc, torch.full_like(sc, -math.inf))
        better = sc > best
        best_u = torch.where(better.view(view), u.detach(), best_u)
        best = torch.where(better, sc, best)
        best_it = torch.where(better.cpu(), torch.full_like(best_it, m), best_it)
        return better.cpu()

    for _ in range(restarts):
        if random_start:
            u0 = random_in_ball(shape, r, mask, generator=generator, dtype=dtype).to(device)
        else:
            u0 = torch.zeros(shape, dtype=dtype, device=device)
        if project is not None:
            u0 = project(u0)
        from_here = torch.zeros(B, dtype=torch.bool)

        def on_step(m: int, u: Tensor) -> None:
            nonlocal from_here
            if score_every and (m % score_every == 0 or m == steps):
                from_here |= consider(m, u)

        if score_every:
            from_here |= consider(0, u0)
        u, hist = perturb_iterative(
            u0, loss_fn, steps, eta, r, mask, project=project, on_step=on_step if score_every else None
        )
        if not score_every:
            from_here |= consider(steps, u)
        best_hist[:, from_here] = hist[:, from_here].to(dtype)
    return PGDOutput(best_u, best, best_hist, best_it)


class WhitenedGeometry:
    """Whitened coordinates of one batch (float64) for the attacks in the ball ``||delta||_w <= rho``.

    ``past_of(u)`` = ``x + from_coords(c + s * u) - from_coords(c)`` (exactly x at u = 0), ``mask``
    the coordinates that carry noise, ``project(u)`` the exact projection onto the feasible set:
    the ball, intersected with the per-step bound ``||delta_t|| <= d_max`` and the first two points
    fixed when ``realistic_d_max`` is given (position noise only: there ``delta = sigma u`` and the
    set is the second-order cone of :mod:`attacks.projection`). ``repair(u)`` runs the final check
    and shrinks (then resets) scenes that fail it (see :meth:`repair`).
    """

    def __init__(
        self, noise: Any, clean: Scenes, rho: float | Tensor, realistic_d_max: float | None, owner: str
    ) -> None:
        B, H = clean.B, clean.H
        self.noise, self.owner, self.dtype = noise, owner, clean.past.dtype
        self.clean = clean
        self.clean64 = dataclasses.replace(clean, past=clean.past.double(), future=clean.future.double())
        self.x64 = self.clean64.target_past
        with torch.no_grad():
            self.c = noise.to_coords(self.clean64, self.x64).detach()
            self.s = noise.stds(self.clean64).detach().double()
            self.base = noise.from_coords(self.clean64, self.c).detach()
        if self.c.shape != (B, H, 2) or self.s.shape != (B, H, 2):
            raise ValueError(
                f"{owner}: noise coordinates {tuple(self.c.shape)} / stds {tuple(self.s.shape)}, "
                f"expected [B={B}, H={H}, 2]"
            )
        self.mask = self.s > 0
        self.rho = _per_scene(rho, B, torch.zeros((), dtype=torch.float64, device=clean.device))
        self.d_max = realistic_d_max
        if realistic_d_max is not None:
            if not isinstance(noise, PositionNoise):
                raise ValueError(
                    f"{owner}: realistic_d_max needs position noise (delta = sigma * u, so the per-step "
                    f"bound is a cone in the attack's coordinates), got {noise!r}"
                )
            if float(noise.sigma) <= 0:
                raise ValueError(f"{owner}: realistic_d_max needs a nonzero noise, got {noise!r}")
            if H < 3:
                raise ValueError(
                    f"{owner}: realistic_d_max fixes the first two points; needs H >= 3, got {H}"
                )
            self.d_u = realistic_d_max / float(noise.sigma)  # the per-step bound in whitened units

    def past_of(self, u: Tensor) -> Tensor:
        """Perturbed past in float64 [B, H, 2] (exactly x when u = 0)."""
        return self.x64 + (self.noise.from_coords(self.clean64, self.c + self.s * u) - self.base)

    def project(self, u: Tensor) -> Tensor:
        """Exact projection of ``u [B, H, 2]`` onto the feasible set (whitened units)."""
        if self.d_max is None:
            return project_l2_ball(u, self.rho, self.mask)
        return project_realistic(u, self.rho, self.d_u, fixed=2)

    def store(self, exact: Tensor) -> Tensor:
        """The perturbed past ``exact`` [B, H, 2] (float64) in the scene dtype, each coordinate rounded
        towards the clean past (never away from it: ``|stored - x| <= |exact - x|`` per coordinate,
        so the rounding of world coordinates, e.g. 1e-4 m in float32 at 1.4 km, cannot push a
        position-noise perturbation out of its ball)."""
        stored = exact.to(self.dtype)
        if self.dtype == torch.float64:
            return stored
        clean = self.clean.target_past.detach().to(self.dtype)
        away = (stored.double() - self.x64).abs() > (exact - self.x64).abs()
        return torch.where(away, torch.nextafter(stored, clean), stored)

    def check(self, u: Tensor) -> tuple[Tensor, Tensor]:
        """Stored (scene dtype) perturbed past and whether it violates a constraint, up to its rounding."""
        rho = self.rho
        with torch.no_grad():
            exact = self.past_of(u)
            stored = self.store(exact)
            wn = self.noise.whitened_norm(self.clean64, stored.double())
            # rounding to the scene dtype moves the point by err: ||delta||_w <= rho + ||err||_w
            w_err = self.noise.whitened_norm(self.clean64, self.x64 + (stored.double() - exact))
            w_err = torch.where(torch.isfinite(w_err), w_err, torch.zeros_like(w_err))
            ok = torch.isfinite(wn) & (wn <= rho + w_err + 1e-6 * (1 + rho))
            if self.d_max is not None:
                delta = stored.double() - self.x64
                step = torch.linalg.vector_norm(delta, dim=-1)
                tol = 1e-6 * (1 + self.d_max) + 8 * torch.finfo(self.dtype).eps * self.x64.abs().amax(-1)
                ok &= (step <= self.d_max + tol).all(dim=1) & (delta[:, :2] == 0).flatten(1).all(dim=1)
        return stored, ~ok

    def repair(self, u: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(u, violated, resets, final_violations)``: counted, never silently kept. Scenes that fail
        the check are shrunk towards 0 (nonlinear coordinates, e.g. the unicycle, round-trip only
        approximately) and reset to 0 when no shrunk point passes."""
        _, violated = self.check(u)
        final = violated
        resets = torch.zeros_like(violated)
        for factor in (1 - 1e-6, 1 - 1e-4, 0.99, 0.9, 0.5, 0.0):
            if not final.any():
                break
            shrunk = torch.where(final[:, None, None], u * factor, u)
            _, still = self.check(shrunk)
            u = torch.where((final & ~still)[:, None, None], shrunk, u)
            resets |= final & ~still & (factor == 0.0)
            final = final & still
        u = self._snap(u)
        _, final = self.check(u)
        return u, violated, resets, final

    def _snap(self, u: Tensor) -> Tensor:
        """Shrink by a few ulps the scenes whose stored perturbation's whitened norm rounds above rho,
        so that an attack at a grid radius is covered by that radius (the check is exact there)."""
        factors = (1 - 1e-12, 1 - 1e-9, 1 - 1e-7, 1 - 1e-6, 1 - 1e-5, 1 - 1e-4, 1 - 1e-3, 0.99, 0.9, 0.5, 0.0)
        for factor in factors:  # ends inside: at factor 0 the stored past is the clean one
            with torch.no_grad():
                stored = self.store(self.past_of(u))
                over = self.noise.whitened_norm(self.clean64, stored.double()) > self.rho
            if not bool(over.any()):
                break
            u = torch.where(over[:, None, None], u * factor, u)
        return u

    def feasibility(self, violated: Tensor, resets: Tensor, final: Tensor) -> Feasibility:
        zeros = torch.zeros(violated.shape[0], dtype=torch.long)
        limits = {"rho": float(self.rho.max()), "rho_min": float(self.rho.min())}
        if self.d_max is not None:
            limits["d_max"] = float(self.d_max)
        return Feasibility(
            constraint="whitened_l2" if self.d_max is None else "whitened_l2+displacement",
            limits=limits,
            violated=violated.cpu(),
            retries=zeros,
            resets=resets.cpu(),
            backtracks=zeros.clone(),
            final_violations=final.cpu(),
        )


class WhitenedL2PGD:
    """PGD on the target's past in the whitened L2 ball ``||delta||_w <= rho`` of ``noise``.

    Parameters
    ----------
    predictor : Predictor or SmoothedPredictor
        Attacked model; a smoothed one is attacked through EOT over ``eot_draws`` draws per step.
    noise : smoothing noise model
        Provides ``to_coords``, ``from_coords``, ``stds`` and ``whitened_norm`` (DESIGN 5).
    rho : float or Tensor [B]
        Whitened radius (position noise: ``rho * sigma`` metres per scene in L2 over all steps).
    steps, step_size, restarts, random_start
        See :func:`pgd`; ``step_size`` is in whitened units.
    loss : AttackLoss | str | None
        Objective to maximise (default ``"ade_truth"``; ``"ade_clean"``, or e.g.
        ``OutputCoordinate(t, d, sign)`` for certificate checks).
    k : int
        Prediction samples per evaluation.
    eot_mode : "aggregate" | "per_draw"
        Objective over the smoothing draws of a smoothed predictor (:mod:`attacks.eot`).
    seed : int
        Seeds the random start and the predictor's (and smoothing's) sampling.
    realistic_d_max : float or None
        Restrict to realistic perturbations: also ``||delta_t||_2 <= realistic_d_max`` metres per
        step with the first two observed points fixed (position noise only); every step projects
        exactly onto that second-order cone (:func:`attacks.projection.project_realistic`).
    """

    method = "whitened_l2_pgd"

    def __init__(
        self,
        predictor: Any,
        noise: Any,
        rho: float | Tensor,
        steps: int = 40,
        step_size: float | None = None,
        restarts: int = 1,
        random_start: bool = True,
        loss: AttackLoss | str | None = None,
        eot_draws: int = 8,
        seed: int = 0,
        k: int = 20,
        eot_mode: str = "aggregate",
        realistic_d_max: float | None = None,
    ) -> None:
        owner = type(self).__name__
        r = torch.as_tensor(rho, dtype=torch.float64)
        if bool((r < 0).any()) or not bool(torch.isfinite(r).all()):
            raise ValueError(f"{owner}: expected finite rho >= 0, got {rho!r}")
        self.steps = check_count(steps, "steps", owner, 0)
        self.restarts = check_count(restarts, "restarts", owner, 1)
        self.eot_draws = check_count(eot_draws, "eot_draws", owner, 1)
        self.k = check_count(k, "k", owner, 1)
        if step_size is not None:
            step_size = check_finite_positive(step_size, "step_size", owner)
        self.realistic_d_max = (
            None
            if realistic_d_max is None
            else check_finite_positive(realistic_d_max, "realistic_d_max", owner, unit="(metres)")
        )
        self.predictor, self.noise, self.rho = predictor, noise, rho
        self.step_size = step_size
        self.random_start = bool(random_start)
        self.seed = int(seed)
        self.loss = make_loss(loss)
        self.eot_mode = check_mode(eot_mode)

    def config(self) -> dict[str, Any]:
        rho = self.rho.tolist() if isinstance(self.rho, Tensor) else float(self.rho)
        return {
            "rho": rho,
            "steps": self.steps,
            "step_size": self.step_size,
            "restarts": self.restarts,
            "random_start": self.random_start,
            "eot_draws": self.eot_draws,
            "eot_mode": self.eot_mode,
            "seed": self.seed,
            "k": self.k,
            "loss": self.loss.config(),
            "noise": repr(self.noise),
            "adaptive": is_smoothed(self.predictor),
            "realistic_d_max": self.realistic_d_max,
        }

    def run(self, scenes: Scenes) -> AttackResult:
        if not isinstance(scenes, Scenes):
            raise ValueError(f"{type(self).__name__}.run: expected Scenes, got {type(scenes).__name__}")
        with evaluation_mode(self.predictor):
            return self._run(scenes.detach())

    def _objective(
        self, clean: Scenes, geo: WhitenedGeometry, gen: torch.Generator
    ) -> Callable[[Tensor], Tensor]:
        """The per-scene objective ``u -> [B]`` to maximise (EOT over ``eot_draws`` draws)."""
        loss_fn = self.loss.prepare(self.predictor, clean, self.k, generator=gen)

        def objective(u: Tensor) -> Tensor:
            sc = clean.with_target_past(geo.past_of(u).to(clean.past.dtype))
            return expected_loss(self.predictor, sc, loss_fn, self.k, self.eot_draws, gen, mode=self.eot_mode)

        return objective

    def _search(self, clean: Scenes, geo: WhitenedGeometry, gen: torch.Generator) -> PGDOutput:
        return pgd(
            self._objective(clean, geo, gen),
            (clean.B, clean.H, 2),
            geo.rho,
            steps=self.steps,
            step_size=self.step_size,
            restarts=self.restarts,
            random_start=self.random_start,
            mask=geo.mask,
            generator=gen,
            device=clean.device,
            project=geo.project,
        )

    def _run(self, clean: Scenes) -> AttackResult:
        gen = torch.Generator().manual_seed(self.seed)
        geo = WhitenedGeometry(self.noise, clean, self.rho, self.realistic_d_max, type(self).__name__)
        out = self._search(clean, geo, gen)
        u, violated, resets, final = geo.repair(out.u)
        stored, _ = geo.check(u)
        attacked = clean.with_target_past(stored).detach()
        best_it = torch.where(resets.cpu(), torch.full_like(out.best_iteration, -1), out.best_iteration)
        eval_gen = torch.Generator().manual_seed(self.seed + 1)
        with torch.no_grad():
            clean_ade = ade(self.predictor.sample(clean, self.k, generator=eval_gen), clean.target_future)
            eval_gen.manual_seed(self.seed + 1)
            att_ade = ade(self.predictor.sample(attacked, self.k, generator=eval_gen), attacked.target_future)
        delta = attacked.target_past - clean.target_past
        whitened, projected = attack_norms(self.predictor, self.noise, clean, attacked.target_past)
        return AttackResult(
            scenes=attacked,
            clean=clean,
            delta=delta,
            loss_history=out.history.to(clean.past.dtype),
            ade=att_ade,
            clean_ade=clean_ade,
            max_displacement=torch.linalg.vector_norm(delta, dim=-1).max(dim=-1).values,
            feasibility=geo.feasibility(violated, resets, final),
            future_delta=None,
            method=self.method,
            params=self.config(),
            iterations=self.steps,
            best_iteration=best_it,
            score=out.score.detach().cpu(),
            whitened=whitened,
            projected=projected,
        )
