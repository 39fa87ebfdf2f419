"""SmoothedPredictor: batched draws, aggregations, exactness, chunking, gradients, errors."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats
import torch

from smoothing import AGGREGATES, ControlNoise, PositionNoise, SmoothedPredictor, trim_count, trimmed_mean
from trajectories.predictors import ConstantVelocity
from trajectories.predictors.base import Predictor, build
from trajectories.scene import Scenes


class Lookup(Predictor):
    """Deterministic fake base: sample j at step t = last target position * (j + 1) + t (known values)."""

    name = "test-lookup"

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[int] = []

    def sample(self, scenes: Scenes, k: int, generator=None) -> torch.Tensor:
        self.calls.append(scenes.B)
        last = scenes.target_past[:, -1]  # [B, 2]
        j = torch.arange(1, k + 1, dtype=last.dtype)[None, :, None, None]
        t = torch.arange(scenes.T, dtype=last.dtype)[None, None, :, None]
        return last[:, None, None, :] * j + t

    def loss(self, scenes: Scenes) -> torch.Tensor:
        return scenes.target_past.sum()


def make_scenes(
    B: int = 4, H: int = 12, T: int = 12, dtype=torch.float64, requires_grad: bool = False
) -> Scenes:
    g = torch.Generator().manual_seed(0)
    past = torch.cumsum(0.1 + 0.05 * torch.randn(B, 2, H, 2, generator=g, dtype=dtype), dim=2)
    past = past + 10 * torch.arange(B, dtype=dtype)[:, None, None, None]
    fut = past[:, :, -1:] + torch.cumsum(torch.full((B, 2, T, 2), 0.1, dtype=dtype), dim=2)
    if requires_grad:
        past.requires_grad_(True)
    return Scenes(past, fut, 0.1, target=1, ego=0)


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# ---------------------------------------------------------------------- the seed's aggregation
def test_index_mean_on_hand_made_draws():
    # B = 1, n = 2 draws, K = 2 samples, T = 1
    draws = torch.tensor(
        [[[[[1.0, 2.0]], [[10.0, 20.0]]], [[[3.0, 6.0]], [[30.0, 60.0]]]]]
    )  # [1, 2, 2, 1, 2]
    sp = SmoothedPredictor(Lookup(), PositionNoise(0.1), n=2)
    out = sp.aggregate_draws(draws, 2)
    assert torch.equal(out, torch.tensor([[[[2.0, 4.0]], [[20.0, 40.0]]]]))


def test_index_mean_reproduces_the_seed_loop():
    """The seed: for each of n draws, one base call on the noisy batch; sample j = mean over draws."""
    scenes, n, k = make_scenes(), 5, 3
    noise = PositionNoise(0.3)
    base = Lookup()
    sp = SmoothedPredictor(base, noise, n=n)
    got = sp.sample(scenes, k, gen(3))
    eps = noise.eps(scenes, n, gen(3)).reshape(scenes.B, n, scenes.H, 2)
    outs = []
    for i in range(n):
        noisy = scenes.with_target_past(scenes.target_past + eps[:, i])
        outs.append(base.sample(noisy, k))
    expected = torch.stack(outs, dim=1).mean(dim=1)
    assert torch.allclose(got, expected, rtol=1e-12, atol=1e-12)
    # by hand: mean over draws of (x_last + eps_last) * (j + 1) + t
    last = (scenes.target_past[:, -1][:, None] + eps[:, :, -1]).mean(dim=1)  # [B, 2]
    j = torch.arange(1, k + 1, dtype=torch.float64)[None, :, None, None]
    t = torch.arange(scenes.T, dtype=torch.float64)[None, None, :, None]
    assert torch.allclose(got, last[:, None, None] * j + t, rtol=1e-12)


@pytest.mark.parametrize("base", [ConstantVelocity(spread=0.5), Lookup()], ids=["cv-stochastic", "lookup"])
def test_n1_zero_noise_returns_base_output_exactly(base):
    scenes = make_scenes()
    sp = SmoothedPredictor(base, PositionNoise(0.0, allow_zero=True), n=1, aggregate="index_mean")
    assert torch.equal(sp.sample(scenes, 6, gen(5)), base.sample(scenes, 6, gen(5)))
    sp_ctrl = SmoothedPredictor(base, ControlNoise(0.0, 2, allow_zero=True), n=1)
    assert torch.equal(sp_ctrl.sample(scenes, 6, gen(5)), base.sample(scenes, 6, gen(5)))


# ---------------------------------------------------------------------- other aggregations
def encoded_draws(B: int, n: int, K: int, T: int = 2) -> torch.Tensor:
    """draws[b, i, j, t, c] = a distinct value per (i, j): i * K + j (+ small offsets per b, t, c)."""
    code = (torch.arange(n)[:, None] * K + torch.arange(K)[None, :]).double()  # [n, K]
    offsets = 0.001 * torch.arange(T).double()[:, None] + 0.0001 * torch.arange(2).double()
    d = code[None, :, :, None, None] + offsets
    return (d + 100.0 * torch.arange(B).double()[:, None, None, None, None]).contiguous()


def test_pool_is_a_uniform_subsample_without_replacement():
    B, n, K, k = 4000, 4, 3, 3
    d = encoded_draws(B, n, K)
    sp = SmoothedPredictor(Lookup(), PositionNoise(0.1), n=n, aggregate="pool")
    out = sp.aggregate_draws(d, k, gen(0))  # [B, k, T, 2]
    idx = (out[:, :, 0, 0] - 100.0 * torch.arange(B).double()[:, None]).round().long()  # pooled indices
    assert ((idx >= 0) & (idx < n * K)).all()
    assert (idx.sort(dim=1).values.diff(dim=1) > 0).all()  # no repeats within a scene
    picked = torch.gather(d.reshape(B, n * K, 2, 2), 1, idx[:, :, None, None].expand(-1, -1, 2, 2))
    assert torch.equal(out, picked)
    counts = torch.bincount(idx.flatten(), minlength=n * K).double()
    p = k / (n * K)
    expected, se = B * p, (B * p * (1 - p)) ** 0.5
    assert ((counts - expected).abs() < 4 * se).all()


def test_mean_median_trimmed_match_numpy_and_scipy():
    B, n, K, k = 3, 7, 4, 5
    g = gen(1)
    d = torch.randn(B, n, K, 6, 2, generator=g, dtype=torch.float64) ** 3  # heavy tails
    pooled = d.reshape(B, n * K, 6, 2).numpy()
    refs = {
        "mean": pooled.mean(axis=1),
        "median": np.median(pooled, axis=1),
        "trimmed": scipy.stats.trim_mean(pooled, 0.2, axis=1),
    }
    for agg, ref in refs.items():
        sp = SmoothedPredictor(Lookup(), PositionNoise(0.1), n=n, aggregate=agg, trim=0.2)
        out = sp.aggregate_draws(d, k)
        assert out.shape == (B, k, 6, 2)
        for j in range(k):
            np.testing.assert_allclose(out[:, j].numpy(), ref, rtol=1e-12, atol=1e-12)
    # odd N median is an order statistic; trim = 0 is the mean
    odd = d[:, :, :1].reshape(B, n, 6, 2)
    np.testing.assert_allclose(trimmed_mean(odd, 0.0).numpy(), odd.mean(1).numpy(), rtol=1e-12)
    assert trim_count(0.29, 100) == 29 and trim_count(0.1, 9) == 0 and trim_count(0.49, 100) == 49


def test_trimmed_removes_outlier_draws():
    scenes = make_scenes(B=2)
    d = SmoothedPredictor(Lookup(), PositionNoise(0.1), n=10).draws(scenes, k=1, generator=gen(0))
    d[:, 0] += 1e6  # one wild draw out of 10
    trimmed = SmoothedPredictor(Lookup(), PositionNoise(0.1), n=10, aggregate="trimmed", trim=0.1)
    assert (trimmed.aggregate_draws(d, 1) - d[:, 1:].mean(1)).abs().max() < 1.0
    mean = SmoothedPredictor(Lookup(), PositionNoise(0.1), n=10, aggregate="mean")
    assert (mean.aggregate_draws(d, 1) - d[:, 1:].mean(1)).abs().max() > 1e4


# ---------------------------------------------------------------------- batching and chunking
def test_draws_are_one_batched_call_and_scene_major():
    scenes, n, k = make_scenes(B=3), 6, 2
    noise = ControlNoise(0.2, 2)
    base = Lookup()
    sp = SmoothedPredictor(base, noise, n=n)
    d = sp.draws(scenes, k=k, generator=gen(2))
    assert d.shape == (3, n, k, scenes.T, 2)
    assert base.calls == [3 * n]  # ONE base call on all B * n noisy copies
    noisy = noise.draw(scenes, n, gen(2)).target_past  # scene-major [B * n, H, 2]
    assert torch.allclose(d[:, :, 0, 0], noisy[:, -1].reshape(3, n, 2), rtol=1e-12)


@pytest.mark.parametrize("chunk", [1, 5, 7, 24, 1000])
def test_chunked_equals_unchunked(chunk):
    scenes, n = make_scenes(B=4), 6
    noise = ControlNoise(0.3, "unicycle")
    full = SmoothedPredictor(Lookup(), noise, n=n).draws(scenes, k=3, generator=gen(4))
    base = Lookup()
    chunked = SmoothedPredictor(base, noise, n=n, chunk_size=chunk).draws(scenes, k=3, generator=gen(4))
    assert torch.equal(full, chunked)
    assert max(base.calls) <= chunk and sum(base.calls) == 4 * n


@pytest.mark.parametrize("aggregate", AGGREGATES)
@pytest.mark.parametrize(
    "noise", [PositionNoise(0.2), ControlNoise(0.2, 1), ControlNoise(0.2, "unicycle")], ids=repr
)
def test_gradients_flow_to_past(aggregate, noise):
    scenes = make_scenes(B=2, requires_grad=True)
    sp = SmoothedPredictor(ConstantVelocity(spread=0.2), noise, n=4, aggregate=aggregate, chunk_size=3)
    out = sp.sample(scenes, 3, gen(0))
    assert out.shape == (2, 3, scenes.T, 2)
    out.sum().backward()
    grad = scenes.past.grad
    assert torch.isfinite(grad).all()
    assert (grad[:, 1].abs().sum(dim=(1, 2)) > 0).all()  # every scene's target past gets a gradient
    assert grad[:, 0].abs().sum() == 0  # the ego is not an input of the CV model


def test_seeded_reproducibility():
    scenes = make_scenes()
    for aggregate in AGGREGATES:
        sp = SmoothedPredictor(ConstantVelocity(spread=0.3), ControlNoise(0.3, 2), n=8, aggregate=aggregate)
        a, b, c = (sp.sample(scenes, 4, gen(s)) for s in (1, 1, 2))
        assert torch.equal(a, b) and not torch.equal(a, c)


def test_smoothed_reduces_noise_of_the_mean():
    """index_mean over n draws: the spread of the smoothed output shrinks like 1 / sqrt(n)."""
    scenes = make_scenes(B=1).repeat(400)
    base = ConstantVelocity(spread=0.0)
    one = SmoothedPredictor(base, PositionNoise(0.1), n=1).sample(scenes, 1, gen(0))[:, 0, -1, 0]
    many = SmoothedPredictor(base, PositionNoise(0.1), n=16).sample(scenes, 1, gen(1))[:, 0, -1, 0]
    ratio = (one.std() / many.std()).item()
    assert 3.3 < ratio < 4.8  # sqrt(16) = 4, 400 scenes: std ratio known to about 7 %


# ---------------------------------------------------------------------- interface and errors
def test_predictor_interface_config_and_loss():
    base = ConstantVelocity(spread=0.1)
    noise = ControlNoise(0.2, "unicycle", noise_initial_state=False)
    sp = SmoothedPredictor(base, noise, n=3, aggregate="median")
    assert isinstance(sp, Predictor) and sp.horizon is None
    again = build("smoothed", **sp.config())
    scenes = make_scenes()
    assert torch.equal(again.sample(scenes, 2, gen(0)), sp.sample(scenes, 2, gen(0)))
    assert sp(scenes, 2, generator=gen(0)).shape == (4, 2, 12, 2)
    lookup = SmoothedPredictor(Lookup(), PositionNoise(0.5), n=2)
    torch.manual_seed(0)
    got = lookup.loss(scenes)
    torch.manual_seed(0)
    assert torch.equal(got, Lookup().loss(PositionNoise(0.5)(scenes)))
    assert not torch.equal(got, Lookup().loss(scenes))


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"n": 0}, "n >= 1"),
        ({"n": 2.5}, "n >= 1"),
        ({"trim": 0.5}, "trim"),
        ({"trim": -0.1}, "trim"),
        ({"trim": "x"}, "trim"),
        ({"aggregate": "max"}, "unknown aggregate 'max'"),
        ({"chunk_size": 0}, "chunk_size"),
    ],
)
def test_bad_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SmoothedPredictor(Lookup(), PositionNoise(0.1), **kwargs)


def test_bad_components_raise():
    with pytest.raises(ValueError, match="Predictor"):
        SmoothedPredictor(object(), PositionNoise(0.1))
    with pytest.raises(ValueError, match="Noise"):
        SmoothedPredictor(Lookup(), 0.1)
    sp = SmoothedPredictor(Lookup(), PositionNoise(0.1))
    with pytest.raises(ValueError, match="n >= 1"):
        sp.draws(make_scenes(), n=0)
    with pytest.raises(ValueError, match="k >= 1"):
        sp.sample(make_scenes(), 0)
