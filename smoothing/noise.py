"""Smoothing noise models on the target agent's past (DESIGN.md sections 4 and 5).

Every noise model acts on the target's observed positions ``x = scenes.target_past`` ([B, H, 2])
only, through the noise's own coordinates ``u = to_coords(scenes, x)`` ([B, H, 2]):

* :class:`PositionNoise`: ``u = x``; eps ~ N(0, sigma^2 I) on the H x 2 positions.
* :class:`ControlNoise` ``order=1`` / ``order=2``: ``u = (p_0, [v_1], controls)`` of the exact
  integrator, ``x = Phi u`` with ``Phi = Integrator(order).matrix(H, dt)``; noisy positions
  ``x + Phi eps_u``.
* :class:`ControlNoise` ``order="unicycle"``: ``u = ((x_0, y_0), (theta_1, v_1), (a_t, kappa_t))``
  of :class:`trajectories.dynamics.Unicycle`; noisy positions ``x + F(u + eps_u) - F(u)`` with
  ``F`` the (nonlinear) unicycle forward map.

``eps_u ~ N(0, diag(stds^2))`` with the per-component standard deviations of :meth:`Noise.stds`.
The whitened norm of a perturbation (DESIGN 5) is ``||diag(s)^-1 (U(x + delta) - U(x))||_2``,
``+inf`` where a perturbation moves a coordinate whose std is 0. Every draw is differentiable
with respect to ``scenes.past`` (the adaptive attack differentiates through the noise).

Zero noise: ``sigma = 0`` is an error unless ``allow_zero=True`` is passed (for tests and
baselines); a zero noise returns exact copies, consumes nothing from the generator and has an
infinite whitened norm for every nonzero perturbation.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from trajectories.dynamics import Integrator, Unicycle, wrap_angle
from trajectories.scene import Scenes

__all__ = [
    "DEFAULT_MIN_REFERENCE_SPEED",
    "DEFAULT_REFERENCE_SPEED",
    "OBSERVED",
    "ControlNoise",
    "Noise",
    "PositionNoise",
    "noise_from_config",
    "noise_from_name",
    "observed_reference_speeds",
    "unicycle_last_position_std",
]

#: The seed study's fixed reference speed (m/s) of the unicycle noise (``reference_speed=2.0``
#: reproduces it). L-GAP targets that move have a median past speed of 1.4 m/s (quartiles 0.8 and
#: 3.0 m/s; 83 % of them are nearly standing, < 0.5 m/s); pedestrians walk at about 1.3 m/s. At
#: 15 m/s it gives 11.5 m of lateral noise for sigma = 0.25 m, hence the per-scene default below.
DEFAULT_REFERENCE_SPEED = 2.0
#: The default reference-speed rule of the unicycle noise: per scene, from the observed speed
#: (:meth:`ControlNoise.reference_speeds`).
OBSERVED = "observed"
#: Floor (m/s) of the per-scene observed reference speed: standing or jittering targets get this
#: one (curvature and heading noise have no effect at v = 0 anyway).
DEFAULT_MIN_REFERENCE_SPEED = 0.5

#: Rounding tolerance factor: a zero-std coordinate counts as moved when its change exceeds this
#: many units of the input dtype's machine epsilon times the propagated magnitude (see
#: :meth:`Noise.whitened`).
_TOL_ULPS = 16.0


def _check_sigma(sigma: Any, allow_zero: bool, owner: str) -> float:
    try:
        value = float(sigma)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}: expected sigma > 0 (metres, finite), got {sigma!r}") from None
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        extra = " (sigma = 0 only with allow_zero=True)" if value == 0 else ""
        raise ValueError(f"{owner}: expected sigma > 0 (metres, finite){extra}, got {sigma!r}")
    return value


def _check_past(scenes: Scenes, past: Tensor, name: str, owner: str) -> None:
    if not isinstance(past, Tensor) or past.shape != (scenes.B, scenes.H, 2):
        shape = tuple(past.shape) if isinstance(past, Tensor) else type(past).__name__
        raise ValueError(f"{owner}: {name}: expected shape [B={scenes.B}, H={scenes.H}, 2], got {shape}")
    finite = torch.isfinite(past.detach()).all(dim=-1).all(dim=-1)
    if not bool(finite.all()):
        i = int((~finite).nonzero()[0, 0])
        raise ValueError(f"{owner}: {name}: scene {i} has non-finite positions [H={scenes.H}, 2]")


class Noise:
    """Base class of the smoothing noises: Gaussian noise in the noise's own coordinates.

    Subclasses implement :meth:`stds`, :meth:`to_coords`, :meth:`from_coords` and may override
    :meth:`apply` (exact linear shortcut), :meth:`coord_delta` and :meth:`tolerance`.
    """

    sigma: float

    def __init__(self, sigma: float, allow_zero: bool = False) -> None:
        self.sigma = _check_sigma(sigma, allow_zero, type(self).__name__)
        self.allow_zero = bool(allow_zero)

    # ------------------------------------------------------------------ coordinates
    def stds(self, scenes: Scenes) -> Tensor:
        """Per-component std of the noise in its own coordinates, [B, H, 2] (dtype of past)."""
        raise NotImplementedError

    def to_coords(self, scenes: Scenes, past: Tensor) -> Tensor:
        """The noise's coordinates ``u`` [B, H, 2] of target positions ``past`` [B, H, 2]."""
        raise NotImplementedError

    def from_coords(self, scenes: Scenes, u: Tensor) -> Tensor:
        """Target positions [B, H, 2] of coordinates ``u`` [B, H, 2] (inverse of to_coords)."""
        raise NotImplementedError

    def config(self) -> dict[str, Any]:
        """JSON-serialisable description; :func:`noise_from_config` rebuilds the noise."""
        raise NotImplementedError

    # ------------------------------------------------------------------ drawing
    @property
    def is_zero(self) -> bool:
        return self.sigma == 0

    def eps(self, scenes: Scenes, n: int = 1, generator: torch.Generator | None = None) -> Tensor:
        """n noise draws per scene in the noise's coordinates, [B * n, H, 2], scene-major.

        Drawn on the generator's device (CPU generators give the same numbers for every device)
        and moved to ``scenes.device``. A zero noise returns zeros and consumes no random numbers.
        """
        n = _check_n(n, f"{type(self).__name__}.eps")
        s = self.stds(scenes).repeat_interleave(n, dim=0)  # [B*n, H, 2]
        if self.is_zero:
            return torch.zeros_like(s)
        device = generator.device if generator is not None else s.device
        z = torch.randn(s.shape, generator=generator, dtype=s.dtype, device=device).to(s.device)
        return z * s

    def apply(self, scenes: Scenes, past: Tensor, eps: Tensor) -> Tensor:
        """Noisy positions [N, H, 2] for positions ``past`` [N, H, 2] and noise ``eps`` [N, H, 2].

        ``scenes`` (N scenes) supplies dt and H. Differentiable w.r.t. ``past``.
        """
        return self.from_coords(scenes, self.to_coords(scenes, past) + eps)

    def draw(self, scenes: Scenes, n: int, generator: torch.Generator | None = None) -> Scenes:
        """B * n noisy copies, scene-major (the n copies of scene 0 first); only the target past
        is noised. Differentiable w.r.t. ``scenes.past``."""
        n = _check_n(n, f"{type(self).__name__}.draw")
        eps = self.eps(scenes, n, generator)
        rep = scenes.repeat(n)
        return rep.with_target_past(self.apply(rep, rep.target_past, eps))

    def __call__(self, scenes: Scenes, generator: torch.Generator | None = None) -> Scenes:
        """One noisy copy per scene (same B): the noise of noisy training."""
        return self.draw(scenes, 1, generator)

    # ------------------------------------------------------------------ whitened norm
    def coord_delta(self, scenes: Scenes, past: Tensor, perturbed: Tensor) -> Tensor:
        """``U(perturbed) - U(past)`` [B, H, 2] (angles wrapped); inputs in float64."""
        return self.to_coords(scenes, perturbed) - self.to_coords(scenes, past)

    def tolerance(self, scenes: Scenes, past: Tensor, perturbed: Tensor, eps: float) -> Tensor:
        """Rounding tolerance [B, H, 2] below which a zero-std coordinate counts as unmoved."""
        u = self.to_coords(scenes, past).abs()
        up = self.to_coords(scenes, perturbed).abs()
        return _TOL_ULPS * eps * (1.0 + torch.maximum(u, up))

    def whitened(self, scenes: Scenes, perturbed_past: Tensor) -> Tensor:
        """Whitened coordinate change ``diag(s)^-1 (U(x + delta) - U(x))``, [B, H, 2].

        ``x = scenes.target_past``, ``x + delta = perturbed_past`` [B, H, 2]. A coordinate with
        std 0 gives 0 where it is unmoved and ``+inf`` where it moves by more than the rounding
        tolerance (:meth:`tolerance`: a few machine epsilons of the input dtype times the
        magnitudes involved). Computed in float64, returned in ``perturbed_past``'s dtype;
        differentiable w.r.t. ``perturbed_past`` where finite.
        """
        owner = f"{type(self).__name__}.whitened"
        _check_past(scenes, perturbed_past, "perturbed_past", owner)
        dtype = perturbed_past.dtype if perturbed_past.is_floating_point() else torch.float32
        eps = max(torch.finfo(dtype).eps, torch.finfo(scenes.past.dtype).eps)
        x = scenes.target_past.double()
        xp = perturbed_past.double()
        # delta relative to the clean past, in float64 and in scene-local coordinates (the noise
        # coordinates are translation-covariant): exact for float32 inputs at city or UTM scale
        origin = x[:, -1:, :].detach()
        du = self.coord_delta(scenes, x - origin, xp - origin)
        s = self.stds(scenes).double()
        zero = s <= 0
        w = du / torch.where(zero, torch.ones_like(s), s)
        w = torch.where(zero, torch.zeros_like(w), w)
        if bool(zero.any()):
            tol = self.tolerance(scenes, x.detach(), xp.detach(), eps)
            moved = zero & (du.detach().abs() > tol)
            w = torch.where(moved, torch.full_like(w, math.inf), w)
        return w.to(dtype)

    def whitened_norm(self, scenes: Scenes, perturbed_past: Tensor) -> Tensor:
        """||delta||_w [B] of DESIGN 5: ``||whitened(scenes, perturbed_past)||_2`` per scene,
        ``+inf`` where a perturbation moves a coordinate that carries no noise."""
        w = self.whitened(scenes, perturbed_past)
        return torch.linalg.vector_norm(w.flatten(1), dim=1)


