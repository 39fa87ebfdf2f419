"""Feature encoding shared by the learned predictors (positions in, everything else derived).

Models read positions only (``scenes.past``, DESIGN.md section 2) and derive velocities,
accelerations and headings here, in a *target frame*: centred on the target's last observed
position ``p_{H-1}`` and rotated so that its x axis points along the target's recent heading.
Every function is batched, differentiable with respect to ``scenes.past`` and NaN-safe: missing
(NaN) steps of non-target agents are replaced by zeros *before* any arithmetic, so neither the
features nor the gradients ever see a NaN, and a mask says which values are real.

The frame heading is the direction of an exponentially time-weighted mean of the target's step
velocities, ``u = sum_t w_t v_t / sum_t w_t`` with ``w_t = exp(-(t_0 - t) / tau)``. Where
``|u| < v_min`` (a standing or crawling target, most L-GAP targets while they wait) the heading
is ill-defined; the frame then keeps the world orientation (rotation 0) and
:attr:`TargetFrame.valid` is False, which the models receive as an input flag. Gradients of the
heading are therefore of order at most ``1 / (v_min dt)`` instead of exploding on jitter.

Scaled features use ``asinh(x / scale)``: linear for small values, logarithmic for the huge
velocities and accelerations that position noise of a few decimetres produces at dt = 0.1 s.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from trajectories.scene import Scenes

__all__ = [
    "AGENT_FEATURES",
    "CONTEXT_FEATURES",
    "TARGET_FEATURES",
    "TargetFrame",
    "agent_features",
    "context_features",
    "future_local",
    "initial_state",
    "other_agents",
    "scaled",
    "target_features",
    "target_frame",
    "unicycle_rollout",
]

#: number of per-step target features from :func:`target_features`
TARGET_FEATURES = 10
#: number of per-step agent features from :func:`agent_features`
AGENT_FEATURES = 9
#: number of per-scene context features from :func:`context_features`
CONTEXT_FEATURES = 1

POS_SCALE = 5.0  # metres
VEL_SCALE = 5.0  # m/s
ACC_SCALE = 5.0  # m/s^2


def scaled(x: Tensor, scale: float) -> Tensor:
    """``asinh(x / scale)``: about ``x / scale`` for small x, logarithmic for outliers."""
    return torch.asinh(x / scale)


@dataclass
class TargetFrame:
    """World <-> target frame map of a batch.

    origin : [B, 2] the target's last observed position (world, metres).
    cos, sin : [B] cosine and sine of the frame heading (world angle of the local x axis).
    valid : [B] bool, False where the target was (nearly) standing and the frame kept the
        world orientation.
    """

    origin: Tensor
    cos: Tensor
    sin: Tensor
    valid: Tensor

    def to_local(self, x: Tensor) -> Tensor:
        """World positions or vectors ``[B, ..., 2]`` -> target frame (positions: subtract origin first)."""
        shape = (x.shape[0],) + (1,) * (x.dim() - 2)
        c, s = self.cos.view(shape), self.sin.view(shape)
        return torch.stack([c * x[..., 0] + s * x[..., 1], -s * x[..., 0] + c * x[..., 1]], dim=-1)

    def to_world(self, x: Tensor) -> Tensor:
        """Target-frame vectors ``[B, ..., 2]`` -> world vectors (rotation only; add origin for positions)."""
        shape = (x.shape[0],) + (1,) * (x.dim() - 2)
        c, s = self.cos.view(shape), self.sin.view(shape)
        return torch.stack([c * x[..., 0] - s * x[..., 1], s * x[..., 0] + c * x[..., 1]], dim=-1)

    def positions_to_local(self, x: Tensor) -> Tensor:
        shape = (x.shape[0],) + (1,) * (x.dim() - 2) + (2,)
        return self.to_local(x - self.origin.view(shape))

    def positions_to_world(self, x: Tensor) -> Tensor:
        shape = (x.shape[0],) + (1,) * (x.dim() - 2) + (2,)
        return self.to_world(x) + self.origin.view(shape)


def _safe_norm(x: Tensor, eps: float = 1e-12) -> Tensor:
    """Euclidean norm over the last axis with a finite gradient at 0."""
    return torch.sqrt((x * x).sum(dim=-1) + eps)


def _velocities(pos: Tensor, dt: float) -> Tensor:
    """Step velocities [..., H-1, 2] = diff(pos) / dt."""
    return torch.diff(pos, dim=-2) / dt


def _pad_front(x: Tensor, n: int) -> Tensor:
    """Repeat the first step n times in front (time axis -2)."""
    if n == 0:
        return x
    return torch.cat([x[..., :1, :].expand(*x.shape[:-2], n, x.shape[-1]), x], dim=-2)


def target_frame(scenes: Scenes, v_min: float = 0.25, tau: float = 0.3) -> TargetFrame:
    """The target frame of each scene (see the module docstring).

    v_min : m/s, weighted speed below which the heading counts as undefined.
    tau : s, time constant of the exponential weights of the recent velocities.
    """
    p = scenes.target_past  # [B, H, 2]
    v = _velocities(p, scenes.dt)  # [B, H-1, 2]
    n = v.shape[1]
    age = torch.arange(n - 1, -1, -1, device=p.device, dtype=p.dtype) * scenes.dt
    w = torch.exp(-age / tau)
    u = (v * w[None, :, None]).sum(dim=1) / w.sum()  # [B, 2]
    speed = _safe_norm(u)
    valid = speed >= v_min
    safe = torch.where(valid, speed, torch.ones_like(speed))
    cos = torch.where(valid, u[:, 0] / safe, torch.ones_like(speed))
    sin = torch.where(valid, u[:, 1] / safe, torch.zeros_like(speed))
    return TargetFrame(origin=p[:, -1], cos=cos, sin=sin, valid=valid)


def initial_state(scenes: Scenes, frame: TargetFrame, v_min: float = 0.25) -> tuple[Tensor, Tensor]:
    """The target's state at time 0 in the target frame: heading ``theta0 [B]`` and speed ``v0 [B]``.

    Where the last step's speed is at least ``v_min``, ``theta0`` is its direction and ``v0``
    its speed, so zero controls reproduce constant velocity exactly. Slower targets keep
    ``theta0 = 0`` (the frame heading) and the signed projection of the last velocity on it.
    """
    p = scenes.target_past
    v_last = frame.to_local((p[:, -1] - p[:, -2]) / scenes.dt)  # [B, 2]
    speed = _safe_norm(v_last)
    moving = speed >= v_min
    safe = torch.where(moving[:, None], v_last, torch.ones_like(v_last))
    theta0 = torch.where(moving, torch.atan2(safe[:, 1], safe[:, 0]), torch.zeros_like(speed))
    v0 = torch.where(moving, speed, v_last[:, 0])
    return theta0, v0


def _kinematics(pos_local: Tensor, dt: float) -> tuple[Tensor, Tensor]:
    """Velocities and accelerations [..., H, 2] (first steps repeated) from local positions."""
    v = _velocities(pos_local, dt)
    a = _velocities(v, dt) if v.shape[-2] > 1 else torch.zeros_like(v)
    return _pad_front(v, 1), _pad_front(a, pos_local.shape[-2] - a.shape[-2])


def target_features(scenes: Scenes, frame: TargetFrame, v_eps: float = 0.1) -> Tensor:
    """Per-step target features ``[B, H, TARGET_FEATURES]`` in the target frame.

    Columns: position (2), velocity (2), acceleration (2) (all asinh-scaled), heading direction
    ``v / sqrt(|v|^2 + v_eps^2)`` (2: about (cos, sin) of the heading when moving, 0 when standing),
    speed (1, asinh-scaled), and the frame-valid flag (1).
    """
    pos = frame.positions_to_local(scenes.target_past)  # [B, H, 2]
    vel, acc = _kinematics(pos, scenes.dt)
    speed2 = (vel * vel).sum(dim=-1, keepdim=True)
    heading = vel / torch.sqrt(speed2 + v_eps**2)
    speed = torch.sqrt(speed2 + 1e-12)
    flag = frame.valid.to(pos.dtype)[:, None, None].expand(-1, pos.shape[1], 1)
    return torch.cat(
        [
            scaled(pos, POS_SCALE),
            scaled(vel, VEL_SCALE),
            scaled(acc, ACC_SCALE),
            heading,
            scaled(speed, VEL_SCALE),
            flag,
        ],
        dim=-1,
    )


def other_agents(scenes: Scenes) -> Tensor:
    """Indices ``[B, A-1]`` of every agent but the target, in their original order."""
    B, A = scenes.B, scenes.A
    idx = torch.arange(A, device=scenes.device).expand(B, A)
    keep = idx != scenes.target_index[:, None]
    return idx[keep].view(B, A - 1)


def agent_features(
    scenes: Scenes, frame: TargetFrame, agents: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Per-step features of a set of agents in the target frame, NaN-safe.

    agents : [B, N] agent indices (default: all A agents, target included).

    Returns ``features [B, N, H, AGENT_FEATURES]``, ``step_mask [B, N, H]`` (observed steps) and
    ``valid [B, N]`` (observed at time 0, i.e. :attr:`Scenes.agent_mask`). Columns: position
    relative to the target's last position (2), velocity (2), position relative to the target at
    the same step (2) (asinh-scaled), speed (1), an "is the target" flag (1) and the step mask
    (1). Unobserved steps (and derivatives touching them) are 0.
    """
    B = scenes.B
    rows = torch.arange(B, device=scenes.device)[:, None]
    if agents is None:
        agents = torch.arange(scenes.A, device=scenes.device).expand(B, scenes.A)
    past = scenes.past[rows, agents]  # [B, N, H, 2]
    observed = torch.isfinite(past).all(dim=-1)  # [B, N, H]
    past = torch.where(observed[..., None], past, torch.zeros_like(past))
    tp = scenes.target_past[:, None]  # [B, 1, H, 2]
    pos = frame.positions_to_local(past)
    rel = frame.to_local(past - tp)
    v = _velocities(pos, scenes.dt)
    v_ok = observed[..., 1:] & observed[..., :-1]
    v = torch.where(v_ok[..., None], v, torch.zeros_like(v))
    v = _pad_front(v, 1)
    zero = torch.zeros_like(pos)
    pos = torch.where(observed[..., None], pos, zero)
    rel = torch.where(observed[..., None], rel, zero)
    speed = torch.sqrt((v * v).sum(dim=-1, keepdim=True) + 1e-12)
    is_target = (agents == scenes.target_index[:, None]).to(pos.dtype)[:, :, None, None].expand_as(speed)
    mask = observed.to(pos.dtype)[..., None]
    feats = torch.cat(
        [
            scaled(pos, POS_SCALE),
            scaled(v, VEL_SCALE),
            scaled(rel, POS_SCALE),
            scaled(speed, VEL_SCALE),
            is_target,
            mask,
        ],
        dim=-1,
    )
    return feats * mask, observed, observed[..., -1]


