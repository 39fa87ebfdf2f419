"""Denoisers (smoothing/denoisers.py, DESIGN 4.1): the linear matrices against their definitions and
against independent references (a sequential Kalman filter + RTS pass, scipy's savgol_filter), the
learned denoiser, specs and descriptions, the projected norm, and the smoothed predictor with a
denoiser in the loop."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
import torch
from scipy.signal import savgol_filter

from smoothing import (
    ControlNoise,
    DenoisedNoise,
    KalmanSmoother,
    LearnedDenoiser,
    PositionNoise,
    Projection,
    SavitzkyGolay,
    SmoothedPredictor,
    denoiser_from_config,
    denoiser_from_spec,
    describe_denoiser,
    load_denoiser,
    projected_whitened_norm,
    row_space_projector,
    train_denoiser,
)
from trajectories.predictors import ConstantVelocity, build
from trajectories.scene import Scenes

SIGMA = 0.25
DT = 0.1


def _scenes(B: int, H: int = 12, T: int = 3, seed: int = 0) -> Scenes:
    """B scenes of one target (agent 0) on curved paths with random speeds, plus a second agent."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(H + T, dtype=torch.float64) * DT
    v = torch.rand(B, 1, 2, generator=g, dtype=torch.float64) * 6 - 3
    acc = torch.rand(B, 1, 2, generator=g, dtype=torch.float64) * 2 - 1
    p0 = torch.rand(B, 1, 2, generator=g, dtype=torch.float64) * 20
    path = p0 + v * t[None, :, None] + 0.5 * acc * t[None, :, None] ** 2  # [B, H + T, 2]
    other = path + 5.0
    both = torch.stack([path, other], dim=1).float()  # [B, 2, H + T, 2]
    return Scenes(past=both[:, :, :H], future=both[:, :, H:], dt=DT, target=0, scene_id=torch.arange(B))


def _linear() -> list:
    return [
        Projection(1),
        Projection(2),
        Projection(3),
        KalmanSmoother("cv", SIGMA),
        KalmanSmoother("ca", SIGMA),
        SavitzkyGolay(7, 2),
        SavitzkyGolay(5, 1),
    ]


# ------------------------------------------------------------------ projection


@pytest.mark.parametrize("degree", [1, 2, 3])
def test_projection_reproduces_its_polynomials_is_idempotent_symmetric_of_rank_d_plus_1(degree: int) -> None:
    H = 12
    P = Projection(degree).matrix(H, DT)
    assert P.dtype == torch.float64 and P.shape == (H, H)
    t = torch.arange(H, dtype=torch.float64) * DT
    for d in range(degree + 1):
        poly = (3.0 - 2.0 * t) ** d
        torch.testing.assert_close(P @ poly, poly, atol=1e-10, rtol=0)
    higher = t ** (degree + 1)
    assert float((P @ higher - higher).abs().max()) > 1e-4  # not the identity
    torch.testing.assert_close(P @ P, P, atol=1e-12, rtol=0)
    torch.testing.assert_close(P, P.T, atol=1e-12, rtol=0)
    assert int(torch.linalg.matrix_rank(P)) == degree + 1
    # the definition V (V^T V)^-1 V^T on the raw times
    V = torch.stack([t**d for d in range(degree + 1)], dim=1)
    torch.testing.assert_close(P, V @ torch.linalg.solve(V.T @ V, V.T), atol=1e-8, rtol=0)


def test_projection_bad_input() -> None:
    for bad in (0, 4, 1.5, True, "1"):
        with pytest.raises(ValueError, match="degree 1, 2 or 3"):
            Projection(bad)
    with pytest.raises(ValueError, match="H >= 3"):
        Projection(2).matrix(2, DT)
    with pytest.raises(ValueError, match=r"\[N, H, 2\]"):
        Projection(1)(torch.zeros(4, 12), DT)
    with pytest.raises(ValueError, match="dt"):
        Projection(1).matrix(12, 0.0)


# ------------------------------------------------------------------ Kalman / RTS


