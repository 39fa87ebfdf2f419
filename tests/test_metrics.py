"""ADE / minADE / FDE / minFDE on hand-computed cases, NaN-padded and fully missing futures."""

from __future__ import annotations

import math

import pytest
import torch

from trajectories.metrics import ade, displacement, fde, min_ade, min_fde

NAN = float("nan")


def t(x) -> torch.Tensor:
    return torch.tensor(x, dtype=torch.float64)


TRUTH = t([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]])  # [1, 3, 2]


def test_constant_offsets() -> None:
    # sample 0 is 1 m off at every step, sample 1 is 5 m off (a 3-4-5 triangle)
    pred = torch.stack([TRUTH[0] + t([0.0, 1.0]), TRUTH[0] + t([3.0, 4.0])])[None]  # [1, 2, 3, 2]
    assert ade(pred, TRUTH).tolist() == [3.0]  # mean over samples (the seed paper's ADE)
    assert min_ade(pred, TRUTH).tolist() == [1.0]
    assert fde(pred, TRUTH).tolist() == [3.0]
    assert min_fde(pred, TRUTH).tolist() == [1.0]


def test_varying_errors() -> None:
    # sample 0 errors 0, 3, 4 (ADE 7/3, FDE 4); sample 1 errors 5, 0, 1 (ADE 2, FDE 1)
    s0 = TRUTH[0] + t([[0.0, 0.0], [3.0, 0.0], [0.0, -4.0]])
    s1 = TRUTH[0] + t([[3.0, 4.0], [0.0, 0.0], [-1.0, 0.0]])
    pred = torch.stack([s0, s1])[None]
    assert torch.allclose(ade(pred, TRUTH), t([(7 / 3 + 2) / 2]))
    assert torch.allclose(min_ade(pred, TRUTH), t([2.0]))
    assert torch.allclose(fde(pred, TRUTH), t([2.5]))
    assert torch.allclose(min_fde(pred, TRUTH), t([1.0]))
    # the best sample by ADE need not be the best by FDE: here both are sample 1


def test_nan_padded_future() -> None:
    truth = t([[[0.0, 0.0], [1.0, 0.0], [NAN, NAN]]])  # last step missing
    s0 = t([[0.0, 0.0], [1.0, 2.0], [100.0, 100.0]])  # errors 0, 2 (step 3 ignored)
    s1 = t([[3.0, 4.0], [1.0, 0.0], [-50.0, 7.0]])  # errors 5, 0
    pred = torch.stack([s0, s1])[None]
    assert torch.allclose(ade(pred, truth), t([(1.0 + 2.5) / 2]))
    assert torch.allclose(min_ade(pred, truth), t([1.0]))
    assert torch.allclose(fde(pred, truth), t([1.0]))  # at the last observed step (t = 2): 2 and 0
    assert torch.allclose(min_fde(pred, truth), t([0.0]))
    err, mask = displacement(pred, truth)
    assert mask.tolist() == [[True, True, False]] and err[0, :, 2].tolist() == [0.0, 0.0]


def test_gap_in_future_and_half_missing_point() -> None:
    # step 2 missing in the middle (one coordinate NaN counts as missing), step 3 observed
    truth = t([[[0.0, 0.0], [NAN, 0.0], [2.0, 0.0]]])
    pred = t([[[[0.0, 1.0], [9.0, 9.0], [2.0, 3.0]]]])  # errors 1, -, 3
    assert torch.allclose(ade(pred, truth), t([2.0]))
    assert torch.allclose(fde(pred, truth), t([3.0]))


def test_fully_missing_future_gives_nan_only_there() -> None:
    truth = torch.stack([TRUTH[0], torch.full((3, 2), NAN, dtype=torch.float64)])  # [2, 3, 2]
    pred = torch.stack([TRUTH[0] + t([0.0, 1.0]), TRUTH[0]])[:, None]  # [2, 1, 3, 2]
    for metric in (ade, min_ade, fde, min_fde):
        out = metric(pred, truth)
        assert out[0].item() == 1.0 and math.isnan(out[1].item()), metric.__name__


def test_batched_matches_per_scene() -> None:
    g = torch.Generator().manual_seed(0)
    pred = torch.randn(4, 6, 5, 2, generator=g, dtype=torch.float64)
    truth = torch.randn(4, 5, 2, generator=g, dtype=torch.float64)
    truth[1, 3:] = NAN
    for b in range(4):
        valid = torch.isfinite(truth[b]).all(-1)
        e = (pred[b][:, valid] - truth[b][valid]).norm(dim=-1)  # [K, T_valid]
        assert torch.allclose(ade(pred, truth)[b], e.mean())
        assert torch.allclose(min_ade(pred, truth)[b], e.mean(1).min())
        assert torch.allclose(fde(pred, truth)[b], e[:, -1].mean())
        assert torch.allclose(min_fde(pred, truth)[b], e[:, -1].min())


def test_gradient_is_finite_with_nan_truth_and_zero_error() -> None:
    truth = t([[[0.0, 0.0], [1.0, 0.0], [NAN, NAN]]])
    pred = torch.stack([truth[0].nan_to_num(0.0), truth[0].nan_to_num(0.0) + 1.0])[None].requires_grad_(True)
    (ade(pred, truth) + fde(pred, truth)).sum().backward()
    assert torch.isfinite(pred.grad).all()
    assert pred.grad[0, :, 2].abs().sum() == 0  # the missing step gets no gradient


def test_shape_errors() -> None:
    with pytest.raises(ValueError, match=r"pred \[B, K, T, 2\]"):
        ade(torch.zeros(1, 3, 2), TRUTH)
    with pytest.raises(ValueError, match=r"truth \[B, T, 2\]"):
        ade(torch.zeros(1, 1, 3, 2), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="disagree"):
        ade(torch.zeros(1, 1, 4, 2), TRUTH)