def context_features(scenes: Scenes, frame: TargetFrame) -> Tensor:
    """Per-scene context ``[B, CONTEXT_FEATURES]``: the frame-valid flag.

    (The world orientation is deliberately not an input: predictions of moving targets are then
    equivariant under rotations and translations of the whole scene.)
    """
    return frame.valid.to(frame.cos.dtype)[:, None]


def unicycle_rollout(theta0: Tensor, v0: Tensor, controls: Tensor, dt: float) -> Tensor:
    """Integrate controls ``[..., T, 2] = (a_t, kappa_t)``, t = 0..T-1, from the state at time 0.

    ``theta0, v0 [...]`` are the heading and speed at time 0 at the origin of the frame. Uses the
    DESIGN.md convention ``v_{t+1} = v_t + a_t dt``, ``theta_{t+1} = theta_t + v_t kappa_t dt``,
    ``p_{t+1} = p_t + v_{t+1} [cos, sin](theta_{t+1}) dt`` by applying the first control here and
    the remaining T - 1 through :meth:`trajectories.dynamics.Unicycle.forward`.
    Returns the future positions ``[..., T, 2]`` (p_1 .. p_T) in the frame.
    """
    from trajectories.dynamics import Unicycle

    a0, k0 = controls[..., 0, 0], controls[..., 0, 1]
    v1 = v0 + a0 * dt
    theta1 = theta0 + v0 * k0 * dt
    zero = torch.zeros_like(v1)
    initial = torch.stack([zero, zero, theta1, v1], dim=-1)
    path = Unicycle().forward(initial, controls[..., 1:, :], dt)  # [..., T + 1, 2]
    return path[..., 1:, :]


def future_local(scenes: Scenes, frame: TargetFrame, horizon: int) -> tuple[Tensor, Tensor]:
    """The target's future in the target frame for training: ``y [B, T', 2]`` (0 where missing)
    and ``mask [B, T']`` with ``T' = min(horizon, scenes.T)``."""
    y = scenes.target_future[:, :horizon]
    mask = torch.isfinite(y).all(dim=-1)
    y = torch.where(mask[..., None], y, frame.origin[:, None].expand_as(y))
    y = frame.positions_to_local(y)
    return torch.where(mask[..., None], y, torch.zeros_like(y)), mask