def _reference_rts(
    y: np.ndarray, model: str, dt: float, sigma: float, q: float, p0: float = 1e8
) -> np.ndarray:
    """A straightforward sequential Kalman filter + Rauch-Tung-Striebel pass (near-diffuse prior)."""
    if model == "cv":
        F = np.array([[1, dt], [0, 1]], dtype=float)
        Q = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    else:
        F = np.array([[1, dt, dt * dt / 2], [0, 1, dt], [0, 0, 1]], dtype=float)
        Q = q * np.array(
            [
                [dt**5 / 20, dt**4 / 8, dt**3 / 6],
                [dt**4 / 8, dt**3 / 3, dt**2 / 2],
                [dt**3 / 6, dt**2 / 2, dt],
            ]
        )
    m, R = F.shape[0], sigma**2
    x, P = np.zeros(m), p0 * np.eye(m)
    xf, Pf, xp, Pp = [], [], [], []
    for t in range(len(y)):
        if t > 0:
            x, P = F @ x, F @ P @ F.T + Q
        xp.append(x)
        Pp.append(P)
        K = P[:, 0] / (P[0, 0] + R)
        x = x + K * (y[t] - x[0])
        P = P - np.outer(K, P[0, :])
        xf.append(x)
        Pf.append(P)
    xs = xf[-1]
    out = [xs[0]]
    for t in range(len(y) - 2, -1, -1):
        C = Pf[t] @ F.T @ np.linalg.inv(Pp[t + 1])
        xs = xf[t] + C @ (xs - xp[t + 1])
        out.append(xs[0])
    return np.array(out[::-1])


@pytest.mark.parametrize("model", ["cv", "ca"])
@pytest.mark.parametrize("q", [0.3, 1.0, 10.0])
def test_kalman_matrix_equals_a_sequential_kalman_rts_pass(model: str, q: float) -> None:
    H = 10
    M = KalmanSmoother(model, SIGMA, q=q).matrix(H, DT).numpy()
    ref = np.stack([_reference_rts(np.eye(H)[j], model, DT, SIGMA, q) for j in range(H)], axis=1)
    np.testing.assert_allclose(M, ref, atol=2e-6)
    y = np.random.default_rng(0).normal(size=H) * 3
    np.testing.assert_allclose(M @ y, _reference_rts(y, model, DT, SIGMA, q), atol=2e-5)
    eig = np.linalg.eigvalsh(M)
    assert np.allclose(M, M.T) and eig.min() > 0 and eig.max() <= 1 + 1e-9


def test_kalman_reproduces_its_model_and_tends_to_the_projection() -> None:
    H = 12
    t = np.arange(H) * DT
    line, parabola = 2 + 3 * t, 1 - t + 4 * t**2
    cv, ca = (
        KalmanSmoother("cv", SIGMA).matrix(H, DT).numpy(),
        KalmanSmoother("ca", SIGMA).matrix(H, DT).numpy(),
    )
    np.testing.assert_allclose(cv @ line, line, atol=1e-9)
    np.testing.assert_allclose(ca @ parabola, parabola, atol=1e-9)
    assert np.abs(cv @ parabola - parabola).max() > 1e-3
    for model, degree in (("cv", 1), ("ca", 2)):
        tiny = KalmanSmoother(model, SIGMA, q=1e-7).matrix(H, DT)
        torch.testing.assert_close(tiny, Projection(degree).matrix(H, DT), atol=1e-5, rtol=0)
    # larger measurement noise smooths more (the matrix moves away from the identity)
    wide = KalmanSmoother("cv", 1.0).matrix(H, DT).numpy()
    assert np.linalg.norm(wide - np.eye(H)) > np.linalg.norm(cv - np.eye(H))


