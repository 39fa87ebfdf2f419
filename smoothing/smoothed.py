"""The smoothed predictor: a base predictor evaluated on n noisy copies, aggregated (DESIGN 4).

All n noisy copies of a batch go through the base model in one batched call of B * n scenes
(split into chunks of at most ``chunk_size`` scenes so that the base model's working memory stays
bounded for any n); the raw outputs ``[B, n, K, T, 2]`` are aggregated to ``[B, k, T, 2]``.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from smoothing.noise import Noise, noise_from_config
from trajectories.predictors.base import Predictor, build, register
from trajectories.scene import Scenes

__all__ = [
    "AGGREGATES",
    "DEFAULT_CHUNK_SIZE",
    "DEFAULT_CPU_CHUNK_SIZE",
    "SmoothedPredictor",
    "median",
    "trim_count",
    "trimmed_mean",
]

AGGREGATES = ("index_mean", "pool", "mean", "median", "trimmed")
#: Default maximum number of scenes per base-model call on an accelerator.
DEFAULT_CHUNK_SIZE = 8192
#: Default on the CPU: recurrent base models are memory-bound there, and their time per scene
#: grows once a call's activations outgrow the caches (the CVAE, 1 thread: ~1.0 s per 5120 scenes
#: in calls of 256-512 scenes, ~2.1 s in one call; benchmarks/smoothing.py).
DEFAULT_CPU_CHUNK_SIZE = 512


def trim_count(trim: float, N: int) -> int:
    """Number of values trimmed from each tail: ``floor(trim * N)`` (robust to float rounding,
    e.g. ``trim_count(0.29, 100) == 29``). Certificates must use this same count (DESIGN 6.3)."""
    return math.floor(trim * N + 1e-9)


def _trim_sorted(values: Tensor, k: int, dim: int) -> Tensor:
    N = values.shape[dim]
    if not 0 <= 2 * k < N:
        raise ValueError(f"trimmed_mean: cannot trim {k} values from each tail of N={N}")
    s = torch.sort(values, dim=dim).values
    return s.narrow(dim, k, N - 2 * k).mean(dim=dim)


def trimmed_mean(values: Tensor, trim: float, dim: int = 1) -> Tensor:
    """Coordinate-wise alpha-trimmed mean along ``dim``: sort, drop ``trim_count(trim, N)`` values
    from each tail, average the rest. ``trim`` in [0, 0.5); ``trim = 0`` is the mean.
    Differentiable (a.e.) w.r.t. ``values``."""
    if not 0 <= trim < 0.5:
        raise ValueError(f"trimmed_mean: expected trim in [0, 0.5), got {trim!r}")
    return _trim_sorted(values, trim_count(trim, values.shape[dim]), dim)


def median(values: Tensor, dim: int = 1) -> Tensor:
    """Coordinate-wise median along ``dim`` (the mean of the two middle values for even N)."""
    return _trim_sorted(values, (values.shape[dim] - 1) // 2, dim)


def _check_int(value: Any, name: str, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"SmoothedPredictor: expected {name} >= {minimum} (int), got {value!r}")
    return value


@register
class SmoothedPredictor(Predictor):
    """Randomized smoothing of any base :class:`~trajectories.predictors.base.Predictor`.

    Parameters
    ----------
    base : Predictor, or ``{"name": ..., "config": ...}``
        The base model (a submodule: ``.eval()``, ``.to()`` and state dicts include it).
    noise : Noise, or its ``config()`` dict
        Noise on the target's past (:class:`smoothing.PositionNoise`, :class:`smoothing.ControlNoise`).
    n : int
        Noise draws per scene (>= 1).
    aggregate : str
        How :meth:`sample` combines the draws ``D = draws(scenes, n, k)`` [B, n, k, T, 2]:

        * ``"index_mean"`` (the seed's): sample j of the result = mean over the n draws of the
          base's sample j, ``D.mean(1)``;
        * ``"pool"``: all n * k samples, uniformly subsampled (without replacement) to k with
          the generator;
        * ``"mean"``: the mean over draws and samples, tiled to k;
        * ``"median"``: coordinate-wise median over the n * k pooled samples, tiled;
        * ``"trimmed"``: coordinate-wise alpha-trimmed mean over the n * k pooled samples,
          trimming ``floor(trim * n * k)`` from each tail (:func:`trimmed_mean`), tiled.
    trim : float
        alpha of ``"trimmed"``, in [0, 0.5).
    chunk_size : int or None
        Maximum scenes per base-model call (default: :data:`DEFAULT_CPU_CHUNK_SIZE` for scenes
        on the CPU, :data:`DEFAULT_CHUNK_SIZE` on an accelerator). Chunking bounds the base
        model's working memory: a call holds the result ``[B, n, K, T, 2]`` (chunks are written
        into it in place), the noise ``[B * n, H, 2]`` and one chunk's activations (CVAE, B = 256,
        n = 1000, K = 6: 242 MiB with chunks of 512 scenes). A deterministic base gives the same output for every chunk size; a
        stochastic base consumes its random stream per chunk, so its samples are equal in
        distribution only.
    k : int
        Base samples per draw that :meth:`draws` uses when called without ``k`` (default 6).

    One ``torch.Generator`` drives both the noise and the base model's own sampling (the noise
    of all B * n copies is drawn first). With a zero noise (``PositionNoise(0.0, allow_zero=True)``),
    which consumes no random numbers, ``n = 1`` and ``"index_mean"``, :meth:`sample` returns
    exactly the base model's output for the same generator state.
    """

    name = "smoothed"

    def __init__(
        self,
        base: Predictor | dict[str, Any],
        noise: Noise | dict[str, Any],
        n: int = 20,
        aggregate: str = "index_mean",
        trim: float = 0.1,
        chunk_size: int | None = None,
        k: int = 6,
    ) -> None:
        super().__init__()
        if isinstance(base, dict):
            base = build(base["name"], **base.get("config", {}))
        if not isinstance(base, Predictor):
            raise ValueError(  # noqa: TRY004 - the project's contract: bad input is a ValueError
                f"SmoothedPredictor: expected a Predictor as base, got {type(base).__name__}")
        if isinstance(noise, dict):
            noise = noise_from_config(noise)
        if not isinstance(noise, Noise):
            raise ValueError(  # noqa: TRY004
                f"SmoothedPredictor: expected a smoothing Noise, got {type(noise).__name__}")
        if aggregate not in AGGREGATES:
            raise ValueError(
                f"SmoothedPredictor: unknown aggregate {aggregate!r}; expected one of {AGGREGATES}")
        try:
            trim = float(trim)
        except (TypeError, ValueError):
            raise ValueError(f"SmoothedPredictor: expected trim in [0, 0.5), got {trim!r}") from None
        if not 0 <= trim < 0.5:
            raise ValueError(f"SmoothedPredictor: expected trim in [0, 0.5), got {trim!r}")
        self.base = base
        self.noise = noise
        self.n = _check_int(n, "n")
        self.aggregate = aggregate
        self.trim = trim
        self.chunk_size = None if chunk_size is None else _check_int(chunk_size, "chunk_size")
        self.k = _check_int(k, "k")

    def __repr__(self) -> str:
        return (f"SmoothedPredictor(base={type(self.base).__name__}, noise={self.noise!r}, n={self.n}, "
                f"aggregate={self.aggregate!r}, trim={self.trim}, chunk_size={self.chunk_size})")

    def chunk_size_for(self, device: torch.device | str) -> int:
        """Scenes per base call for scenes on ``device`` (``chunk_size`` or the device default)."""
        if self.chunk_size is not None:
            return self.chunk_size
        return DEFAULT_CPU_CHUNK_SIZE if torch.device(device).type == "cpu" else DEFAULT_CHUNK_SIZE

    @property
    def horizon(self) -> int | None:  # type: ignore[override]
        return self.base.horizon

    def config(self) -> dict[str, Any]:
        return {
            "base": {"name": self.base.name, "config": self.base.config()},
            "noise": self.noise.config(),
            "n": self.n,
            "aggregate": self.aggregate,
            "trim": self.trim,
            "chunk_size": self.chunk_size,
            "k": self.k,
        }

    # ------------------------------------------------------------------ draws
    def draws(self, scenes: Scenes, n: int | None = None, k: int | None = None,
              generator: torch.Generator | None = None) -> Tensor:
        """Raw base outputs on n noisy copies of each scene, [B, n, K, T, 2] (K = k).

        Draw i of scene b is the base model's K samples on the i-th noisy copy of scene b.
        Differentiable w.r.t. ``scenes.past``.
        """
        n = self.n if n is None else _check_int(n, "n")
        k = self.k if k is None else _check_int(k, "k")
        total = scenes.B * n
        eps = self.noise.eps(scenes, n, generator)  # [B*n, H, 2], scene-major
        chunk = self.chunk_size_for(scenes.device)
        y = None
        for start in range(0, total, chunk):
            stop = min(total, start + chunk)
            if start == 0 and stop == total:
                sub = scenes.repeat(n)
            else:
                sub = scenes[torch.arange(start, stop, device=scenes.device) // n]
            noisy = sub.with_target_past(self.noise.apply(sub, sub.target_past, eps[start:stop]))
            part = self.base.sample(noisy, k, generator=generator)  # [stop - start, k, T, 2]
            if stop - start == total:
                y = part
            else:  # written in place (autograd-safe): no second copy of all the draws
                if y is None:
                    y = part.new_empty((total, *part.shape[1:]))
                y[start:stop] = part
        return y.reshape(scenes.B, n, k, *y.shape[2:])

    # ------------------------------------------------------------------ aggregation
    def aggregate_draws(self, draws: Tensor, k: int, generator: torch.Generator | None = None) -> Tensor:
        """Combine raw draws [B, n, K, T, 2] into k trajectories [B, k, T, 2] (``self.aggregate``)."""
        B, n, K = draws.shape[:3]
        if self.aggregate == "index_mean":
            if K != k:
                raise ValueError(f"SmoothedPredictor: index_mean needs K={k} samples per draw, got {K}")
            return draws.mean(dim=1)
        pooled = draws.reshape(B, n * K, *draws.shape[3:])
        if self.aggregate == "pool":
            N = n * K
            device = generator.device if generator is not None else draws.device
            if k <= N:
                idx = torch.rand((B, N), generator=generator, device=device).argsort(dim=1)[:, :k]
            else:
                idx = torch.randint(N, (B, k), generator=generator, device=device)
            idx = idx.to(draws.device)
            return torch.gather(pooled, 1, idx[:, :, None, None].expand(-1, -1, *pooled.shape[2:]))
        if self.aggregate == "mean":
            centre = pooled.mean(dim=1)
        elif self.aggregate == "median":
            centre = median(pooled, dim=1)
        else:
            centre = trimmed_mean(pooled, self.trim, dim=1)
        return centre[:, None].expand(-1, k, *centre.shape[1:])

    def sample(self, scenes: Scenes, k: int, generator: torch.Generator | None = None) -> Tensor:
        """k smoothed future trajectories of the target, [B, k, T, 2] (n draws of k base samples,
        aggregated by ``self.aggregate``); differentiable w.r.t. ``scenes.past``."""
        k = _check_int(k, "k")
        return self.aggregate_draws(self.draws(scenes, self.n, k, generator), k, generator)

    def loss(self, scenes: Scenes) -> Tensor:
        """The base model's loss on one noisy copy of the batch (noisy training; the noise comes
        from torch's global generator, which ``trajectories.training.train`` seeds)."""
        return self.base.loss(self.noise(scenes))
