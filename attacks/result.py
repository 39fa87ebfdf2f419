"""The outcome of an attack: :class:`AttackResult` and its :class:`Feasibility` report (DESIGN.md 8).

Every attack returns perturbed scenes together with what the perturbation is (metres, per step),
what it achieved (ADE on the attacked predictor, re-evaluated with fresh samples) and whether it
stayed inside the attack's constraints. Violations are counted and repaired (the scene is reset
to its last feasible iterate or to zero), never silently kept.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

import smoothing
from trajectories.scene import Scenes

__all__ = ["AttackResult", "Feasibility", "attack_norms"]


def _ids(mask: Tensor) -> list[int]:
    return [int(i) for i in mask.nonzero().flatten().tolist()]


@dataclass
class Feasibility:
    """Feasibility report of one attack run over B scenes.

    Fields
    ------
    constraint : str
        What was enforced, e.g. ``"polyline"`` (every perturbed point within ``d_max`` of the
        original past+future polyline and the last observed point within ``d_max`` of its
        original position), ``"displacement"`` (every step within ``d_max`` of its own original
        position) or ``"whitened_l2"`` (``||delta||_w <= rho``).
    limits : dict
        The numeric limits (``d_max``, ``a_max``, ``kappa_max``, ``delta_a_max``, ``rho``, ...).
    violated : Tensor [B] bool
        Scenes whose *optimised* perturbation broke a constraint in the final check (before repair).
        Such scenes were reset to their last feasible iterate (or zero, see ``resets``), so the
        returned perturbation is feasible.
    retries : Tensor [B] long
        Non-finite-loss retries per scene (each halves the scene's step sizes).
    resets : Tensor [B] bool
        Scenes whose perturbation was reset to zero (retries exhausted, or a violation that could
        not be repaired with a feasible iterate).
    backtracks : Tensor [B] long
        Steps that would have left the feasible set and were shortened (halved) to stay inside.
    final_violations : Tensor [B] bool
        Constraint check on the *returned* perturbation; all False unless something is badly wrong.
    """

    constraint: str
    limits: dict[str, float]
    violated: Tensor
    retries: Tensor
    resets: Tensor
    backtracks: Tensor
    final_violations: Tensor

    @property
    def n_violations(self) -> int:
        """Scenes that violated a constraint before repair."""
        return int(self.violated.sum())

    @property
    def violating_ids(self) -> list[int]:
        return _ids(self.violated)

    @property
    def n_resets(self) -> int:
        return int(self.resets.sum())

    @property
    def reset_ids(self) -> list[int]:
        return _ids(self.resets)

    @property
    def n_final_violations(self) -> int:
        """Returned perturbations that still violate a constraint (0 unless something is badly wrong)."""
        return int(self.final_violations.sum())

    @property
    def ok(self) -> bool:
        """True when every *returned* perturbation satisfies every constraint."""
        return not bool(self.final_violations.any())

    def to_dict(self) -> dict[str, Any]:
        return {
            "constraint": self.constraint,
            "limits": {k: (float(v) if v is not None else None) for k, v in self.limits.items()},
            "n_scenes": int(self.violated.numel()),
            "n_violations": self.n_violations,
            "violating_ids": self.violating_ids,
            "n_resets": self.n_resets,
            "reset_ids": self.reset_ids,
            "total_retries": int(self.retries.sum()),
            "total_backtracks": int(self.backtracks.sum()),
            "n_final_violations": self.n_final_violations,
        }


def attack_norms(
    predictor: Any, noise: Any, clean: Scenes, perturbed_past: Tensor
) -> tuple[Tensor | None, Tensor | None]:
    """``(whitened [B], projected [B] or None)`` norms of a perturbed past (float64, detached).

    ``noise`` (or, when None, ``predictor.noise`` of a smoothed predictor) gives ``||delta||_w``;
    without either both are None. The projected norm ``||P delta|| / sigma`` needs the smoothed
    predictor's ``denoiser`` and ``smoothing.projected_whitened_norm``; it is None without a
    denoiser, or where the statement does not apply (a nonlinear denoiser, a non-position noise:
    that function returns NaN, or refuses with a ValueError).
    """
    noise = getattr(predictor, "noise", None) if noise is None else noise
    if noise is None:
        return None, None
    c64 = dataclasses.replace(clean, past=clean.past.double(), future=clean.future.double())
    past = perturbed_past.detach().double()
    with torch.no_grad():
        whitened = noise.whitened_norm(c64, past).detach().cpu().double()
        denoiser = getattr(predictor, "denoiser", None)
        projected = None
        fn = getattr(smoothing, "projected_whitened_norm", None)
        if denoiser is not None and fn is not None:
            try:
                projected = fn(noise, c64, past, denoiser).detach().cpu().double()
            except ValueError:  # not a linear denoiser: only the plain norm applies
                projected = None
            if projected is not None and not bool(torch.isfinite(projected).any()):
                projected = None  # NaN: the statement does not apply (nonlinear denoiser, control noise)
    return whitened, projected


def _nanmean(x: Tensor) -> float:
    x = x[torch.isfinite(x)]
    return float(x.mean()) if x.numel() else math.nan


@dataclass
class AttackResult:
    """Perturbed scenes and everything measured about the perturbation.

    Fields
    ------
    scenes : Scenes
        The perturbed scenes (only the target's past, and with ``perturb_future`` its future,
        differ from ``clean``); detached.
    clean : Scenes
        The original scenes.
    delta : Tensor [B, H, 2]
        Target past perturbation in metres, ``scenes.target_past - clean.target_past``.
    loss_history : Tensor [iters, B]
        The per-scene objective at every iteration (the attack's own loss as it was evaluated:
        ``-ADE + barrier`` for the control-action attack, the maximised loss for PGD; NaN/inf where
        the evaluation was non-finite). For PGD with restarts: the restart that was kept.
    ade : Tensor [B]
        ADE (mean over the K samples, DESIGN 2) of the attacked predictor on the perturbed scenes
        against the target future of ``scenes`` (the perturbed future when ``perturb_future``),
        from a fresh evaluation after the attack.
    clean_ade : Tensor [B]
        The same on the clean scenes (against the clean future).
    max_displacement : Tensor [B]
        ``max_t ||delta_t||_2`` in metres over the past steps.
    feasibility : Feasibility
        Constraint report (see :class:`Feasibility`).
    future_delta : Tensor [B, T, 2] or None
        Target future perturbation in metres (NaN at missing future steps) when the attack
        perturbed the future, else None.
    control_delta : Tensor [B, L - 2, 2] or None
        Control-action attack: the change of the unicycle controls ``(a, kappa)`` (L = H, or
        H + T with ``perturb_future``), else None.
    method : str
        Attack name.
    params : dict
        The attack's settings (JSON-serialisable).
    iterations : int or None
        Optimisation steps the attack actually ran (0: the perturbation was not optimised, e.g.
        ``iterations=0``, ``steps=0`` or ``d_max=0``; read :attr:`ran`). None when unknown.
    best_iteration : Tensor [B] long or None
        The iterate kept per scene (attacks keep their best iterate, not their last): 0 is the
        starting point (zero perturbation for the control-action attack), m the iterate after m
        steps; -1 where the kept iterate was replaced (reset to zero, or repaired after a failed
        final check).
    score : Tensor [B] or None
        The value the kept iterate was selected by (the attack's objective, re-estimated where the
        attack says so), larger = stronger.
    whitened : Tensor [B] or None
        ``||delta||_w`` under the noise the attack is stated in (DESIGN 5; the smoothed predictor's
        noise, or the PGD's), float64; None without a noise (a base predictor attacked by the
        control-action attack: call :meth:`whitened_norm`).
    projected : Tensor [B] or None
        ``||P delta|| / sigma`` (DESIGN 4.1) where the smoothed predictor has a linear (projection)
        denoiser, else None.
    """

    scenes: Scenes
    clean: Scenes
    delta: Tensor
    loss_history: Tensor
    ade: Tensor
    clean_ade: Tensor
    max_displacement: Tensor
    feasibility: Feasibility
    future_delta: Tensor | None = None
    control_delta: Tensor | None = None
    method: str = ""
    params: dict[str, Any] = field(default_factory=dict)
    iterations: int | None = None
    best_iteration: Tensor | None = None
    score: Tensor | None = None
    whitened: Tensor | None = None
    projected: Tensor | None = None

    @property
    def B(self) -> int:
        return self.delta.shape[0]

    @property
    def ran(self) -> bool:
        """False when the attack ran no optimisation step (``iterations == 0``): its perturbation
        is zero or a random start, not an attack, and must not be read as robustness."""
        return self.iterations is None or self.iterations > 0

    def whitened_norm(self, noise: Any) -> Tensor:
        """``||delta||_w`` [B] of the past perturbation under a noise model (DESIGN 5).

        Delegates to ``noise.whitened_norm(clean, perturbed_past)``; infinite where the
        perturbation moves a coordinate that carries no noise.
        """
        return noise.whitened_norm(self.clean, self.scenes.target_past)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable summary (means over scenes with a finite value)."""
        clean = _nanmean(self.clean_ade)
        out = {
            "method": self.method,
            "params": self.params,
            "iterations": self.iterations,
            "ran": self.ran,
            "n_scenes": self.B,
            "ade_mean": _nanmean(self.ade),
            "clean_ade_mean": _nanmean(self.clean_ade),
            "ade_ratio": _nanmean(self.ade) / clean if clean else math.nan,
            "max_displacement_mean": _nanmean(self.max_displacement),
            "max_displacement_max": float(self.max_displacement.max()) if self.B else math.nan,
            "feasibility": self.feasibility.to_dict(),
        }
        for name in ("whitened", "projected"):
            value = getattr(self, name)
            out[f"{name}_norm_median"] = float(value.median()) if value is not None and self.B else None
            out[f"{name}_norm_max"] = float(value.max()) if value is not None and self.B else None
        return out