def test_kalman_sigma_comes_from_the_noise() -> None:
    with pytest.raises(ValueError, match="sigma is not set"):
        KalmanSmoother("cv")(torch.zeros(2, 12, 2), DT)
    sm = SmoothedPredictor(ConstantVelocity(), PositionNoise(0.4), n=4, denoiser=KalmanSmoother("cv", q=2.0))
    assert sm.denoiser.sigma == 0.4 and sm.denoiser.q == 2.0
    assert sm.config()["denoiser"] == {"name": "kalman", "model": "cv", "sigma": 0.4, "q": 2.0}
    own = KalmanSmoother("ca", sigma=0.1)
    assert SmoothedPredictor(ConstantVelocity(), PositionNoise(0.4), n=4, denoiser=own).denoiser is own
    assert denoiser_from_spec("kalman:ca", ControlNoise(0.3, order=2)).sigma == 0.3
    for bad in ({"model": "xx"}, {"sigma": -1.0}, {"q": 0.0}, {"q": math.nan}):
        with pytest.raises(ValueError, match="KalmanSmoother"):
            KalmanSmoother(**bad)


# ------------------------------------------------------------------ Savitzky-Golay


@pytest.mark.parametrize(
    ("window", "order", "H"), [(7, 2, 12), (5, 1, 8), (5, 3, 12), (11, 2, 11), (3, 0, 6)]
)
def test_savgol_matches_scipy_interp_mode(window: int, order: int, H: int) -> None:
    x = torch.randn(6, H, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(window + H))
    out = SavitzkyGolay(window, order)(x, DT).numpy()
    np.testing.assert_allclose(
        out, savgol_filter(x.numpy(), window, order, axis=1, mode="interp"), atol=1e-12
    )


def test_savgol_bad_input() -> None:
    with pytest.raises(ValueError, match="odd window"):
        SavitzkyGolay(6, 2)
    with pytest.raises(ValueError, match="odd window"):
        SavitzkyGolay(5, 5)
    with pytest.raises(ValueError, match="H >= 7"):
        SavitzkyGolay(7, 2).matrix(6, DT)


# ------------------------------------------------------------------ all denoisers: shapes, dtype, batching, gradients


def _learned(H: int = 12) -> LearnedDenoiser:
    torch.manual_seed(0)
    d = LearnedDenoiser(H, DT, hidden=16, layers=2, scale=1.0)
    with torch.no_grad():  # non-zero output weights, so that it is not the identity
        d.net[-1].weight.normal_(0.0, 0.1)
    return d


@pytest.mark.parametrize("index", range(8))
def test_every_denoiser_is_batched_keeps_dtype_and_device_and_is_differentiable(index: int) -> None:
    den = (_linear() + [_learned()])[index]
    x = _scenes(5).target_past.double()
    for dtype in (torch.float32, torch.float64):
        out = den(x.to(dtype), DT)
        assert out.shape == x.shape and out.dtype == dtype and out.device == x.device
    full = den(x, DT)
    for i in range(x.shape[0]):  # batching: each row only depends on its own past
        torch.testing.assert_close(den(x[i : i + 1], DT), full[i : i + 1], atol=1e-6, rtol=0)
    xg = x[:2].clone().requires_grad_(True)
    exact = den if den.is_linear else copy.deepcopy(den).double()  # the learned one in float64 for gradcheck
    assert torch.autograd.gradcheck(lambda p: exact(p, DT), (xg,), eps=1e-6, atol=1e-4)
    if den.is_linear:  # translation equivariance: constants are reproduced
        torch.testing.assert_close(den(x + 7.0, DT), full + 7.0, atol=1e-9, rtol=0)
        assert describe_denoiser(den)["name"] in ("projection", "kalman", "savgol")
    if torch.cuda.is_available():
        out = den.to("cuda")(x.cuda(), DT)
        assert out.device.type == "cuda"
        torch.testing.assert_close(out.cpu(), full, atol=1e-5, rtol=0)


# ------------------------------------------------------------------ learned denoiser


def test_learned_denoiser_starts_as_identity_commutes_with_translation_and_checks_dt() -> None:
    x = _scenes(4).target_past
    fresh = LearnedDenoiser(12, DT)
    torch.testing.assert_close(fresh(x, DT), x)
    d = _learned()
    torch.testing.assert_close(d(x + 3.0, DT), d(x, DT) + 3.0, atol=1e-5, rtol=0)
    assert (d(x, DT) - x).abs().max() > 1e-3
    with pytest.raises(ValueError, match="dt=0.1"):
        d(x, 0.2)
    with pytest.raises(ValueError, match=r"H=12"):
        d(x[:, :8], DT)


