"""Certificates with a denoiser in the loop (DESIGN 4.1), the certificates' shared draw
specification, and the probes of issue 10 item 3 (clipping warning, memory estimate, counts).

Coverage, linear denoisers: ConstantVelocity is linear in the past, ``z = W x`` per axis (W [T, H],
``W_t = (1 + t) e_{H-1} - t e_{H-2}``), so with ``D(x) = M x`` under position noise each output
coordinate ``z_t = W_t M (x + delta + eps)`` is Gaussian with std ``sigma ||W_t M||``: its median
and mean at ``x + delta`` lie in ``m_t +- rho sigma ||W_t M||`` for every ``||delta||_w <= rho``, with
both ends reached (delta along ``(W_t M)^T``). A certificate's statement "for every delta within
rho ..." therefore holds exactly when its box contains that interval in every coordinate.

Coverage, the learned (nonlinear) denoiser: no closed form; the attack moves the past along the
gradient of the smoothed mean of the last step (an EOT estimate, both signs), and the certified
statistic at the attacked input is re-estimated with many fresh draws (``compare_attack``).

Each test certifies many independent copies of one scene in one batch (every copy gets its own
noise) and compares the share of copies whose statement fails with alpha + 3 standard errors (for
alpha-trimming the inside rate with (1 - beta) P - 3 s.e.). The mutation tests feed the denoiser the
clean past instead of the noisy one and show the same checks then fail far more often than alpha.
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import torch
from helpers import failure_limit, straight_line_scenes

from certify import (
    CertificateWarning,
    alpha_trimming_certificate,
    bounded_mean_certificate,
    percentile_certificate,
    read_jsonl,
)
from certify.certificate import DrawSpec, memory_limit, sample_summaries
from certify.empirical import compare_attack, reestimate_seed
from smoothing import (
    ControlNoise,
    KalmanSmoother,
    LearnedDenoiser,
    PositionNoise,
    Projection,
    SmoothedPredictor,
    describe_denoiser,
    median,
    train_denoiser,
)
from trajectories.predictors import ConstantVelocity, Predictor
from trajectories.scene import Scenes

SIGMA = 0.25
H, T, DT = 8, 2, 0.1
CV = ConstantVelocity()
NOISE = PositionNoise(SIGMA)
CHUNK = 8192


def _scenes(B: int) -> Scenes:
    """B copies of the straight-line scene; future = the constant-velocity prediction + 0.3 m."""
    return straight_line_scenes(B, H=H, T=T, dt=DT, future="cv+0.3")


def _W() -> np.ndarray:
    W = np.zeros((T, H))
    for t in range(1, T + 1):
        W[t - 1, -1], W[t - 1, -2] = 1 + t, -t
    return W


def _worst_shift(denoiser, rho: float, noise=NOISE) -> np.ndarray:
    """[1, 1, T, 1]: the largest move of each coordinate's median / mean within radius rho."""
    WM = _W() @ denoiser.matrix(H, DT).numpy()
    if isinstance(noise, ControlNoise):  # z = W M (x + Phi diag(s) w), w standard normal
        phi, _ = noise.matrices(H, DT)
        s = noise.component_stds(H, DT)[:, 0].numpy()
        std = np.linalg.norm(WM @ phi.numpy() * s[None, :], axis=1)
    else:
        std = SIGMA * np.linalg.norm(WM, axis=1)
    return (rho * std)[None, None, :, None]


def _clean_output(scenes: Scenes, denoiser) -> np.ndarray:
    """[B, 1, T, 2]: the smoothed median / mean at the clean input, ``W M x`` (noise has mean 0)."""
    past = denoiser(scenes.target_past.double(), DT)
    return CV.sample(scenes.with_target_past(past), 1)[:, 0].double().numpy()[:, None]


