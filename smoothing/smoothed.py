"""The smoothed predictor: a base predictor evaluated on n noisy copies, aggregated (DESIGN 4).

All n noisy copies of a batch go through the base model in one batched call of B * n scenes
(split into chunks of at most ``chunk_size`` scenes so that the base model's working memory stays
bounded for any n); the raw outputs ``[B, n, K, T, 2]`` are aggregated to ``[B, k, T, 2]``.
The chunks are independent, so on the CPU ``workers`` of them run at once, in threads (torch
releases the GIL inside its operators); each chunk samples from its own generator, seeded from
the caller's, so the result does not depend on ``workers`` or on the threads' timing.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from typing import Any

import torch
from torch import Tensor

from smoothing.denoisers import DenoisedNoise, bind_denoiser, describe_denoiser
from smoothing.noise import Noise, noise_from_config
from trajectories.predictors.base import Predictor, build, register
from trajectories.scene import Scenes

__all__ = [
    "AGGREGATES",
    "DEFAULT_CHUNK_SIZE",
    "DEFAULT_CPU_CHUNK_ROWS",
    "SmoothedPredictor",
    "default_chunk_size",
    "default_workers",
    "median",
    "ordered_map",
    "trim_count",
    "trimmed_mean",
]

AGGREGATES = ("index_mean", "pool", "mean", "median", "trimmed")
#: Default maximum number of scenes per base-model call on an accelerator.
DEFAULT_CHUNK_SIZE = 8192
#: Default size of a base-model call on the CPU, in rows of ``scenes * (k + 1)`` (one encoder row
#: and k decoder rows per scene for a CVAE-like model): recurrent base models are memory-bound
#: there, and their time per row grows once a call's activations outgrow the caches. The CVAE,
#: 2 workers (benchmarks/smoothing.py): k = 20 in calls of 64 scenes 1.4 s per 5000 scenes, of 512
#: scenes 2.0 s; k = 6 in calls of 128-512 scenes 0.50-0.55 s per 5120 scenes, of 1024 0.64 s.
DEFAULT_CPU_CHUNK_ROWS = 2048


def default_chunk_size(device: torch.device | str, k: int) -> int:
    """Default maximum scenes per base-model call for k samples per scene: on the CPU
    ``max(1, DEFAULT_CPU_CHUNK_ROWS // (k + 1))`` (k = 6: 292, k = 20: 97), on an accelerator
    :data:`DEFAULT_CHUNK_SIZE`. Depends on the device type and k only, so that the draws of a
    seeded run are the same on every machine of a kind."""
    if torch.device(device).type != "cpu":
        return DEFAULT_CHUNK_SIZE
    return max(1, DEFAULT_CPU_CHUNK_ROWS // (int(k) + 1))


def default_workers(device: torch.device | str) -> int:
    """Chunks evaluated at once by default: ``torch.get_num_threads()`` on the CPU (each chunk's
    operators then run single-threaded, :func:`ordered_map`), 1 on an accelerator (whose kernels
    already run in parallel).

    On the CPU, concurrent single-threaded chunks use the cores better than torch's intra-op
    parallelism within one call: the CVAE's operators are small, and each parallel operator
    wakes and waits for the other threads. On a shared 2-core machine (OMP_WAIT_POLICY=PASSIVE,
    ``benchmarks/smoothing.py``) chunks one at a time on 2 threads took between 0.7x and 2.5x
    their time on 1 thread from run to run, while 2 single-threaded chunks at once were 1.4-1.5x
    faster than the faster of the two."""
    if torch.device(device).type != "cpu":
        return 1
    return max(1, torch.get_num_threads())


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


def ordered_map(fn: Callable[[int], Tensor], count: int, workers: int) -> Iterator[Tensor]:
    """Yield ``fn(0), ..., fn(count - 1)`` in order, with up to ``workers`` calls running at once
    (``workers <= 1``: in the caller's thread, one after the other).

    The calls run in threads (torch releases the GIL inside its operators) that inherit the
    caller's grad mode and inference mode (per-thread state in torch) and split the caller's
    torch threads among them: each runs its operators on ``max(1, T // workers)`` intra-op threads,
    T = ``torch.get_num_threads()``, so that ``workers`` concurrent calls use the T threads and no
    more. (``torch.set_num_threads`` in a thread also sets the default of threads started later;
    the caller's T is set again when the calls are done.) At most ``workers`` results are
    computed ahead of the consumer. After an error, calls that have not started are cancelled and
    the error is raised to the consumer."""
    workers = min(workers, count)
    if workers <= 1:
        yield from map(fn, range(count))
        return
    grad, inference = torch.is_grad_enabled(), torch.is_inference_mode_enabled()
    threads = torch.get_num_threads()
    per_worker = max(1, threads // workers)

    def call(i: int) -> Tensor:
        if torch.get_num_threads() != per_worker:
            torch.set_num_threads(per_worker)
        with ExitStack() as modes:
            modes.enter_context(torch.set_grad_enabled(grad))
            if inference:
                modes.enter_context(torch.inference_mode())
            return fn(i)

    try:
        with ThreadPoolExecutor(workers, thread_name_prefix="smoothed-chunk") as pool:
            running = deque(pool.submit(call, i) for i in range(workers))
            try:
                for i in range(count):
                    out = running.popleft().result()
                    if i + workers < count:
                        running.append(pool.submit(call, i + workers))
                    yield out
            finally:
                for future in running:
                    future.cancel()
    finally:
        torch.set_num_threads(threads)  # the default for threads started later, as it was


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
        Maximum scenes per base-model call (default :func:`default_chunk_size`: about
        2048 / (K + 1) scenes on the CPU, :data:`DEFAULT_CHUNK_SIZE` on an accelerator). Chunking
        bounds the base model's working memory: a call holds the result ``[B, n, K, T, 2]``
        (chunks are written into it in place), the noise ``[B * n, H, 2]`` and ``workers``
        chunks' activations (CVAE, B = 256, n = 1000, K = 6, 2 workers: 279 MiB peak, 141 MiB of
        it the result). A deterministic base gives the same output for every chunk size; a
        stochastic base samples from one generator per chunk, so its samples are equal in
        distribution only.
    k : int
        Base samples per draw that :meth:`draws` uses when called without ``k`` (default 6).
    workers : int or None
        Chunks evaluated at once, each in its own thread (default :func:`default_workers`:
        torch's thread count on the CPU, 1 on an accelerator); the torch threads are split among
        them (:func:`ordered_map`). Up to ``workers`` chunks' activations are alive at a time;
        ``workers`` changes the speed, never the result. ``base.sample`` must tolerate concurrent
        calls, as a torch module does that only reads its parameters (pass ``workers=1``
        otherwise). The threads inherit the caller's grad mode and inference mode.
    denoiser : nn.Module, spec string, config dict or None
        Denoised smoothing (DESIGN 4.1): applied to the target's noisy past of every draw before
        the base model, ``f(D(x + eps_i))`` (a :mod:`smoothing.denoisers` module called as
        ``denoiser(past [N, H, 2], dt)``, a spec such as ``"projection:1"`` or
        ``"kalman:cv"`` (:func:`smoothing.denoiser_from_spec`), or its
        :func:`smoothing.describe_denoiser` dict). A Kalman smoother without sigma gets the noise's
        sigma (:func:`smoothing.bind_denoiser`). A submodule (``.to()`` moves it, a learned one's
        weights are in the state dict); gradients flow through it (adaptive attacks). Its
        description is ``config()["denoiser"]`` (the key is absent without a denoiser).

    One ``torch.Generator`` drives both the noise and the base model's own sampling: the noise
    of all B * n copies is drawn first; then, where the call has more than one chunk, one seed
    per chunk (``torch.randint(2**62, ...)``), each seeding a fresh generator on the caller
    generator's device (the scenes' device where ``generator`` is None: the seeds then come from
    torch's global generator) for that chunk's base sampling. The draws are therefore the same
    for every ``workers`` and every scheduling of the threads; with a single chunk the base
    samples from ``generator`` itself. With a zero noise (``PositionNoise(0.0, allow_zero=True)``),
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
        workers: int | None = None,
        denoiser: Any = None,
    ) -> None:
        super().__init__()
        if isinstance(base, dict):
            base = build(base["name"], **base.get("config", {}))
        if not isinstance(base, Predictor):
            raise ValueError(  # noqa: TRY004 - the project's contract: bad input is a ValueError
                f"SmoothedPredictor: expected a Predictor as base, got {type(base).__name__}"
            )
        if isinstance(noise, dict):
            noise = noise_from_config(noise)
        if not isinstance(noise, Noise):
            raise ValueError(  # noqa: TRY004
                f"SmoothedPredictor: expected a smoothing Noise, got {type(noise).__name__}"
            )
        if aggregate not in AGGREGATES:
            raise ValueError(
                f"SmoothedPredictor: unknown aggregate {aggregate!r}; expected one of {AGGREGATES}"
            )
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
        self.workers = None if workers is None else _check_int(workers, "workers")
        self.denoiser = bind_denoiser(denoiser, noise)

    def __repr__(self) -> str:
        return (
            f"SmoothedPredictor(base={type(self.base).__name__}, noise={self.noise!r}, n={self.n}, "
            f"aggregate={self.aggregate!r}, trim={self.trim}, chunk_size={self.chunk_size}, "
            f"workers={self.workers}, denoiser={self.denoiser!r})"
        )

    def chunk_size_for(self, device: torch.device | str, k: int | None = None) -> int:
        """Scenes per base call for scenes on ``device`` and k samples per draw (default
        ``self.k``): ``chunk_size``, or :func:`default_chunk_size`."""
        if self.chunk_size is not None:
            return self.chunk_size
        return default_chunk_size(device, self.k if k is None else k)

    def workers_for(self, device: torch.device | str) -> int:
        """Chunks evaluated at once for scenes on ``device`` (``workers`` or :func:`default_workers`)."""
        return self.workers if self.workers is not None else default_workers(device)

    @property
    def horizon(self) -> int | None:  # type: ignore[override]
        return self.base.horizon

    def config(self) -> dict[str, Any]:
        cfg = {
            "base": {"name": self.base.name, "config": self.base.config()},
            "noise": self.noise.config(),
            "n": self.n,
            "aggregate": self.aggregate,
            "trim": self.trim,
            "chunk_size": self.chunk_size,
            "k": self.k,
            "workers": self.workers,
        }
        if self.denoiser is not None:
            cfg["denoiser"] = describe_denoiser(self.denoiser)
        return cfg

    def denoise(self, scenes: Scenes, noisy_past: Tensor) -> Tensor:
        """The base model's input past [N, H, 2] for the noisy target pasts ``noisy_past`` of
        ``scenes`` (N scenes, which supply dt): ``denoiser(noisy_past, dt)``, or ``noisy_past``
        itself without a denoiser."""
        return noisy_past if self.denoiser is None else self.denoiser(noisy_past, scenes.dt)

    # ------------------------------------------------------------------ draws
    def draws(
        self,
        scenes: Scenes,
        n: int | None = None,
        k: int | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Raw base outputs on n noisy copies of each scene, [B, n, K, T, 2] (K = k).

        Draw i of scene b is the base model's K samples on the i-th noisy copy of scene b (its
        target past denoised by :meth:`denoise`).
        Differentiable w.r.t. ``scenes.past``.
        """
        n = self.n if n is None else _check_int(n, "n")
        k = self.k if k is None else _check_int(k, "k")
        total = scenes.B * n
        eps = self.noise.eps(scenes, n, generator)  # [B*n, H, 2], scene-major
        chunk = self.chunk_size_for(scenes.device, k)
        bounds = [(start, min(total, start + chunk)) for start in range(0, total, chunk)]
        single = len(bounds) == 1  # the base samples from `generator` itself
        if not single:  # one seeded generator per chunk: the same draws for every `workers`
            seeds = torch.randint(
                2**62,
                (len(bounds),),
                generator=generator,
                device=generator.device if generator is not None else "cpu",
            ).tolist()
        gen_device = generator.device if generator is not None else scenes.device

        def part(i: int) -> Tensor:  # chunk i: its noisy copies through the base model
            start, stop = bounds[i]
            sub = scenes.repeat(n) if single else scenes[torch.arange(start, stop, device=scenes.device) // n]
            noisy_past = self.noise.apply(sub, sub.target_past, eps[start:stop])
            noisy = sub.with_target_past(self.denoise(sub, noisy_past))
            g = generator if single else torch.Generator(device=gen_device).manual_seed(seeds[i])
            return self.base.sample(noisy, k, generator=g)  # [stop - start, k, T, 2]

        if single:
            only = part(0)
            return only.reshape(scenes.B, n, k, *only.shape[2:])
        y: Tensor | None = None
        workers = self.workers_for(scenes.device)
        for (start, stop), out in zip(bounds, ordered_map(part, len(bounds), workers)):
            if y is None:  # written in place (autograd-safe): no second copy of all the draws
                y = out.new_empty((total, *out.shape[1:]))
            y[start:stop] = out
        assert y is not None  # at least one chunk (total >= 1)
        return y.reshape(scenes.B, n, k, *y.shape[2:])

    # ------------------------------------------------------------------ aggregation
    def aggregate_draws(self, draws: Tensor, k: int, generator: torch.Generator | None = None) -> Tensor:
        """Combine raw draws [B, n, K, T, 2] into k trajectories [B, k, T, 2] (``self.aggregate``)."""
        B, n, K = draws.shape[:3]
        if self.aggregate == "index_mean":
            if k != K:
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
        """The base model's loss on one noisy, denoised copy of the batch (noisy training; the
        noise comes from torch's global generator, which ``trajectories.training.train`` seeds)."""
        return self.base.loss(DenoisedNoise(self.noise, self.denoiser)(scenes))