def _check_n(n: Any, owner: str) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"{owner}: expected the number of draws n >= 1 (int), got {n!r}")
    return n


class PositionCoords:
    """The coordinates of noise on the target's positions: the positions themselves (``to_coords``
    and ``from_coords`` the identity, ``apply`` adds, ``coord_delta`` subtracts; [B, H, 2] in and
    out), shared by :class:`PositionNoise` and :class:`smoothing.shaped.StepPositionNoise`."""

    def to_coords(self, scenes: Scenes, past: Tensor) -> Tensor:
        return past

    def from_coords(self, scenes: Scenes, u: Tensor) -> Tensor:
        return u

    def apply(self, scenes: Scenes, past: Tensor, eps: Tensor) -> Tensor:
        return past + eps

    def coord_delta(self, scenes: Scenes, past: Tensor, perturbed: Tensor) -> Tensor:
        return perturbed - past

    def tolerance(self, scenes: Scenes, past: Tensor, perturbed: Tensor, eps: float) -> Tensor:
        return _TOL_ULPS * eps * torch.maximum(past.abs(), perturbed.abs())


class PositionNoise(PositionCoords, Noise):
    """i.i.d. N(0, sigma^2) on each of the target's H x 2 observed positions (metres).

    ``stds = sigma`` everywhere, ``to_coords`` is the identity, and the whitened norm of a
    perturbation is ``||delta||_2 / sigma`` (Frobenius norm over H x 2).
    """

    def __init__(self, sigma: float, allow_zero: bool = False) -> None:
        super().__init__(sigma, allow_zero)

    def __repr__(self) -> str:
        return f"PositionNoise(sigma={self.sigma})"

    def config(self) -> dict[str, Any]:
        return {"kind": "position", "sigma": self.sigma}

    def stds(self, scenes: Scenes) -> Tensor:
        return torch.full((scenes.B, scenes.H, 2), self.sigma, dtype=scenes.past.dtype, device=scenes.device)