def _fails(lower: np.ndarray, upper: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    bad = (lower > lo) | (upper < hi)
    return bad.reshape(bad.shape[0], -1).any(axis=1)


def _feed_clean_input(monkeypatch) -> None:
    """The mutation: a broken wrapper that gives the denoiser the clean past, not the noisy one."""
    monkeypatch.setattr(
        SmoothedPredictor,
        "denoise",
        lambda self, scenes, noisy_past: self.denoiser(scenes.target_past, scenes.dt),
    )


@pytest.fixture(scope="module")
def learned() -> LearnedDenoiser:
    """A learned denoiser trained briefly (reconstruction loss) on straight and curved pasts."""
    g = torch.Generator().manual_seed(0)
    B = 256
    t = torch.arange(H, dtype=torch.float32) * DT
    v = torch.rand(B, 1, 2, generator=g) * 6 - 3
    acc = torch.rand(B, 1, 2, generator=g) * 2 - 1
    path = torch.rand(B, 1, 2, generator=g) * 10 + v * t[None, :, None] + 0.5 * acc * t[None, :, None] ** 2
    train = Scenes(past=path[:, None], future=torch.zeros(B, 1, T, 2), dt=DT, target=0)
    d = train_denoiser(CV, train, NOISE, epochs=15, lr=3e-3, seed=0, hidden=32, batch_size=32)
    assert isinstance(d, LearnedDenoiser)
    return d


LINEAR = {"projection": Projection(1), "kalman": KalmanSmoother("cv", SIGMA, q=1.0)}


# ---------------------------------------------------------------------------- linear denoisers (exact truth)


def _linear_certificate(method: str, scenes: Scenes, denoiser, rho: float, seed: int, noise=NOISE):
    if method == "percentile":
        return percentile_certificate(
            CV,
            scenes,
            noise,
            [rho],
            n=200,
            alpha=0.2,
            summary="sample",
            seed=seed,
            chunk_size=CHUNK,
            denoiser=denoiser,
        )
    return bounded_mean_certificate(
        CV,
        scenes,
        noise,
        [rho],
        n=200,
        alpha=0.2,
        summary="sample",
        seed=seed,
        chunk_size=CHUNK,
        denoiser=denoiser,
    )


@pytest.mark.parametrize("method", ["percentile", "bounded-mean"])
@pytest.mark.parametrize("name", ["projection", "kalman"])
def test_coverage_with_a_linear_denoiser(method: str, name: str) -> None:
    reps, rho = 400, 0.75
    sc, den = _scenes(reps), LINEAR[name]
    cert = _linear_certificate(method, sc, den, rho, seed=11)
    assert cert.denoiser == describe_denoiser(den)
    m, shift = _clean_output(sc, den), _worst_shift(den, rho)
    fails = _fails(cert.lower, cert.upper, m - shift, m + shift)
    assert fails.mean() <= failure_limit(0.2, reps)
    if method == "percentile":  # the denoiser is what makes these boxes small: the plain ones are wider
        plain = _linear_certificate(method, sc, None, rho, seed=11)
        assert np.median(cert.upper - cert.lower) < 0.7 * np.median(plain.upper - plain.lower)


def test_coverage_with_a_denoiser_under_control_noise() -> None:
    reps, rho = 400, 0.5
    noise = ControlNoise(SIGMA, order=2)
    sc, den = _scenes(reps), Projection(1)
    cert = _linear_certificate("percentile", sc, den, rho, seed=8, noise=noise)
    m, shift = _clean_output(sc, den), _worst_shift(den, rho, noise)
    assert _fails(cert.lower, cert.upper, m - shift, m + shift).mean() <= failure_limit(0.2, reps)
    assert "P_row" not in cert.statement  # the projected norm is a position-noise statement


def test_mutation_denoiser_fed_the_clean_input_fails_the_coverage_check(monkeypatch) -> None:
    """(The bounded mean's Hoeffding boxes do not depend on the draws' spread, and are wide enough
    to contain the truth even for the mutant's constant draws: the percentile shows the mutation.)"""
    reps, rho, den = 200, 0.75, Projection(1)
    sc = _scenes(reps)
    _feed_clean_input(monkeypatch)
    cert = _linear_certificate("percentile", sc, den, rho, seed=11)
    m, shift = _clean_output(sc, den), _worst_shift(den, rho)
    assert _fails(cert.lower, cert.upper, m - shift, m + shift).mean() > 0.9  # far above alpha = 0.2


def _worst_direction(denoiser, rho: float, scenes: Scenes, t: int = T - 1, axis: int = 0) -> torch.Tensor:
    """delta [B, H, 2] of plain whitened norm rho along (W_t M)^T on ``axis``: moves output (t, axis) most."""
    row = (_W() @ denoiser.matrix(H, DT).numpy())[t]
    d = torch.zeros(scenes.B, H, 2, dtype=torch.float64)
    d[:, :, axis] = torch.as_tensor(rho * SIGMA * row / np.linalg.norm(row))
    return d


@pytest.mark.parametrize("name", ["projection", "kalman"])
def test_alpha_trimming_with_a_linear_denoiser_inside_rate(name: str) -> None:
    reps, den = 300, LINEAR[name]
    sc = _scenes(reps)
    cert = alpha_trimming_certificate(
        CV,
        sc,
        NOISE,
        n0=100,
        n_tr=400,
        beta=0.1,
        eps_y=0.8,
        trim=0.1,
        n_deploy=100,
        P=0.9,
        seed=3,
        chunk_size=CHUNK,
        denoiser=den,
    )
    radius = cert.per_scene["radius"]
    assert np.median(radius) > 0.3 and cert.denoiser == describe_denoiser(den)
    unit = _worst_direction(den, 1.0, sc) / SIGMA  # whitened norm 1
    attacked = (
        sc.target_past.double()
        + unit * SIGMA * torch.as_tensor(np.maximum(radius, 0) * (1 - 1e-4))[:, None, None]
    )
    z = sample_summaries(
        CV,
        sc.with_target_past(attacked.float()),
        NOISE,
        100,
        k=1,
        summary="sample",
        generator=torch.Generator().manual_seed(reestimate_seed(cert)),
        chunk_size=CHUNK,
        denoiser=den,
    )
    check = compare_attack(cert, CV, NOISE, sc, attacked.float(), summaries=z)
    rate, _, _, n_cov = check.inside_rate()
    assert n_cov >= 0.9 * reps
    expected = check.expected_inside_rate
    assert rate >= expected - 3 * math.sqrt(expected * (1 - expected) / n_cov), check.summary()


# ---------------------------------------------------------------------------- the learned denoiser


def _eot_direction(denoiser, scenes: Scenes, draws: int = 2000) -> torch.Tensor:
    """Unit-whitened-norm direction [H, 2] of the gradient of the smoothed mean of the last step's x."""
    one = scenes[:1]
    past = one.target_past.double().clone().requires_grad_(True)
    sm = SmoothedPredictor(CV, NOISE, n=draws, denoiser=denoiser)
    out = sm.draws(one.with_target_past(past), k=1, generator=torch.Generator().manual_seed(0))
    out[..., -1, 0].mean().backward()
    g = past.grad[0]
    return g / (g.norm() / SIGMA) / SIGMA  # ||direction * SIGMA||_2 / SIGMA = 1


def _learned_certificate(method: str, denoiser, scenes: Scenes, rho: float):
    if method == "percentile":
        cert = percentile_certificate(
            CV,
            scenes,
            NOISE,
            [rho],
            n=200,
            alpha=0.2,
            summary="sample",
            seed=5,
            chunk_size=CHUNK,
            denoiser=denoiser,
        )
    else:
        cert = bounded_mean_certificate(
            CV,
            scenes,
            NOISE,
            [rho],
            n=200,
            alpha=0.2,
            summary="sample",
            seed=5,
            chunk_size=CHUNK,
            denoiser=denoiser,
        )
    return cert


def _leaves(cert, denoiser, scenes: Scenes, rho: float, n_re: int = 4000) -> np.ndarray:
    """[B] bool: the certified statistic, re-estimated with n_re draws at the two attacked inputs
    (+- the EOT gradient direction at whitened radius just below rho), leaves the box."""
    direction = _eot_direction(denoiser, scenes)
    outside = np.zeros(scenes.B, dtype=bool)
    for sign in (1.0, -1.0):
        attacked = (scenes.target_past.double() + sign * rho * (1 - 1e-4) * SIGMA * direction).float()
        z = sample_summaries(
            CV,
            scenes.with_target_past(attacked),
            NOISE,
            n_re,
            k=1,
            summary="sample",
            generator=torch.Generator().manual_seed(100 + int(sign)),
            chunk_size=CHUNK,
            denoiser=denoiser,
        )
        check = compare_attack(cert, CV, NOISE, scenes, attacked, summaries=z)
        assert check.covered.all()
        outside |= ~check.inside
    return outside


@pytest.mark.parametrize("method", ["percentile", "bounded-mean"])
def test_coverage_with_the_learned_denoiser(method: str, learned: LearnedDenoiser) -> None:
    reps, rho = 300, 0.75
    sc = _scenes(reps)
    cert = _learned_certificate(method, learned, sc, rho)
    assert cert.denoiser["name"] == "learned" and cert.denoiser["weights_sha256"] == learned.weights_sha256()
    assert _leaves(cert, learned, sc, rho).mean() <= failure_limit(0.2, reps)


def test_mutation_learned_denoiser_fed_the_clean_input_fails(learned: LearnedDenoiser, monkeypatch) -> None:
    reps, rho = 150, 0.75
    sc = _scenes(reps)
    with monkeypatch.context() as mp:
        _feed_clean_input(mp)
        cert = _learned_certificate("percentile", learned, sc, rho)
    assert _leaves(cert, learned, sc, rho).mean() > 0.9


def test_alpha_trimming_with_the_learned_denoiser_inside_rate(learned: LearnedDenoiser) -> None:
    reps = 300
    sc = _scenes(reps)
    cert = alpha_trimming_certificate(
        CV,
        sc,
        NOISE,
        n0=100,
        n_tr=400,
        beta=0.1,
        eps_y=1.0,
        trim=0.1,
        n_deploy=100,
        P=0.9,
        seed=4,
        chunk_size=CHUNK,
        denoiser=learned,
    )
    radius = cert.per_scene["radius"]
    assert np.median(radius) > 0.2
    direction = _eot_direction(learned, sc)
    attacked = (
        sc.target_past.double()
        + direction * SIGMA * torch.as_tensor(np.maximum(radius, 0) * (1 - 1e-4))[:, None, None]
    )
    z = sample_summaries(
        CV,
        sc.with_target_past(attacked.float()),
        NOISE,
        100,
        k=1,
        summary="sample",
        generator=torch.Generator().manual_seed(reestimate_seed(cert)),
        chunk_size=CHUNK,
        denoiser=learned,
    )
    check = compare_attack(cert, CV, NOISE, sc, attacked.float(), summaries=z)
    rate, _, _, n_cov = check.inside_rate()
    expected = check.expected_inside_rate
    assert n_cov >= 0.8 * reps
    assert rate >= expected - 3 * math.sqrt(expected * (1 - expected) / n_cov), check.summary()


# ---------------------------------------------------------------------------- the shared draw specification


def test_the_three_methods_draw_through_one_spec_with_the_denoiser() -> None:
    sc = _scenes(4)
    den = Projection(1)
    spec = DrawSpec(NOISE, 300, 1, "sample", CHUNK, den)
    z = spec.draw(CV, sc, torch.Generator().manual_seed(9)).double()
    pc = percentile_certificate(
        CV, sc, NOISE, [0.0], n=300, alpha=0.1, summary="sample", seed=9, chunk_size=CHUNK, denoiser=den
    )
    np.testing.assert_allclose(pc.center, torch.kthvalue(z, 150, dim=1).values.numpy())
    bm = bounded_mean_certificate(
        CV, sc, NOISE, [0.0], n=300, alpha=0.1, summary="sample", seed=9, chunk_size=CHUNK, denoiser=den
    )
    np.testing.assert_allclose(bm.center, z.mean(dim=1).numpy(), rtol=1e-6)
    at = alpha_trimming_certificate(
        CV,
        sc,
        NOISE,
        n0=300,
        n_tr=50,
        beta=0.1,
        eps_y=1.0,
        trim=0.1,
        n_deploy=50,
        P=0.9,
        seed=9,
        chunk_size=CHUNK,
        denoiser=den,
    )
    np.testing.assert_allclose(at.center, median(z, dim=1).numpy())  # the selection draws come first
    for cert in (pc, bm, at):
        assert cert.denoiser == {"name": "projection", "degree": 1}
        assert "D(x + delta + eps)" in cert.statement and "P_row(D)" in cert.statement
        assert cert.params["summary"] == "sample" and cert.params["k"] == 1
    # a spec string and a Kalman smoother bound to the noise
    ks = percentile_certificate(CV, sc, NOISE, [0.0], n=50, alpha=0.1, k=1, denoiser="kalman:cv")
    assert ks.denoiser == {"name": "kalman", "model": "cv", "sigma": SIGMA, "q": 1.0}
    plain = percentile_certificate(CV, sc, NOISE, [0.0], n=50, alpha=0.1, k=1)
    assert plain.denoiser is None and "D(x" not in plain.statement
    with pytest.raises(ValueError, match="denoiser"):
        percentile_certificate(CV, sc, NOISE, [0.0], n=50, alpha=0.1, k=1, denoiser="projection:7")


class _ModeSpy(torch.nn.Module):
    """Identity denoiser that records the training flag it is called in."""

    def __init__(self) -> None:
        super().__init__()
        self.modes: list[bool] = []

    def forward(self, past: torch.Tensor, dt: float) -> torch.Tensor:
        self.modes.append(self.training)
        return past


def test_the_denoiser_is_certified_in_evaluation_mode_and_its_mode_restored() -> None:
    spy = _ModeSpy().train()
    cert = percentile_certificate(CV, _scenes(2), NOISE, [0.0], n=20, alpha=0.2, k=1, denoiser=spy)
    assert spy.modes and not any(spy.modes) and spy.training
    assert cert.denoiser == {"name": "_ModeSpy", "repr": "_ModeSpy()"}


def test_certificate_json_records_the_denoiser_and_reads_old_lines(tmp_path) -> None:
    sc = _scenes(3)
    cert = percentile_certificate(CV, sc, NOISE, [0.0, 0.5], n=100, alpha=0.1, k=1, denoiser=Projection(2))
    path = tmp_path / "c.jsonl"
    cert.to_jsonl(path)
    back = read_jsonl(path)
    assert back.denoiser == {"name": "projection", "degree": 2}
    np.testing.assert_array_equal(back.upper, cert.upper)
    # a line written before the field existed
    old = [json.loads(line) for line in path.read_text().splitlines()]
    for rec in old:
        del rec["denoiser"]
    (tmp_path / "old.jsonl").write_text("".join(json.dumps(r) + "\n" for r in old))
    legacy = read_jsonl(tmp_path / "old.jsonl")
    assert legacy.denoiser is None and legacy.B == 3


# ---------------------------------------------------------------------------- probes (issue 10 item 3)


def test_bounded_mean_warns_and_reports_when_many_draws_are_clipped() -> None:
    sc = _scenes(3)
    m = CV.sample(sc, 1)[:, 0].double().numpy()
    narrow = (m - 0.05, m + 0.05)  # the noisy predictions often leave a 5 cm box
    with pytest.warns(CertificateWarning, match="clipped"):
        cert = bounded_mean_certificate(CV, sc, NOISE, [0.5], n=200, alpha=0.1, box=narrow, summary="sample")
    assert cert.per_scene["clipped"].all() and (cert.per_scene["clip_fraction_max"] > 0.05).all()
    with warnings.catch_warnings():
        warnings.simplefilter("error", CertificateWarning)
        wide = bounded_mean_certificate(CV, sc, NOISE, [0.5], n=200, alpha=0.1, summary="sample")
    assert not wide.per_scene["clipped"].any() and (wide.per_scene["clip_fraction_max"] <= 0.05).all()


class _Exploding(Predictor):
    """Fails the test if the certificate calls it: the memory check must come first."""

    name = "test_exploding"

    def sample(self, scenes: Scenes, k: int, generator: torch.Generator | None = None) -> torch.Tensor:
        raise AssertionError("the predictor was called before the memory check")


def test_memory_estimate_refuses_an_n_that_cannot_fit_before_drawing(monkeypatch) -> None:
    sc = _scenes(4)
    n = 10**10  # 4 * 10^10 draws * T * 2 values: terabytes
    calls = [
        lambda: percentile_certificate(_Exploding(), sc, NOISE, [0.5], n=n, alpha=0.1, k=1),
        lambda: bounded_mean_certificate(_Exploding(), sc, NOISE, [0.5], n=n, alpha=0.1, k=1),
        lambda: alpha_trimming_certificate(
            _Exploding(), sc, NOISE, n0=100, n_tr=n, beta=0.1, eps_y=1.0, trim=0.1, n_deploy=100, P=0.9
        ),
        lambda: sample_summaries(_Exploding(), sc, NOISE, n),
    ]
    limit_gib = f"{memory_limit() / 2**30:.3g} GiB"
    for call in calls:
        with pytest.raises(ValueError, match=r"n=10000\d* draws of B=4 .* GiB .*limit of " + limit_gib):
            call()
    # the limit is a fraction of the physical memory; a smaller one refuses a moderate n
    import certify.certificate as cc

    monkeypatch.setattr(cc, "memory_limit", lambda: 1_000_000)
    with pytest.raises(ValueError, match="n=20000 draws"):
        percentile_certificate(_Exploding(), sc, NOISE, [0.5], n=20_000, alpha=0.1, k=1)
    est = DrawSpec(NOISE, 1000, 1, "sample").check_memory(4, T, "percentile")
    assert est == 4 * 1000 * T * 2 * cc.BYTES_PER_DRAW_VALUE["percentile"] + 4 * 1000 * T * 2 * 4


def test_non_integer_counts_are_refused_not_truncated() -> None:
    sc = _scenes(2)
    at = {"n0": 50, "n_tr": 50, "beta": 0.1, "eps_y": 1.0, "trim": 0.1, "n_deploy": 50, "P": 0.9}
    cases = [
        ("n", lambda: percentile_certificate(CV, sc, NOISE, [0.5], n=10.5, alpha=0.1, k=1)),
        ("k", lambda: percentile_certificate(CV, sc, NOISE, [0.5], n=10, alpha=0.1, k=2.7)),
        (
            "chunk_size",
            lambda: percentile_certificate(CV, sc, NOISE, [0.5], n=50, alpha=0.1, k=1, chunk_size=2.7),
        ),
        ("n", lambda: bounded_mean_certificate(CV, sc, NOISE, [0.5], n=10.5, alpha=0.1, k=1)),
        (
            "chunk_size",
            lambda: bounded_mean_certificate(CV, sc, NOISE, [0.5], n=50, alpha=0.1, chunk_size=7.5),
        ),
        ("n0", lambda: alpha_trimming_certificate(CV, sc, NOISE, **{**at, "n0": 10.5})),
        ("n_tr", lambda: alpha_trimming_certificate(CV, sc, NOISE, **{**at, "n_tr": 2.7})),
        ("n_deploy", lambda: alpha_trimming_certificate(CV, sc, NOISE, **{**at, "n_deploy": 50.5})),
        ("chunk_size", lambda: alpha_trimming_certificate(CV, sc, NOISE, **at, chunk_size=3.3)),
        ("n", lambda: sample_summaries(CV, sc, NOISE, 10.5)),
        ("k", lambda: sample_summaries(CV, sc, NOISE, 10, k=2.7)),
    ]
    for name, call in cases:
        with pytest.raises(ValueError, match=rf"{name}.*integer"):
            call()
    # integral values of other types are fine and mean the same count
    a = percentile_certificate(CV, sc, NOISE, [0.5], n=np.int64(50), alpha=0.1, k=1.0, chunk_size=64.0)
    b = percentile_certificate(CV, sc, NOISE, [0.5], n=50, alpha=0.1, k=1, chunk_size=64)
    np.testing.assert_array_equal(a.upper, b.upper)


def test_a_noise_that_reads_its_scale_from_the_input_is_refused_by_every_certificate() -> None:
    """The unicycle noise with reference_speed='observed' takes its scale from the (attackable)
    observed speed: the noise at x + delta is not the noise at x, so no certificate may use it."""
    from certify.alpha_trimming import alpha_trimming_certificate
    from certify.bounded_mean import bounded_mean_certificate
    from certify.percentile import percentile_certificate
    from smoothing.noise import ControlNoise
    from trajectories.predictors import ConstantVelocity

    sc = _scenes(4)
    observed = ControlNoise(0.25, "unicycle")
    assert observed.input_dependent
    for fn in (percentile_certificate, bounded_mean_certificate):
        with pytest.raises(ValueError, match="reference_speed"):
            fn(ConstantVelocity(), sc, observed, [0.0], n=50, alpha=0.1)
    with pytest.raises(ValueError, match="reference_speed"):
        alpha_trimming_certificate(
            ConstantVelocity(),
            sc,
            observed,
            n0=20,
            n_tr=50,
            beta=0.1,
            eps_y=1.0,
            trim=0.1,
            n_deploy=20,
            P=0.9,
        )
    fixed = ControlNoise(0.25, "unicycle", reference_speed=2.0)
    assert not fixed.input_dependent
    cert = percentile_certificate(ConstantVelocity(), sc, fixed, [0.0], n=50, alpha=0.1)
    assert cert.B == 4
