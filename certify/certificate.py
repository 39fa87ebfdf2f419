"""The :class:`Certificate` value object (DESIGN.md sections 6 and 6.4) and the draws it rests on.

Every certificate method (percentile, bounded mean, alpha-trimming) returns one
:class:`Certificate`: per scene and per whitened radius rho a box ``[lower, upper]`` for every future
step, or an abstention (the box is infinite) with its reason and, where more draws would help, the
number of draws that would have been needed. The certified statement itself (what lies in the box,
with which probability) is method specific and recorded verbatim in :attr:`Certificate.statement`.

:func:`sample_summaries` draws the n summaries ``z_i = S(f(x + eps_i))`` that all methods use:
the base model's own sampling is part of the randomness, and the draws for a scene never depend
on other scenes' values (only on the shared generator stream).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np
import torch
from torch import Tensor

from certify import jsonio
from trajectories.predictors.base import Predictor, evaluation_mode
from trajectories.scene import Scenes

__all__ = [
    "BYTES_PER_DRAW_VALUE",
    "MEMORY_FRACTION",
    "Certificate",
    "CertificateWarning",
    "DrawSpec",
    "check_radii",
    "draw_plan",
    "make_certificate",
    "memory_limit",
    "noise_description",
    "read_jsonl",
    "sample_summaries",
    "worst_distance",
]

Summary = Literal["mean", "sample"]


class CertificateWarning(UserWarning):
    """Raised (as a warning) when a certificate abstains because n cannot reach alpha and radius,
    or when its statement is about a clipped statistic that differs from the unclipped one."""


# ---------------------------------------------------------------------------------------------
# input helpers shared by the certificate methods


def check_radii(radii: Sequence[float] | np.ndarray | float, where: str) -> np.ndarray:
    """Whitened radii as a float64 array [R] (R >= 1, finite, >= 0), or a ValueError."""
    arr = np.atleast_1d(np.asarray(radii, dtype=np.float64))
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{where}: expected radii as a non-empty 1-d sequence, got shape {arr.shape}")
    if np.any(~np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"{where}: expected finite whitened radii >= 0, got {arr.tolist()}")
    return arr


def noise_description(noise: Any) -> tuple[str, float, bool]:
    """(name, sigma, is position noise) of a smoothing noise model."""
    name = type(noise).__name__
    sigma = float(noise.sigma)
    try:
        from smoothing import PositionNoise

        is_position = isinstance(noise, PositionNoise)
    except ImportError:  # pragma: no cover
        is_position = name == "PositionNoise"
    return name, sigma, is_position


# ---------------------------------------------------------------------------------------------
# memory: an up-front estimate refuses an n that cannot fit

#: Bytes a certificate holds per summary value ``z_i[t, c]`` (B * n * T * 2 values) at its peak,
#: with about 30 % margin over the peak measured by ``python benchmarks/denoised.py --memory``
#: (ConstantVelocity, B = 1, T = 12, n = 10^6, fresh process, VmHWM - VmRSS): percentile 30.4
#: bytes (float32 summaries, their float64 transposed copy, the sort, the padded order statistics),
#: bounded mean 18.1 (float64 summaries, the clipped copy, the clip masks), alpha-trimming 27.6
#: (the selection and estimation summaries, float64 copies, the in-box test); ``summaries``: the
#: float32 draws and their concatenation (sample_summaries alone).
BYTES_PER_DRAW_VALUE = {"percentile": 40, "bounded-mean": 24, "alpha-trimming": 36, "summaries": 8}
#: Share of the machine's physical memory a certificate may plan to use.
MEMORY_FRACTION = 0.5


def memory_limit() -> int:
    """Bytes a certificate may plan to hold: :data:`MEMORY_FRACTION` of the physical memory
    (``os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")``); 8 GiB where unknown."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
        total = 16 * 2**30
    return int(MEMORY_FRACTION * total)


# ---------------------------------------------------------------------------------------------
# the draws: one specification shared by every certificate method


@dataclass(frozen=True)
class DrawSpec:
    """What a certificate's draws are: n summaries ``z_i = S(f(D(x + eps_i)))`` per scene.

    ``noise``: the smoothing noise (eps_i i.i.d. on the target's past); ``n`` draws per scene;
    ``k`` base samples per noisy input and ``summary`` S (``"mean"`` over the k samples, or
    ``"sample"``: the single sample, k = 1); ``chunk_size``: noisy scenes per base-model call
    (None: the smoother's per-device default); ``denoiser``: the denoiser D of denoised smoothing
    (DESIGN 4.1; None: the identity), bound to the noise (:func:`smoothing.bind_denoiser`: a
    Kalman smoother gets the noise's sigma, spec strings are parsed). Counts must be integers
    (10.0 is 10; 10.5 is refused, never truncated). ``where`` names the caller in errors.
    """

    noise: Any
    n: int
    k: int = 1
    summary: Summary = "mean"
    chunk_size: int | None = None
    denoiser: Any = None
    where: str = field(default="sample_summaries", compare=False, repr=False)

    def __post_init__(self) -> None:
        from certify.bounds import check_count
        from smoothing import bind_denoiser

        w = self.where
        if getattr(self.noise, "input_dependent", False):
            raise ValueError(
                f"{w}: {self.noise!r} reads its scale from the input it smooths (reference_speed='observed'), "
                "so the noise at a perturbed input is not the noise at the clean one and no certificate "
                "holds; give a fixed reference_speed in m/s (e.g. "
                "certify.calibration.data_defaults(train).reference_speed_median)"
            )
        if self.summary not in ("mean", "sample"):
            raise ValueError(f"{w}: summary must be 'mean' or 'sample', got {self.summary!r}")
        object.__setattr__(self, "n", check_count(self.n, "n", where=f"{w}: "))
        object.__setattr__(self, "k", check_count(self.k, "k", where=f"{w}: "))
        if self.summary == "sample" and self.k != 1:
            raise ValueError(f"{w}: summary='sample' uses one base sample per draw (k=1), got k={self.k}")
        if self.chunk_size is not None:
            chunk = check_count(
                self.chunk_size, "chunk_size (noisy scenes per base-model call)", where=f"{w}: "
            )
            object.__setattr__(self, "chunk_size", chunk)
        try:
            object.__setattr__(self, "denoiser", bind_denoiser(self.denoiser, self.noise))
        except ValueError as err:
            raise ValueError(f"{w}: denoiser: {err}") from None

    @classmethod
    def for_certificate(
        cls,
        noise: Any,
        n: int,
        summary: Summary,
        k: int | None,
        chunk_size: int | None,
        denoiser: Any,
        where: str,
        *,
        n_name: str = "n",
        n_minimum: int = 1,
    ) -> DrawSpec:
        """The draws of a certificate method: k defaults to 20 for ``summary="mean"`` and 1 for
        ``"sample"``; ``n`` (called ``n_name`` in errors) must be an integer >= ``n_minimum``."""
        from certify.bounds import check_count

        n = check_count(n, n_name, minimum=n_minimum, where=f"{where}: ")
        K = (20 if summary == "mean" else 1) if k is None else k
        return cls(noise, n, K, summary, chunk_size, denoiser, where=where)

    def with_n(self, n: int) -> DrawSpec:
        return dataclasses.replace(self, n=n)

    # ------------------------------------------------------------------ descriptions
    def denoiser_description(self) -> dict[str, Any] | None:
        from smoothing import describe_denoiser

        return describe_denoiser(self.denoiser)

    def summary_text(self) -> str:
        """``S(f(D(x + delta + eps)))`` with S and D spelled out, for certificate statements."""
        s = f"S = {self.summary} of {self.k} base samples"
        if self.denoiser is None:
            return f"S(f(x + delta + eps)) ({s})"
        return f"S(f(D(x + delta + eps))) ({s}; denoiser D = {self.denoiser!r})"

    def norm_text(self, radius: str) -> str:
        """``||delta||_w <= radius under Noise(sigma)``, plus the projected norm where it applies."""
        from smoothing import LinearDenoiser, PositionNoise, StepPositionNoise

        name, sigma, _ = noise_description(self.noise)
        described = getattr(self.noise, "norm_description", None)  # noises with more than a sigma
        text = f"||delta||_w <= {radius} under {described() if callable(described) else f'{name}(sigma={sigma:g})'}"
        if isinstance(self.denoiser, LinearDenoiser) and isinstance(self.noise, PositionNoise):
            text += (
                " (equally for every delta with ||P_row(D) delta||_2 / sigma <= the same radius, "
                "smoothing.projected_whitened_norm: D is linear)"
            )
        elif isinstance(self.denoiser, LinearDenoiser) and isinstance(self.noise, StepPositionNoise):
            text += (
                " (equally for every delta whose reduced norm min{||Sigma^-1/2 delta'|| : D delta' = D delta} "
                "is <= the same radius, smoothing.shaped.reduced_whitened_norm: D is linear)"
            )
        return text

    def grid_statement(self, alpha: float, T: int, claim: str) -> str:
        """The statement of boxes over a radius grid: with probability >= 1 - alpha over the n
        draws, for every radius and every perturbation within it, ``claim`` lies in the box."""
        return (
            f"With probability >= {1 - alpha:g} over the n={self.n} noisy draws, for every radius rho in the grid "
            f"and every perturbation delta of the target's past with {self.norm_text('rho')}, {claim} lies in "
            f"[lower, upper], jointly over all T={T} steps, both coordinates and all radii."
        )

    # ------------------------------------------------------------------ memory
    def check_memory(self, B: int, T: int, method: str, draws: int | None = None) -> int:
        """Refuse, before anything is allocated, draws whose estimated peak memory exceeds
        :func:`memory_limit`: ``B * draws * T * 2 * BYTES_PER_DRAW_VALUE[method]`` bytes plus one
        block of raw base outputs (``draws`` defaults to n). Returns the estimate in bytes."""
        m = self.n if draws is None else int(draws)
        block, chunk = draw_plan(m, B, self.chunk_size, "cpu", self.k)
        estimate = B * m * T * 2 * BYTES_PER_DRAW_VALUE[method] + B * block * self.k * T * 2 * 4
        limit = memory_limit()
        if estimate > limit:
            raise ValueError(
                f"{self.where}: n={m} draws of B={B} scenes (T={T}) need about {estimate / 2**30:.3g} GiB "
                f"({BYTES_PER_DRAW_VALUE[method] * T * 2} bytes per draw and scene), more than the limit of "
                f"{limit / 2**30:.3g} GiB ({MEMORY_FRACTION:g} of the physical memory); certify fewer scenes "
                "per call or lower n"
            )
        return estimate

    # ------------------------------------------------------------------ drawing
    @torch.no_grad()
    def draw(self, predictor: Predictor, scenes: Scenes, generator: torch.Generator | None = None) -> Tensor:
        """The summaries [B, n, T, 2] (detached); see :func:`sample_summaries`."""
        block, chunk = draw_plan(self.n, scenes.B, self.chunk_size, scenes.device, self.k)
        from smoothing import SmoothedPredictor

        smoother = SmoothedPredictor(predictor, self.noise, n=block, chunk_size=chunk, denoiser=self.denoiser)
        # certify the deployed (evaluation-mode) model and denoiser
        with evaluation_mode(predictor), evaluation_mode(self.denoiser):
            return _draw_blocks(smoother, scenes, self.n, block, self.k, self.summary, generator, self.where)


def sample_summaries(
    predictor: Predictor,
    scenes: Scenes,
    noise: Any,
    n: int,
    *,
    k: int = 1,
    summary: Summary = "mean",
    generator: torch.Generator | None = None,
    chunk_size: int | None = None,
    where: str = "sample_summaries",
    denoiser: Any = None,
) -> Tensor:
    """The n summaries ``z_i = S(f(D(x + eps_i)))`` per scene, ``[B, n, T, 2]`` (detached).

    ``eps_i`` are i.i.d. draws of ``noise`` on the target's past (``noise.draw``, via
    ``smoothing.SmoothedPredictor.draws``), ``D`` the ``denoiser`` (identity for None; DESIGN
    4.1), ``f`` is ``predictor`` with its own sampling (``k`` samples per noisy input) and ``S``
    is the mean over the k samples (``summary="mean"``) or the single sample
    (``summary="sample"``, k must be 1). ``chunk_size`` bounds the number of noisy
    scenes per base-model call (default: the smoother's per-device default, :func:`draw_plan`);
    the draws are made in blocks of ``max(1, BLOCK_CHUNKS * chunk_size // B)`` copies per scene,
    each block one :meth:`smoothing.SmoothedPredictor.draws` call whose chunks run
    ``smoothing.default_workers`` at a time, and reduced to summaries at once, so memory stays at
    about ``BLOCK_CHUNKS * chunk_size * k * T * 2`` raw values plus the ``B * n * T * 2`` summaries,
    for any n. The draws depend on the seed, B and ``chunk_size`` (not on the number of workers,
    threads or anything else). Same as ``DrawSpec(noise, n, k, summary, chunk_size,
    denoiser).draw(predictor, scenes, generator)``.

    Raises ValueError naming the scene index when the predictor returns a non-finite value, and
    for non-integer counts.
    """
    spec = DrawSpec(noise, n, k, summary, chunk_size, denoiser, where=where)
    spec.check_memory(scenes.B, predictor.horizon_for(scenes), "summaries")
    return spec.draw(predictor, scenes, generator)


#: Chunks per :func:`sample_summaries` block (at least the number of workers worth running).
BLOCK_CHUNKS = 8


def draw_plan(
    n: int, B: int, chunk_size: int | None = None, device: torch.device | str = "cpu", k: int = 1
) -> tuple[int, int]:
    """``(block, chunk)`` of :func:`sample_summaries`: draws per scene made at a time, and the most
    noisy scenes per base-model call (``chunk_size``, default the smoother's
    ``smoothing.default_chunk_size(device, k)``, k base samples per draw).
    ``block = max(1, min(BLOCK_CHUNKS * chunk // B, n))``: a block of several chunks, so that the
    smoother can run them concurrently (``smoothing.default_workers``); a constant, so that the
    draws do not depend on the machine's thread count."""
    from smoothing.smoothed import default_chunk_size

    chunk = default_chunk_size(device, k) if chunk_size is None else int(chunk_size)
    return max(1, min(BLOCK_CHUNKS * chunk // B, n)), chunk


def _draw_blocks(
    smoother: Any,
    scenes: Scenes,
    n: int,
    block: int,
    k: int,
    summary: str,
    generator: torch.Generator | None,
    where: str,
) -> Tensor:
    out: list[Tensor] = []
    done = 0
    while done < n:
        m = min(block, n - done)
        draws = smoother.draws(scenes, n=m, k=k, generator=generator)  # [B, m, k, T, 2]
        z = draws.mean(dim=2) if summary == "mean" else draws[:, :, 0]
        bad = ~torch.isfinite(z).flatten(1).all(dim=1)
        if bool(bad.any()):
            i = int(bad.nonzero()[0, 0])
            sid = "" if scenes.scene_id is None else f" (scene_id {int(scenes.scene_id[i])})"
            raise ValueError(
                f"{where}: the predictor returned non-finite predictions [n, k, T, 2] for scene {i}{sid} "
                f"on its noisy inputs; expected finite positions in metres"
            )
        out.append(z.detach())
        done += m
    return torch.cat(out, dim=1)


# ---------------------------------------------------------------------------------------------
# JSON encoding: one encoder for the project (certify.jsonio): finite floats stay numbers,
# +-inf become the strings "inf" / "-inf", NaN "nan" (files written before it hold null for NaN)


def _encode(value: Any) -> Any:
    return jsonio.encode(value)


def _decode_number(value: Any) -> Any:
    if isinstance(value, list):
        return [_decode_number(v) for v in value]
    if value is None:  # NaN in files written before certify.jsonio
        return float("nan")
    return jsonio.decode(value)


def _decode_params(value: Any) -> Any:
    return jsonio.decode(value)


_HEADER = (
    "method",
    "noise",
    "sigma",
    "n",
    "alpha",
    "seed",
    "statement",
    "radii",
    "radii_m",
    "params",
    "denoiser",
)


def worst_distance(lower: np.ndarray, upper: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Largest mean distance [B, R] of any trajectory inside the boxes ``[lower, upper]`` [B, R, T, 2]
    from ``points`` [B, T, 2] (NaN = a missing step, left out of the mean):
    ``(1/T_obs) sum_t ||max(|lo_t - y_t|, |hi_t - y_t|)||_2`` over the observed steps. inf where a
    box is infinite, NaN without observed steps (:meth:`Certificate.certified_ade`)."""
    mask = np.asarray(np.isfinite(points).all(axis=-1))  # [B, T]
    ys = np.where(mask[..., None], points, 0.0)[:, None]  # [B, 1, T, 2]
    with np.errstate(invalid="ignore"):
        worst = np.maximum(np.abs(lower - ys), np.abs(upper - ys))  # [B, R, T, 2]
        dist = np.sqrt((worst**2).sum(axis=-1))  # [B, R, T]
    dist = np.where(mask[:, None], dist, 0.0)
    count = mask.sum(axis=-1)[:, None]  # [B, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        out = dist.sum(axis=-1) / count
    return np.where(count > 0, out, np.nan)


@dataclass
class Certificate:
    """Per-scene certified boxes over a grid of whitened radii (DESIGN.md 6).

    Fields
    ------
    method : str
        ``"percentile"``, ``"bounded-mean"`` or ``"alpha-trimming"``.
    noise, sigma : str, float
        The smoothing noise model's class name and its sigma (metres for position noise).
    n : int
        Number of noisy draws the bounds were estimated from (estimation draws only).
    alpha : float
        The certificate's failure probability: the statement holds with probability >= 1 - alpha
        over the draws (for alpha-trimming: beta, the Clopper-Pearson level).
    seed : int or None
        Seed of the ``torch.Generator`` the draws came from.
    radii : ndarray [R]
        Whitened radii rho (DESIGN.md 5). ``radii_m`` [R]: rho * sigma in metres for position noise,
        None for other noise models (their whitened norm is not a distance).
    lower, upper : ndarray [B, R, T, 2]
        The boxes; -inf / +inf where the certificate abstains.
    abstain : ndarray [B, R] bool
        True where no (finite) box is certified; ``reasons[b][r]`` says why ("" otherwise).
    n_needed : ndarray [B, R] float
        Where an abstention could be lifted by more draws, the number of draws that would be
        needed (see each method); +inf where no number of draws would do, NaN where not applicable.
    center : ndarray [B, T, 2]
        The point estimate of the smoothed prediction at the clean input (method specific).
    scene_id : ndarray [B] int or None
        ``scenes.scene_id`` of the certified scenes.
    statement : str
        The certified statement in words, with the noise model, radius and failure probability.
    params : dict
        Method parameters (JSON-serialisable scalars and lists), e.g. ``p``, ``band``, ``trim``.
    per_scene : dict of str -> ndarray [B, ...]
        Method-specific per-scene results, e.g. alpha-trimming's certified ``radius``.
    denoiser : dict or None
        The denoiser D of denoised smoothing the draws went through (DESIGN 4.1;
        :func:`smoothing.describe_denoiser`), None without one (and in JSON lines written before
        the field existed).

    For alpha-trimming, which certifies one radius per scene rather than a box per radius, the box
    at a query radius rho is the accepted box A when ``rho <= per_scene["radius"]`` and an
    abstention otherwise (also when the certified radius is <= 0).

    An abstained box is infinite, so :meth:`contains` is True and :meth:`certified_ade` is inf
    there: mask with :attr:`abstain` when computing rates.
    """

    method: str
    noise: str
    sigma: float
    n: int
    alpha: float
    seed: int | None
    radii: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    abstain: np.ndarray
    reasons: list[list[str]]
    n_needed: np.ndarray
    center: np.ndarray
    scene_id: np.ndarray | None = None
    radii_m: np.ndarray | None = None
    statement: str = ""
    params: dict[str, Any] = field(default_factory=dict)
    per_scene: dict[str, np.ndarray] = field(default_factory=dict)
    denoiser: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        self.radii = np.asarray(self.radii, dtype=np.float64).reshape(-1)
        self.lower = np.asarray(self.lower, dtype=np.float64)
        self.upper = np.asarray(self.upper, dtype=np.float64)
        R = self.radii.shape[0]
        if self.lower.ndim != 4 or self.lower.shape[1] != R or self.lower.shape[-1] != 2:
            raise ValueError(f"Certificate.lower: expected shape [B, R={R}, T, 2], got {self.lower.shape}")
        if self.upper.shape != self.lower.shape:
            raise ValueError(
                f"Certificate.upper: expected shape {self.lower.shape} like lower, got {self.upper.shape}"
            )
        B, _, T, _ = self.lower.shape
        self.abstain = np.asarray(self.abstain, dtype=bool).reshape(B, R)
        self.n_needed = np.asarray(self.n_needed, dtype=np.float64).reshape(B, R)
        self.center = np.asarray(self.center, dtype=np.float64)
        if self.center.shape != (B, T, 2):
            raise ValueError(f"Certificate.center: expected shape [B={B}, T={T}, 2], got {self.center.shape}")
        if len(self.reasons) != B or any(len(r) != R for r in self.reasons):
            raise ValueError(f"Certificate.reasons: expected B={B} lists of R={R} strings")
        self.reasons = [[str(s) for s in r] for r in self.reasons]
        if self.scene_id is not None:
            self.scene_id = np.asarray(self.scene_id, dtype=np.int64).reshape(B)
        if self.radii_m is not None:
            self.radii_m = np.asarray(self.radii_m, dtype=np.float64).reshape(R)
        bad = np.isnan(self.lower) | np.isnan(self.upper) | (self.lower > self.upper)
        if bad.any():
            b = int(np.argwhere(bad)[0, 0])
            raise ValueError(f"Certificate: scene {b} has NaN or empty boxes (lower > upper)")
        self.per_scene = {k: np.asarray(v) for k, v in self.per_scene.items()}
        for k, v in self.per_scene.items():
            if v.ndim == 0 or v.shape[0] != B:
                raise ValueError(f"Certificate.per_scene[{k!r}]: expected shape [B={B}, ...], got {v.shape}")
        self.n = int(self.n)
        self.alpha = float(self.alpha)
        self.sigma = float(self.sigma)

    # ------------------------------------------------------------------ shapes
    @property
    def B(self) -> int:
        return self.lower.shape[0]

    @property
    def R(self) -> int:
        return self.lower.shape[1]

    @property
    def T(self) -> int:
        return self.lower.shape[2]

    def __len__(self) -> int:
        return self.B

    def box(self, radius_index: int) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper), each [B, T, 2], at ``radii[radius_index]``."""
        if not -self.R <= radius_index < self.R:
            raise IndexError(f"Certificate.box: radius index {radius_index} out of range for R={self.R}")
        return self.lower[:, radius_index], self.upper[:, radius_index]

    # ------------------------------------------------------------------ planner quantities (6.4)
    def _worst_distance(self, points: np.ndarray | Tensor, name: str) -> np.ndarray:
        y = np.asarray(points.detach().cpu() if isinstance(points, Tensor) else points, dtype=np.float64)
        if y.shape != (self.B, self.T, 2):
            raise ValueError(f"Certificate.{name}: expected shape [B={self.B}, T={self.T}, 2], got {y.shape}")
        return worst_distance(self.lower, self.upper, y)

    def certified_ade(self, future: np.ndarray | Tensor) -> np.ndarray:
        """Certified ADE bound [B, R] against the ground truth ``future`` [B, T, 2] (NaN = missing).

        ``(1/T_obs) sum_t ||max(|lo_t - y_t|, |hi_t - y_t|)||_2`` over the observed steps: the
        largest ADE of any trajectory inside the box. inf where abstaining, NaN without observed steps.
        """
        return self._worst_distance(future, "certified_ade")

    def certified_fde(self, future: np.ndarray | Tensor) -> np.ndarray:
        """Certified FDE bound [B, R]: the largest distance of any point of the box from the ground
        truth ``future`` [B, T, 2] at its last observed (finite) step. inf where abstaining, NaN
        without observed steps."""
        y = np.asarray(future.detach().cpu() if isinstance(future, Tensor) else future, dtype=np.float64)
        if y.shape != (self.B, self.T, 2):
            raise ValueError(
                f"Certificate.certified_fde: expected shape [B={self.B}, T={self.T}, 2], got {y.shape}"
            )
        obs = np.asarray(np.isfinite(y).all(axis=-1), dtype=bool)  # [B, T]
        seen: np.ndarray = np.asarray(obs.any(axis=1), dtype=bool)  # [B]
        last = self.T - 1 - np.argmax(obs[:, ::-1], axis=1)  # [B] last observed step
        rows = np.arange(self.B)
        yl = np.where(seen[:, None], y[rows, last], 0.0)[:, None]  # [B, 1, 2]
        lo, hi = self.lower[rows, :, last], self.upper[rows, :, last]  # [B, R, 2]
        with np.errstate(invalid="ignore"):
            dist = np.sqrt((np.maximum(np.abs(lo - yl), np.abs(hi - yl)) ** 2).sum(axis=-1))
        return np.where(seen[:, None], dist, np.nan)

    def certified_deviation(self, reference: np.ndarray | Tensor | None = None) -> np.ndarray:
        """Largest mean deviation [B, R] of any point of the box from ``reference`` [B, T, 2].

        ``reference`` defaults to :attr:`center`, the clean smoothed prediction; same formula as
        :meth:`certified_ade`.
        """
        return self._worst_distance(self.center if reference is None else reference, "certified_deviation")

    def contains(self, points: np.ndarray | Tensor, radius_index: int) -> np.ndarray:
        """[B] bool: ``points`` [B, T, 2] lie in the box at ``radii[radius_index]`` at every finite step."""
        y = np.asarray(points.detach().cpu() if isinstance(points, Tensor) else points, dtype=np.float64)
        if y.shape != (self.B, self.T, 2):
            raise ValueError(
                f"Certificate.contains: expected points [B={self.B}, T={self.T}, 2], got {y.shape}"
            )
        lo, hi = self.box(radius_index)
        finite = np.isfinite(y)
        inside = (lo <= y) & (y <= hi)
        return np.asarray(np.where(finite, inside, True).all(axis=(1, 2)))

    # ------------------------------------------------------------------ serialisation
    def records(self) -> list[dict[str, Any]]:
        """One JSON-ready dict per scene (finite floats; +-inf as "inf"/"-inf"; NaN as null)."""
        header = {
            "method": self.method,
            "noise": self.noise,
            "sigma": self.sigma,
            "n": self.n,
            "alpha": self.alpha,
            "seed": self.seed,
            "statement": self.statement,
            "radii": _encode(self.radii),
            "radii_m": None if self.radii_m is None else _encode(self.radii_m),
            "params": _encode(self.params),
            "denoiser": _encode(self.denoiser),
        }
        out = []
        for b in range(self.B):
            rec = {
                "scene_index": b,
                "scene_id": None if self.scene_id is None else int(self.scene_id[b]),
                **header,
                "center": _encode(self.center[b]),
                "lower": _encode(self.lower[b]),
                "upper": _encode(self.upper[b]),
                "abstain": _encode(self.abstain[b]),
                "reasons": list(self.reasons[b]),
                "n_needed": _encode(self.n_needed[b]),
                "per_scene": {k: _encode(v[b]) for k, v in self.per_scene.items()},
            }
            out.append(rec)
        return out

    def to_jsonl(self, path_or_file: str | Path | IO[str], *, append: bool = False) -> None:
        """Write one JSON line per scene to a path (``append`` to add to it) or an open text file."""
        lines = [json.dumps(r, allow_nan=False, separators=(",", ":")) + "\n" for r in self.records()]
        if hasattr(path_or_file, "write"):
            path_or_file.writelines(lines)  # type: ignore[union-attr]
            path_or_file.flush()  # type: ignore[union-attr]
            return
        with open(path_or_file, "a" if append else "w", encoding="utf-8") as f:
            f.writelines(lines)

    @classmethod
    def from_records(cls, records: Iterable[dict[str, Any]]) -> Certificate:
        """Stack per-scene records (from :meth:`records` or JSON lines) sharing one header."""
        recs = list(records)
        if not recs:
            raise ValueError("Certificate.from_records: expected at least one record")
        first = recs[0]
        for i, r in enumerate(recs):
            for key in _HEADER:
                if r.get(key) != first.get(key):
                    raise ValueError(
                        f"Certificate.from_records: record {i} has {key}={r.get(key)!r}, "
                        f"expected {first.get(key)!r} like record 0"
                    )
        ids = [r.get("scene_id") for r in recs]
        per_keys = list(first.get("per_scene", {}))
        return cls(
            method=first["method"],
            noise=first["noise"],
            sigma=first["sigma"],
            n=first["n"],
            alpha=first["alpha"],
            seed=first["seed"],
            statement=first.get("statement", ""),
            radii=np.asarray(_decode_number(first["radii"]), dtype=np.float64),
            radii_m=None if first.get("radii_m") is None else np.asarray(_decode_number(first["radii_m"])),
            params=_decode_params(first.get("params", {})),
            center=np.asarray([_decode_number(r["center"]) for r in recs], dtype=np.float64),
            lower=np.asarray([_decode_number(r["lower"]) for r in recs], dtype=np.float64),
            upper=np.asarray([_decode_number(r["upper"]) for r in recs], dtype=np.float64),
            abstain=np.asarray([r["abstain"] for r in recs], dtype=bool),
            reasons=[list(r["reasons"]) for r in recs],
            n_needed=np.asarray([_decode_number(r["n_needed"]) for r in recs], dtype=np.float64),
            scene_id=None if any(i is None for i in ids) else np.asarray(ids, dtype=np.int64),
            per_scene={k: np.asarray([_decode_number(r["per_scene"][k]) for r in recs]) for k in per_keys},
            denoiser=_decode_params(first.get("denoiser")),
        )

    @classmethod
    def cat(cls, certificates: Sequence[Certificate]) -> Certificate:
        """Concatenate certificates of different scenes computed with the same settings."""
        return cls.from_records([rec for c in certificates for rec in c.records()])


def _noise_config(noise: Any) -> dict[str, Any]:
    """``{"noise_config": noise.config()}`` for a noise whose description needs more than its
    class name and sigma (a per-step profile: :class:`smoothing.StepPositionNoise`), else ``{}``."""
    if callable(getattr(noise, "norm_description", None)) and callable(getattr(noise, "config", None)):
        return {"noise_config": noise.config()}
    return {}


def make_certificate(
    method: str,
    spec: DrawSpec,
    scenes: Scenes,
    *,
    alpha: float,
    seed: int,
    radii: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    center: np.ndarray,
    statement: str,
    params: dict[str, Any],
    abstain: np.ndarray | None = None,
    reasons: list[list[str]] | None = None,
    n_needed: np.ndarray | None = None,
    per_scene: dict[str, np.ndarray] | None = None,
) -> Certificate:
    """The one construction of a method's :class:`Certificate` from its boxes [B, R, T, 2].

    Fills in what every method records the same way: the noise's name and sigma, ``n`` (the
    spec's), ``radii_m`` (rho * sigma for position noise), the scene ids, the denoiser's
    description, ``summary`` and ``k`` in ``params`` (and ``noise_config`` for a noise shaped per
    step); no abstention, empty reasons and NaN
    ``n_needed`` unless given.
    """
    noise_name, sigma, is_position = noise_description(spec.noise)
    B, R = lower.shape[0], radii.shape[0]
    return Certificate(
        method=method,
        noise=noise_name,
        sigma=sigma,
        n=spec.n,
        alpha=alpha,
        seed=int(seed),
        radii=radii,
        radii_m=radii * sigma if is_position else None,
        lower=lower,
        upper=upper,
        abstain=np.zeros((B, R), dtype=bool) if abstain is None else abstain,
        reasons=[[""] * R for _ in range(B)] if reasons is None else reasons,
        n_needed=np.full((B, R), np.nan) if n_needed is None else n_needed,
        center=center,
        scene_id=None if scenes.scene_id is None else scenes.scene_id.cpu().numpy(),
        statement=statement,
        params={**params, "summary": spec.summary, "k": spec.k, **_noise_config(spec.noise)},
        per_scene={} if per_scene is None else per_scene,
        denoiser=spec.denoiser_description(),
    )


def read_jsonl(path_or_file: str | Path | IO[str]) -> Certificate:
    """Read a file written by :meth:`Certificate.to_jsonl` or ``trajcert certify`` (blank lines
    ignored; a run file's header line is skipped and its line checksums are checked)."""
    if hasattr(path_or_file, "read"):
        text, where = path_or_file.read(), "JSON lines"  # type: ignore[union-attr]
    else:
        text, where = Path(path_or_file).read_text(encoding="utf-8"), str(path_or_file)
    _, records = jsonio.read_records(text, where)
    return Certificate.from_records(records)
