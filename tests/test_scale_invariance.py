"""Scale invariance (issue 11, "What it must show"): translating a data set by 3.5e5 m (UTM scale)
changes no ADE, certificate bound (percentile, bounded mean) or whitened norm (position and control
noise) by more than 1e-4 relative — through ``load_tracks`` (scene-local coordinates) and with raw
world coordinates passed directly in Scenes (float64; float32 at 1.4 km: the PGD stays in its ball,
a 1 cm shift given in float64 has its exact whitened norm)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from attacks import WhitenedL2PGD
from certify.bounded_mean import bounded_mean_certificate
from certify.percentile import percentile_certificate
from smoothing import ControlNoise, PositionNoise
from trajectories.datasets import load_tracks
from trajectories.datasets.synthetic import highway, highway_tracks
from trajectories.metrics import ade
from trajectories.predictors import ConstantVelocity
from trajectories.scene import Scenes

UTM = (3.5e5, 5.6e6)
CITY = (1.4e3, -9.0e2)
REL = 1e-4
SIGMA = 0.25
CV = ConstantVelocity()
NOISES = {
    "position": PositionNoise(SIGMA),
    "control-2": ControlNoise(SIGMA, 2),
    "unicycle": ControlNoise(SIGMA, "unicycle"),
}


def _delta(scenes: Scenes) -> torch.Tensor:
    """A fixed, smooth perturbation [B, H, 2] (float64, metres) of the target's past, first two
    points unmoved: a 5 cm lateral drift and a 2 cm longitudinal one."""
    H = scenes.H
    ramp = torch.clamp(torch.arange(H, dtype=torch.float64) - 1, min=0) / (H - 2)
    return torch.stack([0.02 * ramp, 0.05 * ramp**2], -1).expand(scenes.B, -1, -1)


def _measure(scenes: Scenes) -> dict[str, np.ndarray]:
    """ADE, certified ADE bounds (percentile, bounded mean) and whitened norms of :func:`_delta`."""
    out: dict[str, np.ndarray] = {}
    pred = CV.sample(scenes, 1, generator=torch.Generator().manual_seed(0))
    out["ade"] = ade(pred, scenes.target_future).double().numpy()
    # certificates need a noise of fixed scale: the unicycle at a fixed reference speed (the observed
    # one reads its scale from the input and is refused by every certificate)
    fixed_unicycle = ControlNoise(SIGMA, "unicycle", reference_speed=10.0)
    for name, noise in (("position", NOISES["position"]), ("unicycle", fixed_unicycle)):
        pc = percentile_certificate(
            CV, scenes, noise, [0.0, 0.5], n=300, alpha=0.05, summary="sample", seed=1
        )
        out[f"percentile-{name}"] = pc.certified_ade(scenes.target_future)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # clipping warnings are compared through the bounds
            bm = bounded_mean_certificate(
                CV, scenes, noise, [0.0, 0.5], n=300, alpha=0.05, summary="sample", seed=1, v_max=45.0
            )
        out[f"bounded-mean-{name}"] = bm.certified_ade(scenes.target_future)
    perturbed = scenes.target_past.double() + _delta(scenes)
    for name, noise in NOISES.items():
        out[f"whitened-{name}"] = noise.whitened_norm(scenes, perturbed).double().numpy()
    return out


def _assert_close(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        x, y = np.asarray(a[key], dtype=np.float64), np.asarray(b[key], dtype=np.float64)
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(y)), key
        rel = np.abs(x - y) / np.maximum(np.abs(y), 1e-12)
        assert rel.max() <= REL, f"{key}: relative change {rel.max():.2e}"


# ---------------------------------------------------------------------- through load_tracks
def test_translation_to_utm_changes_nothing_through_load_tracks() -> None:
    local = load_tracks(highway_tracks(12, seed=0, jitter=0.02), past=12, future=18, stride=7)
    world = load_tracks(highway_tracks(12, seed=0, jitter=0.02, origin=UTM), past=12, future=18, stride=7)
    assert local.B == world.B > 20 and local.past.dtype == world.past.dtype == torch.float32
    shift = world.info["origin"] - local.info["origin"]
    assert torch.allclose(shift, torch.tensor(UTM, dtype=torch.float64).expand_as(shift), rtol=0, atol=1e-6)
    assert torch.allclose(world.past, local.past, atol=1e-5, equal_nan=True)
    _assert_close(_measure(world), _measure(local))


# ---------------------------------------------------------------------- raw world coordinates in Scenes
def _translated(scenes: Scenes, origin: tuple[float, float], dtype: torch.dtype) -> Scenes:
    o = torch.tensor(origin, dtype=torch.float64)
    return Scenes(
        past=(scenes.past.double() + o).to(dtype),
        future=(scenes.future.double() + o).to(dtype),
        dt=scenes.dt,
        target=scenes.target,
        ego=scenes.ego,
    )


def test_raw_float64_world_coordinates_change_nothing() -> None:
    local = highway(16, seed=3, jitter=0.02, dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # float64 is exact enough: no warning
        world = _translated(local, UTM, torch.float64)
    _assert_close(_measure(world), _measure(local))


@pytest.mark.parametrize("origin", [(0.0, 0.0), CITY, UTM], ids=["local", "city", "utm"])
def test_pgd_never_overshoots_its_radius_in_world_coordinates(origin) -> None:
    local = highway(6, seed=4, jitter=0.02)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # Scenes warns at UTM scale in float32
        scenes = _translated(local, origin, torch.float32)
        for noise in (NOISES["position"], NOISES["control-2"]):
            res = WhitenedL2PGD(CV, noise, 1.0, steps=5, k=1, seed=0).run(scenes)
            assert bool((res.whitened <= 1.0 + 1e-9).all()), (origin, noise, res.whitened.max().item())
            recomputed = noise.whitened_norm(scenes, res.scenes.target_past.double())
            assert torch.allclose(recomputed.double(), res.whitened.double(), rtol=1e-6)
            assert not bool(res.feasibility.final_violations.any())


def test_one_cm_shift_has_its_whitened_norm_at_utm_scale() -> None:
    local = highway(4, seed=5)
    with pytest.warns(UserWarning, match="scene-local"):  # float32 cannot store a 1 cm shift there
        world = _translated(local, UTM, torch.float32)
    shift = torch.zeros(world.B, world.H, 2, dtype=torch.float64)
    shift[:, 2:, 1] = 0.01
    expected = 0.01 * np.sqrt(world.H - 2) / SIGMA
    for scenes in (local, world):  # the perturbed past given in float64, relative to the stored past
        w = NOISES["position"].whitened_norm(scenes, scenes.target_past.double() + shift)
        assert torch.allclose(w, torch.full_like(w, expected), rtol=1e-9)
        for name in ("control-2", "unicycle"):
            w = NOISES[name].whitened_norm(scenes, scenes.target_past.double() + shift)
            assert bool((w > 0).all() and torch.isfinite(w).all()), name
    # the two control-noise norms agree between local and world coordinates where the stored pasts agree
    world64 = _translated(local, UTM, torch.float64)
    for name in ("control-2", "unicycle"):
        a = NOISES[name].whitened_norm(local, local.target_past.double() + shift).double()
        b = NOISES[name].whitened_norm(world64, world64.target_past + shift).double()
        assert torch.allclose(a, b, rtol=REL), name


def test_ade_at_city_scale_in_float32_moves_only_by_the_storage_rounding() -> None:
    """float32 at 1.4 km stores positions to res = 2^-13 m; the constant-velocity prediction at
    step t then moves by at most res (1/2 + t) and the truth by res / 2, so the ADE by at most
    res (1 + (T + 1) / 2): below 3 mm, while the same data in float64 or scene-local is exact."""
    local = highway(32, seed=6, jitter=0.02)
    city = _translated(local, CITY, torch.float32)
    res = float(torch.finfo(torch.float32).eps) * float(city.past.abs().amax())  # an upper bound of the ulp
    a = ade(CV.sample(local, 1), local.target_future).double()
    b = ade(CV.sample(city, 1), city.target_future).double()
    assert float((a - b).abs().max()) <= res * (1 + (local.T + 1) / 2) + 1e-5
    city64 = _translated(local, CITY, torch.float64)
    c = ade(CV.sample(city64, 1), city64.target_future).double()
    assert torch.allclose(a, c, rtol=REL)