class ControlNoise(Noise):
    """Gaussian noise on the target's controls, pushed through an exact dynamics map.

    Parameters
    ----------
    sigma : float
        Position-equivalent noise level in metres (> 0).
    order : 1, 2 or "unicycle"
        1: noise on velocities, 2: on accelerations (exact integrators,
        ``x = Phi u`` with ``Phi = Integrator(order).matrix(H, dt)``); "unicycle": on
        acceleration and curvature of :class:`trajectories.dynamics.Unicycle`.
    noise_initial_state : bool
        Also noise the initial state (full rank; certificates need it). False reproduces the
        seed study (the first state is noise-free; the whitened norm of any perturbation that
        moves it is infinite).
    reference_speed : float or "observed"
        Unicycle only: the speed (m/s) at which heading and curvature stds are position-matched.
        ``"observed"`` (the default): per scene, the target's mean observed speed over its past,
        floored at ``min_reference_speed`` (:func:`observed_reference_speeds`), so that the last
        observed position's lateral std stays near sigma at any speed (highway included). A
        number fixes it for every scene; ``reference_speed=2.0`` reproduces the seed study.
    min_reference_speed : float
        Unicycle with ``reference_speed="observed"``: the floor (m/s) of the per-scene speed.

    Coordinates ``u`` [B, H, 2] and their stds (H observed steps, time step dt):

    * order 1: ``u = (p_0, v_1, ..., v_{H-1})``; ``std(v) = sigma / (sqrt(H) dt)``,
      ``std(p_0) = sigma / sqrt(H)`` (0 without initial-state noise). The last observed
      position then has std exactly sigma (``sigma sqrt((H-1)/H)`` without initial-state noise).
    * order 2: ``u = (p_0, v_1, a_2, ..., a_{H-1})``; ``std(a) = sigma sqrt(3) / (sqrt(H^3) dt^2)``,
      ``std(p_0) = sigma / sqrt(H)``, ``std(v_1) = sigma / (sqrt(H) (H - 1) dt)``. The last
      position's std is ``sigma sqrt(W_H / H^3 * 3 + 2 / H)`` with ``W_H = (H-2)(H-1)(2H-3)/6``,
      e.g. 0.914 sigma for H = 12 and 0.885 sigma for H = 8 (0.818 and 0.730 sigma without
      initial-state noise, which the seed's matching does not bring within 15 % of sigma).
    * "unicycle": ``u = ((x_0, y_0), (theta_1, v_1), (a_t, kappa_t) for t = 1..H-2)``;
      ``std(a) = sigma sqrt(3) / (sqrt(H^3) dt^2)`` as for order 2,
      ``std(kappa) = std(a) / v_ref^2``, ``std(x_0) = std(y_0) = sigma / sqrt(H)``,
      ``std(v_1) = sigma / (sqrt(H) (H - 1) dt)``, ``std(theta_1) = std(v_1) / v_ref``, with
      ``v_ref = reference_speed`` (per scene for ``"observed"``: the stds, and so the whitened
      norm, are then those of the clean scene passed as ``scenes``; a perturbed input drawn
      through :meth:`draw` gets the stds of its own observed speed — a certificate at x covers the
      smoother whose noise is fixed at x's stds, so pass a fixed number where the smoother must not
      depend on the input, e.g. the training split's ``certify.calibration.data_defaults``). Derivation: linearised about straight motion at speed v, an
      acceleration a_t moves the last position along the heading by ``dt^2 (H - 1 - t) a_t`` and a
      curvature kappa_t moves it sideways by ``v^2 dt^2 (H - 1 - t) kappa_t``, the same weights;
      a heading error theta_1 moves it sideways by ``v (H - 1) dt theta_1``. At ``v = v_ref`` the
      last position's longitudinal and lateral stds therefore both equal the order-2 value
      (0.914 sigma for H = 12); at speed v the lateral std is
      ``sigma sqrt(1/H + (v/v_ref)^2 / H + (v/v_ref)^4 3 W_H / H^3)``
      (:func:`unicycle_last_position_std`). Curvature and heading noise have no effect on a
      standing vehicle (v = 0): its noisy copies only move along its (filled-in) heading, plus the
      isotropic noise on (x_0, y_0). Its whitened norm is in (a, kappa) coordinates, computed via
      the nonlinear inverse map ``Unicycle.inverse`` (heading differences wrapped to [-pi, pi)).
      Because the clean curvature of a standing step is defined as 0, a tiny perturbation that
      sets a standing vehicle in motion can have a large whitened norm.
    """

    def __init__(
        self,
        sigma: float,
        order: int | str = 1,
        noise_initial_state: bool = True,
        reference_speed: float | str = OBSERVED,
        allow_zero: bool = False,
        min_reference_speed: float = DEFAULT_MIN_REFERENCE_SPEED,
    ) -> None:
        super().__init__(sigma, allow_zero)
        if order not in (1, 2, "unicycle") or isinstance(order, bool):
            raise ValueError(f"ControlNoise: expected order 1, 2 or 'unicycle', got {order!r}")
        self.reference_speed: float | str = _check_speed(
            reference_speed, "reference_speed", allow_observed=True
        )
        self.min_reference_speed = float(_check_speed(min_reference_speed, "min_reference_speed"))
        self.order = order
        self.noise_initial_state = bool(noise_initial_state)
        self._integrator = Integrator(order) if order in (1, 2) else None
        self._unicycle = Unicycle() if order == "unicycle" else None
        self._matrices: dict[tuple, tuple[Tensor, Tensor]] = {}

    def __repr__(self) -> str:
        extra = ""
        if self.order == "unicycle":
            extra = f", reference_speed={self.reference_speed!r}"
            if self.reference_speed == OBSERVED:
                extra += f", min_reference_speed={self.min_reference_speed}"
        return (
            f"ControlNoise(sigma={self.sigma}, order={self.order!r}, "
            f"noise_initial_state={self.noise_initial_state}{extra})"
        )

    def config(self) -> dict[str, Any]:
        cfg = {
            "kind": "control",
            "sigma": self.sigma,
            "order": self.order,
            "noise_initial_state": self.noise_initial_state,
        }
        if self.order == "unicycle":
            cfg["reference_speed"] = self.reference_speed
            if self.reference_speed == OBSERVED:
                cfg["min_reference_speed"] = self.min_reference_speed
        return cfg

    @property
    def min_steps(self) -> int:
        return 2 if self.order == 1 else 3

    def _check_scenes(self, scenes: Scenes) -> None:
        if self.min_steps > scenes.H:
            raise ValueError(
                f"ControlNoise(order={self.order!r}): expected at least H={self.min_steps} "
                f"observed steps, got H={scenes.H}"
            )

    @property
    def input_dependent(self) -> bool:
        """True when the noise's scale is read from the input it smooths (the unicycle with
        ``reference_speed="observed"``): then the noise at a perturbed input differs from the noise
        at the clean one, and no certificate holds for it (an attacker moves the observed speed too).
        Certificates refuse such a noise: fix the reference speed with a number, e.g.
        ``certify.calibration.data_defaults(train).reference_speed_median``."""
        return self.order == "unicycle" and self.reference_speed == OBSERVED

    # ------------------------------------------------------------------ stds
    def reference_speeds(self, scenes: Scenes) -> Tensor:
        """Unicycle: the reference speed (m/s) of every scene, float64 [B] (the fixed
        ``reference_speed``, or :func:`observed_reference_speeds` for ``"observed"``)."""
        if self.reference_speed == OBSERVED:
            return observed_reference_speeds(scenes, self.min_reference_speed)
        return torch.full((scenes.B,), float(self.reference_speed), dtype=torch.float64, device=scenes.device)

    def component_stds(self, H: int, dt: float, reference_speed: float | None = None) -> Tensor:
        """The per-component stds [H, 2] (float64) for H observed steps of dt seconds (unicycle:
        at ``reference_speed`` m/s, by default the fixed ``self.reference_speed``; required for
        ``"observed"``, whose stds are per scene: :meth:`stds`)."""
        s, sq = self.sigma, math.sqrt(H)
        out = torch.zeros(H, 2, dtype=torch.float64)
        init = 1.0 if self.noise_initial_state else 0.0
        if self.order == 1:
            out[0] = init * s / sq
            out[1:] = s / (sq * dt)
            return out
        sigma_a = s * math.sqrt(3.0) / (math.sqrt(H**3) * dt * dt)
        sigma_v1 = s / (sq * (H - 1) * dt)
        out[0] = init * s / sq
        if self.order == 2:
            out[1] = init * sigma_v1
            out[2:] = sigma_a
        else:  # unicycle: rows (x0, y0), (theta1, v1), (a_t, kappa_t)
            v = self.reference_speed if reference_speed is None else reference_speed
            if v == OBSERVED:
                raise ValueError(
                    "ControlNoise.component_stds: reference_speed='observed' is per scene: "
                    "give a reference_speed (m/s) or use stds(scenes)"
                )
            v = float(_check_speed(v, "reference_speed"))
            out[1, 0] = init * sigma_v1 / v
            out[1, 1] = init * sigma_v1
            out[2:, 0] = sigma_a
            out[2:, 1] = sigma_a / (v * v)
        return out

    def stds(self, scenes: Scenes) -> Tensor:
        """Per-component stds [B, H, 2] (dtype of past); unicycle: at each scene's reference speed
        (:meth:`reference_speeds`; constant w.r.t. ``scenes.past``, no gradient flows through it)."""
        self._check_scenes(scenes)
        dtype, device = scenes.past.dtype, scenes.device
        if self.order != "unicycle":
            s = self.component_stds(scenes.H, scenes.dt).to(dtype=dtype, device=device)
            return s.expand(scenes.B, -1, -1).clone()
        v = self.reference_speeds(scenes).to(device)  # [B] float64
        base = self.component_stds(scenes.H, scenes.dt, 1.0).to(device)  # [H, 2] at 1 m/s
        scale = torch.ones(scenes.B, scenes.H, 2, dtype=torch.float64, device=device)
        scale[:, 1, 0] = 1.0 / v  # theta_1: std(v_1) / v_ref
        scale[:, 2:, 1] = (1.0 / (v * v))[:, None]  # kappa_t: std(a) / v_ref^2
        return (base[None] * scale).to(dtype)

    # ------------------------------------------------------------------ integrator matrices
    def matrices(
        self, H: int, dt: float, dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu"
    ) -> tuple[Tensor, Tensor]:
        """Integrators only: ``(Phi, Phi^-1)`` [H, H] with ``x = Phi u`` per coordinate."""
        if self._integrator is None:
            raise ValueError("ControlNoise.matrices: the unicycle map is nonlinear (no matrix)")
        key = (H, float(dt), dtype, str(device))
        if key not in self._matrices:
            phi = self._integrator.matrix(H, dt, dtype=torch.float64)
            inv = torch.linalg.inv(phi)
            self._matrices[key] = (phi.to(dtype=dtype, device=device), inv.to(dtype=dtype, device=device))
        return self._matrices[key]

    # ------------------------------------------------------------------ coordinates
    def to_coords(self, scenes: Scenes, past: Tensor) -> Tensor:
        self._check_scenes(scenes)
        if self._integrator is not None:
            initial, controls = self._integrator.inverse(past, scenes.dt)
            return torch.cat([initial, controls], dim=-2)
        assert self._unicycle is not None  # order == "unicycle" (checked in __init__)
        initial, controls = self._unicycle.inverse(past, scenes.dt)
        return torch.cat([initial.reshape(*initial.shape[:-1], 2, 2), controls], dim=-2)

    def from_coords(self, scenes: Scenes, u: Tensor) -> Tensor:
        self._check_scenes(scenes)
        if self._integrator is not None:
            o = self.order
            return self._integrator.forward(u[..., :o, :], u[..., o:, :], scenes.dt)
        initial = u[..., :2, :].reshape(*u.shape[:-2], 4)
        assert self._unicycle is not None  # order == "unicycle" (checked in __init__)
        return self._unicycle.forward(initial, u[..., 2:, :], scenes.dt)

    def apply(self, scenes: Scenes, past: Tensor, eps: Tensor) -> Tensor:
        """Integrators: ``past + Phi eps`` (exact, linear). Unicycle:
        ``past + F(U(past) + eps) - F(U(past))`` in float64, so zero noise returns ``past``
        exactly (the unicycle round trip is exact only to 1e-4 m on jittering standing vehicles)."""
        self._check_scenes(scenes)
        if self._integrator is not None:
            phi, _ = self.matrices(scenes.H, scenes.dt, dtype=past.dtype, device=past.device)
            return past + torch.matmul(phi, eps)
        x = past.double()
        u = self.to_coords(scenes, x)
        moved = self.from_coords(scenes, u + eps.double()) - self.from_coords(scenes, u)
        return past + moved.to(past.dtype)

    # ------------------------------------------------------------------ whitened norm
    def coord_delta(self, scenes: Scenes, past: Tensor, perturbed: Tensor) -> Tensor:
        if self._integrator is not None:  # linear: U(x + delta) - U(x) = Phi^-1 delta
            return self.to_coords(scenes, perturbed - past)
        du = (self.to_coords(scenes, perturbed) - self.to_coords(scenes, past)).clone()
        du[..., 1, 0] = wrap_angle(du[..., 1, 0])  # heading theta_1
        return du

    def tolerance(self, scenes: Scenes, past: Tensor, perturbed: Tensor, eps: float) -> Tensor:
        """Integrators: ``16 eps |Phi^-1| max(|x|, |x'|)`` (rounding propagated from positions).
        Unicycle: ``16 eps |p_0|`` for (x_0, y_0), ``16 eps (|p_0| + |p_1|)_1 / dt`` for v_1 and
        ``16 eps (1 + max(|u|, |u'|))`` for theta_1 and the controls."""
        mag = torch.maximum(past.abs(), perturbed.abs())  # [B, H, 2]
        if self._integrator is not None:
            _, inv = self.matrices(scenes.H, scenes.dt, dtype=mag.dtype, device=mag.device)
            return _TOL_ULPS * eps * torch.matmul(inv.abs(), mag)
        tol = super().tolerance(scenes, past, perturbed, eps).clone()
        tol[..., 0, :] = _TOL_ULPS * eps * mag[..., 0, :]
        tol[..., 1, 1] = _TOL_ULPS * eps * mag[..., :2, :].sum(dim=(-1, -2)) / scenes.dt
        return tol


