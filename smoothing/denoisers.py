"""Denoisers between the smoothing noise and the base model (DESIGN 4.1, denoised smoothing).

A denoiser ``D`` is an ``nn.Module`` called as ``D(past, dt)`` on target pasts ``[N, H, 2]``
(metres, oldest first, dt seconds) and returning ``[N, H, 2]`` on the input's device and dtype;
batched and differentiable w.r.t. ``past``. The smoothed draws become ``z_i = S(f(D(x + eps_i)))``;
every certificate holds unchanged because ``f o D`` is just another base function, provided D is
deterministic given its input (all denoisers here are).

* Linear denoisers (:class:`LinearDenoiser`) apply one fixed matrix ``M`` [H, H] to each
  coordinate (``D(x)[:, :, c] = M x[:, :, c]``), exposed by :meth:`LinearDenoiser.matrix` and cached
  per ``(H, dt, dtype, device)``:

  - :class:`Projection` (degree d): least-squares polynomial fit in time,
    ``M = V (V^T V)^-1 V^T`` (V the H x (d + 1) Vandermonde matrix), an orthogonal projection of
    rank d + 1;
  - :class:`KalmanSmoother`: the Rauch-Tung-Striebel smoother of a constant-velocity (``"cv"``)
    or constant-acceleration (``"ca"``) model with a diffuse prior, measurement std ``sigma``
    (the noise's sigma) and white-noise acceleration (cv) / jerk (ca) of spectral density ``q``;
  - :class:`SavitzkyGolay`: ``scipy.signal.savgol_filter(..., mode="interp")`` as a matrix.

* :class:`LearnedDenoiser`: a small residual MLP on the flattened, scene-local past (positions
  relative to the last observed one), trained by :func:`train_denoiser` with the reconstruction
  loss or the stability loss through the frozen base model; :meth:`LearnedDenoiser.save` /
  :func:`load_denoiser` (``torch.load(weights_only=True)``).

:func:`projected_whitened_norm` states a certificate in the smaller norm ``||P_row(M) delta||_2 / sigma``
(position noise, linear denoiser; DESIGN 4.1); :func:`denoiser_from_spec` parses the command-line
form and :func:`describe_denoiser` gives the JSON description recorded in configs and certificates.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy import linalg as sla
from scipy import signal
from torch import Tensor, nn

from trajectories.scene import Scenes

__all__ = [
    "DenoisedNoise",
    "Denoiser",
    "KalmanSmoother",
    "LearnedDenoiser",
    "LinearDenoiser",
    "Projection",
    "SavitzkyGolay",
    "bind_denoiser",
    "denoiser_from_config",
    "denoiser_from_spec",
    "describe_denoiser",
    "load_denoiser",
    "projected_whitened_norm",
    "row_space_projector",
    "train_denoiser",
]

#: File names of a saved :class:`LearnedDenoiser` inside its directory.
WEIGHTS_FILE = "denoiser.pt"
CONFIG_FILE = "denoiser.json"


def _check_past(past: Tensor, owner: str, H: int | None = None) -> None:
    if not isinstance(past, Tensor) or past.dim() != 3 or past.shape[-1] != 2:
        shape = tuple(past.shape) if isinstance(past, Tensor) else type(past).__name__
        raise ValueError(f"{owner}: expected target pasts [N, H, 2] (metres), got {shape}")
    if H is not None and past.shape[1] != H:
        raise ValueError(f"{owner}: expected target pasts [N, H={H}, 2], got {tuple(past.shape)}")


def _check_dt(dt: Any, owner: str) -> float:
    return _positive(dt, "a time step dt (seconds)", owner)


def _check_int(value: Any, name: str, owner: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) < minimum:
        raise ValueError(f"{owner}: expected {name} >= {minimum} (int), got {value!r}")
    return int(value)


class Denoiser(nn.Module):
    """Base class: ``forward(past [N, H, 2], dt) -> [N, H, 2]``; :meth:`describe` for configs."""

    name = "denoiser"

    def describe(self) -> dict[str, Any]:
        """JSON-able description (``{"name": ..., ...}``); :func:`denoiser_from_config` rebuilds it."""
        raise NotImplementedError

    @property
    def is_linear(self) -> bool:
        return False


class LinearDenoiser(Denoiser):
    """A fixed matrix ``M`` [H, H] applied to each coordinate of the past: ``D(x) = M x``."""

    def __init__(self) -> None:
        super().__init__()
        self._cache: dict[tuple, Tensor] = {}

    @property
    def is_linear(self) -> bool:
        return True

    def _matrix64(self, H: int, dt: float) -> np.ndarray:
        """The matrix [H, H] in float64 (subclasses)."""
        raise NotImplementedError

    def matrix(
        self, H: int, dt: float, dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu"
    ) -> Tensor:
        """``M`` [H, H] for H observed steps of dt seconds (computed in float64, cached)."""
        owner = f"{type(self).__name__}.matrix"
        H = _check_int(H, "H", owner, 1)
        dt = _check_dt(dt, owner)
        key = (H, dt, dtype, str(torch.device(device)))
        m = self._cache.get(key)
        if m is None:
            m = torch.as_tensor(self._matrix64(H, dt), dtype=torch.float64).to(dtype=dtype, device=device)
            self._cache[key] = m
        return m

    def forward(self, past: Tensor, dt: float) -> Tensor:
        _check_past(past, type(self).__name__)
        m = self.matrix(past.shape[1], dt, dtype=past.dtype, device=past.device)
        return torch.matmul(m, past)  # [H, H] @ [N, H, 2]


def row_space_projector(matrix: Tensor | np.ndarray, rtol: float = 1e-10) -> np.ndarray:
    """Orthogonal projector [H, H] (float64) on the row space of ``matrix`` [H, H]: ``V_r V_r^T``
    from the SVD, keeping singular values above ``rtol`` times the largest."""
    m = np.asarray(matrix.detach().cpu() if isinstance(matrix, Tensor) else matrix, dtype=np.float64)
    _, s, vt = np.linalg.svd(m)
    keep = s > rtol * (s[0] if s.size else 0.0)
    v = vt[keep]
    return v.T @ v


class Projection(LinearDenoiser):
    """Least-squares polynomial fit of degree ``degree`` (1, 2 or 3) in time, per coordinate:
    ``M = V (V^T V)^-1 V^T``, V the H x (d + 1) Vandermonde matrix (an orthogonal projection of
    rank d + 1; needs H >= d + 1). Computed as ``Q Q^T`` of a QR factorisation on times scaled to
    [-1, 1] (the same projection, better conditioned); independent of dt.

    ``halflife`` (observed steps, > 0; None: equal weights) makes it the *weighted* fit that keeps
    the latest motion: step t of H weighs ``w_t = 2^(-(H - 1 - t) / halflife)`` (the last step 1,
    one half-life earlier 1/2), ``M = V (V^T W V)^-1 V^T W`` with W = diag(w). Still linear of rank
    d + 1 and exact on polynomials of degree <= d (so with degree 2 the fit keeps a constant
    deceleration: the last velocity is not lagged), but an oblique projection (not symmetric):
    every certificate of ``f o D`` also holds in the norm ``||P delta|| / sigma`` with P the
    orthogonal projector on M's row space, span(W V) (:func:`row_space_projector`)."""

    name = "projection"

    def __init__(self, degree: int = 1, halflife: float | None = None) -> None:
        super().__init__()
        if isinstance(degree, bool) or degree not in (1, 2, 3):
            raise ValueError(f"Projection: expected degree 1, 2 or 3, got {degree!r}")
        if halflife is not None:
            if isinstance(halflife, bool) or not isinstance(halflife, (int, float)):
                raise ValueError(f"Projection: halflife must be a number of steps or None, got {halflife!r}")
            if not (math.isfinite(halflife) and halflife > 0):
                raise ValueError(
                    f"Projection: halflife must be > 0 observed steps (finite), got {halflife!r}"
                )
        self.degree = int(degree)
        self.halflife = None if halflife is None else float(halflife)

    def __repr__(self) -> str:
        extra = "" if self.halflife is None else f", halflife={self.halflife:g}"
        return f"Projection(degree={self.degree}{extra})"

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name, "degree": self.degree}
        if self.halflife is not None:  # absent = equal weights (descriptions from before the option)
            out["halflife"] = self.halflife
        return out

    def _matrix64(self, H: int, dt: float) -> np.ndarray:
        if self.degree + 1 > H:
            raise ValueError(
                f"Projection(degree={self.degree}): needs H >= {self.degree + 1} observed steps, got H={H}"
            )
        t = np.linspace(-1.0, 1.0, H) if H > 1 else np.zeros(1)
        V = np.vander(t, self.degree + 1, increasing=True)
        if self.halflife is None:
            q, _ = np.linalg.qr(V)
            return q @ q.T
        r = np.sqrt(0.5 ** ((H - 1 - np.arange(H)) / self.halflife))  # sqrt of the weights
        q, R = np.linalg.qr(r[:, None] * V)  # sqrt(W) V = Q R: M = V R^-1 Q^T sqrt(W)
        return (V @ np.linalg.solve(R, q.T)) * r[None, :]


