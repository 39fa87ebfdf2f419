"""Data: L-GAP and ETH/UCY loaders, the synthetic gap-acceptance generator, splits, default data."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from trajectories import Scenes
from trajectories.datasets import (
    ETH_UCY_FILES,
    default_data,
    gap_acceptance,
    gap_acceptance_statistics,
    load_eth_ucy,
    load_lgap,
    scene_files,
    split_by_group,
    train_val_split,
)
from trajectories.dynamics import Unicycle


# ---------------------------------------------------------------- L-GAP
def test_load_lgap_layout(lgap_path: Path) -> None:
    s = load_lgap(lgap_path)
    assert isinstance(s, Scenes)
    assert tuple(s.past.shape) == (1024, 2, 12, 2) and tuple(s.future.shape) == (1024, 2, 12, 2)
    assert s.past.dtype == torch.float32 and s.future.dtype == torch.float32
    assert s.agent_names == ("ego", "tar") and set(s.target.tolist()) == {1} and set(s.ego.tolist()) == {0}
    assert s.dt == pytest.approx(0.1, abs=1e-9)
    assert s.scene_id.tolist() == list(range(1024))
    assert torch.unique(s.group_id).numel() == 16
    assert set(s.info) == {"accepted", "path_id", "t0", "future_len"}
    assert s.info["accepted"].dtype == torch.bool and 0.03 < s.info["accepted"].float().mean() < 0.08
    assert torch.isfinite(s.future).all()  # future_len >= 12 everywhere
    # the ego drives +x along y = -1.75
    assert torch.allclose(s.past[:, 0, :, 1], torch.tensor(-1.75))
    assert (s.past[:, 0, -1, 0] > s.past[:, 0, 0, 0]).all()


def test_load_lgap_long_future_is_nan_after_future_len(lgap_path: Path) -> None:
    s = load_lgap(lgap_path, future_steps=18)
    valid = torch.isfinite(s.future).all(-1)  # [B, A, T]
    steps = torch.arange(18)
    expected = steps[None, :] < s.info["future_len"][:, None]
    assert torch.equal(valid[:, 1], expected) and torch.equal(valid[:, 0], expected)
    with pytest.raises(ValueError, match="future_steps"):
        load_lgap(lgap_path, future_steps=19)


def test_load_lgap_lookup(lgap_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    data_dir = lgap_path.parents[1]
    assert load_lgap(data_dir).B == 1024  # a data folder holding lgap/...
    monkeypatch.setenv("TRAJCERT_DATA", str(data_dir))
    assert load_lgap().B == 1024
    monkeypatch.setenv("TRAJCERT_DATA", str(tmp_path))
    with pytest.raises(FileNotFoundError) as e:
        load_lgap()
    assert str(tmp_path) in str(e.value) and "lgap_left_turns.npz" in str(e.value)
    with pytest.raises(FileNotFoundError, match="nowhere.npz"):
        load_lgap(tmp_path / "nowhere.npz")


# ---------------------------------------------------------------- ETH/UCY
def world(s: Scenes) -> Scenes:
    """The scenes in the source's coordinates (scene-local positions + info["origin"])."""
    o = s.info["origin"][:, None, None]
    return dataclasses.replace(s, past=(s.past.double() + o).float(), future=(s.future.double() + o).float())


