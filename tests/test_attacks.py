"""Tests of the attacks (issue 4): control-action attack, whitened-L2 PGD, EOT, results."""

from __future__ import annotations

import json
import math

import pytest
import torch

from attacks import (
    AdeToTruth,
    ControlActionAttack,
    OutputCoordinate,
    WhitenedL2PGD,
    a_max_from_data,
    expected_loss,
    polyline_distance,
    project_l2_ball,
    random_in_ball,
)
from smoothing import ControlNoise, PositionNoise, SmoothedPredictor
from trajectories.dynamics import Unicycle
from trajectories.metrics import ade
from trajectories.predictors import ConstantVelocity
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

H, T, DT = 12, 12, 0.1


def make_scenes(
    B: int = 60,
    seed: int = 0,
    standing: float = 0.3,
    missing: bool = True,
    dtype: torch.dtype = torch.float32,
) -> Scenes:
    """Target 0 drives curved paths (a fraction stands and jitters); agent 1 is a straight driver."""
    g = torch.Generator().manual_seed(seed)
    L = H + T
    speed = 3.0 + 7.0 * torch.rand(B, 1, generator=g, dtype=torch.float64)
    accel = 2.0 * (torch.rand(B, 1, generator=g, dtype=torch.float64) - 0.5)
    curv = 0.1 * (torch.rand(B, 1, generator=g, dtype=torch.float64) - 0.5)
    t = torch.arange(L, dtype=torch.float64) * DT
    v = (speed + accel * t).clamp(min=0.0)
    heading0 = torch.rand(B, 1, generator=g, dtype=torch.float64) * 2 * math.pi
    heading = heading0 + torch.cumsum(v * curv * DT, dim=1)
    step = torch.stack([torch.cos(heading), torch.sin(heading)], -1) * (v * DT)[..., None]
    start = 20 * torch.randn(B, 1, 2, generator=g, dtype=torch.float64)
    traj = start + torch.cumsum(step, dim=1)
    stand = torch.rand(B, generator=g) < standing
    jitter = start + 1e-3 * torch.randn(B, L, 2, generator=g, dtype=torch.float64)
    traj = torch.where(stand[:, None, None], jitter, traj)
    other = start + 5 + torch.stack([t * 8, 0 * t], -1).expand(B, -1, -1)
    seqs = torch.stack([traj, other], dim=1)  # [B, 2, L, 2]
    past, future = seqs[:, :, :H].clone(), seqs[:, :, H:].clone()
    if missing:  # a few futures end early (NaN padded), as in L-GAP
        n_obs = torch.randint(4, T + 1, (B,), generator=g)
        pad = torch.arange(T)[None] >= n_obs[:, None]
        future[:, 0][pad] = math.nan
    return Scenes(past=past.to(dtype), future=future.to(dtype), dt=DT, target=0, ego=1)