def _kalman_model(model: str, dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, Q) of the continuous white-noise constant-velocity / constant-acceleration model."""
    if model == "cv":
        F = np.array([[1.0, dt], [0.0, 1.0]])
        Q = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    else:
        F = np.array([[1.0, dt, dt**2 / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        Q = q * np.array(
            [
                [dt**5 / 20, dt**4 / 8, dt**3 / 6],
                [dt**4 / 8, dt**3 / 3, dt**2 / 2],
                [dt**3 / 6, dt**2 / 2, dt],
            ]
        )
    return F, Q


class KalmanSmoother(LinearDenoiser):
    """Rauch-Tung-Striebel smoother of a constant-velocity (``model="cv"``, state (p, v)) or
    constant-acceleration (``"ca"``, state (p, v, a)) model, per coordinate, returning the smoothed
    positions.

    Measurement std ``sigma`` (metres): the smoothing noise's sigma, set from the noise when the
    smoother is attached to a :class:`smoothing.SmoothedPredictor` or a certificate
    (:func:`bind_denoiser`), or given here. ``q``: spectral density of the white-noise
    acceleration (cv, m^2/s^3) or jerk (ca, m^2/s^5). The prior on the first state is diffuse, so
    the smoother reproduces every noise-free trajectory of its model (lines for cv, parabolas for
    ca) exactly and, as q -> 0, tends to :class:`Projection` of degree 1 (cv) / 2 (ca).

    Being linear in the measurements, it is computed once per (H, dt) as the matrix of the
    equivalent batch least-squares problem (the posterior mean under the diffuse prior, which is
    what the sequential Kalman filter + RTS pass computes):
    minimise ``sum_t (y_t - p_t)^2 / sigma^2 + sum_t (s_t - F s_{t-1})^T Q^-1 (s_t - F s_{t-1})``,
    ``M = C Lambda^-1 C^T / sigma^2`` with ``Lambda = C^T C / sigma^2 + G^T Q^-1 G`` (C picks the
    positions, G the transition residuals; solved as the whitened stacked least-squares problem).
    M is symmetric with eigenvalues in (0, 1].
    """

    name = "kalman"

    def __init__(self, model: str = "cv", sigma: float | None = None, q: float = 1.0) -> None:
        super().__init__()
        if model not in ("cv", "ca"):
            raise ValueError(f"KalmanSmoother: expected model 'cv' or 'ca', got {model!r}")
        self.model = model
        self.sigma = None if sigma is None else _positive(sigma, "sigma (metres)", "KalmanSmoother")
        self.q = _positive(q, "q (process noise spectral density)", "KalmanSmoother")

    def __repr__(self) -> str:
        return f"KalmanSmoother(model={self.model!r}, sigma={self.sigma}, q={self.q})"

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "model": self.model, "sigma": self.sigma, "q": self.q}

    def with_sigma(self, sigma: float) -> KalmanSmoother:
        """A copy with measurement std ``sigma``."""
        return KalmanSmoother(self.model, sigma, self.q)

    def _matrix64(self, H: int, dt: float) -> np.ndarray:
        if self.sigma is None:
            raise ValueError(
                "KalmanSmoother: the measurement std sigma is not set; pass sigma=... or attach the "
                "smoother to a SmoothedPredictor / certificate, which sets it from the noise"
            )
        m = 2 if self.model == "cv" else 3
        if m > H:
            raise ValueError(
                f"KalmanSmoother(model={self.model!r}): needs H >= {m} observed steps, got H={H}"
            )
        F, Q = _kalman_model(self.model, dt, self.q)
        C = np.zeros((H, m * H))
        C[np.arange(H), m * np.arange(H)] = 1.0
        G = np.zeros((m * (H - 1), m * H))
        for t in range(1, H):
            G[m * (t - 1) : m * t, m * t : m * (t + 1)] = np.eye(m)
            G[m * (t - 1) : m * t, m * (t - 1) : m * t] = -F
        # whitened stacked system [C / sigma; L^-1 G] s = [y / sigma; 0] (Q = L L^T), solved by
        # least squares (QR), better conditioned than the normal equations for small q
        l_inv = sla.solve_triangular(np.linalg.cholesky(Q), np.eye(m), lower=True)
        A = np.vstack([C / self.sigma, np.kron(np.eye(H - 1), l_inv) @ G])
        rhs = np.vstack([np.eye(H) / self.sigma, np.zeros((m * (H - 1), H))])
        sol = np.linalg.lstsq(A, rhs, rcond=None)[0]  # [mH, H]
        M = C @ sol
        return (M + M.T) / 2


def _positive(value: Any, name: str, owner: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}: expected {name} > 0, got {value!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{owner}: expected {name} > 0, got {value!r}")
    return v


class SavitzkyGolay(LinearDenoiser):
    """Savitzky-Golay filter of odd ``window`` and polynomial ``order`` < window, as the matrix of
    ``scipy.signal.savgol_filter(x, window, order, mode="interp")`` along time: interior rows are
    ``scipy.signal.savgol_coeffs(window, order, use="dot")``, the first and last ``window // 2``
    rows evaluate the degree-``order`` least-squares fit to the first / last ``window`` points.
    Needs ``window <= H``; independent of dt."""

    name = "savgol"

    def __init__(self, window: int = 7, order: int = 2) -> None:
        super().__init__()
        window = _check_int(window, "window", "SavitzkyGolay", 1)
        order = _check_int(order, "order", "SavitzkyGolay", 0)
        if window % 2 == 0 or order >= window:
            raise ValueError(
                f"SavitzkyGolay: expected an odd window > order, got window={window}, order={order}"
            )
        self.window, self.order = window, order

    def __repr__(self) -> str:
        return f"SavitzkyGolay(window={self.window}, order={self.order})"

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "window": self.window, "order": self.order}

    def _matrix64(self, H: int, dt: float) -> np.ndarray:
        w, half = self.window, self.window // 2
        if w > H:
            raise ValueError(f"SavitzkyGolay(window={w}): needs H >= {w} observed steps, got H={H}")
        M = np.zeros((H, H))
        coeffs = signal.savgol_coeffs(w, self.order, use="dot")
        for i in range(half, H - half):
            M[i, i - half : i + half + 1] = coeffs
        t = np.arange(w, dtype=np.float64) - half
        q, _ = np.linalg.qr(np.vander(t, self.order + 1, increasing=True))
        fit = q @ q.T  # the least-squares fit on one window [w, w]
        M[:half, :w] = fit[:half]
        M[H - half :, H - w :] = fit[w - half :]
        return M


# ---------------------------------------------------------------------------------------------
# learned denoiser


class LearnedDenoiser(Denoiser):
    """Residual MLP on the scene-local past: ``D(x) = x + scale * mlp((x - x_last) / scale)``.

    ``x_last`` is the last observed position, so D commutes with translations. Input and output of
    the MLP are the flattened ``H x 2`` local past; ``layers`` hidden layers of width ``hidden``
    (SiLU); the last layer starts at zero (D starts as the identity). ``dt`` is the time step it was
    trained for (calls with another dt are refused). Runs in its parameters' dtype and device and
    returns the input's.
    """

    name = "learned"

    def __init__(self, H: int, dt: float, hidden: int = 64, layers: int = 2, scale: float = 1.0) -> None:
        super().__init__()
        self.H = _check_int(H, "H", "LearnedDenoiser", 1)
        self.dt = _check_dt(dt, "LearnedDenoiser")
        self.hidden = _check_int(hidden, "hidden", "LearnedDenoiser", 1)
        self.layers = _check_int(layers, "layers", "LearnedDenoiser", 1)
        self.scale = _positive(scale, "scale (metres)", "LearnedDenoiser")
        mods: list[nn.Module] = []
        width = 2 * self.H
        for _ in range(self.layers):
            mods += [nn.Linear(width, self.hidden), nn.SiLU()]
            width = self.hidden
        last = nn.Linear(width, 2 * self.H)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        self.net = nn.Sequential(*mods, last)
        self.source: str | None = None  # the checkpoint it was loaded from, if any

    def __repr__(self) -> str:
        return (
            f"LearnedDenoiser(H={self.H}, dt={self.dt}, hidden={self.hidden}, layers={self.layers}, "
            f"scale={self.scale:.4g})"
        )

    def architecture(self) -> dict[str, Any]:
        return {"H": self.H, "dt": self.dt, "hidden": self.hidden, "layers": self.layers, "scale": self.scale}

    def weights_sha256(self) -> str:
        """SHA-256 of the parameters (float64 bytes, in state-dict order): identifies the weights."""
        h = hashlib.sha256()
        for key, value in self.state_dict().items():
            h.update(key.encode())
            h.update(value.detach().cpu().double().numpy().tobytes())
        return h.hexdigest()

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "name": self.name,
            "config": self.architecture(),
            "weights_sha256": self.weights_sha256(),
        }
        if self.source is not None:
            out["path"] = self.source
        return out

    def forward(self, past: Tensor, dt: float) -> Tensor:
        _check_past(past, "LearnedDenoiser", self.H)
        dt = _check_dt(dt, "LearnedDenoiser")
        if abs(dt - self.dt) > 1e-9 * max(1.0, self.dt):
            raise ValueError(f"LearnedDenoiser: trained for dt={self.dt} s, called with dt={dt} s")
        w = next(self.net.parameters())
        x = past.to(dtype=w.dtype, device=w.device)
        local = (x - x[:, -1:, :]) / self.scale
        out = x + self.scale * self.net(local.flatten(1)).view_as(x)
        return out.to(dtype=past.dtype, device=past.device)

    def save(self, path: str | Path) -> Path:
        """Write ``path/denoiser.pt`` (state dict) and ``path/denoiser.json`` (architecture and the
        weights' hash) into the directory ``path`` (created); returns the weights file."""
        d = Path(path)
        d.mkdir(parents=True, exist_ok=True)
        weights = d / WEIGHTS_FILE
        torch.save({k: v.detach().cpu() for k, v in self.state_dict().items()}, weights)
        cfg = {"name": self.name, "config": self.architecture(), "weights_sha256": self.weights_sha256()}
        (d / CONFIG_FILE).write_text(json.dumps(cfg, indent=2) + "\n", encoding="utf-8")
        return weights


def load_denoiser(path: str | Path, map_location: str | torch.device = "cpu") -> LearnedDenoiser:
    """Load a :meth:`LearnedDenoiser.save` checkpoint: the directory, or its ``denoiser.pt``
    (``torch.load(weights_only=True)``; the JSON config beside it gives the architecture). The
    loaded weights' hash must match the one recorded in the config."""
    p = Path(path)
    d = p if p.is_dir() else p.parent
    weights, cfg_file = d / WEIGHTS_FILE, d / CONFIG_FILE
    if not weights.is_file() or not cfg_file.is_file():
        raise ValueError(
            f"load_denoiser: {path}: expected a directory with {WEIGHTS_FILE} and {CONFIG_FILE} "
            "(written by LearnedDenoiser.save)"
        )
    try:
        cfg = json.loads(cfg_file.read_text(encoding="utf-8"))
        arch = dict(cfg["config"])
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"load_denoiser: {cfg_file}: not a denoiser config ({err})") from None
    if cfg.get("name") != LearnedDenoiser.name:
        raise ValueError(f"load_denoiser: {cfg_file}: expected name 'learned', got {cfg.get('name')!r}")
    try:
        model = LearnedDenoiser(**arch)
    except (TypeError, ValueError) as err:
        raise ValueError(f"load_denoiser: {cfg_file}: not a denoiser config ({err})") from None
    try:
        state = torch.load(weights, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises many types for a damaged file
        raise ValueError(
            f"load_denoiser: {weights}: corrupt weights file ({type(err).__name__}: {err})"
        ) from None
    if not isinstance(state, dict):
        raise ValueError(f"load_denoiser: {weights}: holds {type(state).__name__}, not a state dict")
    try:
        model.load_state_dict(state)
    except (RuntimeError, KeyError) as err:
        raise ValueError(
            f"load_denoiser: {weights}: weights do not fit the architecture {arch} ({err})"
        ) from None
    expected = cfg.get("weights_sha256")
    if expected is not None and expected != model.weights_sha256():
        raise ValueError(f"load_denoiser: {weights}: the weights' hash differs from the one in {cfg_file}")
    model.source = str(d)
    model.to(map_location)
    return model.eval()


def _frozen(module: nn.Module) -> list[tuple[nn.Parameter, bool]]:
    flags = [(p, p.requires_grad) for p in module.parameters()]
    for p, _ in flags:
        p.requires_grad_(False)
    return flags


def train_denoiser(
    base: Any,
    scenes: Scenes,
    noise: Any,
    loss: str = "reconstruction",
    epochs: int = 20,
    lr: float = 1e-3,
    seed: int = 0,
    *,
    batch_size: int = 256,
    hidden: int = 64,
    layers: int = 2,
    k: int = 1,
    log: Callable[[dict[str, Any]], None] | None = None,
) -> LearnedDenoiser:
    """Train a :class:`LearnedDenoiser` on (noisy, clean) target pasts of ``scenes`` (a training
    split) under ``noise`` (a smoothing Noise: one fresh draw per batch).

    ``loss="reconstruction"``: mean of ``||D(x + eps) - x||^2``; ``loss="stability"``: mean of
    ``||S(f(D(x + eps))) - S(f(x))||^2`` through the frozen base model ``base`` (eval mode, its
    parameters frozen for the call; S = mean of ``k`` base samples, both sides drawn with the same
    seeded generator, i.e. common random numbers). Adam with learning rate ``lr``; ``epochs``
    passes over shuffled batches of ``batch_size`` scenes. Everything is seeded from ``seed``
    (initialisation, shuffling, noise). The MLP's ``scale`` is the std of the clean local pasts
    (at least the noise's sigma). Returns the denoiser in eval mode on ``scenes``' device.
    """
    if loss not in ("reconstruction", "stability"):
        raise ValueError(f"train_denoiser: loss must be 'reconstruction' or 'stability', got {loss!r}")
    epochs = _check_int(epochs, "epochs", "train_denoiser", 1)
    batch_size = _check_int(batch_size, "batch_size", "train_denoiser", 1)
    k = _check_int(k, "k", "train_denoiser", 1)
    lr = _positive(lr, "lr", "train_denoiser")
    if not isinstance(scenes, Scenes) or scenes.B < 1:
        raise ValueError("train_denoiser: expected a non-empty Scenes batch of training scenes")
    clean_all = scenes.target_past.detach()
    local = clean_all - clean_all[:, -1:, :]
    scale = max(float(local.std()) if local.numel() > 1 else 0.0, float(noise.sigma), 1e-3)
    gen = torch.Generator().manual_seed(int(seed))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        model = LearnedDenoiser(scenes.H, scenes.dt, hidden=hidden, layers=layers, scale=scale)
    model.to(scenes.device).train()
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    flags = _frozen(base) if loss == "stability" else []
    was_training = bool(getattr(base, "training", False))
    if loss == "stability":
        base.eval()
    try:
        for epoch in range(epochs):
            order = torch.randperm(scenes.B, generator=gen).to(scenes.device)
            total, count = 0.0, 0
            for start in range(0, scenes.B, batch_size):
                batch = scenes[order[start : start + batch_size]]
                noisy = noise(batch, gen).target_past
                out = model(noisy, batch.dt)
                if loss == "reconstruction":
                    value = ((out - batch.target_past) ** 2).sum(dim=(1, 2)).mean()
                else:
                    s = int(torch.randint(2**62, (1,), generator=gen))
                    with torch.no_grad():
                        ref = base.sample(
                            batch, k, generator=torch.Generator(batch.device).manual_seed(s)
                        ).mean(1)
                    pred = base.sample(
                        batch.with_target_past(out), k, generator=torch.Generator(batch.device).manual_seed(s)
                    ).mean(1)
                    value = ((pred - ref) ** 2).sum(dim=(1, 2)).mean()
                opt.zero_grad()
                value.backward()
                opt.step()
                total += float(value.detach()) * batch.B
                count += batch.B
            if log is not None:
                log({"epoch": epoch, "loss": total / count, "objective": loss})
    finally:
        for p, flag in flags:
            p.requires_grad_(flag)
        if was_training:
            base.train()
    return model.eval()


# ---------------------------------------------------------------------------------------------
# specs, descriptions, binding to a noise


def describe_denoiser(denoiser: nn.Module | None) -> dict[str, Any] | None:
    """JSON-able description of a denoiser (None for none): ``{"name": ..., ...parameters}``,
    for a learned one its architecture, the weights' SHA-256 and the checkpoint path if loaded.
    Any other module: ``{"name": <class name>, "repr": repr(module)}`` (not rebuildable)."""
    if denoiser is None:
        return None
    if isinstance(denoiser, Denoiser):
        return denoiser.describe()
    return {"name": type(denoiser).__name__, "repr": repr(denoiser)}


def denoiser_from_config(config: dict[str, Any] | None, noise: Any = None) -> nn.Module | None:
    """Rebuild a denoiser from :func:`describe_denoiser` (a learned one from its ``path`` if given,
    else its architecture with fresh weights that a state dict then fills)."""
    if config is None:
        return None
    cfg = dict(config)
    name = cfg.pop("name", None)
    if name == "projection":
        return Projection(cfg["degree"], cfg.get("halflife"))
    if name == "kalman":
        return bind_denoiser(
            KalmanSmoother(cfg.get("model", "cv"), cfg.get("sigma"), cfg.get("q", 1.0)), noise
        )
    if name == "savgol":
        return SavitzkyGolay(cfg["window"], cfg["order"])
    if name == "anchored":
        from smoothing.anchored import AnchoredFit

        return AnchoredFit(cfg["degree"], cfg["steps"])
    if name == "learned":
        if cfg.get("path"):
            return load_denoiser(cfg["path"])
        return LearnedDenoiser(**cfg["config"])
    raise ValueError(
        f"denoiser_from_config: unknown denoiser {name!r}; expected projection, kalman, savgol, anchored or learned"
    )


_SPEC_HELP = (
    "expected none, projection:D[:HALFLIFE] (D = 1, 2, 3; HALFLIFE > 0 steps), kalman:cv|ca[:Q], "
    "savgol:WINDOW:ORDER, "
    "anchored:D:STEP,STEP,... (e.g. anchored:2:0,1,-1) or a checkpoint path"
)


def _spec_ints(parts: list[str], spec: str) -> list[int]:
    try:
        return [int(p) for p in parts]
    except ValueError:
        raise ValueError(f"denoiser_from_spec: bad denoiser {spec!r}: {_SPEC_HELP}") from None


def denoiser_from_spec(spec: str | None, noise: Any = None) -> nn.Module | None:
    """The command-line form ``--denoiser NAME[:ARGS]``: ``none`` (None), ``projection:1`` (degree
    1, 2 or 3; ``projection:2:6`` the fit weighted with a half-life of 6 steps), ``kalman:cv`` / ``kalman:ca`` (optionally ``kalman:cv:Q`` with the spectral density
    Q), ``savgol:7:2`` (window, order), ``anchored:2:0,1,-1`` (degree, the steps it reads:
    :class:`smoothing.anchored.AnchoredFit`) or a path to a saved learned denoiser. ``noise`` sets the
    Kalman smoother's measurement std (its sigma). A bad spec is a ValueError saying what is
    expected."""
    if spec is None:
        return None
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"denoiser_from_spec: bad denoiser {spec!r}: {_SPEC_HELP}")
    text = spec.strip()
    name, *args = text.split(":")
    name = name.lower()
    if name == "none" and not args:
        return None
    if name == "projection" and len(args) in (1, 2):
        (degree,) = _spec_ints(args[:1], spec)
        if len(args) == 1:
            return Projection(degree)
        try:
            halflife = float(args[1])
        except ValueError:
            raise ValueError(f"denoiser_from_spec: bad denoiser {spec!r}: {_SPEC_HELP}") from None
        return Projection(degree, halflife)
    if name == "kalman" and len(args) in (1, 2) and args[0] in ("cv", "ca"):
        q = 1.0
        if len(args) == 2:
            try:
                q = float(args[1])
            except ValueError:
                raise ValueError(f"denoiser_from_spec: bad denoiser {spec!r}: {_SPEC_HELP}") from None
        return bind_denoiser(KalmanSmoother(args[0], q=q), noise)
    if name == "anchored" and len(args) == 2:
        from smoothing.anchored import AnchoredFit

        (degree,) = _spec_ints(args[:1], spec)
        return AnchoredFit(degree, _spec_ints(args[1].split(","), spec))
    if name == "savgol" and len(args) == 2:
        window, order = _spec_ints(args, spec)
        return SavitzkyGolay(window, order)
    if name in ("projection", "kalman", "savgol", "anchored", "none"):
        raise ValueError(f"denoiser_from_spec: bad denoiser {spec!r}: {_SPEC_HELP}")
    path = Path(text)
    if path.exists():
        return load_denoiser(path)
    raise ValueError(f"denoiser_from_spec: bad denoiser {spec!r} (no such checkpoint): {_SPEC_HELP}")


