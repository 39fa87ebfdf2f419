"""Certified versus empirical (certify/empirical.py) on the analytic ConstantVelocity model.

ConstantVelocity is linear in the past: output coordinate j (step t, axis d) is
``z_j = (1 + t) p_{H-1,d} - t p_{H-2,d}`` (dt cancels), a linear map with row norm
``||W_j|| = sqrt((1 + t)^2 + t^2)``). Under position noise z_j is exactly Gaussian, so the worst
perturbation of whitened norm rho for coordinate j moves its smoothed median (and mean) by
``rho * sigma * ||W_j||`` along ``W_j`` — the attack below sits exactly on the certificate's edge
for that coordinate, the hardest case for the inside-the-certificate rate.

Each statistical test certifies B independent copies of one scene in one batch (every copy gets
its own noise) and compares the share of copies whose re-estimated output leaves the certified box
with alpha (or 1 - (1 - beta) P) plus three standard errors.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from helpers import coverage_floor, straight_line_scenes
from statsmodels.stats.proportion import proportion_confint

from certify import alpha_trimming_certificate, bounded_mean_certificate, percentile_certificate
from certify.empirical import (
    DEFAULT_CI_ALPHA,
    RADIUS_RTOL,
    REESTIMATE_FACTOR,
    EmpiricalCheck,
    compare_attack,
    radius_indices,
    reestimate_seed,
    statistic_interval,
    summarise,
    tightness,
)
from smoothing import ControlNoise, PositionNoise
from trajectories.datasets.synthetic import gap_acceptance
from trajectories.predictors import ConstantVelocity
from trajectories.scene import Scenes

SIGMA = 0.25
H, T = 6, 3


def _scenes(B: int) -> Scenes:
    """B copies of the straight-line scene; future = the constant-velocity prediction + 0.3 m."""
    return straight_line_scenes(B, H=H, T=T, dt=0.1, future="cv+0.3")


def _worst_attack(scenes: Scenes, rho: float, step: int = T, axis: int = 0) -> torch.Tensor:
    """Perturbed target past [B, H, 2] of whitened norm rho moving output (step, axis) the most."""
    w = torch.tensor([1.0 + step, -float(step)], dtype=torch.float64)
    w = w / w.norm()
    past = scenes.target_past.double().clone()
    past[:, -1, axis] += rho * SIGMA * w[0]
    past[:, -2, axis] += rho * SIGMA * w[1]
    return past


CV = ConstantVelocity()
NOISE = PositionNoise(SIGMA)
CHUNK = 8192  # noisy scenes per call: ConstantVelocity is cheap, large calls are fastest


def _certificate(method: str, scenes: Scenes, radii, seed: int = 0):
    if method == "percentile":
        return percentile_certificate(
            CV, scenes, NOISE, radii, n=400, alpha=0.1, k=1, band="dkw", seed=seed, chunk_size=CHUNK
        )
    if method == "bounded-mean":
        return bounded_mean_certificate(
            CV, scenes, NOISE, radii, n=400, alpha=0.1, k=1, v_max=20.0, seed=seed, chunk_size=CHUNK
        )
    return alpha_trimming_certificate(
        CV,
        scenes,
        NOISE,
        n0=100,
        n_tr=400,
        beta=0.1,
        eps_y=4.0,
        trim=0.1,
        n_deploy=100,
        P=0.9,
        radii=radii,
        seed=seed,
        chunk_size=CHUNK,
    )


# ---------------------------------------------------------------------------- statistical checks


@pytest.mark.parametrize("method", ["percentile", "bounded-mean", "alpha-trimming"])
def test_worst_case_attack_within_the_radius_is_covered_and_inside_at_the_expected_rate(method: str) -> None:
    B = 200
    scenes = _scenes(B)
    radii = [0.0, 0.25, 0.5, 1.0]
    cert = _certificate(method, scenes, radii)
    rho = 0.5 * (1 - 1e-4)  # just inside the grid radius 0.5 (exactly 0.5 could round above it)
    if method == "alpha-trimming":
        radius = cert.per_scene["radius"]
        assert np.median(radius) > 0.3, "the accepted box should certify a useful radius here"
        rho = 0.25 * (1 - 1e-4)
    attacked = _worst_attack(scenes, rho)
    check = compare_attack(
        cert, CV, NOISE, scenes, attacked.float(), label="worst", n_reestimate=1500, chunk_size=CHUNK
    )
    np.testing.assert_allclose(check.rho_adv, rho, rtol=1e-5)
    if method != "alpha-trimming":
        assert check.covered.all() and (check.radius_index == radii.index(0.5)).all()
        assert check.rule == "ci" and check.ci_alpha == DEFAULT_CI_ALPHA
        assert check.expected_inside_rate == pytest.approx(0.9 - DEFAULT_CI_ALPHA)
    else:
        np.testing.assert_array_equal(check.covered, cert.per_scene["radius"] >= check.rho_adv)
        assert check.covered.mean() > 0.9
        assert check.expected_inside_rate == pytest.approx(0.9 * 0.9)
    rate, _, _, n_cov = check.inside_rate()
    assert n_cov == int(check.covered.sum())
    assert rate >= coverage_floor(check.expected_inside_rate, n_cov), check.summary()
    # the bound holds wherever the output is inside the box
    both = check.covered & check.inside
    assert (check.empirical_ade[both] <= check.certified_ade[both] + 1e-9).all()
    assert np.isnan(check.certified_ade[~check.covered]).all()


def test_the_check_detects_a_certificate_that_claims_too_large_a_radius() -> None:
    """Negative control: relabel the radius-0 boxes as radius 0.5; the worst attack at 0.5 leaves them."""
    B = 100
    scenes = _scenes(B)
    cert = _certificate("percentile", scenes, [0.0, 1.0])
    wrong = dataclasses.replace(cert, radii=np.array([0.5, 1.5]), radii_m=None)
    check = compare_attack(
        wrong,
        CV,
        NOISE,
        scenes,
        _worst_attack(scenes, 0.5 * (1 - 1e-4)).float(),
        n_reestimate=1000,
        chunk_size=CHUNK,
    )
    assert check.covered.all()
    assert check.inside_rate()[0] < 0.2  # far below 1 - alpha: the check has power
    honest = compare_attack(
        cert,
        CV,
        NOISE,
        scenes,
        _worst_attack(scenes, 0.5 * (1 - 1e-4)).float(),
        n_reestimate=1000,
        chunk_size=CHUNK,
    )
    assert (honest.radius_index == 1).all() and honest.inside.mean() > 0.9


# ---------------------------------------------------------------------------- coverage, abstention, radii


@pytest.mark.parametrize("method", ["percentile", "bounded-mean", "alpha-trimming"])
def test_an_attack_beyond_the_grid_is_not_covered(method: str) -> None:
    scenes = _scenes(8)
    cert = _certificate(method, scenes, [0.0, 0.25, 0.5])
    check = compare_attack(cert, CV, NOISE, scenes, _worst_attack(scenes, 3.0).float(), n_reestimate=200)
    assert not check.covered.any() and not check.inside.any()
    assert np.isnan(check.certified_ade).all() and np.isfinite(check.empirical_ade).all()
    s = check.summary()
    assert s["n_covered"] == 0 and s["covered_rate"] == 0.0 and math.isnan(s["inside_rate"])
    if method != "alpha-trimming":
        assert (check.radius_index == -1).all()


def test_alpha_trimming_covers_up_to_each_scenes_certified_radius_between_grid_points() -> None:
    scenes = _scenes(40)
    cert = _certificate("alpha-trimming", scenes, [0.0, 2.0])
    radius = cert.per_scene["radius"]
    assert (radius > 0.2).all() and (radius < 2.0).all()
    check = compare_attack(cert, CV, NOISE, scenes, _worst_attack(scenes, 0.2).float())
    assert (
        check.covered.all() and (check.radius_index == 1).all()
    )  # the grid radius 2 abstains, A still covers
    eps = 4.0
    box_ade = np.sqrt(2) * eps  # a box of half-width eps per axis centred on the truth would give this
    assert np.isfinite(check.certified_ade).all() and (check.certified_ade >= eps).all()
    assert (check.certified_ade < box_ade + 3.0).all()


def test_abstained_radius_is_not_covered() -> None:
    scenes = _scenes(4)
    with pytest.warns(UserWarning, match="abstaining"):
        cert = percentile_certificate(CV, scenes, NOISE, [0.0, 4.0], n=30, alpha=0.1, k=1, band="dkw")
    assert cert.abstain[:, 1].all() and not cert.abstain[:, 0].any()
    check = compare_attack(cert, CV, NOISE, scenes, _worst_attack(scenes, 1.0).float(), n_reestimate=50)
    assert (check.radius_index == 1).all() and not check.covered.any()
    none = compare_attack(cert, CV, NOISE, scenes, scenes.target_past, n_reestimate=50)
    assert none.covered.all() and (none.rho_adv == 0).all() and (none.radius_index == 0).all()


def test_radius_indices_edge_cases() -> None:
    radii = np.array([0.5, 0.0, 1.0, 0.5])  # unsorted, with a duplicate
    tol = RADIUS_RTOL
    rho = np.array(
        [0.0, 0.3, 0.5, 0.5 * (1 + tol), 0.5 * (1 + 2 * tol), 1.0, 1.0 * (1 + 2 * tol), np.inf, np.nan]
    )
    np.testing.assert_array_equal(radius_indices(radii, rho), [1, 0, 0, 0, 2, 2, -1, -1, -1])
    assert radius_indices(radii, [np.nextafter(0.5, 1.0)], rtol=0.0).tolist() == [2]  # exact when asked
    assert radius_indices([0.0, 1.0], [1e-12]).tolist() == [1]  # radius 0 covers exactly 0 only
    assert radius_indices([0.25], [0.1]).tolist() == [0]  # below the smallest radius: the smallest
    assert radius_indices([0.25], np.zeros(0)).shape == (0,)
    with pytest.raises(ValueError, match="rho >= 0"):
        radius_indices([0.0, 1.0], [-0.1])
    with pytest.raises(ValueError, match="non-empty grid"):
        radius_indices([], [0.1])
    with pytest.raises(ValueError, match="finite radii"):
        radius_indices([0.0, np.inf], [0.1])
    with pytest.raises(ValueError, match="rtol >= 0"):
        radius_indices([0.0, 1.0], [0.1], rtol=-1.0)


@pytest.mark.parametrize("noise", [PositionNoise(SIGMA), ControlNoise(SIGMA)], ids=["pos", "ctrl"])
def test_float32_attacks_at_exactly_the_top_radius_are_checked_and_beyond_the_grid_counted(noise) -> None:
    """Issue 23 item 2: a perturbation of whitened norm exactly the top grid radius, stored in float32,
    rounds to a norm a hair above it on about half of the scenes; it must be checked at that radius
    (it was dropped on 24 of 40 scenes), and attacks beyond the grid are counted, not dropped."""
    B = 40
    scenes = gap_acceptance(B, seed=3)
    g = torch.Generator().manual_seed(0)
    s64 = dataclasses.replace(scenes, past=scenes.past.double(), future=scenes.future.double())
    direction = torch.randn(B, scenes.H, 2, generator=g, dtype=torch.float64)
    unit = noise.whitened_norm(s64, s64.target_past + direction)
    top = 1.0
    exact = (s64.target_past + direction * (top / unit)[:, None, None]).float()
    rho = noise.whitened_norm(s64, exact.double()).numpy()
    assert (rho > top).sum() >= 5, "float32 rounding should push some norms above the radius"
    assert (np.abs(rho / top - 1) < RADIUS_RTOL / 10).all()  # the tolerance is ten times what it absorbs
    cert = percentile_certificate(CV, scenes, noise, [0.0, 0.5, top], n=200, alpha=0.1, k=1, band="dkw")
    check = compare_attack(cert, CV, noise, scenes, exact, n_reestimate=200)
    assert (check.radius_index == 2).all() and check.covered.all() and not check.beyond_grid.any()
    far = (s64.target_past + direction * (1.5 * top / unit)[:, None, None]).float()
    mixed = torch.where(torch.arange(B)[:, None, None] % 4 == 0, far, exact)
    out = compare_attack(cert, CV, noise, scenes, mixed, n_reestimate=200)
    s = out.summary()
    assert s["n_beyond_grid"] == B // 4 and s["n_covered"] == B - B // 4 and s["n_abstained"] == 0
    assert [r["beyond_grid"] for r in out.records()] == (np.arange(B) % 4 == 0).tolist()


# ---------------------------------------------------------------------------- summaries and error bars


def test_summary_rates_and_clopper_pearson_error_bars() -> None:
    B = 50
    covered = np.arange(B) < 40
    inside = covered & (np.arange(B) % 10 != 3)  # 4 of the 40 covered scenes leave the box
    emp = np.linspace(0.1, 1.0, B)
    cert = np.where(covered, emp * 2, np.nan)
    check = EmpiricalCheck(
        label="t",
        rho_adv=np.linspace(0, 2, B),
        radius_index=np.zeros(B, int),
        covered=covered,
        inside=inside,
        empirical_ade=emp,
        certified_ade=cert,
        alpha=0.05,
    )
    rate, lo, hi, n = check.inside_rate()
    assert (rate, n) == (36 / 40, 40)
    np.testing.assert_allclose([lo, hi], proportion_confint(36, 40, alpha=0.05, method="beta"))
    s = check.summary(confidence=0.9)
    np.testing.assert_allclose(s["inside_rate_ci"], proportion_confint(36, 40, alpha=0.1, method="beta"))
    np.testing.assert_allclose(s["covered_rate_ci"], proportion_confint(40, 50, alpha=0.1, method="beta"))
    assert s["covered_rate"] == 0.8 and s["violations"] == 4 and s["expected_inside_rate"] == 0.95
    assert s["tightness_median"] == pytest.approx(0.5)
    assert s["rho_adv_median"] == pytest.approx(1.0)
    # exact at the edges: all inside gives an upper bound of exactly 1
    full = dataclasses.replace(check, inside=covered.copy())
    assert full.inside_rate()[2] == 1.0 and full.inside_rate()[0] == 1.0
    assert summarise([check, full])[1]["violations"] == 0
    recs = check.records()
    assert (
        len(recs) == B
        and recs[4]["inside"] is True
        and recs[3]["inside"] is False
        and recs[45]["covered"] is False
    )


# ---------------------------------------------------------------------------- input checks, seeds


def test_bad_inputs_raise_clear_errors() -> None:
    scenes = _scenes(3)
    cert = _certificate("percentile", scenes, [0.0, 0.5])
    with pytest.raises(ValueError, match=r"\[B=3, H=6, 2\]"):
        compare_attack(cert, CV, NOISE, scenes, scenes.target_past[:, :-1])
    with pytest.raises(ValueError, match="B=3"):
        compare_attack(cert, CV, NOISE, scenes[:2], scenes.target_past[:2])
    with pytest.raises(ValueError, match="same noise"):
        compare_attack(cert, CV, PositionNoise(0.5), scenes, scenes.target_past)
    with pytest.raises(ValueError, match="same noise"):
        compare_attack(cert, CV, ControlNoise(SIGMA, order=2), scenes, scenes.target_past)
    shuffled = scenes[[1, 0, 2]]
    with pytest.raises(ValueError, match="scene 0 has scene_id 1"):
        compare_attack(cert, CV, NOISE, shuffled, shuffled.target_past)
    bad = scenes.target_past.clone()
    bad[2, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="scene 2"):
        compare_attack(cert, CV, NOISE, scenes, bad)


def test_reestimate_uses_fresh_draws_and_is_reproducible() -> None:
    scenes = _scenes(5)
    cert = _certificate("percentile", scenes, [0.0, 0.5], seed=7)
    assert reestimate_seed(cert) != cert.seed
    a = compare_attack(cert, CV, NOISE, scenes, scenes.target_past, n_reestimate=400, chunk_size=CHUNK)
    b = compare_attack(cert, CV, NOISE, scenes, scenes.target_past, n_reestimate=400, chunk_size=CHUNK)
    np.testing.assert_array_equal(a.empirical_ade, b.empirical_ade)
    # reusing the certificate's own stream would return its centre exactly (a deterministic model)
    same = compare_attack(
        cert, CV, NOISE, scenes, scenes.target_past, n_reestimate=400, seed=7, chunk_size=CHUNK
    )
    truth = scenes.target_future.double().numpy()
    centre_ade = np.linalg.norm(cert.center - truth, axis=-1).mean(-1)
    np.testing.assert_allclose(same.empirical_ade, centre_ade, rtol=1e-6)
    assert not np.allclose(a.empirical_ade, centre_ade, rtol=1e-6)


def test_shared_summaries_give_the_same_check_as_drawing_them() -> None:
    """One set of fresh draws can serve several certificates with the same summary."""
    from certify.certificate import sample_summaries

    scenes = _scenes(6)
    attacked = _worst_attack(scenes, 0.3).float()
    pc = _certificate("percentile", scenes, [0.0, 0.5])
    bm = _certificate("bounded-mean", scenes, [0.0, 0.5])
    z = sample_summaries(
        CV,
        scenes.with_target_past(attacked),
        NOISE,
        300,
        k=1,
        generator=torch.Generator().manual_seed(reestimate_seed(pc)),
        chunk_size=CHUNK,
    )
    for cert in (pc, bm):
        drawn = compare_attack(
            cert, CV, NOISE, scenes, attacked, n_reestimate=300, chunk_size=CHUNK, seed=reestimate_seed(pc)
        )
        shared = compare_attack(cert, CV, NOISE, scenes, attacked, summaries=z)
        np.testing.assert_array_equal(shared.empirical_ade, drawn.empirical_ade)
        np.testing.assert_array_equal(shared.inside, drawn.inside)
        assert shared.n_reestimate == 300
    with pytest.raises(ValueError, match=r"summaries \[B=6, n, T=3, 2\]"):
        compare_attack(pc, CV, NOISE, scenes, attacked, summaries=z[:, :, :2])
    bad = z.clone()
    bad[4, 0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="scene 4"):
        compare_attack(pc, CV, NOISE, scenes, attacked, summaries=bad)


# ---------------------------------------------------------------------------- Monte Carlo correction (issue 14.5)


def test_the_default_reestimate_is_ten_times_n() -> None:
    scenes = _scenes(4)
    cert = _certificate("percentile", scenes, [0.0, 0.5])
    check = compare_attack(cert, CV, NOISE, scenes, scenes.target_past, chunk_size=CHUNK)
    assert REESTIMATE_FACTOR == 10 and check.n_reestimate == 10 * cert.n
    assert check.summary()["n_reestimate"] == 4000 and check.summary()["rule"] == "ci"


@pytest.mark.parametrize("method", ["percentile", "bounded-mean"])
@pytest.mark.parametrize("rho", [0.0, 0.5 * (1 - 1e-4)])
def test_flagged_violation_rate_within_the_radius_is_at_most_alpha(method: str, rho: float) -> None:
    """Unattacked (rho = 0) and the worst attack just inside the grid radius 0.5, re-estimated with
    as many draws as the certificate (n): with the CI rule the flagged rate stays <= alpha + 3 s.e.,
    and every CI flag is also a point-rule flag (the CI rule only removes Monte Carlo noise)."""
    B, alpha = 300, 0.1
    scenes = _scenes(B)
    cert = _certificate(method, scenes, [0.0, 0.5])
    attacked = _worst_attack(scenes, rho).float() if rho > 0 else scenes.target_past
    check = compare_attack(cert, CV, NOISE, scenes, attacked, n_reestimate=cert.n, chunk_size=CHUNK)
    assert check.covered.all()
    flagged = check.violations.mean()
    assert flagged <= alpha + 3 * math.sqrt(alpha * (1 - alpha) / B), check.summary()
    point_flags = check.covered & ~check.point_inside
    assert not (check.violations & ~point_flags).any()
    assert check.summary()["point_violations"] >= check.summary()["violations"]


def test_point_rule_reads_monte_carlo_noise_as_violations() -> None:
    """Negative control for the correction: statistics sitting exactly on the box edge (a box whose
    upper edge is the population median) are flagged by the point rule about half the time, by the
    CI rule at most ci_alpha of the time."""
    B = 300
    scenes = _scenes(B)
    cert = _certificate("percentile", scenes, [0.0])
    truth = CV.sample(scenes, 1)[:, 0].double().numpy()  # the population median of every coordinate
    edge = dataclasses.replace(cert, upper=truth[:, None].copy(), lower=truth[:, None] - 10.0)
    kw = {"n_reestimate": 400, "chunk_size": CHUNK}
    point = compare_attack(edge, CV, NOISE, scenes, scenes.target_past, rule="point", **kw)
    ci = compare_attack(edge, CV, NOISE, scenes, scenes.target_past, rule="ci", ci_alpha=0.05, **kw)
    assert point.violations.mean() > 0.5  # any of the 2T coordinates above its edge
    assert ci.violations.mean() <= 0.05 + 3 * math.sqrt(0.05 * 0.95 / B)
    assert (
        point.rule == "point" and point.ci_alpha == 0.0 and point.expected_inside_rate == pytest.approx(0.9)
    )


@pytest.mark.parametrize(
    "method,interval",
    [
        ("percentile", None),
        ("bounded-mean", "clt"),
        ("bounded-mean", "hoeffding"),
        ("bounded-mean", "bernstein"),
    ],
)
def test_statistic_interval_covers_the_population_statistic(method: str, interval: str | None) -> None:
    """CV under position noise: the population median and (unclipped) mean are the clean output.
    With ci_alpha = 0.2 the intervals miss it in some coordinate at most 0.2 + 3 s.e. of the time."""
    from certify.certificate import sample_summaries

    B, ci_alpha = 400, 0.2
    scenes = _scenes(B)
    cert = _certificate(method, scenes, [0.0])
    z = sample_summaries(
        CV, scenes, NOISE, 200, k=1, generator=torch.Generator().manual_seed(5), chunk_size=CHUNK
    )
    low, high = statistic_interval(cert, z, ci_alpha, **({"mean_interval": interval} if interval else {}))
    truth = CV.sample(scenes, 1)[:, 0].double().numpy()
    miss = ((truth < low) | (truth > high)).reshape(B, -1).any(axis=1)
    assert miss.mean() <= ci_alpha + 3 * math.sqrt(ci_alpha * (1 - ci_alpha) / B)
    assert (high > low).all()
    if interval in (None, "clt"):
        assert miss.mean() > 0.01  # not vacuous: the intervals are tight enough to miss sometimes


def test_compare_attack_refuses_bad_rules() -> None:
    scenes = _scenes(3)
    cert = _certificate("percentile", scenes, [0.0])
    with pytest.raises(ValueError, match="rule"):
        compare_attack(cert, CV, NOISE, scenes, scenes.target_past, rule="loose")
    with pytest.raises(ValueError, match="ci_alpha"):
        compare_attack(cert, CV, NOISE, scenes, scenes.target_past, ci_alpha=0.0)
    with pytest.raises(ValueError, match="mean_interval"):
        compare_attack(cert, CV, NOISE, scenes, scenes.target_past, mean_interval="bootstrap")


# ---------------------------------------------------------------------------- tightness


@pytest.mark.parametrize("method", ["percentile", "bounded-mean"])
def test_tightness_ratio_of_the_worst_attack(method: str) -> None:
    """The analytic worst attack for the last step's x coordinate: the ratio is positive, at most 1
    (the population deviation lies within the certified one) and grows with the radius; a zero
    attack has deviation 0 exactly (common random numbers)."""
    B = 40
    scenes = _scenes(B)
    radii = [0.0, 0.5, 1.0]
    cert = _certificate(method, scenes, radii)
    attacks = {
        1: [_worst_attack(scenes, 0.5 * (1 - 1e-4)).float(), scenes.target_past],
        2: [_worst_attack(scenes, 1.0 - 1e-4).float()],
        0: [scenes.target_past],
    }
    t = tightness(cert, CV, NOISE, scenes, attacks, n_reestimate=2000, chunk_size=CHUNK)
    np.testing.assert_array_equal(t.radius_index, [0, 1, 2])
    assert (t.deviation[:, 0] == 0).all() and (t.ratio[:, 0] == 0).all()
    assert (t.ratio[:, 1:] > 0).all() and (t.ratio[:, 1:] <= 1.0).all()
    assert np.median(t.ratio[:, 2]) > np.median(t.ratio[:, 1])
    np.testing.assert_allclose(t.certified, cert.certified_deviation())
    # CV is linear, so with common random numbers the statistic moves by exactly W delta: the attack
    # moves p_{H-1} and p_{H-2} along (1 + T, -T) / norm by rho sigma, and step t by that dot (1 + t, -t)
    steps = np.arange(1, T + 1)
    shift = (1.0 - 1e-4) * SIGMA * ((1 + steps) * (1 + T) + steps * T) / np.hypot(1 + T, T)
    # (exact for the percentile; the clipped mean loses the few draws clipped at the output range)
    np.testing.assert_allclose(t.deviation[:, 2], shift.mean(), rtol=1e-4 if method == "percentile" else 5e-3)
    s = t.summary()
    assert [r["rho"] for r in s] == radii and s[1]["n_attacks"] == 2 and s[1]["n_scenes"] == B
    assert s[2]["ratio_max"] >= s[2]["ratio_median"] > 0


def test_tightness_leaves_out_attacks_beyond_the_radius_and_checks_input() -> None:
    scenes = _scenes(6)
    cert = _certificate("percentile", scenes, [0.0, 0.5])
    t = tightness(cert, CV, NOISE, scenes, {1: [_worst_attack(scenes, 2.0).float()]}, n_reestimate=200)
    assert np.isnan(t.ratio).all() and t.summary()[0]["n_scenes"] == 0
    with pytest.raises(ValueError, match="out of range"):
        tightness(cert, CV, NOISE, scenes, {5: [scenes.target_past]})
    with pytest.raises(ValueError, match="percentile or bounded-mean"):
        tightness(_certificate("alpha-trimming", scenes, [0.0]), CV, NOISE, scenes, {0: [scenes.target_past]})
    with pytest.raises(ValueError, match=r"\[B=6, H=6, 2\]"):
        tightness(cert, CV, NOISE, scenes, {1: [scenes.target_past[:, 1:]]})


def test_the_reestimate_goes_through_the_certificates_denoiser() -> None:
    """A perturbation in the null space of the degree-1 projection does not move the denoised
    statistic: the re-estimate (same seed) equals the clean one only when it uses the denoiser."""
    from certify.empirical import smoothed_statistic
    from smoothing import Projection

    scenes = _scenes(5)
    cert = percentile_certificate(
        CV,
        scenes,
        NOISE,
        [0.0, 0.5],
        n=400,
        alpha=0.1,
        k=1,
        band="dkw",
        chunk_size=CHUNK,
        denoiser=Projection(1),
    )
    assert cert.denoiser is not None
    t = torch.arange(H, dtype=torch.float64)
    q = (t - t.mean()) ** 2
    basis = torch.stack([torch.ones(H, dtype=torch.float64), t], dim=1)
    q = q - basis @ torch.linalg.lstsq(basis, q[:, None]).solution[:, 0]  # orthogonal to 1 and t
    past = scenes.target_past.double().clone()
    past[..., 0] += 0.12 * q / q.norm()  # whitened norm 0.48, within the grid radius 0.5
    kw = {"seed": 3, "chunk_size": CHUNK}
    clean = smoothed_statistic(cert, CV, scenes, NOISE, 300, **kw)
    moved = smoothed_statistic(cert, CV, scenes.with_target_past(past.float()), NOISE, 300, **kw)
    np.testing.assert_allclose(moved, clean, atol=1e-5)
    plain = dataclasses.replace(cert, denoiser=None)  # the mutation: the check without the denoiser
    assert (
        np.abs(
            smoothed_statistic(plain, CV, scenes.with_target_past(past.float()), NOISE, 300, **kw) - clean
        ).max()
        > 0.02
    )
    check = compare_attack(cert, CV, NOISE, scenes, past.float(), n_reestimate=300, chunk_size=CHUNK)
    assert check.covered.all()
    with pytest.raises(ValueError, match="denoiser"):
        compare_attack(cert, CV, NOISE, scenes, past.float(), n_reestimate=300, denoiser=Projection(2))


def test_the_first_stage_draws_certify_the_attacked_input_as_a_fresh_certificate_would() -> None:
    """compare_attack's first-stage draws (on_first_draws) are what percentile_certificate draws with
    the same seed at the attacked input: a certificate on them equals the fresh one, and the
    callback leaves the check as it was (the audit's robust-tube boxes reuse them)."""
    from smoothing import Projection

    scenes = _scenes(6)
    attacked = _worst_attack(scenes, 0.3).float()
    kw = {"alpha": 0.1, "k": 1, "band": "dkw", "chunk_size": CHUNK}
    cert = percentile_certificate(CV, scenes, NOISE, [0.0, 0.5], n=200, denoiser=Projection(1), **kw)
    got: list[torch.Tensor] = []
    check = dict(n_reestimate=2000, seed=11, chunk_size=CHUNK)
    with_callback = compare_attack(cert, CV, NOISE, scenes, attacked, on_first_draws=got.append, **check)
    without = compare_attack(cert, CV, NOISE, scenes, attacked, **check)
    np.testing.assert_array_equal(with_callback.empirical_ade, without.empirical_ade)
    np.testing.assert_array_equal(with_callback.inside, without.inside)
    (z,) = got
    assert tuple(z.shape) == (6, 200, T, 2)
    at = scenes.with_target_past(attacked)
    radii = [0.0, 0.5, 1.0]
    fresh = percentile_certificate(CV, at, NOISE, radii, n=200, seed=11, denoiser=Projection(1), **kw)
    reused = percentile_certificate(
        CV, at, NOISE, radii, n=200, seed=11, denoiser=Projection(1), summaries=z, **kw
    )
    for name in ("lower", "upper", "center"):
        np.testing.assert_array_equal(getattr(reused, name), getattr(fresh, name))
    other = percentile_certificate(CV, at, NOISE, radii, n=200, seed=12, denoiser=Projection(1), **kw)
    assert not np.array_equal(other.center, fresh.center)  # the seed matters: the equality is not vacuous
    with pytest.raises(ValueError, match=r"summaries \[B=6, n=200, T, 2\]"):
        percentile_certificate(CV, at, NOISE, radii, n=200, summaries=z[:, :100], **kw)
