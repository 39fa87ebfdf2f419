"""Position noise shaped per observed step (DESIGN 4, 5 and 6.8; issue 18).

:class:`StepPositionNoise` draws ``eps_t ~ N(0, s_t^2 I_2)`` on the target's observed position t
(t = 0 the oldest of the H steps) with ``s_t = sigma * scale_t`` and ``s_t = 0`` on the first
``fixed`` steps. Two uses:

* **No noise where the threat cannot move the past.** The realistic threat set of
  :class:`certify.threat.RealisticThreat` keeps its first ``fixed`` steps (the control-action
  attack's initial state): noise there only blurs what the model reads without buying any
  certified radius, because the whitened norm of a perturbation that leaves those steps alone does
  not involve them. ``StepPositionNoise(sigma, fixed=2)`` gives the same threat radius as
  ``PositionNoise(sigma)``, ``sqrt(H - 2) d / sigma``, with less noise in the input.
* **Noise shaped to the threat set.** The certificate pays for the whitened radius of the set,
  ``rho_T = d sqrt(sum_{t >= fixed} 1 / s_t^2)`` for per-step discs of radius d (every free step on
  its disc's rim), while the boxes are as wide as the prediction's spread under the noise. For a
  prediction that depends linearly on the past with weight a_t on step t, the box half-width
  ``rho_T sqrt(sum_t a_t^2 s_t^2)`` is smallest for ``s_t^2`` proportional to ``1 / |a_t|``, where
  it equals the exact worst case ``d sum_t |a_t|`` (Cauchy-Schwarz); isotropic noise pays
  ``sqrt(H - fixed) d ||a||_2`` instead. ``scale`` sets the profile (e.g. more noise on the old
  steps a predictor barely reads); :func:`step_scale` builds the power-law profiles
  ``scale_t = (H / (t + 1)) ** gamma``.

The whitened norm (DESIGN 5) is ``sqrt(sum_t ||delta_t||^2 / s_t^2)``, ``+inf`` where delta moves a
step whose std is 0 (:meth:`smoothing.Noise.whitened`). Every certificate of ``certify`` holds
word for word in this norm: the Gaussian shift argument needs only that the perturbation lies in
the span of the noisy coordinates.

**The reduced norm of a linear denoiser.** With a linear denoiser ``D(x) = M x`` the smoothed
function sees ``M (x + delta + eps)`` only: its law at ``x + delta`` is that at ``x + delta'`` for
every delta' with ``M delta' = M delta``, and ``M eps ~ N(0, M Sigma M^T)`` per coordinate
(``Sigma = diag(s_t^2)``). A certificate at radius rho therefore covers every delta with

    ||delta||_{M, Sigma} = min { ||Sigma^-1/2 delta'|| : M delta' = M delta }
                         = sqrt( (M delta)^T (M Sigma M^T)^+ (M delta) )  <= rho,

``+inf`` where ``M delta`` leaves the range of ``M Sigma M^T`` (the denoiser reads a noise-free
coordinate that delta moves). It is never larger than the plain whitened norm (delta' = delta is
feasible) and equals ``||P_row(M) delta|| / sigma`` for isotropic noise
(:func:`smoothing.projected_whitened_norm`). :func:`linear_norm_form` gives its quadratic form,
:func:`reduced_whitened_norm` evaluates it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from smoothing.noise import _TOL_ULPS, Noise, PositionCoords
from trajectories.scene import Scenes

__all__ = ["StepPositionNoise", "linear_norm_form", "reduced_whitened_norm", "step_scale"]


def step_scale(H: int, gamma: float) -> tuple[float, ...]:
    """The power-law profile ``scale_t = (H / (t + 1)) ** gamma`` for t = 0..H-1 (oldest first):
    1 on the last observed step; ``gamma > 0`` puts more noise on older steps (``H ** gamma`` times
    the last step's on the oldest), ``gamma = 0`` is flat."""
    if isinstance(H, bool) or not isinstance(H, int) or H < 1:
        raise ValueError(f"step_scale: expected H >= 1 observed steps (int), got {H!r}")
    if not (isinstance(gamma, (int, float)) and math.isfinite(gamma)):
        raise ValueError(f"step_scale: expected a finite exponent gamma, got {gamma!r}")
    return tuple(float((H / (t + 1)) ** gamma) for t in range(H))


class StepPositionNoise(PositionCoords, Noise):
    """Gaussian noise on the target's positions with a std per observed step (module docstring).

    ``sigma`` (metres, > 0) the level; ``fixed`` (int >= 0) leading steps without noise;
    ``scale`` None (1 on every step) or H positive multipliers, oldest step first (checked against
    the scenes' H when used). ``stds(scenes)`` is ``[B, H, 2]`` with ``s_t = sigma * scale_t`` on
    both coordinates and 0 on the first ``fixed`` steps; ``to_coords`` is the identity.
    """

    def __init__(self, sigma: float, fixed: int = 0, scale: Sequence[float] | None = None) -> None:
        super().__init__(sigma)
        if isinstance(fixed, bool) or not isinstance(fixed, (int, np.integer)) or fixed < 0:
            raise ValueError(
                f"StepPositionNoise: expected fixed >= 0 noise-free leading steps (int), got {fixed!r}"
            )
        self.fixed = int(fixed)
        if scale is not None:
            values = [float(v) for v in scale]
            if not values or not all(math.isfinite(v) and v > 0 for v in values):
                raise ValueError(
                    f"StepPositionNoise: scale must hold one finite multiplier > 0 per observed step, got {scale!r}"
                )
            scale = tuple(values)
        self.scale: tuple[float, ...] | None = scale

    def __repr__(self) -> str:
        extra = "" if self.scale is None else f", scale={[round(v, 4) for v in self.scale]}"
        return f"StepPositionNoise(sigma={self.sigma}, fixed={self.fixed}{extra})"

    def config(self) -> dict[str, Any]:
        return {
            "kind": "position-steps",
            "sigma": self.sigma,
            "fixed": self.fixed,
            "scale": None if self.scale is None else list(self.scale),
        }

    def norm_description(self) -> str:
        """The noise in certificate statements (``certify.certificate.DrawSpec.norm_text``)."""
        return repr(self)

    def step_stds(self, H: int) -> np.ndarray:
        """The per-step std ``s_t`` [H] (float64, metres; 0 on the first ``fixed`` steps)."""
        if self.scale is not None and len(self.scale) != H:
            raise ValueError(
                f"StepPositionNoise: scale has {len(self.scale)} multipliers but the scenes have H={H} observed steps"
            )
        if self.fixed > H:
            raise ValueError(
                f"StepPositionNoise: fixed={self.fixed} exceeds the scenes' H={H} observed steps"
            )
        s = np.full(H, float(self.sigma)) * (1.0 if self.scale is None else np.asarray(self.scale))
        s[: self.fixed] = 0.0
        return s

    def stds(self, scenes: Scenes) -> Tensor:
        s = torch.as_tensor(self.step_stds(scenes.H), dtype=scenes.past.dtype, device=scenes.device)
        return s[None, :, None].expand(scenes.B, scenes.H, 2).contiguous()

    def disc_radius(self, d_max: float, H: int, fixed: int) -> float:
        """``sup ||delta||_w`` over the per-step discs ``||delta_t|| <= d_max`` for t >= ``fixed``
        (steps before ``fixed`` unmoved): ``d_max sqrt(sum_{t >= fixed} 1 / s_t^2)``, exact (every
        free step on its rim); ``inf`` where a free step carries no noise."""
        s = self.step_stds(H)[int(fixed) :]
        if d_max == 0 or s.size == 0:
            return 0.0
        if (s <= 0).any():
            return math.inf
        return float(d_max * math.sqrt(float((1.0 / s**2).sum())))


def _noise_stds(noise: Any, H: int) -> np.ndarray:
    """Per-step stds [H] of a position-type noise (PositionNoise or StepPositionNoise)."""
    from smoothing.noise import PositionNoise

    if isinstance(noise, StepPositionNoise):
        return noise.step_stds(H)
    if isinstance(noise, PositionNoise):
        return np.full(H, float(noise.sigma))
    raise ValueError(
        f"linear_norm_form: expected PositionNoise or StepPositionNoise (a diagonal noise on the positions), got {noise!r}"
    )


def linear_norm_form(
    noise: Any, H: int, dt: float, denoiser: Any = None, rtol: float = 1e-10
) -> tuple[np.ndarray, np.ndarray, str]:
    """``(Q [H, H], zero_rows [k, H], norm)`` of the norm a certificate of ``f o D`` holds in under
    a diagonal position noise (module docstring), per coordinate and the same for both:
    ``||delta||^2 = sum_c delta[:, c]^T Q delta[:, c]`` wherever every row of ``zero_rows``
    annihilates both coordinates of delta, ``+inf`` otherwise. ``norm`` is ``"reduced"`` with a
    linear denoiser (``Q = M^T (M Sigma M^T)^+ M``), ``"plain"`` without one (``Q = Sigma^+``, the
    zero rows the noise-free steps). ``rtol``: eigenvalues of ``M Sigma M^T`` below ``rtol`` times
    the largest count as zero. float64."""
    from smoothing.denoisers import LinearDenoiser, bind_denoiser

    s = _noise_stds(noise, H)
    denoiser = bind_denoiser(denoiser, noise)
    if denoiser is None:
        M, norm = np.eye(H), "plain"
    elif isinstance(denoiser, LinearDenoiser):
        M, norm = np.asarray(denoiser.matrix(H, dt).double().cpu().numpy()), "reduced"
    else:
        raise ValueError(f"linear_norm_form: {denoiser!r} is not linear; no reduced norm (use the plain one)")
    C = (M * s[None, :] ** 2) @ M.T
    C = (C + C.T) / 2
    lam, U = np.linalg.eigh(C)
    top = float(lam.max()) if lam.size else 0.0
    keep = lam > rtol * top if top > 0 else np.zeros_like(lam, dtype=bool)
    Ur, lr = U[:, keep], lam[keep]
    MU = Ur.T @ M  # [r, H]
    Q = MU.T @ (MU / lr[:, None])
    outside = U[:, ~keep].T @ M  # the part of M delta outside range(C): must vanish
    if outside.size:  # an orthonormal basis of its row space
        _, sv, vt = np.linalg.svd(outside, full_matrices=False)
        zero = vt[sv > rtol * max(float(np.abs(M).max()), 1e-300)]
    else:
        zero = np.zeros((0, H))
    return (Q + Q.T) / 2, zero, norm


def reduced_whitened_norm(noise: Any, scenes: Scenes, perturbed_past: Tensor, denoiser: Any) -> Tensor:
    """``||delta||_{M, Sigma}`` [B] of :func:`linear_norm_form` for ``delta = perturbed_past -
    scenes.target_past`` ([B, H, 2]): the norm in which every certificate of the denoised smoother
    holds (never above the plain whitened norm); ``+inf`` where delta moves what the denoiser reads
    of a noise-free step. Computed in float64, returned in ``perturbed_past``'s dtype."""
    if perturbed_past.shape != (scenes.B, scenes.H, 2):
        raise ValueError(
            f"reduced_whitened_norm: perturbed_past: expected shape [B={scenes.B}, H={scenes.H}, 2], "
            f"got {tuple(perturbed_past.shape)}"
        )
    dtype = perturbed_past.dtype if perturbed_past.is_floating_point() else torch.float32
    Q, zero, _ = linear_norm_form(noise, scenes.H, scenes.dt, denoiser)
    delta = (perturbed_past.double() - scenes.target_past.double()).detach().cpu().numpy()  # [B, H, 2]
    sq = np.einsum("bhc,hk,bkc->b", delta, Q, delta)
    out = np.sqrt(np.maximum(sq, 0.0))
    if zero.size:
        eps = max(torch.finfo(dtype).eps, torch.finfo(scenes.past.dtype).eps)
        mag = np.abs(scenes.target_past.double().cpu().numpy()).max(axis=(1, 2)) + np.abs(delta).max(
            axis=(1, 2)
        )
        moved = np.abs(np.einsum("kh,bhc->bkc", zero, delta)).max(axis=(1, 2)) > _TOL_ULPS * eps * (1.0 + mag)
        out = np.where(moved, np.inf, out)
    return torch.as_tensor(out, dtype=dtype, device=perturbed_past.device)
