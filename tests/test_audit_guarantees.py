"""What the audit derives for a planner and a safety engineer: paired worst-of-attacks comparison,
strongest attack, tubes against the ego, conformal coverage and the variance proxy (issue 12)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from certify.certificate import Certificate
from trajcert.studies import audit_guarantees as G
from trajcert.studies.audit_records import AttackRecord, AuditData, CheckRecord, SettingRecord
from trajectories.scene import Scenes


def certificate(
    B: int, R: int = 2, T: int = 3, half: float = 0.5, centre: np.ndarray | None = None
) -> Certificate:
    c = np.zeros((B, T, 2)) if centre is None else centre
    widths = half * (1 + np.arange(R))[None, :, None, None]
    return Certificate(
        method="percentile",
        noise="PositionNoise",
        sigma=0.25,
        n=100,
        alpha=0.05,
        seed=0,
        radii=np.linspace(0, 0.5, R),
        lower=c[:, None] - widths,
        upper=c[:, None] + widths,
        abstain=np.zeros((B, R), bool),
        reasons=[[""] * R for _ in range(B)],
        n_needed=np.full((B, R), np.nan),
        center=c,
        radii_m=np.linspace(0, 0.5, R) * 0.25,
    )


def check(
    B: int, empirical: np.ndarray, certified: np.ndarray, covered: np.ndarray | None = None
) -> CheckRecord:
    cov = np.ones(B, bool) if covered is None else covered
    return CheckRecord(
        rho_adv=np.full(B, 0.2),
        radius_index=np.where(cov, 1, -1),
        covered=cov,
        inside=cov.copy(),
        empirical_ade=empirical,
        certified_ade=np.where(cov, certified, np.nan),
    )


def audit_data(none: np.ndarray, transfer: np.ndarray, adaptive: np.ndarray, d: float = 1.0) -> AuditData:
    """Constructed audit records: the base model's ADE under its attack, a smoothed setting's ADE under
    transfer and adaptive attacks at one d_max (and a PGD)."""
    B = none.size
    cert = certificate(B)
    certified = np.full(B, 4.0)
    attacks = {}
    for kind, ade, ratio in (
        ("transfer", transfer, 0.2),
        ("adaptive", adaptive, 0.6),
        ("pgd", transfer, 0.4),
    ):
        dd = None if kind == "pgd" else d
        attacks[(kind, dd)] = AttackRecord(
            kind=kind, d_max=dd, ade=ade, u=np.ones(B), check=check(B, ratio * certified, certified)
        )
    s = SettingRecord(
        name="pos-0.25",
        clean_ade=transfer * 0.9,
        clean_u=np.ones(B),
        certificate=cert,
        certified_ade=np.full((B, 2), 4.0),
        attacks=attacks,
    )
    return AuditData(
        scene_ids=list(range(B)),
        base_clean=none * 0.5,
        base_transfer={d: none},
        violations=0,
        attacks_not_run=[],
        settings={"pos-0.25": s},
    )


def test_worst_attack_comparison_is_paired_per_scene() -> None:
    rng = np.random.default_rng(0)
    none = rng.uniform(0.2, 1.0, 40)
    transfer = none + rng.normal(0.3, 0.1, 40)
    adaptive = none + rng.normal(0.5, 0.3, 40)
    c = G.worst_attack_comparison(audit_data(none, transfer, adaptive), "pos-0.25", 1.0)
    worst = np.maximum(transfer, adaptive)  # per scene, not the larger of the two means
    assert c.n == 40 and c.attacks == ("transfer:1", "adaptive:1")
    assert c.mean_smoothed == pytest.approx(worst.mean()) and c.mean_none == pytest.approx(none.mean())
    assert c.diff == pytest.approx((worst - none).mean())
    assert c.se == pytest.approx((worst - none).std(ddof=1) / math.sqrt(40))
    assert c.excess_low == pytest.approx(c.diff - 2 * c.se) and c.excess_low > 0
    # a NaN scene is left out of both sides
    transfer[3] = math.nan
    c2 = G.worst_attack_comparison(audit_data(none, transfer, adaptive), "pos-0.25", 1.0)
    keep = np.arange(40) != 3
    assert c2.n == 39 and c2.mean_none == pytest.approx(none[keep].mean())
    with pytest.raises(ValueError, match="d_max=0.5"):
        G.worst_attack_comparison(audit_data(none, transfer, adaptive), "pos-0.25", 0.5)


def test_strongest_attack_is_the_one_closest_to_the_bound() -> None:
    none = np.full(6, 0.5)
    data = audit_data(none, none + 0.1, none + 0.2)
    st = G.strongest_attack(data.settings["pos-0.25"])
    assert st.label == "adaptive:1" and st.median_ratio == pytest.approx(0.6)
    assert st.median_empirical == pytest.approx(2.4) and st.median_certified == pytest.approx(4.0)
    assert st.n_covered == 6 and st.n_scenes == 6
    s = data.settings["pos-0.25"]
    for a in s.attacks.values():  # nothing covered: not measurable
        object.__setattr__(a, "check", check(6, a.check.empirical_ade, np.full(6, 4.0), np.zeros(6, bool)))
    none_st = G.strongest_attack(s)
    assert none_st.n_covered == 0 and math.isnan(none_st.median_ratio)


def _scenes(ego_y: float, B: int = 2, T: int = 3) -> Scenes:
    past = torch.zeros(B, 2, 4, 2)
    past[:, 0, :, 1] = ego_y
    future = torch.zeros(B, 2, T, 2)
    future[:, 0, :, 1] = ego_y  # the ego stands at (0, ego_y), the target at the origin
    return Scenes(past=past, future=future, dt=0.1, target=1, ego=0, agent_names=("ego", "tar"))


@pytest.mark.parametrize("ego_y, expected", [(5.0, "free"), (2.2, "undecided"), (0.3, "colliding")])
def test_collision_summary_against_the_recorded_ego_future(ego_y: float, expected: str) -> None:
    # boxes of half width 0.5 (radius 0) around the origin; discs of 1 m each: touching needs <= 2 m
    scenes = _scenes(ego_y)
    ego = G.ego_future(scenes)
    assert ego.shape == (2, 3, 2) and np.allclose(ego[..., 1], ego_y)
    out = G.collision_summary(certificate(2, R=1), ego, 1.0, 1.0)
    assert out["status"].tolist() == [[expected], [expected]]
    assert out["rates"][0.0][expected] == 1.0
    assert out["abd_median"][0] == pytest.approx(math.sqrt(0.5))  # half diagonal of a 1 m x 1 m box


def test_conformal_summary_counts_coverage_and_leaves_uncovered_attacks_out() -> None:
    B, T = 8, 3
    cal = G.ConformalCalibration(
        alpha=0.1, alpha_c=0.05, tau=1.0, tau_robust=1.0, weights=np.arange(1, T + 1) * 0.1, m=20
    )
    future = np.zeros((B, T, 2))
    future[:, :, 0] = 0.05 * np.arange(B)[:, None]  # scene b is 0.05 b m from the centre at every step
    # clean region radii tau w_t = 0.1, 0.2, 0.3: scenes within 0.1 m are covered (b <= 2)
    out = G.conformal_summary(cal, certificate(B, R=2, half=0.0), future, {})
    assert out["clean"][0] == pytest.approx(3 / 8) and out["clean"][2] == 8
    assert out["clean"][1] == pytest.approx(math.sqrt(0.9 * 0.1 / 8))
    # robust: boxes of half width 0.1 (radius 0) / 0.2 (radius 1) dilated by 0.1 at t = 1
    att = certificate(B, R=2, half=0.1)
    idx = np.array([0, 0, 0, 0, 1, 0, -1, -1])
    out = G.conformal_summary(cal, certificate(B, R=2, half=0.0), future, {"pgd": (att, idx)})
    cov, se, n = out["robust"]["pgd"]
    # reach: box half width + 0.1; scene b at 0.05 b: radius 0 covers b <= 4 (0.2), radius 1 covers b <= 6,
    # so scene 5 (checked at radius 0) is the one miss; scenes 6, 7 (beyond the grid) are left out
    assert n == 6 and cov == pytest.approx(5 / 6) and se == pytest.approx(math.sqrt(0.8 * 0.2 / 6))
    assert out["robust_mean_radius"] > out["clean_mean_radius"]


def test_calibration_split_is_by_group_and_the_proxy_uses_100_draws() -> None:
    from smoothing import SmoothedPredictor
    from trajcert.studies.audit_setup import make_noise
    from trajectories.datasets import default_data
    from trajectories.predictors import ConstantVelocity

    _, test = default_data("synthetic", seed=0, n_synthetic=200, split="group")
    cal, rest = G.conformal_split(test, seed=0)
    assert cal.B + rest.B == test.B and cal.B > 0 and rest.B > 0
    assert not set(cal.group_id.tolist()) & set(rest.group_id.tolist())
    model = ConstantVelocity(spread=0.3).eval()
    noise = make_noise("pos", 0.25)
    c = G.calibrate_conformal(model, noise, cal, alpha=0.2, alpha_c=0.05, n=100, k=2, band="dkw", seed=1)
    assert c.m == cal.B and math.isfinite(c.tau) and c.tau_robust >= c.tau  # farthest box point >= centre
    assert c.level == pytest.approx(0.7)
    sm = SmoothedPredictor(model, noise, n=10, aggregate="index_mean")
    ev = G.proxy_evaluation(sm, rest[:6], rest[:6].target_past.numpy() + 0.2, n_draws=100, k=2, seed=0)
    assert ev.n_draws == 100 and ev.u_clean.shape == (6,) and 0.0 <= ev.auroc.auroc <= 1.0
    assert G.proxy_evaluation(sm, rest[:2], rest[:2].target_past.numpy(), n_draws=100, k=2, seed=0) is None
    with pytest.raises(ValueError, match="at least 100"):
        G.proxy_evaluation(sm, rest[:6], rest[:6].target_past.numpy(), n_draws=50, k=2, seed=0)


def test_conformal_split_by_scene_mixes_groups_and_the_findings_say_which() -> None:
    # conformal.split = "scene": a seeded random half of the held-out scenes (exchangeable with the
    # audited half, so groups appear on both sides); the findings name the kind of calibration
    from trajectories.datasets import default_data

    _, test = default_data("synthetic", seed=0, n_synthetic=200, split="group")
    cal, rest = G.conformal_split(test, seed=0, by="scene")
    assert cal.B + rest.B == test.B and abs(cal.B - rest.B) <= 1
    assert set(cal.group_id.tolist()) & set(rest.group_id.tolist())
    assert sorted(cal.scene_id.tolist() + rest.scene_id.tolist()) == sorted(test.scene_id.tolist())
    assert G.calibration_description(rest, cal) == "drawn at random from the same held-out scenes"
    cal_g, rest_g = G.conformal_split(test, seed=0, by="group")
    assert G.calibration_description(rest_g, cal_g) == "of other groups"
    with pytest.raises(ValueError, match="by='group' or 'scene'"):
        G.conformal_split(test, seed=0, by="subject")


def test_the_default_calibration_is_exchangeable_with_the_audited_scenes() -> None:
    # issue 19: calibrated on one held-out subject of the synthetic data (a quarter of 4), the clean
    # region covered 54% of 24 audited scenes against a stated 90%: the subjects differ (per-subject
    # stop point, decision threshold and acceleration), so one subject's quantile is no quantile of
    # the others'. The default conformal.split = "scene" calibrates on a random half of the held-out
    # tracks (here the scenes): exchangeable. Monte Carlo over the split's seed, scores with strong
    # per-group effects: the mean coverage lies in split conformal's [1 - alpha, 1 - alpha + 1/(m+1)]
    # up to 3 s.e.; the group split's coverage is far more spread (one group's quantile).
    from trajcert.studies.audit_config import default_audit_config
    from trajectories.datasets import default_data

    assert default_audit_config()["conformal"]["split"] == "scene"
    import dataclasses

    _, test = default_data("synthetic", seed=0, n_synthetic=600, split="group")
    test = dataclasses.replace(test, scene_id=torch.arange(test.B))  # positions in ``score``
    group = test.group_id.numpy()
    rng = np.random.default_rng(0)
    effect = {g: rng.normal(0.0, 0.8) for g in np.unique(group)}
    alpha, runs = 0.1, 300
    cover: dict[str, list[float]] = {"scene": [], "group": []}
    for r in range(runs):
        score = np.exp(np.array([effect[g] for g in group]) + rng.normal(0.0, 0.5, group.size))
        for by in cover:
            cal, rest = G.conformal_split(test, seed=r, by=by)
            sc = np.sort(score[cal.scene_id.numpy()])
            tau = sc[math.ceil((sc.size + 1) * (1 - alpha)) - 1]
            cover[by].append(float(np.mean(score[rest.scene_id.numpy()] <= tau)))
    mean, sd = np.mean(cover["scene"]), np.std(cover["scene"])
    m = test.B // 2
    assert 1 - alpha - 3 * sd / math.sqrt(runs) <= mean <= 1 - alpha + 1 / (m + 1) + 3 * sd / math.sqrt(runs)
    assert np.std(cover["group"]) > 2 * sd


def test_a_group_calibration_clusters_the_coverage_on_the_groups() -> None:
    # calibrated on other groups, the audited scenes of one group are covered or missed together
    # (one quantile meets that group's own distribution): the coverage's s.e. counts the groups
    from trajectories.datasets import default_data

    _, test = default_data("synthetic", seed=0, n_synthetic=200, split="group")
    cal_g, rest_g = G.conformal_split(test, seed=0, by="group")
    units = np.arange(rest_g.B)
    groups = G.coverage_groups(rest_g, units, G.calibration_description(rest_g, cal_g))
    assert groups is not None and np.array_equal(groups, rest_g.group_id.numpy())
    assert G.coverage_se(0.9, rest_g.B, groups) > G.coverage_se(0.9, rest_g.B, units)
    cal, rest = G.conformal_split(test, seed=0, by="scene")
    assert G.coverage_groups(rest, units, G.calibration_description(rest, cal)) is units


def test_the_recommendation_is_chosen_on_scenes_neither_audited_nor_calibrated_on() -> None:
    import dataclasses

    from trajcert.studies.audit import audit_split
    from trajcert.studies.audit_config import load_audit_config
    from trajectories.datasets import default_data

    _, held = default_data("synthetic", seed=0, n_synthetic=600, split="group")
    held = dataclasses.replace(held, scene_id=torch.arange(held.B))
    cfg = load_audit_config(None, {})
    audited, calibration, selection = audit_split(held, cfg)
    assert calibration is not None and selection is not None
    assert (audited.B, selection.B) == (24, cfg["gate_options"]["selection_scenes"]) == (24, 6)
    ids = [set(s.scene_id.tolist()) for s in (audited, calibration, selection)]
    assert not ids[0] & ids[1] and not ids[0] & ids[2] and not ids[1] & ids[2]
    assert len(set(selection.group_id.tolist())) > 1  # spread over the held-out groups
    none = load_audit_config(None, {"gate_options": {"selection_scenes": 0}})
    assert audit_split(held, none)[2] is None
    one = load_audit_config(None, {"smoothing": {"denoisers": ["none"]}})
    assert audit_split(held, one)[2] is None  # one setting: nothing to choose