def bind_denoiser(denoiser: Any, noise: Any = None) -> nn.Module | None:
    """A denoiser ready for ``noise``: a spec string or config dict is parsed, and a
    :class:`KalmanSmoother` without ``sigma`` gets a copy with the noise's sigma (the measurement
    std; for control noise its position-equivalent sigma). Other modules are returned as given."""
    if denoiser is None:
        return None
    if isinstance(denoiser, str):
        return denoiser_from_spec(denoiser, noise)
    if isinstance(denoiser, dict):
        return denoiser_from_config(denoiser, noise)
    if not isinstance(denoiser, nn.Module):
        raise ValueError(
            f"expected a denoiser nn.Module called as denoiser(past, dt), got {type(denoiser).__name__}"
        )
    if isinstance(denoiser, KalmanSmoother) and denoiser.sigma is None and noise is not None:
        if float(noise.sigma) <= 0:
            raise ValueError(
                "KalmanSmoother: a zero noise gives no measurement std; pass sigma=... explicitly"
            )
        return denoiser.with_sigma(float(noise.sigma))
    return denoiser


# ---------------------------------------------------------------------------------------------
# the projected norm and noisy training through the denoiser


def projected_whitened_norm(noise: Any, scenes: Scenes, perturbed_past: Tensor, denoiser: Any) -> Tensor:
    """``||P_row(M) delta||_2 / sigma`` [B] for position noise and a linear denoiser ``D(x) = M x``.

    ``delta = perturbed_past - scenes.target_past`` ([B, H, 2]) and ``P_row(M)`` the orthogonal
    projector on M's row space (per coordinate; :func:`row_space_projector`). Because
    ``f(D(x + delta + eps)) = f(D(x + P_row delta + eps))``, every certificate of the denoised
    smoother at whitened radius rho also covers every delta with this norm <= rho; it is never
    larger than the plain whitened norm ``||delta||_2 / sigma``, equals it for a full-rank
    smoother (Kalman, most Savitzky-Golay filters) and for :class:`Projection` (degree d) it is
    ``||P delta|| / sigma`` with P itself (rank d + 1). Under a per-step position noise
    (:class:`smoothing.StepPositionNoise`) it is the reduced norm of
    :func:`smoothing.shaped.reduced_whitened_norm` instead.

    NaN where the statement does not apply: no denoiser or a nonlinear one (a learned denoiser),
    a non-position noise (control noise), or a zero noise. Computed in float64, returned in
    ``perturbed_past``'s dtype.
    """
    from smoothing.noise import PositionNoise
    from smoothing.shaped import StepPositionNoise, reduced_whitened_norm

    denoiser = bind_denoiser(denoiser, noise)
    dtype = perturbed_past.dtype if perturbed_past.is_floating_point() else torch.float32
    if isinstance(noise, StepPositionNoise) and isinstance(denoiser, LinearDenoiser):
        return reduced_whitened_norm(noise, scenes, perturbed_past, denoiser)
    if not isinstance(noise, PositionNoise) or noise.is_zero or not isinstance(denoiser, LinearDenoiser):
        return torch.full((scenes.B,), math.nan, dtype=dtype, device=perturbed_past.device)
    if perturbed_past.shape != (scenes.B, scenes.H, 2):
        raise ValueError(
            f"projected_whitened_norm: perturbed_past: expected shape [B={scenes.B}, H={scenes.H}, 2], "
            f"got {tuple(perturbed_past.shape)}"
        )
    delta = perturbed_past.double() - scenes.target_past.double()
    proj = torch.as_tensor(row_space_projector(denoiser.matrix(scenes.H, scenes.dt)), device=delta.device)
    out = torch.linalg.vector_norm(torch.matmul(proj, delta).flatten(1), dim=1) / noise.sigma
    return out.to(dtype)