class LinearPredictor(Predictor):
    """A tiny differentiable predictor: a fixed random linear map of the past plus sample noise."""

    name = "test_linear"

    def __init__(self, spread: float = 0.3, seed: int = 0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.w = torch.nn.Parameter(0.1 * torch.randn(T, H, generator=g))
        self.spread = spread

    def sample(self, scenes: Scenes, k: int, generator: torch.Generator | None = None) -> torch.Tensor:
        p = scenes.target_past
        rel = p - p[:, -1:]
        mean = p[:, -1:] + torch.einsum("th,bhd->btd", self.w.to(p.dtype), rel) * 3.0
        noise = torch.randn((p.shape[0], k, T, 2), generator=generator, dtype=p.dtype)
        return mean[:, None] + self.spread * noise


class NaNPredictor(Predictor):
    """Wraps a predictor and returns NaN for the scenes whose target starts at one marked x_0."""

    name = "test_nan"

    def __init__(self, base: Predictor, bad_x0: torch.Tensor) -> None:
        super().__init__()
        self.base = base
        self.bad_x0 = bad_x0

    def sample(self, scenes: Scenes, k: int, generator: torch.Generator | None = None) -> torch.Tensor:
        out = self.base.sample(scenes, k, generator=generator)
        bad = torch.isin(scenes.target_past[:, 0, 0].detach(), self.bad_x0)
        return torch.where(bad[:, None, None, None], torch.full_like(out, math.nan), out)


def _sequence(scenes: Scenes) -> torch.Tensor:
    return torch.cat([scenes.target_past, scenes.target_future], dim=1).double()


# ---------------------------------------------------------------------- control-action attack
def test_zero_iterations_leave_scenes_unchanged() -> None:
    sc = make_scenes(40)
    cases = ({"iterations": 0}, {"iterations": 0, "perturb_future": True}, {"d_max": 0.0, "iterations": 5})
    for kwargs in cases:
        kw = {"d_max": 1.0, **kwargs}
        res = ControlActionAttack(ConstantVelocity(spread=0.3), **kw).run(sc)
        assert torch.equal(res.scenes.past, sc.past)
        same_future = torch.nan_to_num(res.scenes.future, nan=-1e9) == torch.nan_to_num(sc.future, nan=-1e9)
        assert bool(same_future.all())
        assert torch.equal(res.delta, torch.zeros_like(res.delta))
        assert res.feasibility.ok and res.feasibility.n_violations == 0
        assert torch.allclose(res.ade, res.clean_ade)


@pytest.mark.parametrize("region", ["polyline", "displacement"])
@pytest.mark.parametrize("perturb_future", [False, True])
def test_every_returned_perturbation_is_feasible(region: str, perturb_future: bool) -> None:
    """Aggressive settings on many scenes: 100 % satisfy d_max and the control limits."""
    sc = make_scenes(200, seed=1)
    d_max = 0.2
    atk = ControlActionAttack(
        LinearPredictor(),
        d_max,
        iterations=12,
        k=4,
        lr_a=4.0,
        lr_kappa=0.5,
        decay=1.0,
        delta_a_max=5.0,
        delta_kappa_max=0.2,
        region=region,
        perturb_future=perturb_future,
        a_max=3.0,
    )
    res = atk.run(sc)
    assert res.feasibility.ok and res.feasibility.n_final_violations == 0
    assert res.delta.abs().max() > 0.5 * d_max  # the attack did move (and pushed against the bound)
    pert_past = res.scenes.target_past.double()
    last = torch.linalg.vector_norm(pert_past[:, -1] - sc.target_past[:, -1].double(), dim=-1)
    assert bool((last <= d_max + 1e-6).all())
    points = pert_past
    if perturb_future:
        points = torch.cat([pert_past, res.scenes.target_future.double()], dim=1)
    if region == "displacement":
        disp = torch.linalg.vector_norm(points - _sequence(sc)[:, : points.shape[1]], dim=-1)
        disp = torch.nan_to_num(disp, nan=0.0)
        assert bool((disp <= d_max + 1e-6).all())
        assert bool((res.max_displacement <= d_max + 1e-6).all())
    else:
        dist = polyline_distance(torch.nan_to_num(points, nan=0.0), _sequence(sc))
        dist = torch.where(torch.isfinite(points).all(-1), dist, torch.zeros_like(dist))
        assert bool((dist <= d_max + 1e-6).all())
    # control limits: changes within the bounds, totals within [min(clean, -lim), max(clean, lim)]
    cd = res.control_delta
    assert bool((cd[..., 0].abs() <= 5.0 + 1e-9).all()) and bool((cd[..., 1].abs() <= 0.2 + 1e-9).all())
    seq = _sequence(sc) if perturb_future else sc.target_past.double()
    filled = torch.where(torch.isfinite(seq), seq, seq[:, H - 1 : H].expand_as(seq))
    if perturb_future:  # missing steps are forward-filled by the attack; reproduce that
        for t in range(H, seq.shape[1]):
            filled[:, t] = torch.where(torch.isfinite(seq[:, t]), seq[:, t], filled[:, t - 1])
    _, clean_ctrl = Unicycle().inverse(filled, DT)
    total = clean_ctrl + cd
    lim = torch.tensor([3.0, 0.2], dtype=torch.float64)
    assert bool((total <= torch.maximum(clean_ctrl, lim) + 1e-9).all())
    assert bool((total >= torch.minimum(clean_ctrl, -lim) - 1e-9).all())


def test_attack_increases_ade_and_history_is_recorded() -> None:
    sc = make_scenes(50, seed=2, standing=0.0)
    res = ControlActionAttack(ConstantVelocity(spread=0.2), 1.0, iterations=20, k=5).run(sc)
    assert res.loss_history.shape == (20, 50)
    assert res.ade.mean() > 1.3 * res.clean_ade.mean()
    # the loss (-ADE + barrier) decreases on average over the run
    assert res.loss_history[-1].mean() < res.loss_history[0].mean()
    d = res.to_dict()
    json.dumps(d)
    assert d["n_scenes"] == 50 and d["feasibility"]["n_final_violations"] == 0


def test_nonfinite_loss_retries_then_resets_only_that_scene() -> None:
    sc = make_scenes(12, seed=3, standing=0.0, missing=False)
    bad = torch.tensor([2, 7])
    base = ConstantVelocity()  # deterministic: the other scenes must come out exactly the same
    kw = {"iterations": 8, "k": 2, "max_retries": 3}
    ref = ControlActionAttack(base, 0.5, **kw).run(sc)
    res = ControlActionAttack(NaNPredictor(base, sc.target_past[bad, 0, 0]), 0.5, **kw).run(sc)
    others = torch.ones(12, dtype=torch.bool)
    others[bad] = False
    assert res.feasibility.reset_ids == bad.tolist()
    assert res.feasibility.retries[bad].tolist() == [4, 4]  # max_retries + 1 evaluations, then reset
    assert torch.equal(res.delta[bad], torch.zeros_like(res.delta[bad]))
    assert torch.equal(res.feasibility.retries[others], torch.zeros(10, dtype=torch.long))
    assert torch.equal(res.delta[others], ref.delta[others])
    assert ref.delta[others].abs().max() > 0.05


def test_nonfinite_loss_mid_run_goes_back_to_the_last_finite_iterate() -> None:
    """A predictor that turns NaN once a scene moved far: retries halve the steps, the result is finite."""

    class FarNaN(Predictor):
        name = "test_far_nan"

        def __init__(self, clean: torch.Tensor) -> None:
            super().__init__()
            self.clean = clean
            self.cv = ConstantVelocity()

        def sample(self, scenes, k, generator=None):
            out = self.cv.sample(scenes, k, generator)
            moved = (scenes.target_past - self.clean).norm(dim=-1).max(dim=-1).values > 0.1
            return torch.where(moved[:, None, None, None], torch.full_like(out, math.nan), out)

    sc = make_scenes(10, seed=4, standing=0.0, missing=False)
    res = ControlActionAttack(FarNaN(sc.target_past), 1.0, iterations=10, k=2, max_retries=20).run(sc)
    assert bool((res.feasibility.retries > 0).any())
    assert bool(torch.isfinite(res.ade).all())
    assert bool((res.max_displacement <= 0.1 + 1e-6).all())


def test_perturb_future_changes_the_future_consistently() -> None:
    sc = make_scenes(40, seed=5, standing=0.0)
    atk = ControlActionAttack(ConstantVelocity(spread=0.2), 0.5, iterations=15, k=4, perturb_future=True)
    res = atk.run(sc)
    fut, fut0 = res.scenes.target_future, sc.target_future
    assert torch.equal(torch.isfinite(fut), torch.isfinite(fut0))  # missing steps stay missing
    fd = torch.nan_to_num(res.future_delta, nan=0.0)
    assert fd.abs().max() > 0.05  # the future was perturbed
    # consistency: past and future form one unicycle trajectory whose controls changed within bounds,
    # including at the junction between the last observed and the first future step
    obs = sc.future_mask.all(dim=1)
    assert obs.sum() >= 3
    _, c0 = Unicycle().inverse(_sequence(sc)[obs], DT)
    _, c1 = Unicycle().inverse(_sequence(res.scenes)[obs], DT)
    da = (c1 - c0)[..., 0]
    assert bool((da.abs() <= 2.0 + 1e-3).all())
    assert float(da[:, H - 3 : H].abs().max()) > 1e-3  # the acceleration did change near the junction
    # ADE is scored against the perturbed future
    gen = torch.Generator().manual_seed(1)
    again = ade(ConstantVelocity(spread=0.2).sample(res.scenes, 4, generator=gen), fut)
    assert torch.allclose(again, res.ade)


def test_a_max_from_data_percentiles() -> None:
    """Targets with constant acceleration a_i: per-agent min = max = a_i; the limit is the larger
    of |5th percentile| and |95th percentile| of those."""
    B, L = 101, H + T
    acc = torch.linspace(-3.0, 1.0, B, dtype=torch.float64)
    t = torch.arange(L, dtype=torch.float64) * DT
    # discrete kinematics exactly as the unicycle: v_t = 10 + a (t - 1) dt, p_t = p_{t-1} + v_t dt
    v = 10.0 + acc[:, None] * (torch.arange(1, L, dtype=torch.float64)[None] - 1) * DT
    x = torch.cat([torch.zeros(B, 1, dtype=torch.float64), torch.cumsum(v * DT, dim=1)], dim=1)
    seq = torch.stack([x, torch.zeros_like(x)], dim=-1)
    sc = Scenes(past=seq[:, None, :H], future=seq[:, None, H:], dt=DT, target=0)
    expected = max(abs(float(torch.quantile(acc, 0.05))), abs(float(torch.quantile(acc, 0.95))))
    assert a_max_from_data(sc) == pytest.approx(expected, abs=1e-6)
    del t


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="d_max"):
        ControlActionAttack(ConstantVelocity(), -1.0)
    for bad in (math.inf, math.nan, -math.inf):  # inf: a flat barrier that reads like a robust model
        with pytest.raises(ValueError, match="d_max a finite number"):
            ControlActionAttack(ConstantVelocity(), bad)
    for name, value in (
        ("iterations", 2.5),
        ("eot_draws", 1.5),
        ("k", 3.0),
        ("max_retries", 1.2),
        ("iterations", True),
        ("k", 0),
    ):
        with pytest.raises(ValueError, match=name):
            ControlActionAttack(ConstantVelocity(), 0.5, **{name: value})
    for name, value in (("steps", 2.5), ("eot_draws", 1.5), ("restarts", 1.0), ("k", 2.2)):
        with pytest.raises(ValueError, match=name):
            WhitenedL2PGD(ConstantVelocity(), PositionNoise(0.5), 1.0, **{name: value})
    for bad in (math.inf, math.nan, 0.0, -0.1):
        with pytest.raises(ValueError, match="realistic_d_max"):
            WhitenedL2PGD(ConstantVelocity(), PositionNoise(0.5), 1.0, realistic_d_max=bad)
    with pytest.raises(ValueError, match="region"):
        ControlActionAttack(ConstantVelocity(), 1.0, region="box")
    with pytest.raises(ValueError, match="rho"):
        WhitenedL2PGD(ConstantVelocity(), PositionNoise(0.5), -0.1)
    with pytest.raises(ValueError, match="H >= 3"):
        sc = make_scenes(3)
        short = Scenes(past=sc.past[:, :, -2:], future=sc.future, dt=DT, target=0)
        ControlActionAttack(ConstantVelocity(), 1.0).run(short)