def _check_speed(value: Any, name: str, allow_observed: bool = False) -> float | str:
    if allow_observed and isinstance(value, str):
        if value != OBSERVED:
            raise ValueError(f"ControlNoise: expected {name} > 0 (m/s) or {OBSERVED!r}, got {value!r}")
        return value
    try:
        speed = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"ControlNoise: expected {name} > 0 (m/s), got {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(speed) or speed <= 0:
        raise ValueError(f"ControlNoise: expected {name} > 0 (m/s), got {value!r}")
    return speed


def observed_reference_speeds(scenes: Scenes, floor: float = DEFAULT_MIN_REFERENCE_SPEED) -> Tensor:
    """Per-scene reference speed (m/s) of the unicycle noise from the observed speed, float64 [B]:
    the mean over the target's H - 1 observed steps of ``||p_t - p_{t-1}|| / dt`` (computed in
    float64, detached), floored at ``floor`` m/s (> 0). Depends on the clean input only."""
    floor = float(_check_speed(floor, "min_reference_speed"))
    p = scenes.target_past.detach().double()  # [B, H, 2]
    p = p - p[:, -1:, :]  # translation-invariant: exact at UTM scale too
    speed = torch.linalg.vector_norm(torch.diff(p, dim=1), dim=-1).mean(dim=1) / float(scenes.dt)
    return speed.clamp(min=floor)


