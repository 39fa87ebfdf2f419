"""The Certificate value object: planner quantities (DESIGN 6.4), containment, JSON lines."""

from __future__ import annotations

import io
import itertools
import json

import numpy as np
import pytest
import torch

from certify import Certificate, read_jsonl


def _certificate(seed: int = 0, scene_ids=(10, 11)) -> Certificate:
    rng = np.random.default_rng(seed)
    B, R, T = 2, 2, 3
    center = rng.normal(size=(B, T, 2))
    half = np.abs(rng.normal(size=(B, R, T, 2))) + np.array([0.1, 1.0])[None, :, None, None]
    lower, upper = center[:, None] - half, center[:, None] + 0.5 * half
    lower[1, 1], upper[1, 1] = -np.inf, np.inf
    return Certificate(
        method="percentile",
        noise="PositionNoise",
        sigma=0.25,
        n=100,
        alpha=0.01,
        seed=seed,
        radii=np.array([0.5, 1.0]),
        radii_m=np.array([0.125, 0.25]),
        lower=lower,
        upper=upper,
        abstain=np.array([[False, False], [False, True]]),
        reasons=[["", ""], ["", "n=100 too small; n >= 400 needed"]],
        n_needed=np.array([[np.nan, np.nan], [np.nan, 400.0]]),
        center=center,
        scene_id=np.array(scene_ids),
        statement="test statement",
        params={"p": 0.5, "band": "binomial", "k_upper": [60, 70], "cap": np.inf},
        per_scene={
            "radius": np.array([0.3, -np.inf]),
            "k_A": np.array([5, 7]),
            "flag": np.array([True, False]),
        },
    )


def _brute_force_worst_ade(lo: np.ndarray, hi: np.ndarray, y: np.ndarray) -> float:
    """Max over the box corners (per step) of the distance to y, averaged over observed steps."""
    dists = []
    for t in range(y.shape[0]):
        if not np.isfinite(y[t]).all():
            continue
        corners = [
            np.array([cx, cy]) for cx, cy in itertools.product((lo[t, 0], hi[t, 0]), (lo[t, 1], hi[t, 1]))
        ]
        dists.append(max(np.linalg.norm(c - y[t]) for c in corners))
    return float(np.mean(dists)) if dists else float("nan")


def test_certified_ade_and_deviation_match_the_brute_force_maximum() -> None:
    cert = _certificate()
    rng = np.random.default_rng(5)
    future = rng.normal(size=(2, 3, 2))
    future[0, 1] = np.nan  # a missing step is left out
    ade = cert.certified_ade(future)
    assert ade.shape == (2, 2)
    for b, r in ((0, 0), (0, 1), (1, 0)):
        assert ade[b, r] == pytest.approx(
            _brute_force_worst_ade(cert.lower[b, r], cert.upper[b, r], future[b])
        )
    assert np.isinf(ade[1, 1])  # abstention: no finite bound
    # the worst ADE of a box is attained, so any point inside has a smaller ADE
    inside = (cert.lower[0, 0] + cert.upper[0, 0]) / 2
    obs = np.isfinite(future[0]).all(axis=-1)
    assert np.linalg.norm(inside - future[0], axis=-1)[obs].mean() <= ade[0, 0]
    dev = cert.certified_deviation()
    for b, r in ((0, 0), (1, 0)):
        assert dev[b, r] == pytest.approx(
            _brute_force_worst_ade(cert.lower[b, r], cert.upper[b, r], cert.center[b])
        )
    np.testing.assert_allclose(cert.certified_deviation(torch.as_tensor(future)), ade)
    future[1] = np.nan
    assert np.isnan(cert.certified_ade(future)[1]).all()
    with pytest.raises(ValueError, match=r"\[B=2, T=3, 2\]"):
        cert.certified_ade(np.zeros((2, 4, 2)))


def test_contains() -> None:
    cert = _certificate()
    lo, hi = cert.box(0)
    mid = (lo + hi) / 2
    assert cert.contains(mid, 0).all()
    out = mid.copy()
    out[1, 2, 0] = hi[1, 2, 0] + 1e-6
    np.testing.assert_array_equal(cert.contains(out, 0), [True, False])
    out[1, 2, 0] = np.nan  # missing steps are not checked
    assert cert.contains(out, 0).all()
    far = mid + 1e6
    np.testing.assert_array_equal(cert.contains(far, 1), [False, True])  # the abstained box is infinite
    with pytest.raises(IndexError):
        cert.box(2)


def test_jsonl_round_trip_with_infinities(tmp_path) -> None:
    cert = _certificate()
    path = tmp_path / "certs.jsonl"
    cert.to_jsonl(path)
    lines = path.read_text().splitlines()
    assert len(lines) == 2
    for line in lines:  # strict JSON: no Infinity / NaN tokens
        rec = json.loads(line, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
        assert rec["method"] == "percentile" and rec["statement"] == "test statement"
    assert json.loads(lines[1])["upper"][1][0][0] == "inf"
    back = read_jsonl(path)
    for name in ("lower", "upper", "center", "radii", "radii_m", "abstain", "scene_id"):
        np.testing.assert_array_equal(getattr(back, name), getattr(cert, name))
    np.testing.assert_array_equal(back.n_needed, cert.n_needed)  # NaN == NaN here
    assert back.reasons == cert.reasons and back.params == cert.params
    for key, value in cert.per_scene.items():
        np.testing.assert_array_equal(back.per_scene[key], value)
    assert (back.method, back.noise, back.sigma, back.n, back.alpha, back.seed) == (
        cert.method,
        cert.noise,
        cert.sigma,
        cert.n,
        cert.alpha,
        cert.seed,
    )
    # appending scenes of a second run with the same settings, and an open file
    buf = io.StringIO()
    cert.to_jsonl(buf)
    _certificate(scene_ids=(12, 13)).to_jsonl(buf)
    both = read_jsonl(io.StringIO(buf.getvalue()))
    assert both.B == 4 and both.scene_id.tolist() == [10, 11, 12, 13]
    cat = Certificate.cat([cert, _certificate(scene_ids=(12, 13))])
    np.testing.assert_array_equal(cat.upper, both.upper)
    cert.to_jsonl(path, append=True)
    assert read_jsonl(path).B == 4


def test_records_with_different_settings_do_not_mix() -> None:
    a, b = _certificate(), _certificate()
    b.alpha = 0.05
    with pytest.raises(ValueError, match="alpha"):
        Certificate.from_records(a.records() + b.records())
    with pytest.raises(ValueError, match="at least one"):
        Certificate.from_records([])


def test_validation() -> None:
    cert = _certificate()
    kw = {
        f: getattr(cert, f)
        for f in (
            "method",
            "noise",
            "sigma",
            "n",
            "alpha",
            "seed",
            "radii",
            "abstain",
            "reasons",
            "n_needed",
            "center",
        )
    }
    with pytest.raises(ValueError, match="scene 0"):
        Certificate(lower=cert.upper + 1, upper=cert.upper, **kw)
    with pytest.raises(ValueError, match="upper"):
        Certificate(lower=cert.lower, upper=cert.upper[:, :, :2], **kw)
    with pytest.raises(ValueError, match="R=2"):
        Certificate(lower=cert.lower[:, :1], upper=cert.upper[:, :1], **kw)
    with pytest.raises(ValueError, match="per_scene"):
        Certificate(lower=cert.lower, upper=cert.upper, per_scene={"x": np.zeros(3)}, **kw)