def test_zero_iterations_are_flagged_in_the_result() -> None:
    sc = make_scenes(6, seed=12)
    for kwargs in ({"d_max": 0.5, "iterations": 0}, {"d_max": 0.0, "iterations": 5}):
        res = ControlActionAttack(ConstantVelocity(spread=0.1), **kwargs).run(sc)
        assert res.iterations == 0 and not res.ran and res.to_dict()["ran"] is False
    res = ControlActionAttack(ConstantVelocity(spread=0.1), 0.5, iterations=2).run(sc)
    assert res.iterations == 2 and res.ran and res.to_dict()["iterations"] == 2
    pgd0 = WhitenedL2PGD(ConstantVelocity(), PositionNoise(0.5), 1.0, steps=0).run(sc)
    assert pgd0.iterations == 0 and not pgd0.ran  # a random start is not an attack


def test_control_action_keeps_its_best_iterate_not_its_last() -> None:
    """At a small d_max the barrier pulls late iterates back: the last one can lower the error.

    With a deterministic predictor the kept perturbation is the best iterate of the run, so it
    never has a lower ADE than the clean scene (the old code returned the last iterate: 21 of the
    60 scenes below their clean ADE here)."""
    sc = make_scenes(60, seed=3, standing=0.3)
    res = ControlActionAttack(ConstantVelocity(spread=0.0), 0.05, iterations=30, k=1).run(sc)
    assert res.feasibility.ok
    assert bool((res.ade >= res.clean_ade - 1e-6).all()), int((res.ade < res.clean_ade - 1e-6).sum())
    assert bool((res.ade > res.clean_ade + 1e-4).float().mean() > 0.9)
    # the kept iterate's objective is the largest of the run, and the returned ADE is that objective
    assert res.best_iteration is not None and bool((res.best_iteration >= 0).all())
    assert torch.allclose(res.ade.double(), res.score, atol=1e-5)
    assert bool((res.best_iteration < 30).float().mean() > 0.2)  # often not the last one