def test_learned_denoiser_save_and_load_round_trip(tmp_path) -> None:
    d = _learned()
    weights = d.save(tmp_path / "den")
    assert weights.name == "denoiser.pt" and (tmp_path / "den" / "denoiser.json").is_file()
    cfg = json.loads((tmp_path / "den" / "denoiser.json").read_text())
    assert cfg["config"]["hidden"] == 16 and cfg["weights_sha256"] == d.weights_sha256()
    for path in (tmp_path / "den", weights, str(weights)):
        back = load_denoiser(path)
        x = _scenes(3).target_past
        torch.testing.assert_close(back(x, DT), d(x, DT))
        assert describe_denoiser(back)["path"] == str(tmp_path / "den")
    spec = denoiser_from_spec(str(tmp_path / "den"))
    assert isinstance(spec, LearnedDenoiser) and spec.weights_sha256() == d.weights_sha256()
    # a tampered config (hash) is refused, as is a directory without the files
    cfg["weights_sha256"] = "0" * 64
    (tmp_path / "den" / "denoiser.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="hash"):
        load_denoiser(tmp_path / "den")
    with pytest.raises(ValueError, match="denoiser.pt"):
        load_denoiser(tmp_path)


def test_train_denoiser_reconstruction_reduces_the_error() -> None:
    train, test = _scenes(256, seed=1), _scenes(128, seed=2)
    noise = PositionNoise(SIGMA)
    kw = {"loss": "reconstruction", "epochs": 30, "lr": 3e-3, "seed": 0, "hidden": 32, "batch_size": 32}
    d = train_denoiser(ConstantVelocity(), train, noise, **kw)
    again = train_denoiser(ConstantVelocity(), train, noise, **kw)
    assert d.weights_sha256() == again.weights_sha256()  # seeded
    assert not d.training
    noisy = noise(test, torch.Generator().manual_seed(5)).target_past
    clean = test.target_past
    before = ((noisy - clean) ** 2).sum((1, 2)).mean()
    with torch.no_grad():
        after = ((d(noisy, DT) - clean) ** 2).sum((1, 2)).mean()
    assert after < 0.5 * before  # a 24-dim noise, smooth paths: most of it is removed


def test_train_denoiser_stability_loss_goes_through_the_frozen_base() -> None:
    train = _scenes(128, seed=3)
    base = build("cvae", horizon=3, hidden=16, neighbour_hidden=8, latents=2, latent_dim=4)
    before = {k: v.clone() for k, v in base.state_dict().items()}
    base.train()
    noise = PositionNoise(SIGMA)
    logs: list[dict] = []
    d = train_denoiser(
        base, train, noise, loss="stability", epochs=3, lr=1e-3, seed=0, hidden=16, log=logs.append
    )
    assert [r["epoch"] for r in logs] == [0, 1, 2] and all(r["objective"] == "stability" for r in logs)
    assert all(torch.equal(before[k], v) for k, v in base.state_dict().items())  # the base is untouched
    assert base.training and all(p.requires_grad for p in base.parameters())  # flags restored
    assert d.weights_sha256() != LearnedDenoiser(12, DT, hidden=16, scale=d.scale).weights_sha256()
    with pytest.raises(ValueError, match="loss"):
        train_denoiser(base, train, noise, loss="l1")


# ------------------------------------------------------------------ specs and descriptions


def test_specs_and_descriptions() -> None:
    noise = PositionNoise(SIGMA)
    assert denoiser_from_spec("none") is None and denoiser_from_spec(None) is None
    p = denoiser_from_spec("projection:2")
    assert isinstance(p, Projection) and p.degree == 2
    k = denoiser_from_spec("kalman:cv", noise)
    assert isinstance(k, KalmanSmoother) and (k.model, k.sigma, k.q) == ("cv", SIGMA, 1.0)
    assert denoiser_from_spec("kalman:ca:0.5", noise).q == 0.5
    s = denoiser_from_spec("savgol:7:2")
    assert isinstance(s, SavitzkyGolay) and (s.window, s.order) == (7, 2)
    for bad in (
        "",
        "projection",
        "projection:4",
        "projection:x",
        "kalman",
        "kalman:xx",
        "kalman:cv:q",
        "savgol:7",
        "savgol:6:2",
        "wiener:3",
        "/no/such/checkpoint",
        "none:1",
    ):
        with pytest.raises(ValueError, match="denoiser|Projection|SavitzkyGolay"):
            denoiser_from_spec(bad, noise)
    for den in [None, *_linear(), _learned()]:
        desc = describe_denoiser(den)
        assert json.loads(json.dumps(desc)) == desc
        back = denoiser_from_config(desc, noise)
        assert describe_denoiser(back) == desc or isinstance(den, LearnedDenoiser)
    assert (
        describe_denoiser(_learned())["weights_sha256"]
        != describe_denoiser(LearnedDenoiser(12, DT, 16))["weights_sha256"]
    )


# ------------------------------------------------------------------ projected norm


def test_projected_norm_against_the_plain_norm_and_the_rank() -> None:
    sc = _scenes(6).detach()
    sc = Scenes(past=sc.past.double(), future=sc.future.double(), dt=DT, target=0)
    noise = PositionNoise(SIGMA)
    g = torch.Generator().manual_seed(0)
    delta = torch.randn(6, 12, 2, generator=g, dtype=torch.float64) * 0.1
    plain = noise.whitened_norm(sc, sc.target_past + delta)
    for degree in (1, 2, 3):
        P = Projection(degree).matrix(12, DT)
        assert np.trace(row_space_projector(P)) == pytest.approx(degree + 1)
        proj = projected_whitened_norm(noise, sc, sc.target_past + delta, Projection(degree))
        torch.testing.assert_close(proj, torch.linalg.vector_norm((P @ delta).flatten(1), dim=1) / SIGMA)
        assert bool((proj < plain).all())
        inside = P @ delta  # in the row space: the norms agree
        torch.testing.assert_close(
            projected_whitened_norm(noise, sc, sc.target_past + inside, Projection(degree)),
            noise.whitened_norm(sc, sc.target_past + inside),
        )
        orth = delta - inside  # orthogonal to it: the projected norm is 0
        assert (
            float(projected_whitened_norm(noise, sc, sc.target_past + orth, Projection(degree)).max()) < 1e-12
        )
    for full in (KalmanSmoother("cv", SIGMA), KalmanSmoother("ca", SIGMA)):  # full rank
        assert np.trace(row_space_projector(full.matrix(12, DT))) == pytest.approx(12)
        torch.testing.assert_close(projected_whitened_norm(noise, sc, sc.target_past + delta, full), plain)
    sg = SavitzkyGolay(7, 2)  # each end's rows evaluate one window's fit (rank 3): rank 10 of 12
    assert np.trace(row_space_projector(sg.matrix(12, DT))) == pytest.approx(10)
    assert bool((projected_whitened_norm(noise, sc, sc.target_past + delta, sg) < plain).all())
    for nan in (
        projected_whitened_norm(noise, sc, sc.target_past + delta, None),
        projected_whitened_norm(noise, sc, sc.target_past + delta, _learned()),
        projected_whitened_norm(ControlNoise(SIGMA, order=2), sc, sc.target_past + delta, Projection(1)),
    ):
        assert nan.shape == (6,) and bool(torch.isnan(nan).all())


def test_the_draws_ignore_a_perturbation_outside_the_row_space() -> None:
    """The reason the projected norm is valid: f(D(x + delta + eps)) = f(D(x + P delta + eps))."""
    from certify.certificate import sample_summaries

    sc = _scenes(4)
    P = Projection(1).matrix(12, DT, dtype=torch.float32)
    delta = torch.randn(4, 12, 2, generator=torch.Generator().manual_seed(1)) * 2.0
    kw = {"k": 1, "summary": "sample", "denoiser": Projection(1)}
    far = sample_summaries(
        ConstantVelocity(),
        sc.with_target_past(sc.target_past + delta),
        PositionNoise(SIGMA),
        50,
        generator=torch.Generator().manual_seed(3),
        **kw,
    )
    near = sample_summaries(
        ConstantVelocity(),
        sc.with_target_past(sc.target_past + P @ delta),
        PositionNoise(SIGMA),
        50,
        generator=torch.Generator().manual_seed(3),
        **kw,
    )
    torch.testing.assert_close(far, near, atol=1e-4, rtol=0)


# ------------------------------------------------------------------ in the smoothed predictor and in training


def test_smoothed_predictor_applies_the_denoiser_to_the_noisy_past() -> None:
    sc = _scenes(3)
    cv = ConstantVelocity()
    zero = PositionNoise(0.0, allow_zero=True)
    for den in [*_linear(), _learned()]:
        sm = SmoothedPredictor(cv, zero, n=1, denoiser=den)
        expected = cv.sample(sc.with_target_past(den(sc.target_past, DT)), 1)
        torch.testing.assert_close(sm.sample(sc, 1), expected)
    sm = SmoothedPredictor(cv, PositionNoise(SIGMA), n=200, denoiser="projection:1")
    y = sm.draws(sc, generator=torch.Generator().manual_seed(0), k=1)[:, :, 0]  # [B, n, T, 2]
    plain = SmoothedPredictor(cv, PositionNoise(SIGMA), n=200).draws(
        sc, generator=torch.Generator().manual_seed(0), k=1
    )[:, :, 0]
    assert float(y.std(dim=1).mean()) < 0.5 * float(plain.std(dim=1).mean())  # the denoiser removes noise
    # gradients flow through the denoiser to the past (adaptive attacks)
    past = sc.past.clone().requires_grad_(True)
    out = sm.sample(Scenes(past=past, future=sc.future, dt=DT, target=0), 1, torch.Generator().manual_seed(0))
    out.sum().backward()
    assert past.grad is not None and bool(past.grad[:, 0].abs().sum() > 0)
    # the config records the denoiser and rebuilds it
    cfg = sm.config()
    assert cfg["denoiser"] == {"name": "projection", "degree": 1}
    assert "denoiser" not in SmoothedPredictor(cv, PositionNoise(SIGMA), n=2).config()
    again = build("smoothed", **cfg)
    assert isinstance(again.denoiser, Projection) and again.denoiser.degree == 1
    learned = SmoothedPredictor(cv, PositionNoise(SIGMA), n=2, denoiser=_learned())
    assert any(k.startswith("denoiser.") for k in learned.state_dict())


def test_denoised_noise_for_noisy_training() -> None:
    from trajectories.training import train

    sc = _scenes(32)
    dn = DenoisedNoise(PositionNoise(SIGMA), Projection(1))
    out = dn(sc, torch.Generator().manual_seed(0))
    P = Projection(1).matrix(12, DT, dtype=torch.float32)
    torch.testing.assert_close(P @ out.target_past, out.target_past, atol=1e-4, rtol=0)  # a denoised past
    assert float((out.target_past - sc.target_past).abs().max()) > 1e-3  # and a noisy one
    torch.testing.assert_close(out.past[:, 1], sc.past[:, 1])  # other agents untouched
    assert dn.config() == {
        "kind": "position",
        "sigma": SIGMA,
        "denoiser": {"name": "projection", "degree": 1},
    }
    learned = _learned()
    dl = DenoisedNoise(PositionNoise(SIGMA), learned)
    assert not dl(sc, torch.Generator().manual_seed(0)).past.requires_grad  # no gradient into the denoiser
    seen: list[torch.Tensor] = []

    def spy(scenes, generator):
        batch = dn(scenes, generator)
        seen.append(batch.target_past)
        return batch

    model = build("cvae", horizon=3, hidden=16, neighbour_hidden=8, latents=2, latent_dim=4)
    train(model, sc, epochs=1, batch_size=16, noise=spy, seed=0)
    assert len(seen) == 2 and all(torch.allclose(P @ s, s, atol=1e-4) for s in seen)
