"""Projection onto realistic perturbations inside a whitened L2 ball (DESIGN 5 and 8; issue 14 item 4).

The set, for one scene's past perturbation ``delta [H, 2]`` (metres, position noise):

    C = { delta : ||delta||_2 <= R,  ||delta_t||_2 <= d for every step t,  delta_t = 0 for t < fixed }

with ``R = rho * sigma`` (the whitened ball of position noise) and ``d = d_max`` (the per-step bound
of the realistic attack; the first ``fixed = 2`` observed points never move, as in the control-action
attack). Projecting a target ``y`` onto C is the second-order cone program

    minimise ||delta - y||_2^2   subject to the H + 1 cone constraints above,

which :func:`project_realistic_cvxpy` solves with cvxpy (the reference) and
:func:`project_realistic` solves exactly in closed form, batched in torch (used inside PGD loops).

Why the closed form is exact. Dualise only the ball constraint with a multiplier ``mu >= 0`` and
keep the per-step discs D (a product of discs, one per step) as the domain:

    L(delta, mu) = ||delta - y||^2 + mu (||delta||^2 - R^2)
                 = (1 + mu) ||delta - y / (1 + mu)||^2 + const(mu).

Its minimiser over D is separable per step: the radial clip of ``y_t / (1 + mu)`` to the disc of
radius d, ``delta_t(mu) = y_t s min(1, d / (s ||y_t||))`` with ``s = 1 / (1 + mu)``. The problem is
convex and strictly feasible (0 is interior to the ball when R > 0), so strong duality holds and
the KKT conditions characterise the solution: either the clip of y itself (``mu = 0``) already has
``||delta(0)|| <= R``, or ``mu > 0`` with ``||delta(mu)|| = R`` (complementary slackness). The map
``s -> f(s) = ||delta(s)||^2 = sum_t min(d^2, s^2 ||y_t||^2)`` is continuous and nondecreasing,
with ``f(0) = 0``; between consecutive breakpoints ``b_t = d / ||y_t||`` it equals
``c d^2 + s^2 A`` (c steps clipped, A the sum of the unclipped ``||y_t||^2``), so the root of
``f(s) = R^2`` is found exactly by locating its segment among the sorted breakpoints and solving
the quadratic there: ``s = sqrt((R^2 - c d^2) / A)``. ``tests/test_projection.py`` checks this
against cvxpy on random inputs.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch
from torch import Tensor

__all__ = ["in_realistic_set", "project_realistic", "project_realistic_cvxpy"]

#: Clarabel at tight tolerances: a duality gap of 1e-10 puts the minimiser within about 1e-5 of the
#: exact one (the objective is 2-strongly convex, so ||x - x*||^2 <= gap); tighter tolerances stall.
_CLARABEL_OPTIONS = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "max_iter": 500}


def _per_scene(value: float | Tensor, B: int, like: Tensor, name: str) -> Tensor:
    r = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    if r.dim() == 0:
        r = r.expand(B)
    if r.shape != (B,):
        raise ValueError(f"project_realistic: expected {name} as a scalar or [B={B}], got {tuple(r.shape)}")
    if bool(torch.isnan(r).any()) or bool((r < 0).any()):
        raise ValueError(f"project_realistic: expected {name} >= 0 (metres; inf allowed), got {value!r}")
    return r


def _check(y: Tensor, fixed: int) -> None:
    if y.dim() != 3 or y.shape[-1] != 2:
        raise ValueError(f"project_realistic: expected a past perturbation [B, H, 2], got {tuple(y.shape)}")
    if isinstance(fixed, bool) or not isinstance(fixed, int) or not 0 <= fixed <= y.shape[1]:
        raise ValueError(
            f"project_realistic: expected fixed steps an int in [0, H={y.shape[1]}], got {fixed!r}"
        )


def project_realistic(y: Tensor, radius: float | Tensor, d_max: float | Tensor, fixed: int = 2) -> Tensor:
    """Exact Euclidean projection of each ``y[b] [H, 2]`` onto the realistic set of the module docstring.

    ``y [B, H, 2]`` (metres, or any units shared by ``radius`` and ``d_max``); ``radius`` the ball
    radius ``R`` (scalar or [B], ``>= 0``, ``inf`` = no ball), ``d_max`` the per-step bound (scalar or
    [B], ``>= 0``, ``inf`` = no per-step bound); the first ``fixed`` steps are set to 0. Returns
    ``[B, H, 2]`` in the dtype of ``y``; differentiable almost everywhere. A point already in the
    set is returned unchanged up to rounding (the per-step clip and the ball scale are both 1).
    """
    _check(y, fixed)
    B, H, _ = y.shape
    R = _per_scene(radius, B, y, "radius")
    d = _per_scene(d_max, B, y, "d_max")
    free = torch.ones(H, dtype=torch.bool, device=y.device)
    free[:fixed] = False
    y = torch.where(free[None, :, None], y, torch.zeros_like(y))
    a = torch.linalg.vector_norm(y, dim=-1)  # [B, H] step lengths
    one = torch.ones_like(a)
    d_col = d[:, None]

    def clip(s: Tensor) -> Tensor:  # per-step radial clip of s * y, s [B]
        ys = y * s[:, None, None]
        n = a * s[:, None]
        f = torch.where(n > d_col, d_col / torch.where(n > 0, n, one), one)
        return ys * f[..., None]

    ones = torch.ones(B, dtype=y.dtype, device=y.device)
    x1 = clip(ones)  # mu = 0
    f1 = (torch.linalg.vector_norm(x1.flatten(1), dim=1)) ** 2
    active = f1 > R * R  # the ball constraint binds
    if not bool(active.any()):
        return x1
    # breakpoints b_t = d / a_t (inf where a_t = 0), sorted ascending with their a_t^2
    with torch.no_grad():
        bpts = torch.where(a > 0, d_col / torch.where(a > 0, a, one), torch.full_like(a, math.inf))
        order = torch.argsort(bpts, dim=1)
    b_sorted = torch.gather(bpts, 1, order)  # [B, H]
    a2_sorted = torch.gather(a * a, 1, order)
    # tail[j] = sum of a^2 over sorted steps j.. (unclipped when s < b_j); f(b_j) = j d^2 + b_j^2 tail[j]
    tail = torch.flip(torch.cumsum(torch.flip(a2_sorted, [1]), dim=1), [1])  # [B, H]
    j_idx = torch.arange(H, dtype=y.dtype, device=y.device)[None]
    d2 = (d * d)[:, None]
    with torch.no_grad():
        fb = torch.where(
            torch.isfinite(b_sorted),
            j_idx * d2 + b_sorted * b_sorted * tail,
            torch.full_like(b_sorted, math.inf),
        )
        R2 = (R * R)[:, None]
        c = (fb <= R2).sum(dim=1)  # steps clipped at the solution, in [0, H)
        c = torch.minimum(c, torch.full_like(c, H - 1))
    A = torch.gather(tail, 1, c[:, None])[:, 0]  # sum of the unclipped a^2
    clipped = c.to(y.dtype) * d * d
    num = (R * R - torch.where(c > 0, clipped, torch.zeros_like(clipped))).clamp(min=0.0)
    s = torch.sqrt(num / torch.where(A > 0, A, torch.ones_like(A)))
    s = torch.where(A > 0, s, torch.zeros_like(s)).clamp(max=1.0)
    s = torch.where(R > 0, s, torch.zeros_like(s))
    return torch.where(active[:, None, None], clip(torch.where(active, s, ones)), x1)


def in_realistic_set(
    delta: Tensor, radius: float | Tensor, d_max: float | Tensor, fixed: int = 2, atol: float = 1e-9
) -> Tensor:
    """[B] bool: ``delta [B, H, 2]`` satisfies the ball, the per-step bound and the fixed steps (``atol``)."""
    _check(delta, fixed)
    B = delta.shape[0]
    R = _per_scene(radius, B, delta, "radius")
    d = _per_scene(d_max, B, delta, "d_max")
    ball = torch.linalg.vector_norm(delta.flatten(1), dim=1) <= R + atol
    steps = (torch.linalg.vector_norm(delta, dim=-1) <= d[:, None] + atol).all(dim=1)
    pinned = (delta[:, :fixed] == 0).flatten(1).all(dim=1) if fixed else torch.ones_like(ball)
    return ball & steps & pinned


def project_realistic_cvxpy(
    y: Tensor | np.ndarray,
    radius: float | np.ndarray,
    d_max: float | np.ndarray,
    fixed: int = 2,
    solver: str = "CLARABEL",
) -> np.ndarray:
    """Reference projection by cvxpy (second-order cone program, one solve per scene), [B, H, 2] float64.

    Same arguments as :func:`project_realistic` (``inf`` radius / d_max drop that constraint). Solved
    with ``solver`` (default Clarabel, an interior-point conic solver) at tight tolerances; a solve
    that does not reach an optimal status raises ValueError naming the scene.
    """
    import cvxpy as cp

    Y = np.asarray(y.detach().cpu() if isinstance(y, Tensor) else y, dtype=np.float64)
    if Y.ndim != 3 or Y.shape[-1] != 2:
        raise ValueError(f"project_realistic_cvxpy: expected [B, H, 2], got {Y.shape}")
    B, H, _ = Y.shape
    if isinstance(fixed, bool) or not isinstance(fixed, int) or not 0 <= fixed <= H:
        raise ValueError(f"project_realistic_cvxpy: expected fixed steps an int in [0, H={H}], got {fixed!r}")
    R = np.broadcast_to(np.asarray(radius, dtype=np.float64), (B,))
    D = np.broadcast_to(np.asarray(d_max, dtype=np.float64), (B,))
    if np.isnan(R).any() or (R < 0).any() or np.isnan(D).any() or (D < 0).any():
        raise ValueError("project_realistic_cvxpy: expected radius >= 0 and d_max >= 0 (inf allowed)")
    out = np.zeros_like(Y)
    opts = _CLARABEL_OPTIONS if solver == "CLARABEL" else {}
    for b in range(B):
        if fixed == H:
            continue
        x = cp.Variable((H - fixed, 2))  # the free steps only (no equality constraints)
        cons = []
        if np.isfinite(R[b]):
            cons.append(cp.norm(cp.vec(x, order="C"), 2) <= R[b])
        if np.isfinite(D[b]):
            cons.append(cp.norm(x, 2, axis=1) <= D[b])
        prob = cp.Problem(cp.Minimize(cp.sum_squares(x - Y[b, fixed:])), cons)
        with warnings.catch_warnings():  # "optimal_inaccurate" is reported through the status below
            warnings.simplefilter("ignore", UserWarning)
            prob.solve(solver=solver, **opts)
        if prob.status not in ("optimal", "optimal_inaccurate") or x.value is None:
            raise ValueError(f"project_realistic_cvxpy: scene {b}: solver status {prob.status!r}")
        out[b, fixed:] = x.value
    return out