def _write(folder: Path, name: str, rows: list[tuple[float, float, float, float]]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.txt").write_text("".join(f"{f}\t{p}\t{x}\t{y}\n" for f, p, x, y in rows))


def test_eth_windows_on_a_hand_made_file(tmp_path: Path) -> None:
    # ped 1 in frames 0..40, ped 2 in frames 10..30, ped 3 in frames 0 and 10 only
    rows = [(10 * k, 1, float(k), 0.0) for k in range(5)]
    rows += [(10 * k, 2, float(k), 5.0) for k in range(1, 4)]
    rows += [(0, 3, 0.0, 1.0), (10, 3, 1.0, 1.0)]
    _write(tmp_path, "biwi_eth", rows)
    s = load_eth_ucy("biwi_eth", root=tmp_path, H=2, T=1, max_agents=3)
    # windows of 3 frames: ped 1 starts at frames 0, 10, 20; ped 2 at 10; ordered by time
    assert list(zip(s.info["frame"].tolist(), s.info["ped_id"].tolist())) == [
        (10, 1),
        (20, 1),
        (20, 2),
        (30, 1),
    ]
    assert s.dt == 0.4 and s.A == 3 and s.H == 2 and s.T == 1 and set(s.group_id.tolist()) == {0}
    # scene-local: the target's last observed position is the origin, kept in info["origin"]
    assert torch.equal(s.past[:, 0, -1], torch.zeros(s.B, 2))
    assert s.info["origin"].dtype == torch.float64 and s.info["origin"][0].tolist() == [1.0, 0.0]
    first = world(s[0])
    # target ped 1, frames 0, 10 | 20; neighbours at frame 10: ped 3 (1 m away), then ped 2 (5 m)
    assert first.past[0, 0].tolist() == [[0.0, 0.0], [1.0, 0.0]] and first.future[0, 0].tolist() == [
        [2.0, 0.0]
    ]
    assert first.past[0, 1].tolist() == [[0.0, 1.0], [1.0, 1.0]]
    assert math.isnan(first.future[0, 1, 0, 0])  # ped 3 gone at frame 20
    assert math.isnan(first.past[0, 2, 0, 0]) and first.past[0, 2, 1].tolist() == [1.0, 5.0]
    assert first.info["n_agents"].tolist() == [3]
    # ped 2's window (frames 10, 20 | 30): its neighbour is ped 1; the third slot is padding
    w = world(s[2])
    assert w.past[0, 0].tolist() == [[1.0, 5.0], [2.0, 5.0]] and w.past[0, 1].tolist() == [
        [1.0, 0.0],
        [2.0, 0.0],
    ]
    assert torch.isnan(w.past[0, 2]).all() and torch.isnan(w.future[0, 2]).all()
    assert load_eth_ucy("biwi_eth", root=tmp_path, H=2, T=1, stride=2).info["frame"].tolist() == [10, 30]
    assert load_eth_ucy("biwi_eth", root=tmp_path, H=2, T=1, max_agents=1).A == 1
    with pytest.raises(ValueError, match="no window"):
        load_eth_ucy("biwi_eth", root=tmp_path, H=4, T=2)


def test_eth_rejects_other_frame_spacing(tmp_path: Path) -> None:
    _write(tmp_path, "biwi_hotel", [(20 * k, 1, float(k), 0.0) for k in range(30)])
    with pytest.raises(ValueError, match="20 apart"):
        load_eth_ucy("hotel", root=tmp_path)


def test_eth_missing_data(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=str(tmp_path)):
        load_eth_ucy("biwi_eth", root=tmp_path)
    with pytest.raises(ValueError, match="unknown scene"):
        scene_files("nowhere")
    with pytest.raises(ValueError, match="split"):
        scene_files("univ", "val")


def test_eth_protocol_files() -> None:
    assert scene_files("univ") == ("students001", "students003")
    assert scene_files("zara1") == ("crowds_zara01",)
    for scene in ("biwi_eth", "biwi_hotel", "crowds_zara01", "crowds_zara02", "univ"):
        test, train = set(scene_files(scene, "test")), set(scene_files(scene, "train"))
        assert not test & train and test | train == set(ETH_UCY_FILES)
        assert {"crowds_zara03", "uni_examples"} <= train
    assert scene_files("eth", "all") == ETH_UCY_FILES


def test_eth_real_scene_against_raw_file(eth_dir: Path) -> None:
    s = load_eth_ucy("biwi_eth", root=eth_dir)
    assert tuple(s.past.shape) == (364, 16, 8, 2) and tuple(s.future.shape) == (364, 16, 12, 2)
    assert s.dt == 0.4 and set(s.group_id.tolist()) == {ETH_UCY_FILES.index("biwi_eth")}
    assert torch.isfinite(s.target_past).all() and torch.isfinite(s.target_future).all()
    raw = np.loadtxt(eth_dir / "biwi_eth.txt")
    s = world(s)
    for i in (0, 100, 363):
        ped, frame = int(s.info["ped_id"][i]), int(s.info["frame"][i])
        frames = frame + 10 * np.arange(-7, 13)
        track = {int(f): xy for f, p, *xy in raw if p == ped}
        want = np.array([track[int(f)] for f in frames])
        got = torch.cat([s.past[i, 0], s.future[i, 0]]).numpy()
        assert np.allclose(got, want, atol=1e-5)
        here = raw[(raw[:, 0] == frame) & (raw[:, 1] != ped)]  # neighbours at the last observed frame
        n = min(len(here), 15)
        assert int(s.info["n_agents"][i]) == n + 1
        d = np.linalg.norm(here[:, 2:] - want[7], axis=1)
        nearest = np.sort(d)[:n]
        got_d = np.linalg.norm(s.past[i, 1 : n + 1, -1].numpy() - want[7], axis=1)
        assert np.allclose(got_d, nearest, atol=1e-4)  # nearest first
        assert torch.isnan(s.past[i, n + 1 :]).all()


# ---------------------------------------------------------------- synthetic
def test_gap_acceptance_layout() -> None:
    s = gap_acceptance(256, seed=0)
    assert tuple(s.past.shape) == (256, 2, 12, 2) and tuple(s.future.shape) == (256, 2, 12, 2)
    assert s.past.dtype == torch.float32 and s.dt == 0.1
    assert s.agent_names == ("ego", "tar") and set(s.target.tolist()) == {1} and set(s.ego.tolist()) == {0}
    assert torch.isfinite(s.past).all() and torch.isfinite(s.future).all()
    assert set(s.group_id.tolist()) <= set(range(16)) and torch.unique(s.group_id).numel() == 16
    assert {"accepted", "time_gap", "wait", "future_len"} <= set(s.info)
    assert torch.allclose(s.past[:, 0, :, 1], torch.tensor(-1.75))
    v_ego = (s.past[:, 0, 1:] - s.past[:, 0, :-1]).norm(dim=-1) / s.dt
    assert v_ego.min() > 14.0 and v_ego.max() < 38.5
    # accepting targets, and only they, cross the ego's lane in the future window
    crosses = (s.future[:, 1, :, 1] < -1.75).any(1)
    assert torch.equal(crosses, s.info["accepted"])


def test_gap_acceptance_is_deterministic_and_uses_no_global_state() -> None:
    a = gap_acceptance(128, seed=5)
    np.random.seed(123)
    torch.manual_seed(123)
    b = gap_acceptance(128, seed=5)
    c = gap_acceptance(128, seed=6)
    assert (
        torch.equal(a.past, b.past)
        and torch.equal(a.future, b.future)
        and torch.equal(a.group_id, b.group_id)
    )
    assert torch.equal(a.info["accepted"], b.info["accepted"])
    assert not torch.equal(a.past, c.past) and not torch.equal(a.group_id, c.group_id)
    np.random.seed(0)
    torch.manual_seed(0)
    np_before, torch_before = np.random.get_state()[1].copy(), torch.get_rng_state().clone()
    gap_acceptance(64, seed=1)
    assert np.array_equal(np.random.get_state()[1], np_before) and torch.equal(
        torch.get_rng_state(), torch_before
    )
    assert gap_acceptance(7, seed=5).B == 7
    with pytest.raises(ValueError, match="n >= 1"):
        gap_acceptance(0)


def test_gap_acceptance_kinematics_in_human_ranges() -> None:
    s = gap_acceptance(1024, seed=0)
    X = torch.cat([s.past, s.future], dim=2).double()
    uni = Unicycle()
    init, ctrl = uni.inverse(X[:, 1], s.dt)
    assert float((uni.forward(init, ctrl, s.dt) - X[:, 1]).norm(dim=-1).max()) < 1e-4
    v = (X[:, 1, 1:] - X[:, 1, :-1]).norm(dim=-1) / s.dt
    a = torch.diff(v, dim=-1) / s.dt
    moving = v[:, :-1] > 1.0
    kappa = ctrl[..., 1]
    assert v.max() < 12.0  # m/s
    assert a.abs().max() < 6.0  # m/s^2
    assert kappa[moving].abs().max() < 0.2  # 1/m (turn radius >= 5 m)
    assert (v[:, :-1] ** 2 * kappa.abs())[moving].max() < 9.0  # lateral acceleration, m/s^2


#: Tolerances for "resembles L-GAP" (gap_acceptance(1024, seed=0) against L-GAP's 1024 samples;
#: the docstring of gap_acceptance lists both): absolute for shares, relative for percentiles.
SHARE_TOL = {
    "slow_step_share": 0.03,
    "standing_scene_share": 0.03,
    "accepted_share": 0.015,
    "crossing_share": 0.015,
}
RATIO_TOL = {"speed_p90": 1.3, "speed_p95": 1.5, "disp_p75": 1.5, "disp_p90": 1.5, "ego_speed_p50": 1.05}


def test_gap_acceptance_statistics_resemble_lgap(lgap_path: Path) -> None:
    real = gap_acceptance_statistics(load_lgap(lgap_path))
    synth = gap_acceptance_statistics(gap_acceptance(1024, seed=0))
    for key, tol in SHARE_TOL.items():
        assert abs(synth[key] - real[key]) <= tol, (key, synth[key], real[key])
    for key, tol in RATIO_TOL.items():
        ratio = synth[key] / real[key]
        assert 1 / tol <= ratio <= tol, (key, synth[key], real[key])
    # most past steps of a waiting target are (almost) standing, as in L-GAP
    assert synth["speed_p50"] < 0.01 and real["speed_p50"] < 0.01


def test_statistics_helper_by_hand() -> None:
    past = torch.zeros(2, 2, 3, 2)
    past[0, 1, :, 0] = torch.tensor([0.0, 0.1, 0.3])  # speeds 1, 2 m/s
    future = torch.zeros(2, 2, 2, 2)
    future[0, 1] = torch.tensor([[0.3, -1.0], [0.3, -2.0]])  # crosses y = -1.75, 2 m displacement
    future[1, 1, 1] = float("nan")  # scene 1 stands; its last valid future step is the first
    st = gap_acceptance_statistics(Scenes(past=past, future=future, dt=0.1, target=1, ego=0))
    assert st["slow_step_share"] == 0.5 and st["standing_scene_share"] == 0.5
    assert st["crossing_share"] == 0.5 and st["disp_p50"] == pytest.approx(1.0)
    assert st["ego_speed_p50"] == 0.0


# ---------------------------------------------------------------- splits
def test_split_by_group_lgap(lgap_path: Path) -> None:
    s = load_lgap(lgap_path)
    train, test = split_by_group(s, n_test=4, seed=0)
    g_train, g_test = set(train.group_id.tolist()), set(test.group_id.tolist())
    assert len(g_train) == 12 and len(g_test) == 4 and not g_train & g_test
    assert train.B + test.B == s.B
    assert sorted(train.scene_id.tolist() + test.scene_id.tolist()) == list(range(s.B))
    assert test.meta["holdout"] == {"test_groups": sorted(g_test), "seed": 0}
    again = split_by_group(s, n_test=4, seed=0)[1]
    assert torch.equal(again.scene_id, test.scene_id)
    others = {
        tuple(split_by_group(s, n_test=4, seed=k)[1].meta["holdout"]["test_groups"]) for k in range(1, 6)
    }
    assert len(others | {tuple(sorted(g_test))}) > 1  # the seed matters
    # explicit groups; default n_test is a quarter
    a, b = split_by_group(s, test_groups=[129, 280])
    assert set(b.group_id.tolist()) == {129, 280} and a.B + b.B == s.B
    assert torch.unique(split_by_group(s)[1].group_id).numel() == 4


def test_split_errors() -> None:
    s = gap_acceptance(64, seed=0)
    with pytest.raises(ValueError, match="not in the group ids"):
        split_by_group(s, test_groups=[99])
    with pytest.raises(ValueError, match="n_test"):
        split_by_group(s, n_test=16)
    with pytest.raises(ValueError, match="group_id"):
        split_by_group(Scenes(past=s.past, future=s.future, dt=0.1, target=1))
    with pytest.raises(ValueError, match="val_fraction"):
        train_val_split(s, 1.5)


def test_train_val_split_by_group_and_fallback() -> None:
    s = gap_acceptance(512, seed=0)
    train, val = train_val_split(s, 0.2, seed=0)
    assert not set(train.group_id.tolist()) & set(val.group_id.tolist())
    assert train.B + val.B == s.B and 0.05 * s.B <= val.B <= 0.2 * s.B
    assert torch.equal(train_val_split(s, 0.2, seed=0)[1].scene_id, val.scene_id)
    single = Scenes(
        past=s.past,
        future=s.future,
        dt=0.1,
        target=1,
        scene_id=s.scene_id,
        group_id=torch.zeros(s.B, dtype=torch.long),
    )
    t2, v2 = train_val_split(single, 0.25, seed=1)
    assert v2.B == 128 and t2.B == 384 and not set(t2.scene_id.tolist()) & set(v2.scene_id.tolist())
    assert v2.meta["holdout"]["val_groups"] is None


def test_default_data_synthetic_and_none() -> None:
    train, test = default_data("synthetic", seed=0, n_synthetic=300)
    assert train.B + test.B == 300 and torch.unique(test.group_id).numel() == 4
    assert not set(train.group_id.tolist()) & set(test.group_id.tolist())
    same_a, same_b = default_data("synthetic", n_synthetic=100, split="none")
    assert same_a is same_b and same_a.B == 100
    with pytest.raises(ValueError, match="unknown data"):
        default_data("kitti")
    with pytest.raises(ValueError, match="split"):
        default_data("synthetic", split="random")


def test_default_data_lgap_and_eth(lgap_path: Path, eth_dir: Path) -> None:
    train, test = default_data("lgap", root=lgap_path)
    assert torch.unique(train.group_id).numel() == 12 and torch.unique(test.group_id).numel() == 4
    assert torch.equal(test.scene_id, split_by_group(load_lgap(lgap_path), n_test=4, seed=0)[1].scene_id)
    train, test = default_data("eth:biwi_hotel", root=eth_dir)
    hotel = ETH_UCY_FILES.index("biwi_hotel")
    assert set(test.group_id.tolist()) == {hotel} and hotel not in set(train.group_id.tolist())
    assert len(set(train.group_id.tolist())) == 7 and train.H == 8 and train.T == 12
    a, b = default_data("eth:biwi_hotel", root=eth_dir, split="none")
    assert a is b and a.B == test.B


# ---------------------------------------------------------------- bad input (issue 10, item 3)
def test_lgap_npz_that_is_not_a_zip_names_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "broken.npz"
    bad.write_bytes(b"this is not a zip archive\n" * 4)
    with pytest.raises(ValueError) as e:
        load_lgap(bad)
    assert str(bad) in str(e.value) and "not an npz" in str(e.value)


def test_lgap_npz_missing_a_key_names_it(tmp_path: Path) -> None:
    partial = tmp_path / "partial.npz"
    np.savez(partial, past=np.zeros((4, 2, 12, 2)), future=np.zeros((4, 2, 18, 2)))
    with pytest.raises(ValueError) as e:
        load_lgap(partial)
    msg = str(e.value)
    assert (
        str(partial) in msg
        and "missing" in msg
        and "subject_id" in msg
        and "'past'" not in msg.split("holds")[0]
    )


def test_lgap_npz_with_wrong_shapes(tmp_path: Path) -> None:
    arrays = {
        "past": np.zeros((4, 2, 10, 2)),
        "future": np.zeros((4, 2, 18, 2)),
        "agents": np.array(["ego", "tar"]),
        "dt": np.float32(0.1),
        "accepted": np.zeros(4, bool),
        "path_id": np.arange(4),
        "t0": np.zeros(4),
        "future_len": np.full(4, 18),
        "subject_id": np.arange(4),
    }
    np.savez(tmp_path / "short.npz", **arrays)
    with pytest.raises(ValueError, match=r"short.npz: expected past \[B, 2, 12, 2\]"):
        load_lgap(tmp_path / "short.npz")


def test_eth_garbage_line_names_file_and_line(tmp_path: Path) -> None:
    rows = [(10 * k, 1, float(k), 0.0) for k in range(30)]
    _write(tmp_path, "biwi_eth", rows)
    path = tmp_path / "biwi_eth.txt"
    lines = path.read_text().splitlines()
    lines[4] = "50\t1\tabc\t0.0"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError) as e:
        load_eth_ucy("biwi_eth", root=tmp_path)
    assert str(path) in str(e.value) and "line 5" in str(e.value) and "non-numeric" in str(e.value)
    lines[4] = "50\t1\t4.0"  # a missing field
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"biwi_eth.txt: line 5: expected 4 fields"):
        load_eth_ucy("biwi_eth", root=tmp_path)


def test_eth_duplicate_rows_name_file_and_lines(tmp_path: Path) -> None:
    rows = [(10 * k, 1, float(k), 0.0) for k in range(30)]
    rows.insert(
        7, (60, 1, 9.0, 9.0)
    )  # a second row for pedestrian 1 at frame 60 (line 8; the first is line 7)
    _write(tmp_path, "biwi_eth", rows)
    with pytest.raises(ValueError) as e:
        load_eth_ucy("biwi_eth", root=tmp_path)
    msg = str(e.value)
    assert "duplicate" in msg and "biwi_eth.txt line 7" in msg and "line 8" in msg and "frame=60" in msg
