"""The anytime-valid inside-the-box check (certify/sequential_check.py, compare_attack(sequential=True)).

Statistical tests in the style of tests/test_check_power.py (its builders are reused): false flags
on the hardest correct certificate (every box the point {population median}) stay at most ci_alpha
+ 3 s.e. although a flag may come at any look, while fixed-n intervals recomputed at every look
flag more often; a 30%-shrunk box is caught as often as by the two-stage screen, with fewer draws;
scenes clearly inside stop at the first look; the stated power is the detection rate.
"""

from __future__ import annotations

import math

import numpy as np
from helpers import failure_limit, straight_line_scenes
from test_check_power import CHUNK, SIGMA, _audit_defaults, _cv_edge_box, _setting, _shrunk

import certify.sequential_check as sc_module
from certify import percentile_certificate
from certify.empirical import compare_attack
from certify.percentile import order_statistic_indices
from certify.reestimate import DEFAULT_POWER
from smoothing import PositionNoise
from trajectories.predictors import ConstantVelocity


def test_false_flags_at_most_ci_alpha_under_looks_and_fixed_n_intervals_flag_more(monkeypatch) -> None:
    B, ci_alpha = 300, 0.1
    scenes = straight_line_scenes(B, H=6, T=3, future="cv+0.3")
    point = _cv_edge_box(scenes, None)
    args = (point, ConstantVelocity(), PositionNoise(SIGMA), scenes, scenes.target_past)
    kw = {
        "chunk_size": CHUNK,
        "ci_alpha": ci_alpha,
        "n_reestimate": 3200,
        "screen_draws": 100,
        "sequential": True,
    }
    check = compare_attack(*args, **kw)
    assert check.violations.mean() <= failure_limit(ci_alpha, B), check.summary()
    assert check.n_draws.min() < 3200  # flags came before the last look

    def fixed_n(schedule, rho, a, p=0.5, method="exact"):
        pairs = [order_statistic_indices(t, rho, a, p) for t in schedule.looks]
        return np.stack([lo for lo, _ in pairs]), np.stack([hi for _, hi in pairs])

    monkeypatch.setattr(sc_module, "sequential_order_statistic_indices", fixed_n)
    naive = compare_attack(*args, **kw)
    assert naive.violations.mean() > failure_limit(ci_alpha, B), naive.summary()


def test_a_shrunk_box_is_caught_like_the_two_stage_screen_with_fewer_draws() -> None:
    d = _audit_defaults()
    B, rho = 120, d["rho"]
    scenes, model, attacked, _ = _setting(B, rho)
    noise = PositionNoise(SIGMA)
    cert = percentile_certificate(
        model, scenes, noise, d["radii"], n=d["n"], alpha=d["alpha"], k=d["k"], band=d["band"], seed=1, chunk_size=CHUNK
    )  # fmt: skip
    broken = _shrunk(cert, 0.7)
    staged = compare_attack(broken, model, noise, scenes, attacked, chunk_size=CHUNK)
    seq = compare_attack(broken, model, noise, scenes, attacked, chunk_size=CHUNK, sequential=True)
    assert seq.violations.mean() >= 0.9 and seq.violations.mean() >= staged.violations.mean() - 0.05
    assert seq.n_draws.mean() < staged.n_draws.mean()
    honest = compare_attack(cert, model, noise, scenes, attacked, chunk_size=CHUNK, sequential=True)
    assert honest.violations.mean() <= failure_limit(d["alpha"], B)


def test_scenes_clearly_inside_stop_at_the_first_look() -> None:
    B = 100
    scenes = straight_line_scenes(B, H=6, T=3, future="cv+0.3")
    cv, noise = ConstantVelocity(), PositionNoise(SIGMA)
    cert = percentile_certificate(
        cv, scenes, noise, [0.5], n=500, alpha=0.05, k=1, band="dkw", chunk_size=CHUNK
    )
    check = compare_attack(cert, cv, noise, scenes, scenes.target_past, chunk_size=CHUNK, sequential=True)
    assert (check.n_draws == 500).mean() >= 0.9 and check.violations.sum() == 0
    assert check.screen_draws == 500 and check.n_reestimate == 5000


def test_the_stated_power_is_the_detection_rate() -> None:
    """As for the two-stage check: an edge ``detectable_level`` inside the attacked distribution is
    flagged with probability >= 0.9 (3 s.e.)."""
    B = 300
    scenes = straight_line_scenes(B, H=6, T=3, future="cv+0.3")
    cv, noise = ConstantVelocity(), PositionNoise(SIGMA)
    kw = {"chunk_size": CHUNK, "sequential": True}
    level = compare_attack(
        _cv_edge_box(scenes, 0.05), cv, noise, scenes, scenes.target_past, **kw
    ).detectable_level
    assert 0.01 < level < 0.05
    at = compare_attack(_cv_edge_box(scenes, level), cv, noise, scenes, scenes.target_past, seed=3, **kw)
    assert at.violations.mean() >= DEFAULT_POWER - 3 * math.sqrt(0.09 / B), at.summary()
