"""Certificates over a threat set (certify/threat_certificate.py, certify/threat_check.py).

The model is the analytic ConstantVelocity under position noise; the threat set is the realistic
disc set. Soundness is tested statistically: for random perturbations in the set and for the
certificate-aimed attack projected onto the set, the re-estimated statistic leaves the threat-set
box in at most alpha of the scenes plus 3 standard errors.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from helpers import failure_limit

from attacks import StatisticPGD
from certify import alpha_trimming_certificate, bounded_mean_certificate, percentile_certificate, read_jsonl
from certify.conformal import RobustConformal
from certify.threat import RealisticThreat, parse_threats
from certify.threat_certificate import threat_grid, threat_tube, threat_view
from certify.threat_check import threat_check, threat_membership
from certify.threat_radius import threat_radius
from certify.tubes import collision_status
from smoothing import PositionNoise, Projection, SmoothedPredictor
from trajectories.predictors import ConstantVelocity
from trajectories.scene import Scenes

SIGMA, H, T, DT = 0.25, 6, 3, 0.1
CV = ConstantVelocity()
NOISE = PositionNoise(SIGMA)
CHUNK = 8192
ALPHA = 0.1
D = 0.05  # rho_T = sqrt(H - 2) D / SIGMA = 0.4


def _scenes(B: int, seed: int = 0, spread: float = 0.0) -> Scenes:
    """B straight-line scenes with random velocities; futures the constant-velocity continuation
    plus Gaussian noise of std ``spread`` (exchangeable across scenes)."""
    g = torch.Generator().manual_seed(seed)
    vel = torch.randn(B, 1, 1, 2, generator=g, dtype=torch.float64) * 2
    t = torch.arange(H, dtype=torch.float64)[None, None, :, None] * DT
    past = torch.randn(B, 1, 1, 2, generator=g, dtype=torch.float64) + vel * t
    steps = torch.arange(1, T + 1, dtype=torch.float64)[None, None, :, None] * DT
    fut = past[:, :, -1:] + vel * steps + spread * torch.randn(B, 1, T, 2, generator=g, dtype=torch.float64)
    return Scenes(past=past, future=fut, dt=DT, target=0, scene_id=torch.arange(B) + 1000 * seed)


def _random_in_set(B: int, d: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    ang = torch.rand(B, H, generator=g, dtype=torch.float64) * 2 * math.pi
    r = d * torch.rand(B, H, generator=g, dtype=torch.float64).sqrt()
    delta = torch.stack([torch.cos(ang), torch.sin(ang)], -1) * r[..., None]
    delta[:, :2] = 0
    return delta


def test_the_grid_holds_every_threat_radius_rounded_up() -> None:
    sc = _scenes(4)
    radii = [threat_radius(t, NOISE, sc) for t in parse_threats("0.05,0.1234567")]
    grid = threat_grid([0.0, 0.5], radii)
    assert np.all(np.diff(grid) > 0) and 0.0 in grid and 0.5 in grid
    for r in radii:
        above = grid[grid >= r.upper[0]]
        assert above.size and above[0] <= r.upper[0] * (1 + 1e-3)  # at most 4 significant digits up
    assert np.array_equal(threat_grid(grid, radii), grid)


def test_the_view_reads_each_scene_at_its_threat_radius() -> None:
    sc = _scenes(6)
    threats = parse_threats([0.05, 0.1, 10.0])
    radii = [threat_radius(t, NOISE, sc) for t in threats]
    grid = threat_grid([0.0], radii[:2])  # the 10 m threat is left off the grid: abstains
    cert = percentile_certificate(CV, sc, NOISE, grid, n=400, alpha=ALPHA, k=1, chunk_size=CHUNK)
    view = threat_view(cert, radii)
    assert view.R == 3 and view.B == 6
    for j in range(2):
        i = int(np.flatnonzero(grid >= radii[j].upper[0])[0])
        assert np.array_equal(view.lower[:, j], cert.lower[:, i]) and np.array_equal(
            view.upper[:, j], cert.upper[:, i]
        )
        assert np.allclose(view.per_scene["grid_radius"][:, j], grid[i])
    assert view.abstain[:, 2].all() and "exceeds the largest grid radius" in view.reasons[0][2]
    assert view.statement.startswith("Threat sets: T1 = every perturbation that moves each observed point")
    assert "0.05 m" in view.statement and cert.statement in view.statement
    assert np.isfinite(view.certified_ade(sc.target_future.numpy())[:, :2]).all()
    fde = view.certified_fde(sc.target_future.numpy())
    assert np.isfinite(fde[:, :2]).all() and np.isinf(fde[:, 2]).all()
    # the per-scene file records the threats and their radii
    path = "/tmp/_threat_view_test.jsonl"
    view.to_jsonl(path)
    back = read_jsonl(path)
    assert back.params["threats"][0]["d_max"] == 0.05
    assert np.allclose(back.per_scene["threat_radius"], view.per_scene["threat_radius"])
    # a radius a hair above a grid radius is not read there (no tolerance in the sound direction)
    hair = dataclasses.replace(radii[0], upper=np.full(6, grid[1] * (1 + 1e-6)))
    assert np.isfinite(grid[1]) and np.allclose(threat_view(cert, [hair]).per_scene["grid_radius"], grid[2])
    # unbounded radius: abstain with its reason
    unb = dataclasses.replace(radii[0], upper=np.full(6, np.inf), unbounded=np.ones(6, dtype=bool))
    v2 = threat_view(cert, [unb])
    assert v2.abstain.all() and "unbounded" in v2.reasons[0][0]
    # planner checks read the view like any certificate
    ego = sc.target_future.numpy() + 50.0
    assert (collision_status(v2, ego, 1.0, 1.0) == "undecided").all()
    assert (collision_status(view, ego, 1.0, 1.0)[:, :2] == "free").all()
    # a radius computed for another denoiser is refused
    with pytest.raises(ValueError, match="denoiser"):
        threat_view(cert, [threat_radius(threats[0], NOISE, sc, Projection(1))])


def test_the_view_of_an_alpha_trimming_certificate() -> None:
    sc = _scenes(5)
    r = threat_radius(RealisticThreat(D), NOISE, sc)
    cert = alpha_trimming_certificate(
        CV, sc, NOISE, 200, 2000, 0.01, 4.0, 0.1, 30, 0.9, radii=threat_grid([0.0], [r]), chunk_size=CHUNK
    )
    view = threat_view(cert, [r])
    ok = cert.per_scene["radius"] >= r.upper
    assert ok.any() and np.array_equal(~view.abstain[:, 0], ok)


def test_found_attacks_outside_the_set_are_reported() -> None:
    sc = _scenes(4)
    r = threat_radius(RealisticThreat(D), NOISE, sc)
    cert = percentile_certificate(
        CV, sc, NOISE, threat_grid([0.0], [r]), n=400, alpha=ALPHA, k=1, chunk_size=CHUNK
    )
    view = threat_view(cert, [r])
    delta = _random_in_set(4, D, seed=1)
    delta[1, 4] = torch.tensor([D * 1.5, 0.0])  # a point moved by more than d_max
    delta[2, 0] = torch.tensor([0.0, 0.01])  # a pinned point moved
    check = threat_check(view, 0, CV, NOISE, sc, sc.target_past + delta, n_reestimate=2000, chunk_size=CHUNK)
    assert check.covered.tolist() == [True, False, False, True]
    assert set(check.extra["outside_threat"]) == {1, 2}
    assert "d_max" in check.extra["outside_threat"][1] and "pinned" in check.extra["outside_threat"][2]
    assert check.inside[[0, 3]].all()


@pytest.mark.parametrize("method", ["percentile", "bounded-mean", "alpha-trimming"])
def test_soundness_random_and_worst_found_perturbations_in_the_set(method: str) -> None:
    """For perturbations inside the threat set, the re-estimated statistic leaves the threat-set box
    in at most alpha of the scenes + 3 s.e. (random ones; for percentile and bounded mean also the
    certificate-aimed attack projected onto the set, which reaches the box's edge region)."""
    B = 100
    sc = _scenes(B, seed=2)
    r = threat_radius(RealisticThreat(D), NOISE, sc)
    grid = threat_grid([0.0], [r])
    if method == "percentile":
        cert = percentile_certificate(
            CV, sc, NOISE, grid, n=400, alpha=ALPHA, k=1, band="dkw", chunk_size=CHUNK
        )
    elif method == "bounded-mean":
        cert = bounded_mean_certificate(CV, sc, NOISE, grid, n=400, alpha=ALPHA, k=1, chunk_size=CHUNK)
    else:
        cert = alpha_trimming_certificate(
            CV, sc, NOISE, 200, 2000, ALPHA, 4.0, 0.1, 30, 0.9, radii=grid, chunk_size=CHUNK
        )
    view = threat_view(cert, [r])
    attacks = {"random": sc.target_past + _random_in_set(B, D, seed=3)}
    if method != "alpha-trimming":
        smoothed = SmoothedPredictor(CV, NOISE, n=50, chunk_size=CHUNK, k=1)
        # the view's radius is >= rho_T = sqrt(H - 2) D / sigma: its ball holds the whole disc set,
        # so the attack's ball-and-discs projection is the projection onto the set
        assert view.radii[0] >= math.sqrt(H - 2) * D / SIGMA
        atk = StatisticPGD.from_certificate(
            smoothed, view, 0, steps=10, eot_draws=64, select_draws=400, realistic_d_max=D
        )
        attacks["statistic_pgd"] = atk.run(sc).scenes.target_past
    limit = (1 - 0.9 * (1 - ALPHA)) if method == "alpha-trimming" else ALPHA
    for label, past in attacks.items():
        check = threat_check(view, 0, CV, NOISE, sc, past, label=label, chunk_size=CHUNK)
        assert check.extra["in_threat_set"].all(), check.extra["outside_threat"]
        n = int(check.covered.sum())
        assert n >= 0.9 * B
        rate = float(check.violations.sum()) / n
        assert rate <= failure_limit(limit, n), (label, check.summary())


def test_threat_tube_covers_the_future_of_attacked_inputs() -> None:
    """The robust conformal tube read at the threat radius covers the true future of inputs moved
    anywhere in the set at the stated level (minus 3 s.e.)."""
    cal, test = _scenes(150, seed=4, spread=0.1), _scenes(150, seed=5, spread=0.1)
    rc = RobustConformal(NOISE, 400, alpha=0.1, alpha_c=0.01, k=1, chunk_size=CHUNK).fit(CV, cal)
    r = threat_radius(RealisticThreat(D), NOISE, test)
    attacked = test.with_target_past(test.target_past + _random_in_set(150, D, seed=6))
    tube = threat_tube(rc.tube(attacked, threat_grid([0.0], [r])), [r])
    cover = tube.covers(test.target_future.numpy())[:, 0]
    level = tube.level
    assert cover.mean() >= level - 3 * math.sqrt(level * (1 - level) / 150)
    assert tube.statement.startswith("Threat sets:")


def test_the_check_detects_a_radius_that_is_too_small() -> None:
    """Mutation: a threat radius a quarter of the sound bound (the box of a smaller set). The
    certificate-aimed attack inside the true set pushes the statistic out of it in most scenes."""
    B, d = 40, 0.15
    sc = _scenes(B, seed=7)
    r = threat_radius(RealisticThreat(d), NOISE, sc)
    small = dataclasses.replace(r, upper=r.upper / 4, lower=r.lower / 4)
    cert = percentile_certificate(
        CV, sc, NOISE, threat_grid([0.0], [small]), n=2000, alpha=ALPHA, k=1, band="dkw", chunk_size=CHUNK
    )
    view = threat_view(cert, [small])
    smoothed = SmoothedPredictor(CV, NOISE, n=50, chunk_size=CHUNK, k=1)
    lo, hi = view.box(0)
    atk = StatisticPGD(
        smoothed,
        float(r.upper[0]),
        lo,
        hi,
        center=view.center,
        summary="mean",
        k=1,
        steps=10,
        eot_draws=64,
        select_draws=400,
        realistic_d_max=d,
    )  # the ball of the sound radius holds the whole set: the search covers the true set
    past = atk.run(sc).scenes.target_past
    check = threat_check(view, 0, CV, NOISE, sc, past, n_reestimate=4000, chunk_size=CHUNK)
    assert check.covered.all() and check.violations.mean() > 0.5, check.summary()


def test_the_threat_statement() -> None:
    from certify.threat_statement import threat_statement

    sc = _scenes(9, seed=8)
    threats = parse_threats([0.05, 0.1, 10.0])
    radii = [threat_radius(t, NOISE, sc) for t in threats]
    cert = percentile_certificate(
        CV, sc, NOISE, threat_grid([0.0], radii[:2]), n=400, alpha=ALPHA, k=1, chunk_size=CHUNK
    )
    view = threat_view(cert, radii)
    st = threat_statement(view, sc.target_future, what="constant velocity")
    ade = view.certified_ade(sc.target_future.numpy())
    median = float(np.sort(ade[:, 1])[4])  # the 5th of 9: at least half the scenes are <= it
    assert st.text.startswith("For every realistic perturbation with d_max <= 0.1 m (every perturbation")
    assert f"<= {median:.3g} m on 50% of the scenes" in st.text and "alpha = 0.1" in st.text
    assert "constant velocity; percentile certificate" in st.text
    assert st.summary["threat_d_max"] == 0.1 and st.summary["threat_bound_m"] == median
    assert [e["finite_share"] for e in st.entries] == [1.0, 1.0, 0.0]
    assert (ade[:, 1] <= st.summary["threat_bound_m"]).mean() >= 0.5
    none = threat_statement(threat_view(cert, radii[2:]), sc.target_future)
    assert none.text.startswith("No realistic threat set is certified on 50% of the scenes")
    assert none.summary["threat_bound_m"] == math.inf


def test_an_alpha_trimming_scene_without_the_threat_radius_is_not_checked() -> None:
    sc = _scenes(6, seed=9)
    r = threat_radius(RealisticThreat(D), NOISE, sc)
    cert = alpha_trimming_certificate(
        CV, sc, NOISE, 200, 2000, 0.01, 4.0, 0.1, 30, 0.9, radii=threat_grid([0.0], [r]), chunk_size=CHUNK
    )
    assert (cert.per_scene["radius"] > 0.4).all()
    # the first three scenes certify only 0.35 < rho_T = 0.4 (but more than the attacks' own norms)
    radius = np.where(np.arange(6) < 3, 0.35, cert.per_scene["radius"])
    abstain = ~(cert.radii[None] <= radius[:, None])
    small = dataclasses.replace(
        cert,
        per_scene={**cert.per_scene, "radius": radius},
        abstain=abstain,
        lower=np.where(abstain[..., None, None], -np.inf, cert.lower),
        upper=np.where(abstain[..., None, None], np.inf, cert.upper),
    )
    view = threat_view(small, [r])
    past = sc.target_past + _random_in_set(6, D, seed=10)
    assert (NOISE.whitened_norm(sc, past).numpy() < 0.35).all()
    check = threat_check(view, 0, CV, NOISE, sc, past, chunk_size=CHUNK)
    assert check.covered.tolist() == [False] * 3 + [True] * 3


def test_a_threat_where_every_scene_abstains_covers_none_and_its_membership_needs_no_draws() -> None:
    """The audit skips the re-estimate of a threat at which every scene abstains
    (trajcert.studies.audit_threat): threat_check covers no scene there, and the membership fields
    it reports are threat_membership's (which draws nothing)."""
    sc = _scenes(4, seed=3)
    r = threat_radius(RealisticThreat(D), NOISE, sc)
    cert = percentile_certificate(
        CV, sc, NOISE, threat_grid([0.0], [r]), n=4, alpha=ALPHA, k=1, chunk_size=CHUNK
    )
    view = threat_view(cert, [r])
    assert view.abstain[:, 0].all()  # n = 4 draws cannot bound the percentiles at rho_T = 0.4
    delta = _random_in_set(4, D, seed=4)
    delta[1, 4] = torch.tensor([D * 1.5, 0.0])  # one attacked past outside the set
    past = sc.target_past + delta
    check = threat_check(view, 0, CV, NOISE, sc, past, n_reestimate=400, chunk_size=CHUNK)
    assert not check.covered.any() and not check.inside.any()
    threat, member = threat_membership(view, 0, sc, past)
    assert threat.describe() == check.extra["threat"]
    assert (
        np.asarray(member.inside).tolist()
        == np.asarray(check.extra["in_threat_set"]).tolist()
        == [
            True,
            False,
            True,
            True,
        ]
    )
    assert list(member.kind) == check.extra["kind"] and np.array_equal(
        member.max_step, check.extra["max_step"]
    )