def test_attack_results_carry_the_whitened_norm() -> None:
    sc = make_scenes(8, seed=13, standing=0.0)
    noise = PositionNoise(0.2)
    smoothed = SmoothedPredictor(ConstantVelocity(spread=0.1), noise, n=4)
    res = ControlActionAttack(smoothed, 0.3, iterations=3, k=2, eot_draws=2).run(sc)
    assert torch.allclose(res.whitened, noise.whitened_norm(res.clean, res.scenes.target_past).double())
    assert res.projected is None  # no denoiser
    assert ControlActionAttack(ConstantVelocity(), 0.3, iterations=2).run(sc).whitened is None
    pg = WhitenedL2PGD(ConstantVelocity(), noise, 0.7, steps=3, k=1).run(sc)
    assert (
        bool((pg.whitened <= 0.7 + 1e-4).all()) and pg.to_dict()["whitened_norm_max"] <= 0.7 + 1e-4
    )  # float32


def test_realistic_pgd_stays_in_the_ball_and_the_per_step_bound() -> None:
    sc = make_scenes(30, seed=14, standing=0.0)
    noise, rho, d_max = PositionNoise(0.3), 2.0, 0.1
    res = WhitenedL2PGD(ConstantVelocity(spread=0.1), noise, rho, steps=12, k=4, realistic_d_max=d_max).run(
        sc
    )
    assert res.feasibility.ok and res.feasibility.constraint == "whitened_l2+displacement"
    assert bool((res.delta.norm(dim=-1) <= d_max + 1e-5).all())  # float32 positions of ~20 m
    assert bool((res.delta[:, :2] == 0).all())
    assert bool((res.whitened <= rho + 1e-4).all())
    assert bool((res.max_displacement >= 0.9 * d_max).all())  # the per-step bound binds (rho*sigma = 0.6 m)
    free = WhitenedL2PGD(ConstantVelocity(spread=0.1), noise, rho, steps=12, k=4).run(sc)
    assert float(free.max_displacement.min()) > d_max  # without it, single steps move further
    with pytest.raises(ValueError, match="position noise"):
        WhitenedL2PGD(ConstantVelocity(), ControlNoise(0.3, order=1), 1.0, realistic_d_max=0.1).run(sc)