class DenoisedNoise:
    """``noise`` followed by ``denoiser`` on the target's past: a callable
    ``(scenes, generator) -> Scenes`` for noisy training through the denoiser,
    ``trajectories.training.train(model, scenes, noise=DenoisedNoise(noise, denoiser))``.

    The denoiser's own parameters receive no gradient (it is evaluated without autograd unless the
    input past requires gradients, e.g. in an attack). ``sigma`` and :meth:`config` are the
    noise's, the latter with the denoiser's description under ``"denoiser"``.
    """

    def __init__(self, noise: Any, denoiser: Any) -> None:
        if not callable(noise) or not hasattr(noise, "sigma"):
            raise ValueError(f"DenoisedNoise: expected a smoothing Noise, got {type(noise).__name__}")
        self.noise = noise
        self.denoiser = bind_denoiser(denoiser, noise)
        self.sigma = noise.sigma

    def __repr__(self) -> str:
        return f"DenoisedNoise({self.noise!r}, {self.denoiser!r})"

    def config(self) -> dict[str, Any]:
        return {**self.noise.config(), "denoiser": describe_denoiser(self.denoiser)}

    def __call__(self, scenes: Scenes, generator: torch.Generator | None = None) -> Scenes:
        noisy = self.noise(scenes, generator)
        if self.denoiser is None:
            return noisy
        past = noisy.target_past
        if past.requires_grad:
            return noisy.with_target_past(self.denoiser(past, scenes.dt))
        with torch.no_grad():
            return noisy.with_target_past(self.denoiser(past, scenes.dt))
