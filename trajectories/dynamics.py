"""Dynamics maps between positions and controls (DESIGN.md section 3).

Every map is batched over arbitrary leading dimensions ``...`` and differentiable.

* :class:`Integrator` (order 1 or 2) is an exact linear operator: the positions
  ``X [..., H, 2]`` equal ``Phi @ U`` per coordinate, with ``U = concat(initial_state, controls)``
  of length H along the time axis and ``Phi = Integrator(order).matrix(H, dt)`` ([H, H]).
* :class:`Unicycle` uses acceleration ``a`` and curvature ``kappa``:
  ``v_{t+1} = v_t + a_t dt``, ``theta_{t+1} = theta_t + v_t kappa_t dt``,
  ``p_{t+1} = p_t + v_{t+1} [cos theta_{t+1}, sin theta_{t+1}] dt``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["STANDING_SPEED", "Integrator", "Unicycle", "wrap_angle"]

#: Below this speed (m/s) a step counts as standing: its heading is filled in, its curvature is 0.
#: DESIGN.md suggests 0.01 m/s; that leaves up to 1 mm of sideways jitter per standing step that
#: no unicycle without turning can reproduce (L-GAP's waiting targets jitter by about that much),
#: so the threshold is lowered until ``forward(inverse(X))`` is exact to 1e-4 m on L-GAP.
STANDING_SPEED = 1e-5


def wrap_angle(angle: Tensor) -> Tensor:
    """Wrap angles to [-pi, pi)."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def _check_past(past: Tensor, min_steps: int, name: str) -> None:
    if past.dim() < 2 or past.shape[-1] != 2:
        raise ValueError(f"{name}: expected positions of shape [..., H, 2], got {tuple(past.shape)}")
    if past.shape[-2] < min_steps:
        raise ValueError(f"{name}: expected at least H={min_steps} steps, got shape {tuple(past.shape)}")


def _check_dt(dt: float, name: str) -> float:
    dt = float(dt)
    if not dt > 0 or not math.isfinite(dt):
        raise ValueError(f"{name}: expected dt > 0 seconds, got {dt}")
    return dt


class Integrator:
    """Single (order 1: velocity controls) or double (order 2: acceleration controls) integrator.

    ``inverse(past [..., H, 2], dt)`` returns ``initial_state [..., order, 2]`` (``p_0`` and, for
    order 2, ``v_1 = (p_1 - p_0) / dt``) and ``controls [..., H - order, 2]``
    (order 1: ``v_t = (p_t - p_{t-1}) / dt`` for t = 1..H-1; order 2:
    ``a_t = (v_t - v_{t-1}) / dt`` for t = 2..H-1). ``forward`` is its exact inverse.
    """

    def __init__(self, order: int) -> None:
        if order not in (1, 2):
            raise ValueError(f"Integrator: expected order 1 or 2, got {order!r}")
        self.order = order

    def __repr__(self) -> str:
        return f"Integrator(order={self.order})"

    def inverse(self, past: Tensor, dt: float) -> tuple[Tensor, Tensor]:
        _check_past(past, self.order + 1, "Integrator.inverse")
        dt = _check_dt(dt, "Integrator.inverse")
        v = torch.diff(past, dim=-2) / dt  # [..., H-1, 2], v_1..v_{H-1}
        if self.order == 1:
            return past[..., :1, :], v
        a = torch.diff(v, dim=-2) / dt  # [..., H-2, 2], a_2..a_{H-1}
        return torch.cat([past[..., :1, :], v[..., :1, :]], dim=-2), a

    def forward(self, initial_state: Tensor, controls: Tensor, dt: float) -> Tensor:
        dt = _check_dt(dt, "Integrator.forward")
        if initial_state.shape[-2:] != (self.order, 2):
            raise ValueError(
                f"Integrator.forward: expected initial_state [..., {self.order}, 2], got {tuple(initial_state.shape)}"
            )
        p0 = initial_state[..., :1, :]
        if self.order == 1:
            v = controls
        else:
            v1 = initial_state[..., 1:2, :]
            v = torch.cat([v1, v1 + dt * torch.cumsum(controls, dim=-2)], dim=-2)
        return torch.cat([p0, p0 + dt * torch.cumsum(v, dim=-2)], dim=-2)

    def matrix(self, H: int, dt: float, dtype: torch.dtype = torch.float64) -> Tensor:
        """Phi [H, H] with ``X[:, d] = Phi @ U[:, d]``, ``U = concat(initial_state, controls)``."""
        dt = _check_dt(dt, "Integrator.matrix")
        if self.order + 1 > H:
            raise ValueError(f"Integrator.matrix: expected H >= {self.order + 1}, got {H}")
        t = torch.arange(H, dtype=dtype)
        s = torch.arange(H, dtype=dtype)
        phi = torch.zeros(H, H, dtype=dtype)
        phi[:, 0] = 1.0
        if self.order == 1:
            phi[:, 1:] = dt * (s[None, 1:] <= t[:, None]).to(dtype)
        else:
            phi[:, 1] = dt * t
            # a_s (s >= 2) contributes dt^2 * (t - s + 1) to p_t for s <= t
            w = (t[:, None] - s[None, :] + 1).clamp(min=0)
            phi[:, 2:] = dt * dt * w[:, 2:]
        return phi