# ---------------------------------------------------------------------- PGD
def test_projection_is_exact() -> None:
    g = torch.Generator().manual_seed(0)
    u = 3 * torch.randn(500, H, 2, generator=g, dtype=torch.float64)
    rho = torch.rand(500, generator=g, dtype=torch.float64) * 2
    mask = torch.rand(500, H, 2, generator=g) > 0.2
    p = project_l2_ball(u, rho, mask)
    n = p.flatten(1).norm(dim=1)
    assert bool((n <= rho + 1e-6).all())
    outside = torch.where(mask, u, 0).flatten(1).norm(dim=1) > rho
    assert torch.allclose(n[outside], rho[outside], atol=1e-9)
    assert bool((p[~mask] == 0).all())
    inside = random_in_ball((500, H, 2), rho, mask, generator=g)
    assert bool((inside.flatten(1).norm(dim=1) <= rho + 1e-12).all())
    assert torch.equal(project_l2_ball(inside, rho, mask), inside)  # inside points are left unchanged


NOISES = [
    PositionNoise(0.3),
    ControlNoise(0.3, order=1),
    ControlNoise(0.3, order=2),
    ControlNoise(0.3, order=1, noise_initial_state=False),
]


@pytest.mark.parametrize("noise", NOISES, ids=repr)
def test_pgd_respects_the_whitened_ball(noise) -> None:
    sc = make_scenes(30, seed=6, standing=0.0, dtype=torch.float64)
    rho = 1.5
    res = WhitenedL2PGD(ConstantVelocity(spread=0.1), noise, rho, steps=10, k=4).run(sc)
    wn = res.whitened_norm(noise)
    assert bool((wn <= rho + 1e-6).all())
    assert bool((wn >= 0.9 * rho).all())  # ascent ends on (or near) the boundary
    assert res.feasibility.ok and res.feasibility.n_violations == 0
    assert res.ade.mean() > res.clean_ade.mean()
    if isinstance(noise, PositionNoise):  # exact: a Euclidean ball of rho * sigma metres
        assert bool((res.delta.flatten(1).norm(dim=1) <= rho * noise.sigma + 1e-6).all())