def unicycle_last_position_std(
    sigma: float,
    H: int,
    speed: float,
    reference_speed: float = DEFAULT_REFERENCE_SPEED,
    noise_initial_state: bool = True,
) -> tuple[float, float]:
    """Linearised (longitudinal, lateral) std in metres of the last observed position under
    ``ControlNoise(sigma, "unicycle", noise_initial_state, reference_speed)`` for a vehicle
    driving straight at ``speed`` m/s (see :class:`ControlNoise`)."""
    w = (H - 2) * (H - 1) * (2 * H - 3) / 6.0
    ctrl = 3.0 * w / H**3
    init = 1.0 / H if noise_initial_state else 0.0
    r = speed / reference_speed
    longitudinal = sigma * math.sqrt(init + init + ctrl)
    lateral = sigma * math.sqrt(init + init * r**2 + ctrl * r**4)
    return longitudinal, lateral


def noise_from_config(config: dict[str, Any]) -> Noise:
    """Rebuild a noise from :meth:`Noise.config` (``{"kind": "position" | "position-steps" |
    "control", ...}``)."""
    cfg = dict(config)
    kind = cfg.pop("kind", None)
    if kind == "position":
        return PositionNoise(**cfg)
    if kind == "position-steps":
        from smoothing.shaped import StepPositionNoise

        return StepPositionNoise(**cfg)
    if kind == "control":
        return ControlNoise(**cfg)
    raise ValueError(
        f"noise_from_config: expected kind 'position', 'position-steps' or 'control', got {kind!r}"
    )


def noise_from_name(kind: str, sigma: float) -> Noise:
    """The command-line noise names: ``"pos"`` -> ``PositionNoise(sigma)``; ``"ctrl"`` ->
    ``ControlNoise(sigma, order=2)`` (double integrator with a noisy initial state: full rank)."""
    if kind == "pos":
        return PositionNoise(sigma)
    if kind == "ctrl":
        return ControlNoise(sigma, order=2)
    raise ValueError(f"noise_from_name: expected 'pos' or 'ctrl', got {kind!r}")
