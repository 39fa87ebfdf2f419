"""Threat models as objects: the set of perturbations an adversary may apply (DESIGN 6.8; issue 18).

A threat model is a set ``T(x)`` of perturbations ``delta [H, 2]`` (metres) of the target's observed
past ``x [H, 2]``. A certificate at whitened radius rho covers the whole set when
``rho >= rho_T = sup_{delta in T(x)} ||delta||_w`` (:func:`certify.threat_radius.threat_radius`
bounds ``rho_T`` from above, soundly, and from below by a feasible perturbation).

:class:`RealisticThreat` is the per-step disc set of the realistic attack
(:func:`attacks.project_realistic` without its ball, the attack's ``region="displacement"``):

    T_d(x) = { delta : ||delta_t||_2 <= d_max for every observed step t,  delta_t = 0 for t < fixed },

optionally intersected with :class:`KinematicLimits` on the *perturbed* track ``x + delta``, read in
the unicycle coordinates of the control-action attack (:class:`trajectories.dynamics.Unicycle`:
signed speed ``v_t``, longitudinal acceleration ``a_t``, curvature ``kappa_t``). As in the attack's
clamp of the totals, a limit at a step where the clean track already exceeds it is that step's clean
magnitude: step t of ``x + delta`` must satisfy ``|a_t'| <= max(a_max, |a_t|)`` (likewise kappa and
speed), so the zero perturbation is always in the set and clean jitter is never "repaired".
Kinematic limits only shrink the set; a radius computed over the disc set alone is a valid (larger)
radius for the limited set.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from attacks.checks import check_count, check_finite_positive
from trajectories.dynamics import Unicycle
from trajectories.scene import Scenes

__all__ = [
    "DEFAULT_ATOL",
    "KinematicLimits",
    "Membership",
    "RealisticThreat",
    "parse_threats",
]

#: Default membership tolerance (metres, and the same number in m/s, m/s^2, 1/m for the limits):
#: float32 positions of a found attack carry about 1e-6 relative rounding.
DEFAULT_ATOL = 1e-5


@dataclass(frozen=True)
class KinematicLimits:
    """Limits on the perturbed track, in the attack's unicycle coordinates (None: no limit).

    ``a_max`` (m/s^2) bounds ``|a_t|``, ``kappa_max`` (1/m) bounds ``|kappa_t|`` and ``v_max`` (m/s)
    bounds the signed speed ``|v_t|`` of ``x + delta``; at a step where the clean track exceeds a
    limit, that step's clean magnitude is the limit (module docstring).
    """

    a_max: float | None = None
    kappa_max: float | None = None
    v_max: float | None = None

    def __post_init__(self) -> None:
        for name in ("a_max", "kappa_max", "v_max"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, check_finite_positive(value, name, "KinematicLimits"))

    @property
    def any(self) -> bool:
        return any(v is not None for v in (self.a_max, self.kappa_max, self.v_max))

    def describe(self) -> dict[str, float | None]:
        return {"a_max": self.a_max, "kappa_max": self.kappa_max, "v_max": self.v_max}


@dataclass(frozen=True)
class Membership:
    """Whether each of B perturbed pasts lies in a threat set: ``inside [B]`` (bool) and, per scene,
    ``reason`` ("" inside, else the first violated constraint with its numbers), ``max_step [B]``
    (the largest per-step displacement, metres)."""

    inside: np.ndarray
    reason: list[str]
    max_step: np.ndarray
    #: per scene the violated constraint: "" (inside), "non-finite", "pinned", "d_max", "speed",
    #: "acceleration" or "curvature"
    kind: list[str] = field(default_factory=list)

    @property
    def rate(self) -> float:
        return float(self.inside.mean()) if self.inside.size else math.nan


def _unicycle_kinematics(past: Tensor, dt: float) -> tuple[Tensor, Tensor, Tensor]:
    """(|v| [B, H-1], |a| [B, H-2], |kappa| [B, H-2]) of tracks ``past [B, H, 2]`` (float64)."""
    _, controls = Unicycle().inverse(past, dt)
    _, v = Unicycle().headings_and_speeds(past, dt)
    return v.abs(), controls[..., 0].abs(), controls[..., 1].abs()


@dataclass(frozen=True)
class RealisticThreat:
    """The realistic disc set of budget ``d_max`` (metres) with the first ``fixed`` steps pinned,
    optionally with :class:`KinematicLimits` (module docstring). Immutable and JSON-describable."""

    d_max: float
    fixed: int = 2
    limits: KinematicLimits | None = None

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "d_max", check_finite_positive(self.d_max, "d_max", "RealisticThreat", True, "m")
        )
        object.__setattr__(self, "fixed", check_count(self.fixed, "fixed", "RealisticThreat"))
        if self.limits is not None and not isinstance(self.limits, KinematicLimits):
            raise ValueError(
                f"RealisticThreat: expected limits a KinematicLimits or None, got {type(self.limits).__name__}"
            )
        if self.limits is not None and not self.limits.any:
            object.__setattr__(self, "limits", None)

    # ------------------------------------------------------------------ descriptions
    @property
    def name(self) -> str:
        return "realistic"

    def describe(self) -> dict[str, Any]:
        """JSON-able description, recorded next to every threat-set certificate and radius."""
        out: dict[str, Any] = {"name": self.name, "d_max": self.d_max, "fixed": self.fixed}
        if self.limits is not None:
            out["limits"] = self.limits.describe()
        return out

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> RealisticThreat:
        """Inverse of :meth:`describe`."""
        if config.get("name", "realistic") != "realistic":
            raise ValueError(
                f"RealisticThreat.from_config: expected name 'realistic', got {config.get('name')!r}"
            )
        lim = config.get("limits")
        limits = KinematicLimits(**lim) if lim else None
        return cls(float(config["d_max"]), int(config.get("fixed", 2)), limits)

    def text(self) -> str:
        """The set in words, for statements: "every perturbation that moves each observed point by at most ..."."""
        words = f"every perturbation that moves each observed point of the target by at most {self.d_max:g} m"
        if self.fixed:
            words += f" and leaves the first {self.fixed} unmoved"
        if self.limits is not None:
            parts = [
                f"{label} <= {value:g} {unit}"
                for label, value, unit in (
                    ("|acceleration|", self.limits.a_max, "m/s^2"),
                    ("|curvature|", self.limits.kappa_max, "1/m"),
                    ("|speed|", self.limits.v_max, "m/s"),
                )
                if value is not None
            ]
            words += " with the perturbed track's " + ", ".join(parts) + " (or the clean value where larger)"
        return words

    def free_steps(self, H: int) -> int:
        """The number of observed steps the threat may move."""
        return max(H - self.fixed, 0)

    # ------------------------------------------------------------------ membership
    def membership(self, scenes: Scenes, perturbed_past: Tensor, atol: float = DEFAULT_ATOL) -> Membership:
        """Is ``perturbed_past [B, H, 2]`` (metres) in ``T(scenes.target_past)``? Checks the pinned
        steps, every step's displacement against ``d_max`` and the kinematic limits, each within
        ``atol`` (metres, or the limit's own unit); computed in float64."""
        H = scenes.H
        if tuple(perturbed_past.shape) != (scenes.B, H, 2):
            raise ValueError(
                f"RealisticThreat.membership: perturbed_past: expected shape [B={scenes.B}, H={H}, 2], "
                f"got {tuple(perturbed_past.shape)}"
            )
        if self.fixed > H:
            raise ValueError(f"RealisticThreat: fixed={self.fixed} exceeds the H={H} observed steps")
        x = scenes.target_past.detach().double()
        xp = perturbed_past.detach().double()
        step = torch.linalg.vector_norm(xp - x, dim=-1)  # [B, H]
        finite = torch.isfinite(xp).flatten(1).all(dim=1)
        reasons = ["" for _ in range(scenes.B)]
        kinds = ["" for _ in range(scenes.B)]
        pinned = step[:, : self.fixed]
        pin_bad = (pinned > atol).any(dim=1) if self.fixed else torch.zeros(scenes.B, dtype=torch.bool)
        far = (step > self.d_max + atol).any(dim=1)
        for b in torch.nonzero(~finite | pin_bad | far).flatten().tolist():
            s = step[b]
            if not bool(finite[b]):
                reasons[b], kinds[b] = "non-finite perturbed past", "non-finite"
            elif bool(pin_bad[b]):
                t = int(pinned[b].argmax())
                reasons[b] = f"pinned step {t} moved {float(s[t]):.4g} m (the first {self.fixed} are fixed)"
                kinds[b] = "pinned"
            else:
                t = int(s.argmax())
                reasons[b] = f"step {t} moved {float(s[t]):.4g} m > d_max = {self.d_max:g} m"
                kinds[b] = "d_max"
        if self.limits is not None and H >= 3:
            self._limit_reasons(x, xp, scenes.dt, atol, reasons, kinds)
        inside = np.array([r == "" for r in reasons], dtype=bool)
        return Membership(inside, reasons, step.max(dim=1).values.numpy(), kinds)

    def limit_bounds(self, clean_past: Tensor, dt: float) -> tuple[Tensor, Tensor, Tensor]:
        """Per-step bounds (|v| [B, H-1], |a| [B, H-2], |kappa| [B, H-2], float64; inf = no limit) that
        the perturbed track must respect: ``max(limit, clean magnitude)`` (module docstring)."""
        v, a, k = _unicycle_kinematics(clean_past.double(), dt)
        lim = self.limits or KinematicLimits()

        def bound(clean: Tensor, value: float | None) -> Tensor:
            if value is None:
                return torch.full_like(clean, math.inf)
            return torch.clamp(clean, min=value)

        return bound(v, lim.v_max), bound(a, lim.a_max), bound(k, lim.kappa_max)

    def _limit_reasons(
        self, x: Tensor, xp: Tensor, dt: float, atol: float, reasons: list[str], kinds: list[str]
    ) -> None:
        bounds = self.limit_bounds(x, dt)
        values = _unicycle_kinematics(xp, dt)
        for label, unit, val, bnd in zip(
            ("speed", "acceleration", "curvature"), ("m/s", "m/s^2", "1/m"), values, bounds
        ):
            excess = val - bnd - atol
            for b in torch.nonzero((excess > 0).any(dim=1)).flatten().tolist():
                if reasons[b]:
                    continue
                t = int(excess[b].argmax())
                reasons[b] = (
                    f"{label} at step {t + 1} is {float(val[b, t]):.4g} {unit} > its limit {float(bnd[b, t]):.4g} {unit}"
                )
                kinds[b] = label


def parse_threats(
    spec: str | float | Sequence[float] | None, fixed: int = 2, limits: KinematicLimits | None = None
) -> list[RealisticThreat]:
    """``"0.25,0.5,1"`` (the ``--threat`` form), a number or a sequence of d_max in metres -> one
    :class:`RealisticThreat` per budget, in the given order (empty for None or "")."""
    if spec is None:
        return []
    if isinstance(spec, str):
        parts = [p.strip() for p in spec.split(",") if p.strip()]
        values: list[float] = []
        for p in parts:
            try:
                values.append(float(p))
            except ValueError:
                raise ValueError(
                    f"--threat: expected comma-separated budgets d_max in metres (e.g. 0.25,0.5), got {spec!r}"
                ) from None
    elif isinstance(spec, (int, float)) and not isinstance(spec, bool):
        values = [float(spec)]
    elif isinstance(spec, Sequence):
        values = [float(v) for v in spec]
    else:
        raise ValueError(f"parse_threats: expected budgets d_max in metres, got {spec!r}")
    return [RealisticThreat(v, fixed, limits) for v in values]
