"""The certificate-aimed attack (attacks/statistic_pgd.py) against percentile and bounded-mean boxes.

The model is the analytic ConstantVelocity of ``tests/test_empirical.py``: linear in the past, so
under position noise the smoothed statistic at ``x + delta`` is the clean one moved by ``W delta``
and the worst perturbation of whitened norm rho for output coordinate j is known (it moves the
coordinate by ``rho sigma ||W_j||``). The attack must reach that worst case, stay inside the radius,
find no violation of an honest certificate beyond alpha (with the corrected check) and find
violations of a certificate that claims too large a radius.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from attacks import (
    OutputCoordinate,
    StatisticPGD,
    WhitenedGeometry,
    WhitenedL2PGD,
    harrell_davis_weights,
    normalised_excursion,
    soft_quantile,
)
from attacks.statistic_pgd import order_quantile
from certify import bounded_mean_certificate, percentile_certificate
from certify.empirical import compare_attack, tightness
from smoothing import PositionNoise, Projection, SmoothedPredictor
from trajectories.predictors import ConstantVelocity
from trajectories.scene import Scenes

SIGMA, H, T, DT = 0.25, 6, 3, 0.1
CV = ConstantVelocity()
NOISE = PositionNoise(SIGMA)
CHUNK = 8192
ALPHA = 0.1


def _scenes(B: int) -> Scenes:
    """B copies of one straight-line scene (target at (3, 1) m/s)."""
    t = torch.arange(H, dtype=torch.float64) * DT
    past = torch.stack([1.0 + 3.0 * t, -2.0 + 1.0 * t], dim=-1).expand(B, 1, H, 2).clone()
    steps = torch.arange(1, T + 1, dtype=torch.float64) * DT
    fut = (
        past[:, :, -1:, :] + steps[None, None, :, None] * torch.tensor([3.0, 1.0], dtype=torch.float64) + 0.3
    )
    return Scenes(past=past, future=fut, dt=DT, target=0, scene_id=torch.arange(B))


def _smoothed(**kw) -> SmoothedPredictor:
    return SmoothedPredictor(CV, NOISE, n=50, chunk_size=CHUNK, k=1, **kw)


def _percentile(scenes: Scenes, radii=(0.0, 0.5, 1.0)):
    return percentile_certificate(
        CV, scenes, NOISE, list(radii), n=400, alpha=ALPHA, k=1, band="dkw", chunk_size=CHUNK
    )


def _analytic_worst(cert, r: int, scenes: Scenes) -> torch.Tensor:
    """Whitened u [B, H, 2] of the worst attack at radius r: the population median is the clean CV
    output (symmetric noise, linear model) and moves by at most rho sigma ||W_j|| in coordinate j."""
    B = scenes.B
    rho = float(cert.radii[r])
    lo, hi = cert.box(r)
    median = CV.sample(scenes, 1)[:, 0].double().numpy()
    steps = np.arange(1, T + 1)
    reach = rho * SIGMA * np.hypot(1 + steps, steps)[None, :, None]
    half = (hi - lo) / 2
    up = (median + reach - hi) / half
    down = (lo - (median - reach)) / half
    both = np.stack([up, down], axis=-1).reshape(B, -1)  # [B, T * 2 * 2]: (t, axis, side)
    u = torch.zeros(B, H, 2, dtype=torch.float64)
    for b, j in enumerate(both.argmax(axis=1)):
        t, rest = divmod(int(j), 4)
        axis, side = divmod(rest, 2)
        w = torch.tensor([2.0 + t, -(1.0 + t)], dtype=torch.float64)
        w = (1.0 if side == 0 else -1.0) * rho * w / w.norm()
        u[b, -1, axis], u[b, -2, axis] = w[0], w[1]
    return u


# ---------------------------------------------------------------------------- building blocks


def test_harrell_davis_quantile() -> None:
    w = harrell_davis_weights(801, 0.3)
    assert torch.allclose(w.sum(), torch.tensor(1.0, dtype=torch.float64)) and bool((w >= 0).all())
    assert abs(int(w.argmax()) - 0.3 * 801) < 3
    z = torch.randn(2, 4000, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    hd, order = soft_quantile(z, 0.3), order_quantile(z, 0.3)
    true = -0.5244005127080407  # Phi^-1(0.3)
    assert (hd - true).abs().max() < 0.06 and (hd - order).abs().max() < 0.03
    zg = z.clone().requires_grad_(True)
    soft_quantile(zg, 0.3)[0, 0].backward()
    assert int((zg.grad[0, :, 0] > 1e-6).sum()) > 20  # every draw near the quantile gets a gradient
    with pytest.raises(ValueError, match="p in"):
        harrell_davis_weights(10, 1.0)


def test_normalised_excursion() -> None:
    lo = torch.tensor([[[0.0, -1.0]]], dtype=torch.float64)
    hi = torch.tensor([[[2.0, math.inf]]], dtype=torch.float64)
    e = normalised_excursion(torch.tensor([[[1.0, 0.0]]], dtype=torch.float64), lo, hi)
    assert e[0, 0, 0] == -1.0 and e[0, 0, 1] == -1e4  # centre; an infinite box is excluded
    assert normalised_excursion(torch.tensor([[[2.0, 0.0]]]).double(), lo, hi)[0, 0, 0] == 0.0
    assert normalised_excursion(torch.tensor([[[-0.5, 0.0]]]).double(), lo, hi)[0, 0, 0] == 0.5


# ---------------------------------------------------------------------------- strength


def test_the_attack_reaches_the_analytic_worst_case_and_beats_output_pgd() -> None:
    B = 24
    scenes = _scenes(B)
    cert = _percentile(scenes)
    sm = _smoothed()
    atk = StatisticPGD.from_certificate(sm, cert, 1, steps=15, eot_draws=64, select_draws=400, seed=1)
    res = atk.run(scenes)
    assert res.ran and res.iterations == 15 and res.method == "statistic_pgd"
    assert res.feasibility.ok and bool((res.whitened <= 0.5 + 1e-9).all())
    # score every candidate with one precise re-estimate (an independent scorer: the same 8000 draws
    # for all, a different seed from the attack's)
    judge = StatisticPGD.from_certificate(sm, cert, 1, select_draws=8000, seed=99)
    geo = WhitenedGeometry(NOISE, scenes, 0.5, None, "test")
    score = judge.score(scenes, geo, judge.clean_statistic(scenes))
    found = score((res.scenes.target_past.double() - scenes.target_past.double()) / SIGMA)
    worst = score(_analytic_worst(cert, 1, scenes))
    zero = score(torch.zeros(B, H, 2, dtype=torch.float64))
    assert float(torch.median(found - worst)) > -0.02, found - worst  # the optimum, up to noise
    assert float((found - worst).min()) > -0.15
    assert bool((found > zero + 0.3).all())
    # an output attack on the mean of the last step (the seed's PGD) does not aim at the box
    out = WhitenedL2PGD(sm, NOISE, 0.5, steps=15, k=1, loss=OutputCoordinate(-1, 0, +1), eot_draws=16).run(
        scenes
    )
    other = score((out.scenes.target_past.double() - scenes.target_past.double()) / SIGMA)
    assert float(torch.median(found - other)) > 0.05


def test_joint_objective_and_the_best_iterate() -> None:
    B = 12
    scenes = _scenes(B)
    cert = _percentile(scenes)
    for loss in ("max", "logsumexp", "deviation"):
        atk = StatisticPGD.from_certificate(
            _smoothed(),
            cert,
            2,
            steps=8,
            eot_draws=32,
            select_draws=200,
            targets=None,
            random_start=False,
            loss=loss,
        )
        res = atk.run(scenes)
        geo = WhitenedGeometry(NOISE, scenes, 1.0, None, "test")
        score = atk.score(scenes, geo, atk.clean_statistic(scenes))
        zero = score(torch.zeros(B, H, 2, dtype=torch.float64))
        # the kept iterate is the best scored one, iterate 0 (no perturbation) included
        assert bool((res.score >= zero).all()) and bool((res.best_iteration >= 0).all())
        assert bool((res.score > zero).float().mean() > 0.9), loss
        again = score((res.scenes.target_past.double() - scenes.target_past.double()) / SIGMA)
        assert torch.allclose(again, res.score, atol=1e-6)


# ---------------------------------------------------------------------------- honest and dishonest certificates


@pytest.mark.parametrize("method", ["percentile", "bounded-mean"])
def test_no_violation_beyond_alpha_of_an_honest_certificate(method: str) -> None:
    B = 100
    scenes = _scenes(B)
    if method == "percentile":
        cert = _percentile(scenes, (0.0, 0.5))
    else:
        cert = bounded_mean_certificate(
            CV, scenes, NOISE, [0.0, 0.5], n=400, alpha=ALPHA, k=1, chunk_size=CHUNK
        )
    res = StatisticPGD.from_certificate(_smoothed(), cert, 1, steps=10, eot_draws=64, select_draws=400).run(
        scenes
    )
    check = compare_attack(cert, CV, NOISE, scenes, res.scenes.target_past, chunk_size=CHUNK)
    assert check.covered.all() and check.rule == "ci" and check.n_reestimate == 4000
    rate = check.violations.mean()
    assert rate <= ALPHA + 3 * math.sqrt(ALPHA * (1 - ALPHA) / B), check.summary()
    t = tightness(cert, CV, NOISE, scenes, {1: [res.scenes.target_past]}, n_reestimate=2000, chunk_size=CHUNK)
    # (the bounded mean's Hoeffding box over a +-20 m/s output range is far looser than the percentile's)
    assert (0.2 if method == "percentile" else 0.05) < t.summary()[0]["ratio_median"] <= 1.0


@pytest.mark.parametrize("method", ["percentile", "bounded-mean"])
def test_the_attack_finds_violations_of_a_box_smaller_than_the_attackers_reach(method: str) -> None:
    """Mutation: a certificate claiming, at radius 0.5, the box centre +- half of what the worst
    attack moves each coordinate (rho sigma ||W_j|| / 2). The attack must push the statistic out of
    it (flagged by the corrected check) in most scenes; without the attack it stays inside."""
    B = 40
    scenes = _scenes(B)
    if method == "percentile":
        honest = _percentile(scenes, (0.0, 0.5))
    else:
        honest = bounded_mean_certificate(
            CV, scenes, NOISE, [0.0, 0.5], n=400, alpha=ALPHA, k=1, chunk_size=CHUNK
        )
    steps = np.arange(1, T + 1)
    half = 0.5 * 0.5 * SIGMA * np.hypot(1 + steps, steps)[None, :, None]
    centre = CV.sample(scenes, 1)[:, 0].double().numpy()  # the population statistic at the clean input
    lower = np.stack([honest.lower[:, 0], centre - half], axis=1)
    upper = np.stack([honest.upper[:, 0], centre + half], axis=1)
    wrong = dataclasses.replace(honest, lower=lower, upper=upper, center=centre)
    res = StatisticPGD.from_certificate(_smoothed(), wrong, 1, steps=10, eot_draws=64, select_draws=400).run(
        scenes
    )
    assert bool((res.whitened <= 0.5).all())
    check = compare_attack(
        wrong, CV, NOISE, scenes, res.scenes.target_past, n_reestimate=2000, chunk_size=CHUNK
    )
    assert check.covered.all() and (check.radius_index == 1).all() and check.violations.mean() > 0.8
    clean = compare_attack(wrong, CV, NOISE, scenes, scenes.target_past, n_reestimate=2000, chunk_size=CHUNK)
    assert clean.violations.mean() <= ALPHA + 3 * math.sqrt(ALPHA * (1 - ALPHA) / B)


# ---------------------------------------------------------------------------- variants, denoisers, input


def test_realistic_variant_stays_in_the_cone() -> None:
    B, d_max = 10, 0.05
    scenes = _scenes(B)
    cert = _percentile(scenes)
    res = StatisticPGD.from_certificate(
        _smoothed(), cert, 2, steps=8, eot_draws=32, select_draws=200, realistic_d_max=d_max
    ).run(scenes)
    assert res.feasibility.ok and res.feasibility.constraint == "whitened_l2+displacement"
    assert bool((res.delta.norm(dim=-1) <= d_max + 1e-9).all()) and bool((res.delta[:, :2] == 0).all())
    assert bool((res.whitened <= 1.0 + 1e-9).all())
    assert bool((res.max_displacement > 0.9 * d_max).all())  # binds: rho * sigma = 0.25 m > d_max


def test_a_denoiser_flows_through_and_both_norms_are_reported() -> None:
    B = 8
    scenes = _scenes(B)
    cert = percentile_certificate(
        CV,
        scenes,
        NOISE,
        [0.0, 0.5],
        n=400,
        alpha=ALPHA,
        k=1,
        band="dkw",
        chunk_size=CHUNK,
        denoiser=Projection(1),
    )
    with pytest.raises(ValueError, match="denoiser"):
        StatisticPGD.from_certificate(_smoothed(), cert, 1)  # the certificate is about the denoised smoother
    sm = _smoothed(denoiser=Projection(1))
    res = StatisticPGD.from_certificate(sm, cert, 1, steps=4, eot_draws=16, select_draws=100).run(scenes)
    assert res.whitened is not None and res.projected is not None
    assert bool((res.projected <= res.whitened + 1e-9).all())
    assert res.to_dict()["projected_norm_max"] <= res.to_dict()["whitened_norm_max"] + 1e-9


def test_bad_inputs_are_refused() -> None:
    scenes = _scenes(3)
    cert = _percentile(scenes)
    lo, hi = cert.box(1)
    sm = _smoothed()
    with pytest.raises(ValueError, match="smoothed predictor"):
        StatisticPGD(CV, 0.5, lo, hi, noise=NOISE)
    with pytest.raises(ValueError, match="eot_draws"):
        StatisticPGD(sm, 0.5, lo, hi, eot_draws=1.5)
    with pytest.raises(ValueError, match="select_draws"):
        StatisticPGD(sm, 0.5, lo, hi, select_draws=0)
    with pytest.raises(ValueError, match="clip"):
        StatisticPGD(sm, 0.5, lo, hi, statistic="mean")
    with pytest.raises(ValueError, match="statistic"):
        StatisticPGD(sm, 0.5, lo, hi, statistic="trimmed")
    with pytest.raises(ValueError, match="loss"):
        StatisticPGD(sm, 0.5, lo, hi, loss="ade")
    with pytest.raises(ValueError, match=r"\[B, T, 2\]"):
        StatisticPGD(sm, 0.5, lo[0], hi[0])
    with pytest.raises(ValueError, match="lower <= upper"):
        StatisticPGD(sm, 0.5, hi + 1, hi)
    with pytest.raises(ValueError, match="B=3"):
        StatisticPGD(sm, 0.5, lo, hi, steps=1).run(_scenes(2))
    other = SmoothedPredictor(CV, PositionNoise(0.5), n=5, chunk_size=CHUNK, k=1)
    with pytest.raises(ValueError, match="same noise"):
        StatisticPGD.from_certificate(other, cert, 1)
    alpha_trim = dataclasses.replace(cert, method="alpha-trimming")
    with pytest.raises(ValueError, match="not supported"):
        StatisticPGD.from_certificate(sm, alpha_trim, 0)