def test_pgd_unicycle_noise_and_float32_are_feasible() -> None:
    sc = make_scenes(30, seed=7, standing=0.2)
    noise = ControlNoise(0.3, order="unicycle")
    res = WhitenedL2PGD(ConstantVelocity(spread=0.1), noise, 1.0, steps=5, k=4).run(sc)
    assert res.feasibility.ok
    wn = noise.whitened_norm(res.clean, res.scenes.target_past)
    assert bool((wn <= 1.0 + 1e-3).all())


def test_pgd_zero_steps_without_random_start_is_the_clean_scene() -> None:
    sc = make_scenes(10, seed=8)
    res = WhitenedL2PGD(ConstantVelocity(), PositionNoise(0.5), 1.0, steps=0, random_start=False).run(sc)
    assert torch.equal(res.scenes.past, sc.past)


def test_pgd_output_coordinate_loss_moves_the_coordinate() -> None:
    sc = make_scenes(20, seed=9, standing=0.0)
    cv = ConstantVelocity()
    clean = cv.sample(sc, 1)[:, 0, -1, 0]
    up = WhitenedL2PGD(cv, PositionNoise(0.2), 1.0, steps=10, loss=OutputCoordinate(-1, 0, +1), k=1).run(sc)
    down = WhitenedL2PGD(cv, PositionNoise(0.2), 1.0, steps=10, loss=OutputCoordinate(-1, 0, -1), k=1).run(sc)
    assert bool((cv.sample(up.scenes, 1)[:, 0, -1, 0] > clean).all())
    assert bool((cv.sample(down.scenes, 1)[:, 0, -1, 0] < clean).all())


# ---------------------------------------------------------------------- EOT
def test_eot_gradient_is_the_average_of_per_draw_gradients() -> None:
    sc = make_scenes(6, seed=10, standing=0.0, missing=False, dtype=torch.float64)
    smoothed = SmoothedPredictor(LinearPredictor(spread=0.2).double(), PositionNoise(0.4), n=20)
    loss = AdeToTruth()
    n = 5
    grads = {}
    for mode in ("per_draw", "aggregate"):
        past = sc.target_past.clone().requires_grad_(True)
        eot = expected_loss(
            smoothed,
            sc.with_target_past(past),
            loss,
            k=3,
            n=n,
            generator=torch.Generator().manual_seed(123),
            mode=mode,
        )
        (grads[mode],) = torch.autograd.grad(eot.sum(), past)
    # the same draws (same generator seed), differentiated one at a time
    past2 = sc.target_past.clone().requires_grad_(True)
    draws = smoothed.draws(sc.with_target_past(past2), n=n, k=3, generator=torch.Generator().manual_seed(123))
    per_draw = []
    for i in range(n):
        (g,) = torch.autograd.grad(loss(draws[:, i], sc).sum(), past2, retain_graph=True)
        per_draw.append(g)
    assert torch.allclose(grads["per_draw"], torch.stack(per_draw).mean(0), atol=1e-10)
    assert not torch.allclose(per_draw[0], per_draw[1])  # the draws differ (a real average)
    # aggregate mode: the gradient of the loss of the smoothed (index_mean) aggregate of the draws
    (g_agg,) = torch.autograd.grad(loss(draws.mean(dim=1), sc).sum(), past2)
    assert torch.allclose(grads["aggregate"], g_agg, atol=1e-10)
    # for a loss linear in the prediction both modes coincide
    lin = OutputCoordinate(-1, 0, +1)
    vals = [
        expected_loss(smoothed, sc, lin, k=3, n=n, generator=torch.Generator().manual_seed(7), mode=m)
        for m in ("per_draw", "aggregate")
    ]
    assert torch.allclose(vals[0], vals[1], atol=1e-10)


def test_attacks_on_a_smoothed_predictor_use_eot_draws() -> None:
    calls = []

    class Spy(SmoothedPredictor):
        def draws(self, scenes, n=None, k=None, generator=None):
            calls.append(n)
            return super().draws(scenes, n=n, k=k, generator=generator)

    sc = make_scenes(8, seed=11, standing=0.0)
    spy = Spy(ConstantVelocity(spread=0.1), PositionNoise(0.2), n=4)
    for mode in ("aggregate", "per_draw"):
        calls.clear()
        res = ControlActionAttack(spy, 0.5, iterations=3, k=2, eot_draws=6, eot_mode=mode).run(sc)
        assert calls[:3] == [6, 6, 6] and res.params["adaptive"] and res.params["eot_mode"] == mode
    calls.clear()
    WhitenedL2PGD(spy, PositionNoise(0.2), 0.5, steps=2, k=2, eot_draws=5).run(sc)
    assert calls[:2] == [5, 5]


