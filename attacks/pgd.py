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
from typing import Any

import torch
from torch import Tensor

from attacks.eot import check_mode, expected_loss, is_smoothed
from attacks.losses import AttackLoss, make_loss
from attacks.result import AttackResult, Feasibility
from trajectories.metrics import ade
from trajectories.predictors.base import evaluation_mode
from trajectories.scene import Scenes

__all__ = ["WhitenedL2PGD", "perturb_iterative", "pgd", "project_l2_ball", "random_in_ball"]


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
    shape: tuple[int, ...], rho: float | Tensor, mask: Tensor | None = None,
    generator: torch.Generator | None = None, dtype: torch.dtype = torch.float64,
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
) -> tuple[Tensor, Tensor]:
    """Normalised-L2 projected gradient ascent from ``u0 [B, ...]`` on ``loss_fn(u) -> [B]``.

    Each step: ``u <- project_l2_ball(u + step_size * g / ||g||, rho, mask)`` with ``g`` the
    gradient of ``sum_b loss_fn(u)_b`` (scenes are independent). Scenes whose loss or gradient is
    non-finite do not move in that step. Returns the final ``u`` and the loss history [steps, B]
    (the loss at the iterate each step started from).
    """
    B = u0.shape[0]
    eta = _per_scene(step_size, B, u0)
    shape = (-1,) + (1,) * (u0.dim() - 1)
    u = project_l2_ball(u0.detach(), rho, mask)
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
        u = project_l2_ball(u + step, rho, mask)
    return u, history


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
) -> tuple[Tensor, Tensor, Tensor]:
    """PGD with restarts in the ball ``||u||_2 <= rho`` (free coordinates ``mask``), maximising ``loss_fn``.

    ``step_size=None`` uses ``2.5 * rho / steps`` (Madry et al.). Each restart starts uniformly in
    the ball (``random_start``; otherwise at 0), runs :func:`perturb_iterative` and is scored by one
    more evaluation of ``loss_fn`` at its final iterate; per scene the best restart is kept.
    Returns ``u [B, ...]``, its score [B] and the loss history of the kept restart [steps, B].
    """
    if steps < 0 or restarts < 1:
        raise ValueError(
            f"pgd: expected steps >= 0 and restarts >= 1, got steps={steps}, restarts={restarts}"
        )
    B = shape[0]
    r = _per_scene(rho, B, torch.zeros((), dtype=dtype, device=device))
    eta = 2.5 * r / max(steps, 1) if step_size is None else _per_scene(step_size, B, r)
    best_u = torch.zeros(shape, dtype=dtype, device=device)
    best = torch.full((B,), -math.inf, dtype=dtype, device=device)
    best_hist = torch.full((steps, B), math.nan, dtype=dtype)
    for _ in range(restarts):
        if random_start:
            u0 = random_in_ball(shape, r, mask, generator=generator, dtype=dtype).to(device)
        else:
            u0 = torch.zeros(shape, dtype=dtype, device=device)
        u, hist = perturb_iterative(u0, loss_fn, steps, eta, r, mask)
        with torch.no_grad():
            score = loss_fn(u).detach().to(dtype)
        score = torch.where(torch.isfinite(score), score, torch.full_like(score, -math.inf))
        better = score > best
        best_u = torch.where(better.view((-1,) + (1,) * (len(shape) - 1)), u, best_u)
        best = torch.where(better, score, best)
        best_hist[:, better.cpu()] = hist[:, better.cpu()].to(dtype)
    return best_u, best, best_hist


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
    ) -> None:
        r = torch.as_tensor(rho, dtype=torch.float64)
        if bool((r < 0).any()) or not bool(torch.isfinite(r).all()):
            raise ValueError(f"WhitenedL2PGD: expected finite rho >= 0, got {rho!r}")
        if steps < 0 or restarts < 1 or eot_draws < 1 or k < 1:
            raise ValueError(
                f"WhitenedL2PGD: expected steps >= 0, restarts >= 1, eot_draws >= 1, k >= 1; got "
                f"steps={steps}, restarts={restarts}, eot_draws={eot_draws}, k={k}"
            )
        if step_size is not None and not step_size > 0:
            raise ValueError(f"WhitenedL2PGD: expected step_size > 0 or None, got {step_size!r}")
        self.predictor, self.noise, self.rho = predictor, noise, rho
        self.steps, self.step_size, self.restarts = int(steps), step_size, int(restarts)
        self.random_start, self.eot_draws = bool(random_start), int(eot_draws)
        self.seed, self.k = int(seed), int(k)
        self.loss = make_loss(loss)
        self.eot_mode = check_mode(eot_mode)

    def config(self) -> dict[str, Any]:
        rho = self.rho.tolist() if isinstance(self.rho, Tensor) else float(self.rho)
        return {
            "rho": rho, "steps": self.steps, "step_size": self.step_size, "restarts": self.restarts,
            "random_start": self.random_start, "eot_draws": self.eot_draws,
            "eot_mode": self.eot_mode, "seed": self.seed, "k": self.k,
            "loss": self.loss.config(), "noise": repr(self.noise), "adaptive": is_smoothed(self.predictor),
        }

    def run(self, scenes: Scenes) -> AttackResult:
        if not isinstance(scenes, Scenes):
            raise ValueError(f"WhitenedL2PGD.run: expected Scenes, got {type(scenes).__name__}")
        with evaluation_mode(self.predictor):
            return self._run(scenes.detach())

    def _run(self, clean: Scenes) -> AttackResult:
        B, H = clean.B, clean.H
        dtype = clean.past.dtype
        gen = torch.Generator().manual_seed(self.seed)
        # the geometry (coordinates, projection, final check) is done in float64
        clean64 = dataclasses.replace(clean, past=clean.past.double(), future=clean.future.double())
        x64 = clean64.target_past
        with torch.no_grad():
            c = self.noise.to_coords(clean64, x64).detach()
            s = self.noise.stds(clean64).detach().double()
            base = self.noise.from_coords(clean64, c).detach()
        if c.shape != (B, H, 2) or s.shape != (B, H, 2):
            raise ValueError(
                f"WhitenedL2PGD: noise coordinates {tuple(c.shape)} / stds {tuple(s.shape)}, "
                f"expected [B={B}, H={H}, 2]"
            )
        mask = s > 0
        rho = _per_scene(self.rho, B, torch.zeros((), dtype=torch.float64, device=clean.device))
        loss_fn = self.loss.prepare(self.predictor, clean, self.k, generator=gen)

        def past_of(u: Tensor) -> Tensor:
            """Perturbed past in float64 (exactly x when u = 0)."""
            return x64 + (self.noise.from_coords(clean64, c + s * u) - base)

        def objective(u: Tensor) -> Tensor:
            sc = clean.with_target_past(past_of(u).to(dtype))
            return expected_loss(self.predictor, sc, loss_fn, self.k, self.eot_draws, gen,
                                 mode=self.eot_mode)

        u, _, history = pgd(
            objective, (B, H, 2), rho, steps=self.steps, step_size=self.step_size, restarts=self.restarts,
            random_start=self.random_start, mask=mask, generator=gen, device=clean.device,
        )

        def check(u: Tensor) -> tuple[Tensor, Tensor]:
            """Stored (scene dtype) perturbed past and whether ||delta||_w <= rho, up to its rounding."""
            with torch.no_grad():
                exact = past_of(u)
                stored = exact.to(dtype)
                wn = self.noise.whitened_norm(clean64, stored.double())
                # rounding to the scene dtype moves the point by err: ||delta||_w <= rho + ||err||_w
                w_err = self.noise.whitened_norm(clean64, x64 + (stored.double() - exact))
                w_err = torch.where(torch.isfinite(w_err), w_err, torch.zeros_like(w_err))
                ok = torch.isfinite(wn) & (wn <= rho + w_err + 1e-6 * (1 + rho))
            return stored, ~ok

        stored, violated = check(u)
        final_violations = violated
        # counted, never silently kept: shrink towards 0 (nonlinear coordinates, e.g. the unicycle,
        # round-trip only approximately) and reset to 0 when no shrunk point passes
        resets = torch.zeros_like(violated)
        for factor in (1 - 1e-6, 1 - 1e-4, 0.99, 0.9, 0.5, 0.0):
            if not final_violations.any():
                break
            shrunk = torch.where(final_violations[:, None, None], u * factor, u)
            _, still = check(shrunk)
            u = torch.where((final_violations & ~still)[:, None, None], shrunk, u)
            resets |= final_violations & ~still & (factor == 0.0)
            final_violations = final_violations & still
        stored, final_violations = check(u)
        attacked = clean.with_target_past(stored).detach()
        violated, final_violations = violated.cpu(), final_violations.cpu()
        zeros = torch.zeros(B, dtype=torch.long)
        feas = Feasibility(
            constraint="whitened_l2", limits={"rho": float(rho.max()), "rho_min": float(rho.min())},
            violated=violated, retries=zeros, resets=resets.cpu(), backtracks=zeros.clone(),
            final_violations=final_violations,
        )
        eval_gen = torch.Generator().manual_seed(self.seed + 1)
        with torch.no_grad():
            clean_ade = ade(self.predictor.sample(clean, self.k, generator=eval_gen), clean.target_future)
            eval_gen.manual_seed(self.seed + 1)
            att_ade = ade(self.predictor.sample(attacked, self.k, generator=eval_gen), attacked.target_future)
        delta = attacked.target_past - clean.target_past
        return AttackResult(
            scenes=attacked, clean=clean, delta=delta, loss_history=history.to(dtype), ade=att_ade,
            clean_ade=clean_ade, max_displacement=torch.linalg.vector_norm(delta, dim=-1).max(dim=-1).values,
            feasibility=feas, future_delta=None, method=self.method, params=self.config(),
        )