class Unicycle:
    """Unicycle with acceleration and curvature controls (the attack's model).

    State convention for positions ``p_0..p_{H-1}``: speed and heading are defined per step,
    ``v_t, theta_t`` for t = 1..H-1 with ``p_t = p_{t-1} + v_t [cos theta_t, sin theta_t] dt``.

    * ``initial_state [..., 4]`` = ``(x_0, y_0, theta_1, v_1)``;
    * ``controls [..., H - 2, 2]`` = ``(a_t, kappa_t)`` for t = 1..H-2 with
      ``v_{t+1} = v_t + a_t dt`` and ``theta_{t+1} = theta_t + v_t kappa_t dt``.

    Standing vehicles: the inverse defines the heading of a step whose displacement is below
    ``standing_speed * dt`` as the heading of the next moving step (backward fill; the last
    moving heading when none follows; 0 when the agent never moves), so a vehicle that waits and
    then drives off is already pointing where it goes and needs no turn while standing. Speed is
    the displacement *projected* on that heading, so it is signed: reversals keep a continuous
    heading and a negative speed (detected when the direction of motion flips by more than 90
    degrees between steps). Curvature is 0 where ``|v_t| < standing_speed``. The round trip
    ``forward(inverse(X))`` is then exact up to ``standing_speed * dt`` per standing step.
    Jittering, nearly standing vehicles get large curvatures (a heading change over a tiny
    displacement); consumers that clamp curvature must clamp the *change*, not the clean value.
    """

    def __init__(self, standing_speed: float = STANDING_SPEED) -> None:
        self.standing_speed = standing_speed

    def __repr__(self) -> str:
        return "Unicycle()"

    def headings_and_speeds(self, past: Tensor, dt: float) -> tuple[Tensor, Tensor]:
        """theta [..., H-1] and signed speed v [..., H-1] for steps t = 1..H-1 (see class doc)."""
        _check_past(past, 3, "Unicycle.inverse")
        dt = _check_dt(dt, "Unicycle.inverse")
        d = torch.diff(past, dim=-2)  # [..., H-1, 2]
        dist = torch.linalg.vector_norm(d, dim=-1)
        moving = dist >= self.standing_speed * dt
        raw = torch.atan2(d[..., 1], d[..., 0])
        theta = _fill_headings(raw.detach(), moving)
        # Reversal: keep the heading continuous across a direction flip of more than 90 degrees.
        theta = _unflip(theta, moving)
        # Use the raw (differentiable) angle where moving and consistent with the filled one.
        same = moving & (wrap_angle(raw.detach() - theta).abs() < 1e-6)
        theta = torch.where(same, raw, theta)
        heading = torch.stack([torch.cos(theta), torch.sin(theta)], dim=-1)
        v = (d * heading).sum(dim=-1) / dt
        return theta, v

    def inverse(self, past: Tensor, dt: float) -> tuple[Tensor, Tensor]:
        dt = _check_dt(dt, "Unicycle.inverse")
        theta, v = self.headings_and_speeds(past, dt)
        a = torch.diff(v, dim=-1) / dt  # [..., H-2]
        dtheta = wrap_angle(torch.diff(theta, dim=-1))
        vt = v[..., :-1]
        standing = vt.abs() < self.standing_speed
        safe_v = torch.where(standing, torch.ones_like(vt), vt)
        kappa = torch.where(standing, torch.zeros_like(dtheta), dtheta / (dt * safe_v))
        initial = torch.stack([past[..., 0, 0], past[..., 0, 1], theta[..., 0], v[..., 0]], dim=-1)
        return initial, torch.stack([a, kappa], dim=-1)

    def forward(self, initial_state: Tensor, controls: Tensor, dt: float) -> Tensor:
        dt = _check_dt(dt, "Unicycle.forward")
        if initial_state.shape[-1] != 4:
            raise ValueError(
                f"Unicycle.forward: expected initial_state [..., 4], got {tuple(initial_state.shape)}"
            )
        if controls.shape[-1] != 2:
            raise ValueError(
                f"Unicycle.forward: expected controls [..., H-2, 2], got {tuple(controls.shape)}"
            )
        p0 = initial_state[..., :2]
        theta1 = initial_state[..., 2:3]
        v1 = initial_state[..., 3:4]
        a, kappa = controls[..., 0], controls[..., 1]
        v = torch.cat([v1, v1 + dt * torch.cumsum(a, dim=-1)], dim=-1)  # v_1..v_{H-1}
        theta = torch.cat([theta1, theta1 + dt * torch.cumsum(v[..., :-1] * kappa, dim=-1)], dim=-1)
        step = torch.stack([torch.cos(theta), torch.sin(theta)], dim=-1) * (v * dt)[..., None]
        return torch.cat([p0[..., None, :], p0[..., None, :] + torch.cumsum(step, dim=-2)], dim=-2)


def _fill_headings(raw: Tensor, moving: Tensor) -> Tensor:
    """Backward-fill the headings of standing steps from the next moving step (then forward)."""
    n = raw.shape[-1]
    idx = torch.arange(n, device=raw.device).expand_as(raw)
    big = torch.full_like(idx, n)
    # next moving index at or after t
    nxt = torch.where(moving, idx, big).flip(-1).cummin(dim=-1).values.flip(-1)
    # previous moving index at or before t
    prv = torch.where(moving, idx, torch.full_like(idx, -1)).cummax(dim=-1).values
    src = torch.where(nxt < n, nxt, prv)
    src = src.clamp(min=0)
    filled = torch.gather(raw, -1, src)
    return torch.where(src >= 0, filled, torch.zeros_like(filled)) * (moving.any(-1, keepdim=True)).to(
        raw.dtype
    )


def _unflip(theta: Tensor, moving: Tensor) -> Tensor:
    """Make consecutive headings differ by at most 90 degrees by adding pi (a reversal)."""
    out = theta.clone()
    n = theta.shape[-1]
    for t in range(1, n):
        jump = wrap_angle(out[..., t] - out[..., t - 1]).abs() > math.pi / 2
        out[..., t] = torch.where(jump, wrap_angle(out[..., t] + math.pi), out[..., t])
    return out