# ---------------------------------------------------------------------- on a (tiny, quickly trained) CVAE
@pytest.fixture(scope="module")
def tiny_cvae():
    from trajectories.datasets.synthetic import gap_acceptance
    from trajectories.training import build_model, train

    model = build_model("cvae", seed=0, hidden=32, neighbour_hidden=16, latents=6, latent_dim=8)
    train(model, gap_acceptance(300, seed=0), epochs=6, batch_size=64, lr=3e-3, progress=False)
    return model, gap_acceptance(40, seed=1)


def test_cvae_attacked_ade_grows_with_d_max(tiny_cvae) -> None:
    model, test = tiny_cvae
    means = []
    # Ten iterations at the study's step sizes (0.4 * 0.99^m for a) do not reach the boundary of
    # the per-step d_max region, so the budget would not bind; 5x larger steps make it bind.
    # (The attack keeps its best iterate, which at small d_max is much stronger than the last one:
    # 10 iterations reach 0.59 m at d_max = 0.25 where the last iterate had 0.26 m; 20 iterations let
    # the larger budgets catch up, so that the ordering tests the budget, not the iteration count.)
    for d_max in (0.0, 0.25, 0.5, 1.0):
        res = ControlActionAttack(model, d_max, iterations=20, k=5, lr_a=2.0, lr_kappa=0.05).run(test)
        assert res.feasibility.ok
        means.append(float(res.ade.mean()))
    assert means[0] < means[1] < means[2] < means[3], means
    assert means[3] > 1.5 * means[0]


# ---------------------------------------------------------------------- the along-track objective
def test_along_track_is_bound_to_the_clean_direction_and_pushes_the_prediction_ahead() -> None:
    from attacks import AlongTrack

    sc = make_scenes(40, seed=5, standing=0.0, missing=False)
    cv = ConstantVelocity()
    loss = AlongTrack(+1.0).prepare(cv, sc, 1)
    past = sc.target_past.double()
    u = past[:, -1] - past[:, -2]
    u = u / u.norm(dim=-1, keepdim=True)
    assert torch.allclose(loss.direction.double(), u, atol=1e-6)
    # a prediction 2 m further along u scores 2 more; one shifted sideways scores the same
    pred = cv.sample(sc, 1).double()
    side = torch.stack([-u[:, 1], u[:, 0]], dim=-1)
    base = loss(pred, sc)
    assert torch.allclose(loss(pred + 2.0 * u[:, None, None], sc), base + 2.0, atol=1e-5)
    assert torch.allclose(loss(pred + 3.0 * side[:, None, None], sc), base, atol=1e-5)
    assert torch.allclose(AlongTrack(-1.0).prepare(cv, sc, 1)(pred, sc), -base)
    with pytest.raises(ValueError, match="prepare"):
        AlongTrack(1.0)(pred, sc)
    with pytest.raises(ValueError, match="sign"):
        AlongTrack(0.5)
    # the attack with it moves the constant-velocity prediction ahead along the clean direction
    from attacks.control_action import STUDY_LR_A, STUDY_LR_KAPPA

    res = ControlActionAttack(
        cv, 0.5, iterations=30, k=1, loss="ahead", lr_a=10 * STUDY_LR_A, lr_kappa=10 * STUDY_LR_KAPPA
    ).run(sc)
    clean_obj = loss(cv.sample(sc, 1).double(), sc)
    attacked_obj = loss(cv.sample(res.scenes, 1).double(), sc)
    assert (attacked_obj >= clean_obj - 1e-6).all()
    assert (attacked_obj - clean_obj).mean() > 0.3  # metres ahead on average (0.50 measured)
    # a standing target has no direction: the objective is constant there
    stand = Scenes(past=torch.zeros(1, 2, H, 2), future=torch.zeros(1, 2, T, 2), dt=DT, target=0, ego=1)
    st = AlongTrack(1.0).prepare(cv, stand, 1)
    assert torch.equal(st.direction, torch.zeros(1, 2))
