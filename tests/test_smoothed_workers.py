"""SmoothedPredictor with concurrent chunks: same draws for every ``workers``, real concurrency,
bounded chunks in flight, grad and inference modes carried into the threads, errors raised."""

from __future__ import annotations

import threading

import pytest
import torch

from certify.certificate import sample_summaries
from smoothing import ControlNoise, PositionNoise, SmoothedPredictor, default_workers
from smoothing.smoothed import ordered_map
from trajectories.predictors import CVAE, ConstantVelocity
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes


def make_scenes(B: int = 4, H: int = 8, T: int = 12, requires_grad: bool = False) -> Scenes:
    g = torch.Generator().manual_seed(0)
    past = torch.cumsum(0.5 + 0.05 * torch.randn(B, 2, H, 2, generator=g, dtype=torch.float64), dim=2)
    fut = past[:, :, -1:] + torch.cumsum(torch.full((B, 2, T, 2), 0.1, dtype=torch.float64), dim=2)
    if requires_grad:
        past.requires_grad_(True)
    return Scenes(past, fut, 0.1, target=1, ego=0)


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


class Gated(Predictor):
    """CV base whose calls record how many of them run at once; with ``barrier``, each call waits
    until ``barrier.parties`` calls are inside (a BrokenBarrierError if they never are)."""

    name = "test-gated"

    def __init__(self, barrier: threading.Barrier | None = None, fail_on: int | None = None) -> None:
        super().__init__()
        self.barrier, self.fail_on = barrier, fail_on
        self.lock = threading.Lock()
        self.inside = self.most = self.calls = 0
        self.threads: set[int] = set()
        self.grad_modes: list[bool] = []
        self.cv = ConstantVelocity(spread=0.1)

    def sample(self, scenes: Scenes, k: int, generator=None) -> torch.Tensor:
        with self.lock:
            self.calls += 1
            call = self.calls
            self.inside += 1
            self.most = max(self.most, self.inside)
            self.threads.add(threading.get_ident())
            self.grad_modes.append(torch.is_grad_enabled())
        try:
            if self.fail_on == call:
                raise ValueError(f"chunk call {call} failed")
            if self.barrier is not None:
                self.barrier.wait(timeout=20)
            return self.cv.sample(scenes, k, generator)
        finally:
            with self.lock:
                self.inside -= 1


@pytest.mark.parametrize("noise", [PositionNoise(0.2), ControlNoise(0.3, "unicycle")], ids=repr)
@pytest.mark.parametrize("chunk", [1, 5, 7])
def test_workers_change_the_speed_never_the_draws(noise, chunk):
    scenes, n = make_scenes(), 6  # a stochastic base: its samples come from the chunk generators
    ref = SmoothedPredictor(ConstantVelocity(spread=0.2), noise, n=n, chunk_size=chunk, workers=1)
    a = ref.draws(scenes, k=3, generator=gen(4))
    for workers in (2, 3, 8):
        sp = SmoothedPredictor(ConstantVelocity(spread=0.2), noise, n=n, chunk_size=chunk, workers=workers)
        assert torch.equal(sp.draws(scenes, k=3, generator=gen(4)), a)
    # the global generator (generator=None) too
    torch.manual_seed(11)
    b = ref.draws(scenes, k=3)
    torch.manual_seed(11)
    assert torch.equal(
        SmoothedPredictor(ConstantVelocity(spread=0.2), noise, n=n, chunk_size=chunk, workers=3).draws(
            scenes, k=3
        ),
        b,
    )
    assert not torch.equal(a, ref.draws(scenes, k=3, generator=gen(5)))


def test_chunks_really_run_concurrently_and_at_most_workers_at_once():
    scenes, n = make_scenes(B=4), 6  # 24 noisy copies, chunks of 4: 6 calls
    base = Gated(barrier=threading.Barrier(2))
    SmoothedPredictor(base, PositionNoise(0.2), n=n, chunk_size=4, workers=2).draws(
        scenes, k=2, generator=gen(0)
    )
    assert base.calls == 6 and base.most == 2 and len(base.threads) == 2
    # without the barrier and with 3 workers: never more than 3 in flight
    base = Gated()
    SmoothedPredictor(base, PositionNoise(0.2), n=n, chunk_size=2, workers=3).draws(
        scenes, k=2, generator=gen(0)
    )
    assert base.calls == 12 and 1 <= base.most <= 3
    # workers = 1: every call in the caller's thread
    base = Gated()
    SmoothedPredictor(base, PositionNoise(0.2), n=n, chunk_size=4, workers=1).draws(
        scenes, k=2, generator=gen(0)
    )
    assert base.threads == {threading.get_ident()} and base.most == 1


