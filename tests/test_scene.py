"""Scenes: every construction error, indexing, to(), repeat, with_target_past, cat, replace."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from trajectories import Scenes


def make(B: int = 3, A: int = 2, H: int = 5, T: int = 4, **kw) -> Scenes:
    g = torch.Generator().manual_seed(0)
    fields = {
        "past": torch.randn(B, A, H, 2, generator=g),
        "future": torch.randn(B, A, T, 2, generator=g),
        "dt": 0.1,
        "target": 1,
        "ego": 0,
        "scene_id": torch.arange(B),
        "group_id": torch.arange(B) % 2,
        "agent_names": ("ego", "tar")[:A] if A <= 2 else None,
        "info": {"accepted": torch.arange(B) % 2 == 0, "t0": torch.arange(B, dtype=torch.float32)},
    }
    fields.update(kw)
    return Scenes(**fields)


def raises(match_all: list[str], **kw) -> None:
    with pytest.raises(ValueError) as e:
        make(**kw)
    msg = str(e.value)
    for m in match_all:
        assert m in msg, f"{m!r} not in {msg!r}"


# ---------------------------------------------------------------- validation errors
def test_wrong_rank_past() -> None:
    raises(["past", "[B, A, H, 2]", "(3, 5, 2)"], past=torch.zeros(3, 5, 2))


def test_wrong_rank_future() -> None:
    raises(["future", "[B, A, T, 2]", "(3, 2, 4)"], future=torch.zeros(3, 2, 4))


def test_wrong_last_dim() -> None:
    raises(["past", "[B, A, H, 2]", "(3, 2, 5, 3)"], past=torch.zeros(3, 2, 5, 3))
    raises(["future", "[B, A, T, 2]", "(3, 2, 4, 1)"], future=torch.zeros(3, 2, 4, 1))


def test_batch_mismatch() -> None:
    raises(["future", "B=3"], future=torch.zeros(4, 2, 4, 2))


def test_agent_mismatch() -> None:
    raises(["future", "A=2"], future=torch.zeros(3, 3, 4, 2))


def test_horizon_mismatch() -> None:
    # H: a replacement past of the wrong length, and too short a past
    s = make()
    with pytest.raises(ValueError, match=r"past.*H=5"):
        s.with_target_past(torch.zeros(3, 4, 2))
    raises(["past", "H=2"], past=torch.zeros(3, 2, 1, 2))
    # T: a replacement future of the wrong length
    with pytest.raises(ValueError, match=r"future.*T=4"):
        s.with_target_future(torch.zeros(3, 5, 2))


def test_agent_names_mismatch() -> None:
    raises(["agent_names", "2"], agent_names=("a", "b", "c"))


def test_non_finite_target_past_names_scene() -> None:
    past = torch.randn(3, 2, 5, 2)
    past[2, 1, 3, 0] = float("nan")
    raises(["past", "scene 2", "[H=5, 2]", "non-finite"], past=past)
    past = torch.randn(3, 2, 5, 2)
    past[1, 1, 0, 1] = float("inf")
    raises(["past", "scene 1"], past=past)


def test_non_finite_other_agent_is_allowed() -> None:
    past = torch.randn(3, 2, 5, 2)
    past[0, 0] = float("nan")  # the ego (not the target) may be missing
    s = make(past=past)
    assert not bool(s.agent_mask[0, 0]) and bool(s.agent_mask[0, 1])


@pytest.mark.parametrize("dt", [0.0, -0.1, math.nan, math.inf, "x"])
def test_bad_dt(dt: object) -> None:
    raises(["dt", "positive"], dt=dt)


def test_target_out_of_range_names_scene() -> None:
    raises(["target", "scene 1", "[0, 2)"], target=torch.tensor([0, 2, 1]))
    raises(["target", "scene 0", "[0, 2)"], target=-1)
    raises(["target", "B=3"], target=torch.tensor([0, 1]))
    raises(["ego", "scene 2"], ego=torch.tensor([0, 0, 5]))


def test_info_shape() -> None:
    raises(["info", "'t0'", "B=3"], info={"t0": torch.zeros(2)})


def test_replace_revalidates() -> None:
    s = make()
    with pytest.raises(ValueError, match="dt"):
        dataclasses.replace(s, dt=-1.0)
    with pytest.raises(ValueError, match="target"):
        dataclasses.replace(s, target=torch.tensor([0, 1, 7]))
    ok = dataclasses.replace(s, dt=0.2)
    assert ok.dt == 0.2 and ok.target.dtype == torch.long


# ---------------------------------------------------------------- properties and batch ops
def test_shapes_and_views() -> None:
    s = make(B=3, A=2, H=5, T=4)
    assert (s.B, s.A, s.H, s.T) == (3, 2, 5, 4) and len(s) == 3
    assert torch.equal(s.target_past, s.past[:, 1])
    assert torch.equal(s.target_future, s.future[:, 1])
    fut = s.future.clone()
    fut[0, 1, 2:] = float("nan")
    s2 = dataclasses.replace(s, future=fut)
    assert s2.future_mask.tolist()[0] == [True, True, False, False]
    assert s2.future_mask[1:].all()


def test_indexing_and_slicing() -> None:
    s = make(B=5)
    one = s[2]
    assert one.B == 1 and torch.equal(one.past[0], s.past[2]) and one.scene_id.tolist() == [2]
    assert one.info["t0"].tolist() == [2.0]
    assert s[-1].scene_id.tolist() == [4]
    sl = s[1:4]
    assert sl.B == 3 and sl.scene_id.tolist() == [1, 2, 3] and sl.group_id.tolist() == [1, 0, 1]
    idx = s[[4, 0]]
    assert idx.scene_id.tolist() == [4, 0] and torch.equal(idx.future[1], s.future[0])
    mask = s[torch.tensor([True, False, True, False, False])]
    assert mask.scene_id.tolist() == [0, 2] and mask.info["accepted"].tolist() == [True, True]
    with pytest.raises(IndexError):
        s[5]


def test_to_device() -> None:
    s = make()
    moved = s.to("cpu")
    assert moved.past.device.type == "cpu" and torch.equal(moved.past, s.past)
    assert moved.info["t0"].device.type == "cpu"
    if torch.cuda.is_available():
        g = s.to("cuda")
        assert g.past.is_cuda and g.target.is_cuda and g.info["t0"].is_cuda


def test_repeat_is_scene_major_and_differentiable() -> None:
    s = make(B=2)
    past = s.past.clone().requires_grad_(True)
    r = dataclasses.replace(s, past=past).repeat(3)
    assert r.B == 6
    assert r.scene_id.tolist() == [0, 0, 0, 1, 1, 1]
    assert r.info["t0"].tolist() == [0, 0, 0, 1, 1, 1]
    assert torch.equal(r.past[2], s.past[0]) and torch.equal(r.past[3], s.past[1])
    r.past.sum().backward()
    assert torch.allclose(past.grad, torch.full_like(past, 3.0))
    with pytest.raises(ValueError):
        s.repeat(0)


def test_with_target_past_is_differentiable_and_leaves_others() -> None:
    s = make(B=3)
    x = torch.randn(3, 5, 2, requires_grad=True)
    s2 = s.with_target_past(x)
    assert torch.equal(s2.target_past, x.detach())
    assert torch.equal(s2.past[:, 0], s.past[:, 0])  # ego untouched
    assert torch.equal(s.past[:, 1], make(B=3).past[:, 1])  # original untouched
    (s2.target_past**2).sum().backward()
    assert torch.allclose(x.grad, 2 * x.detach())
    # per-scene targets
    s3 = dataclasses.replace(s, target=torch.tensor([0, 1, 0]))
    y = torch.zeros(3, 5, 2)
    s4 = s3.with_target_past(y)
    assert torch.equal(s4.past[0, 0], y[0]) and torch.equal(s4.past[1, 1], y[1])
    assert torch.equal(s4.past[0, 1], s.past[0, 1])


def test_with_target_past_rejects_non_finite() -> None:
    s = make()
    bad = s.target_past.clone()
    bad[1, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="scene 1"):
        s.with_target_past(bad)


def test_cat() -> None:
    a, b = make(B=2), make(B=3)
    c = Scenes.cat([a, b])
    assert c.B == 5 and torch.equal(c.past[2:], b.past) and c.info["t0"].tolist() == [0, 1, 0, 1, 2]
    with pytest.raises(ValueError, match="batch 1"):
        Scenes.cat([a, make(B=2, T=3)])
    with pytest.raises(ValueError, match="batch 1"):
        Scenes.cat([a, dataclasses.replace(b, dt=0.4)])
    with pytest.raises(ValueError):
        Scenes.cat([])
    # info keys that differ are dropped rather than mismatched
    d = Scenes.cat([a, dataclasses.replace(b, info={"other": torch.zeros(3)})])
    assert d.info is None
