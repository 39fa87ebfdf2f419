"""Statistics over overlapping windows (issue 20 item 2): standard errors, coverage shares, AUROC
intervals and the selection of audited windows by group (track or recording)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from certify.clustered import (
    cluster_bootstrap_se,
    cluster_mean,
    clustered_auroc,
    paired_difference,
    spread_over_groups,
    stated_level_se,
)
from certify.uncertainty import delong_interval
from trajectories.datasets import load_tracks
from trajectories.datasets.synthetic import highway_tracks
from trajectories.metrics import ade
from trajectories.predictors import ConstantVelocity


def few_track_windows() -> tuple[np.ndarray, np.ndarray]:
    """Per-window ADE of constant velocity on every window (stride 1) of 6 highway tracks: windows of
    a track 0.1 s apart share almost everything, so their errors are strongly correlated."""
    s = load_tracks(highway_tracks(6, seed=3, duration=12.0, accel=1.5, lane_change=1.0), past=10, future=20)
    with torch.no_grad():
        pred = ConstantVelocity().sample(s, 1, torch.Generator().manual_seed(0))  # [B, 1, T, 2]
        err = ade(pred, s.target_future).reshape(-1).double().numpy()
    return err, s.info["track"].numpy()


def test_standard_errors_of_windows_from_few_tracks_are_as_wide_as_a_track_bootstrap() -> None:
    err, track = few_track_windows()
    assert len(err) > 400 and len(np.unique(track)) == 6
    naive = err.std(ddof=1) / math.sqrt(len(err))  # what the audit computed: windows as independent
    boot = cluster_bootstrap_se(err, track, draws=4000, seed=0)
    c = cluster_mean(err, track)
    assert c.groups == 6 and c.n == len(err)
    assert c.se >= boot  # at least as wide as the track-level bootstrap (CR1 ~ sqrt(G / (G - 1)) x)
    assert naive < 0.5 * boot  # the independent-window s.e. is several times too narrow
    # with one window per track the cluster s.e. is the usual one
    first = np.unique(track, return_index=True)[1]
    one = cluster_mean(err[first], track[first])
    assert one.se == pytest.approx(err[first].std(ddof=1) / math.sqrt(6), rel=1e-12)


def test_cluster_t_interval_covers_at_its_level_where_the_naive_one_does_not() -> None:
    """Monte Carlo: 8 groups of 30 windows, intra-group correlation 0.8. 2000 data sets give the
    coverage of the 95% interval to +-0.5% (s.e.); the cluster-t interval must reach 95% - 3 s.e.,
    the independent-window one falls far below (about 50%)."""
    rng = np.random.default_rng(0)
    G, per, rho, runs = 8, 30, 0.8, 2000
    group = np.repeat(np.arange(G), per)
    hit_cluster = hit_naive = 0
    for _ in range(runs):
        x = math.sqrt(rho) * rng.standard_normal(G)[group] + math.sqrt(1 - rho) * rng.standard_normal(G * per)
        lo, hi = cluster_mean(x, group).interval(0.95)
        hit_cluster += lo <= 0.0 <= hi
        half = 1.96 * x.std(ddof=1) / math.sqrt(len(x))
        hit_naive += abs(x.mean()) <= half
    se = math.sqrt(0.95 * 0.05 / runs)
    assert hit_cluster / runs >= 0.95 - 3 * se
    assert hit_naive / runs < 0.7


def test_coverage_share_standard_error_counts_groups() -> None:
    # 4 groups of 6 windows: at the stated level the effective number is 4, not 24
    groups = np.repeat(np.arange(4), 6)
    assert stated_level_se(0.9, groups) == pytest.approx(math.sqrt(0.9 * 0.1 / 4))
    assert stated_level_se(0.9, None, n=24) == pytest.approx(math.sqrt(0.9 * 0.1 / 24))
    # it bounds the spread of a share whose windows are covered or missed group by group
    rng = np.random.default_rng(1)
    shares = [np.repeat(rng.uniform(size=4) < 0.9, 6).mean() for _ in range(20000)]
    assert float(np.std(shares)) == pytest.approx(stated_level_se(0.9, groups), rel=0.03)


def test_paired_difference_counts_groups() -> None:
    rng = np.random.default_rng(2)
    G, per = 5, 20
    group = np.repeat(np.arange(G), per)
    shift = rng.standard_normal(G)[group]
    clean = shift + 0.1 * rng.standard_normal(G * per)
    attacked = clean + 0.3 + rng.standard_normal(G)[group] * 0.2  # each group's effect differs
    d = paired_difference(attacked, clean, group)
    naive = (attacked - clean).std(ddof=1) / math.sqrt(G * per)
    assert d.groups == G and d.n == G * per and d.se > 3 * naive


def test_clustered_auroc_interval_covers_at_its_level_where_delong_on_windows_does_not() -> None:
    """Monte Carlo: clean and attacked windows from 10 groups each (20 windows per group share the
    group's random effect, sd 1, against 0.3 within), attacked shifted by 0.5: the population AUROC
    is Phi(0.5 / sqrt(2 (1 + 0.09))). 600 data sets give the coverage of the 95% interval to +-0.9%;
    the clustered interval must reach 95% - 3 s.e., DeLong on windows as independent falls below 70%."""
    from scipy.stats import norm

    rng = np.random.default_rng(3)
    G, per, runs = 10, 20, 600
    truth = float(norm.cdf(0.5 / math.sqrt(2 * (1 + 0.09))))
    gc, ga = np.repeat(np.arange(G), per), np.repeat(np.arange(G, 2 * G), per)
    hit = hit_naive = 0
    for _ in range(runs):
        clean = rng.standard_normal(G)[gc - 0] + 0.3 * rng.standard_normal(G * per)
        attacked = 0.5 + rng.standard_normal(G)[ga - G] + 0.3 * rng.standard_normal(G * per)
        _, lo, hi, groups = clustered_auroc(clean, attacked, gc, ga)
        hit += lo <= truth <= hi
        _, lo0, hi0 = delong_interval(clean, attacked)
        hit_naive += lo0 <= truth <= hi0
    assert groups == 2 * G
    se = math.sqrt(0.95 * 0.05 / runs)
    assert hit / runs >= 0.95 - 3 * se
    assert hit_naive / runs < 0.7


def test_clustered_auroc_reduces_to_delong_for_independent_windows() -> None:
    rng = np.random.default_rng(4)
    clean, attacked = rng.standard_normal(40), 0.5 + rng.standard_normal(30)
    a, b, c, n = clustered_auroc(clean, attacked)
    a0, b0, c0 = delong_interval(clean, attacked)
    assert n == 70 and a == pytest.approx(a0) and (c - b) == pytest.approx(c0 - b0, rel=0.05)
    with pytest.raises(ValueError, match="both"):
        clustered_auroc(clean, attacked, np.arange(40), None)


def test_audited_windows_spread_over_groups() -> None:
    _, track = few_track_windows()
    pick = spread_over_groups(track, 24, seed=0)
    assert len(pick) == 24 and len(set(pick.tolist())) == 24
    counts = np.bincount(np.unique(track, return_inverse=True)[1][pick])
    assert len(counts) == 6 and counts.min() == counts.max() == 4  # 4 from each of the 6 tracks
    assert (spread_over_groups(track, 24, seed=0) == pick).all()  # seeded
    assert not (spread_over_groups(track, 24, seed=1) == pick).all()
    first24 = track[:24]  # the former default: the first 24 held-out windows
    assert len(np.unique(first24)) < 6
    assert (spread_over_groups(None, 5, n=9) == np.arange(5)).all()
    assert len(spread_over_groups(np.zeros(3), 10)) == 3  # fewer windows than asked: all of them


def test_spreading_inside_a_group_goes_round_the_tracks() -> None:
    _, track = few_track_windows()
    recording = np.where(track < 3, 0, 1)  # 2 recordings of 3 tracks each
    pick = spread_over_groups(recording, 6, seed=0, within=track)
    assert sorted(track[pick].tolist()) == [0, 1, 2, 3, 4, 5]  # one window of each track
    assert np.bincount(recording[pick]).tolist() == [3, 3]
    plain = spread_over_groups(recording, 6, seed=0)  # without: three windows per recording, any tracks
    assert np.bincount(recording[plain]).tolist() == [3, 3]


def test_the_audit_spreads_its_scenes_and_keeps_a_track_on_one_side_of_the_conformal_split() -> None:
    """Issue 20 item 2 in the audit: 24 audited windows from every group, not the first 24 (from 1-2
    tracks 0.1 s apart), and conformal.split = "scene" never calibrates on windows of an audited track."""
    from trajcert.studies.audit import audited_and_calibration
    from trajcert.studies.audit_config import load_audit_config
    from trajcert.studies.audit_guarantees import conformal_split, coverage_se, track_keys

    held_out = load_tracks(
        highway_tracks(8, seed=5, duration=10.0, recordings=4, accel=0.3), past=10, future=20
    )
    assert len(np.unique(held_out.group_id.numpy())) == 8  # group by track (the generic default)
    assert len(np.unique(held_out.info["track"][:24].numpy())) == 2  # what main audited: 2 of 8 tracks
    for split in ("group", "scene"):
        cfg = load_audit_config(None, {"conformal": {"split": split}, "data": {"max_scenes": 24}})
        audited, calibration = audited_and_calibration(held_out, cfg)
        a, c = set(track_keys(audited).tolist()), set(track_keys(calibration).tolist())
        assert audited.B == 24 and not a & c  # no track on both sides
        assert len(a) == len(set(track_keys(held_out).tolist()) - c)  # every remaining track audited
    cal, rest = conformal_split(held_out, 0, by="scene")
    assert not set(track_keys(cal).tolist()) & set(track_keys(rest).tolist())
    groups = np.repeat(np.arange(4), 6)
    assert coverage_se(0.9, 24, groups) == pytest.approx(math.sqrt(0.09 / 4))
    assert coverage_se(0.9, 24) == pytest.approx(math.sqrt(0.09 / 24))


def test_the_proxy_tests_count_groups_under_a_null_of_no_average_effect() -> None:
    """Monte Carlo: the attack shifts u by a random delta_g ~ N(0, 1) per track (8 tracks x 10 windows,
    mean 0: no average effect). Relabelling single pairs (main) rejects far above 5%; swapping whole
    tracks, and Wilcoxon on one mean per track, stay at 5% + 3 s.e. (400 runs: +-1.1%)."""
    from certify.clustered import cluster_chance_test
    from certify.uncertainty import auroc_attacked_vs_clean, chance_test, paired_wilcoxon

    rng = np.random.default_rng(5)
    G, per, runs = 8, 10, 400
    group = np.repeat(np.arange(G), per)
    naive = clustered = wilcoxon = 0
    for _ in range(runs):
        base = rng.standard_normal(G * per)
        clean = base + 0.1 * rng.standard_normal(G * per)
        attacked = base + rng.standard_normal(G)[group] + 0.1 * rng.standard_normal(G * per)
        naive += chance_test(clean, attacked, paired=True, n_resamples=999, seed=1)[0] <= 0.05
        clustered += cluster_chance_test(clean, attacked, group)[0] <= 0.05
        wilcoxon += paired_wilcoxon(clean, attacked, groups=group).pvalue <= 0.05
    se = math.sqrt(0.05 * 0.95 / runs)
    assert naive / runs > 0.3
    assert clustered / runs <= 0.05 + 3 * se and wilcoxon / runs <= 0.05 + 3 * se
    r = auroc_attacked_vs_clean(clean, attacked, paired=True, groups=group)
    r0 = auroc_attacked_vs_clean(clean, attacked, paired=True)
    assert r.ci_method == "clustered delong" and r.auroc == pytest.approx(r0.auroc)
    assert r.chance_min_pvalue == pytest.approx(2 / 2**G)
    with pytest.raises(ValueError, match="paired"):
        auroc_attacked_vs_clean(clean, attacked, groups=group)