def test_gradients_through_concurrent_chunks_equal_the_sequential_ones():
    grads = []
    for workers in (1, 2):
        scenes = make_scenes(B=3, requires_grad=True)
        sp = SmoothedPredictor(
            ConstantVelocity(spread=0.2), ControlNoise(0.2, 2), n=5, chunk_size=4, workers=workers
        )
        sp.sample(scenes, 2, gen(1)).square().sum().backward()
        grads.append(scenes.past.grad.clone())
    assert torch.equal(grads[0], grads[1])
    assert (grads[1][:, 1].abs().sum(dim=(1, 2)) > 0).all()


def test_grad_and_inference_modes_reach_the_threads():
    scenes = make_scenes(requires_grad=True)
    base = Gated()
    sp = SmoothedPredictor(base, PositionNoise(0.2), n=6, chunk_size=4, workers=2)
    with torch.no_grad():
        out = sp.draws(scenes, k=2, generator=gen(0))
    assert not out.requires_grad and base.grad_modes and not any(base.grad_modes)
    with torch.inference_mode():
        out = sp.draws(scenes, k=2, generator=gen(0))
    assert out.is_inference()
    base.grad_modes.clear()
    assert sp.draws(scenes, k=2, generator=gen(0)).requires_grad and all(base.grad_modes)


def test_an_error_in_one_chunk_is_raised_and_stops_the_rest():
    base = Gated(fail_on=2)
    sp = SmoothedPredictor(base, PositionNoise(0.2), n=10, chunk_size=2, workers=2)
    with pytest.raises(ValueError, match="chunk call 2 failed"):
        sp.draws(make_scenes(), k=2, generator=gen(0))
    assert base.calls < 20  # the chunks not yet started were cancelled
    assert base.inside == 0  # nothing left running


def test_ordered_map_keeps_the_order():
    out = list(ordered_map(lambda i: torch.tensor(i), 9, 4))
    assert [int(x) for x in out] == list(range(9))
    assert list(ordered_map(lambda i: torch.tensor(i), 0, 4)) == []


def test_default_workers_and_bad_values():
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert default_workers("cpu") == 1
        torch.set_num_threads(2)
        assert default_workers("cpu") == 2
        assert default_workers(torch.device("cuda", 0)) == 1
        assert SmoothedPredictor(ConstantVelocity(), PositionNoise(0.1)).workers_for("cpu") == 2
        assert SmoothedPredictor(ConstantVelocity(), PositionNoise(0.1), workers=5).workers_for("cpu") == 5
    finally:
        torch.set_num_threads(before)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="workers >= 1"):
            SmoothedPredictor(ConstantVelocity(), PositionNoise(0.1), workers=bad)


def test_certificate_draws_do_not_depend_on_the_thread_count():
    """sample_summaries' blocks hold several chunks (run concurrently with 2 threads); the
    summaries are the same with 1 and with 2 torch threads."""
    torch.manual_seed(0)
    model = CVAE(hidden=16, neighbour_hidden=8, latents=4, latent_dim=4).eval()
    scenes = make_scenes(B=2)  # float64 positions; the CVAE computes in float32
    before = torch.get_num_threads()
    out = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            out.append(
                sample_summaries(model, scenes, PositionNoise(0.2), 300, k=2, generator=gen(3), chunk_size=16)
            )
    finally:
        torch.set_num_threads(before)
    assert out[0].shape == (2, 300, 12, 2)
    assert torch.equal(out[0], out[1])


def test_default_chunk_size_counts_encoder_and_decoder_rows():
    from certify.certificate import BLOCK_CHUNKS, draw_plan
    from smoothing import DEFAULT_CHUNK_SIZE, DEFAULT_CPU_CHUNK_ROWS, default_chunk_size

    assert default_chunk_size("cpu", 6) == DEFAULT_CPU_CHUNK_ROWS // 7
    assert default_chunk_size("cpu", 20) == DEFAULT_CPU_CHUNK_ROWS // 21
    assert default_chunk_size("cpu", 10**6) == 1
    assert default_chunk_size(torch.device("cuda", 0), 20) == DEFAULT_CHUNK_SIZE
    base = Gated()
    sp = SmoothedPredictor(base, PositionNoise(0.2), n=300, workers=1)
    assert sp.chunk_size_for("cpu") == default_chunk_size("cpu", sp.k)
    sp.draws(make_scenes(B=4), k=20, generator=gen(0))  # 1200 copies in calls of <= 97 scenes
    assert base.calls == -(-1200 // default_chunk_size("cpu", 20))
    chunk = default_chunk_size("cpu", 20)
    assert draw_plan(10_000, 1, None, "cpu", k=20) == (BLOCK_CHUNKS * chunk, chunk)
    assert draw_plan(10_000, 1, 64, "cpu", k=20) == (BLOCK_CHUNKS * 64, 64)
