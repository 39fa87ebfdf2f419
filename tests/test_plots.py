"""The audit's figures (issue 6, item 3), drawn from real results.

Everything plotted comes from the real pipeline on synthetic gap-acceptance scenes: a
``ConstantVelocity`` base model, ``PositionNoise`` smoothing, percentile certificates, and the
whitened-L2 PGD (transfer and adaptive) and control-action attacks. Each test checks that the
figure holds the artists that carry those numbers (tube rectangles, lines, IQR band, scatters,
ROC) with the numbers themselves.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from matplotlib.collections import PathCollection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from scipy.stats import mannwhitneyu

from attacks import ControlActionAttack, WhitenedL2PGD
from certify.certificate import CertificateWarning
from certify.percentile import percentile_certificate
from certify.uncertainty import auroc_attacked_vs_clean, spearman_with_error, variance_proxy
from smoothing import PositionNoise, SmoothedPredictor
from trajcert.report import figures as plots
from trajectories.datasets import gap_acceptance
from trajectories.metrics import ade
from trajectories.predictors.constant_velocity import ConstantVelocity

RADII = [0.0, 0.25, 0.5, 1.0, 3.0]  # n = 200 cannot certify rho = 3: the last radius abstains
SIGMA = 0.25


@pytest.fixture(scope="module")
def run():
    """A small real audit: certificates, attacks and smoothing draws on 8 synthetic scenes."""
    torch.manual_seed(0)
    scenes = gap_acceptance(8, seed=3)
    base = ConstantVelocity(spread=0.3)
    noise = PositionNoise(SIGMA)
    smoothed = SmoothedPredictor(base, noise, n=16)
    with pytest.warns(CertificateWarning, match="abstaining"):
        cert = percentile_certificate(base, scenes, noise, RADII, n=200, alpha=0.1, seed=0)
    transfer = WhitenedL2PGD(base, noise, rho=0.5, steps=10, seed=1).run(scenes)
    adaptive = WhitenedL2PGD(smoothed, noise, rho=0.5, steps=5, eot_draws=4, k=4, seed=2).run(scenes)
    control = ControlActionAttack(base, d_max=0.5, iterations=10, k=4, seed=3).run(scenes)
    g = torch.Generator().manual_seed(4)

    def smoothed_ade(s):  # the smoothed model's empirical ADE on (attacked) scenes, [B]
        return ade(smoothed.sample(s, 8, generator=g), s.target_future).detach().numpy()

    return {
        "scenes": scenes,
        "base": base,
        "noise": noise,
        "smoothed": smoothed,
        "cert": cert,
        "transfer": transfer,
        "adaptive": adaptive,
        "control": control,
        "g": g,
        "smoothed_ade": smoothed_ade,
    }


def _lines(ax, label):
    return [ln for ln in ax.get_lines() if ln.get_label() == label]


def _legend_texts(ax):
    return [t.get_text() for t in ax.get_legend().get_texts()]


# ---------------------------------------------------------------------------------- scene view
def test_plot_scene_draws_tube_predictions_and_attack(run):
    scenes, cert, base, smoothed, g = run["scenes"], run["cert"], run["base"], run["smoothed"], run["g"]
    i, r = 5, 2
    base_pred = base.sample(scenes, 6, generator=g)[i]  # [K, T, 2]
    smooth_pred = smoothed.sample(scenes, 4, generator=g)[i]
    fig = plots.plot_scene(
        scenes,
        i,
        base_pred=base_pred,
        smoothed_pred=smooth_pred,
        attacked_past=run["transfer"],
        certificate=cert,
        radius_index=r,
    )
    assert isinstance(fig, Figure)
    ax = fig.axes[0]

    rects = [p for p in ax.patches if isinstance(p, Rectangle)]
    assert len(rects) == scenes.T
    for t, rect in enumerate(rects):
        np.testing.assert_allclose(rect.get_xy(), cert.lower[i, r, t])
        np.testing.assert_allclose(
            [rect.get_width(), rect.get_height()], cert.upper[i, r, t] - cert.lower[i, r, t]
        )
    assert rects[0].get_label().startswith("certified tube (rho=0.5, 0.125 m")

    (past,) = _lines(ax, "target past (tar)")
    np.testing.assert_allclose(past.get_xydata(), scenes.target_past[i].numpy())
    (truth,) = _lines(ax, "ground truth future")
    np.testing.assert_allclose(truth.get_xydata(), scenes.target_future[i].numpy())
    (attacked,) = _lines(ax, "attacked past")
    np.testing.assert_allclose(
        attacked.get_xydata(), run["transfer"].scenes.target_past[i].numpy(), rtol=1e-6
    )
    assert not np.allclose(attacked.get_xydata(), past.get_xydata())
    base_lines = [ln for ln in ax.get_lines() if ln.get_color() == plots.BASE_COLOR]
    smooth_lines = [ln for ln in ax.get_lines() if ln.get_color() == plots.SMOOTH_COLOR]
    assert len(base_lines) == 6 and len(smooth_lines) == 4
    for k, ln in enumerate(base_lines):
        np.testing.assert_allclose(ln.get_xydata(), base_pred[k].numpy())
    (ego,) = _lines(ax, "other agents (past / future)")
    np.testing.assert_allclose(ego.get_xydata(), scenes.past[i, 0].numpy())

    legend = _legend_texts(ax)
    for label in (
        "target past (tar)",
        "ground truth future",
        "base prediction",
        "smoothed prediction",
        "attacked past",
    ):
        assert label in legend
    # the ego (x -93 to -52 m) lies outside the view fitted to the target (x 5-8 m): drawn, not listed
    # (issue 23 item 10: worst-scene legends listed lines that are not visible)
    assert "other agents (past / future)" not in legend
    assert any(t.startswith("certified tube") for t in legend)
    assert ax.get_aspect() == 1.0
    assert ax.get_xlabel() == "x [m]" and ax.get_ylabel() == "y [m]"
    # the tube lies inside the view
    x0, x1 = ax.get_xlim()
    assert x0 <= cert.lower[i, r, :, 0].min() and cert.upper[i, r, :, 0].max() <= x1


def test_plot_scene_abstention_and_bad_input(run):
    scenes, cert = run["scenes"], run["cert"]
    assert cert.abstain[0, -1]
    fig = plots.plot_scene(scenes, 0, certificate=cert, radius_index=len(RADII) - 1)
    ax = fig.axes[0]
    assert not [p for p in ax.patches if isinstance(p, Rectangle)]
    assert any(t.get_text().startswith("abstained") for t in ax.texts)
    # an existing axes is drawn on and its figure returned; an AttackResult or a plain tensor for the attack
    fig2 = Figure()
    ax2 = fig2.add_subplot()
    out = plots.plot_scene(scenes, 1, attacked_past=run["control"].scenes.target_past, ax=ax2)
    assert out is fig2 and len(_lines(ax2, "attacked past")) == 1
    with pytest.raises(ValueError, match="index 8 out of range"):
        plots.plot_scene(scenes, 8)
    with pytest.raises(ValueError, match=r"base_pred: expected shape \[K, T=12, 2\]"):
        plots.plot_scene(scenes, 0, base_pred=torch.zeros(3, 5, 2))
    with pytest.raises(ValueError, match=r"attacked_past: expected shape \[H=12, 2\]"):
        plots.plot_scene(scenes, 0, attacked_past=torch.zeros(4, 2))
    with pytest.raises(ValueError, match="radius_index 7 out of range"):
        plots.plot_scene(scenes, 0, certificate=cert, radius_index=7)


# ---------------------------------------------------------------------------------- certified curves
def _attack_points(run):
    noise, f = run["noise"], run["smoothed_ade"]
    return [
        {
            "label": "transfer PGD",
            "whitened_norm": run["transfer"].whitened_norm(noise),
            "ade": f(run["transfer"].scenes),
        },
        {
            "label": "adaptive PGD",
            "whitened_norm": run["adaptive"].whitened_norm(noise),
            "ade": f(run["adaptive"].scenes),
        },
        {
            "label": "control action",
            "whitened_norm": run["control"].whitened_norm(noise),
            "ade": f(run["control"].scenes),
        },
    ]


def test_certified_ade_curve_median_band_and_attack_points(run):
    cert, scenes = run["cert"], run["scenes"]
    cad = cert.certified_ade(scenes.target_future)  # [B, R], inf at the abstaining radius
    assert np.isinf(cad[:, -1]).all() and np.isfinite(cad[:, :-1]).all()
    points = _attack_points(run)
    fig = plots.plot_certified_ade_curve(cert.radii, cad, attack_points=points, radii_m=cert.radii_m)
    ax = fig.axes[0]

    (median,) = [ln for ln in ax.get_lines() if ln.get_label().startswith("median certified ADE")]
    np.testing.assert_allclose(median.get_xdata(), RADII)
    y = np.asarray(median.get_ydata(), dtype=float)
    np.testing.assert_allclose(y[:-1], np.median(cad[:, :-1], axis=0))
    assert np.isnan(y[-1])  # unbounded: not drawn
    assert np.all(np.diff(y[:-1]) > 0)  # the bound grows with the radius

    assert median.get_drawstyle() == "steps-pre"  # the bound at rho_j drawn on (rho_j-1, rho_j]
    bands = [c for c in ax.collections if isinstance(c, PolyCollection)]
    assert len(bands) == 1 and bands[0].get_label() == "interquartile range over scenes"
    verts = np.concatenate([p.vertices for p in bands[0].get_paths()])
    q25, q75 = np.quantile(cad[:, :-1], [0.25, 0.75], axis=0)
    for j, rho in enumerate(RADII[:-1]):
        at = verts[np.isclose(verts[:, 0], rho)][:, 1]
        assert np.isclose(at, q25[j]).any() and np.isclose(at, q75[j]).any()
        if j + 1 < len(RADII) - 1:  # a step: right of rho_j the band shows rho_j+1's quartiles
            assert np.isclose(at, q25[j + 1]).any() and np.isclose(at, q75[j + 1]).any()
    assert verts[:, 0].max() <= RADII[-2] + 1e-12  # no band where the quartiles are unbounded
    shaded = [p for p in ax.patches if p.get_label() == "median unbounded (abstentions)"]
    assert len(shaded) == 1
    x0 = shaded[0].get_x()
    np.testing.assert_allclose([x0, x0 + shaded[0].get_width()], RADII[-2:])

    scatters = [c for c in ax.collections if isinstance(c, PathCollection)]
    assert [c.get_label() for c in scatters] == ["transfer PGD", "adaptive PGD", "control action"]
    for c, p in zip(scatters, points):
        np.testing.assert_allclose(
            c.get_offsets(), np.stack([p["whitened_norm"].numpy(), p["ade"]], 1), rtol=1e-6
        )
    # the metres axis on top: rho * sigma
    (sec,) = ax.child_axes
    assert sec.get_xlabel() == "radius [m]"
    assert not plots.plot_certified_ade_curve(cert.radii, cad).axes[0].child_axes

    with pytest.raises(ValueError, match=r"certified_ade: expected shape \[B, R=5\]"):
        plots.plot_certified_ade_curve(cert.radii, cad[:, :3])
    with pytest.raises(ValueError, match="proportional"):
        plots.plot_certified_ade_curve(cert.radii, cad, radii_m=np.arange(5.0) ** 2)
    with pytest.raises(ValueError, match=r"attack_points\[0\]: missing key"):
        plots.plot_certified_ade_curve(cert.radii, cad, attack_points=[{"ade": [1.0]}])


def test_certified_ade_curve_infinite_norm_points_are_counted():
    # control noise without noise on the first state: an attack moving p_0 has an infinite norm
    from smoothing import ControlNoise

    scenes = gap_acceptance(4, seed=5)
    noise = ControlNoise(SIGMA, order=1, noise_initial_state=False)
    delta = torch.zeros(scenes.B, scenes.H, 2)
    delta[:2, 0] = 0.1  # scenes 0, 1 move the first observed point
    delta[2:, -1] = 0.1
    rho = noise.whitened_norm(scenes, scenes.target_past + delta).numpy()
    assert np.isinf(rho[:2]).all() and np.isfinite(rho[2:]).all()
    fig = plots.plot_certified_ade_curve(
        [0.0, 1.0], np.ones((4, 2)), attack_points={"whitened_norm": rho, "ade": np.ones(4), "label": "a"}
    )
    # (finite points beyond the radius grid are drawn at the axis' edge by a second, unlabelled scatter)
    sc, *edge = [c for c in fig.axes[0].collections if isinstance(c, PathCollection)]
    assert len(sc.get_offsets()) + sum(len(c.get_offsets()) for c in edge) == 2
    assert sc.get_label().startswith("a (2 with infinite norm not shown")


def test_certified_accuracy_counts_abstentions_as_uncertified(run):
    cert, scenes = run["cert"], run["scenes"]
    cad = cert.certified_ade(scenes.target_future)
    tolerances = (1.5, 2.5, 4.0)
    fig = plots.plot_certified_accuracy(
        cert.radii, cad, tolerances, abstain=cert.abstain, radii_m=cert.radii_m
    )
    ax = fig.axes[0]
    lines = ax.get_lines()
    assert [ln.get_label() for ln in lines] == [f"certified ADE <= {t:g} m" for t in tolerances]
    for ln, tol in zip(lines, tolerances):
        assert ln.get_drawstyle() == "steps-pre"
        expected = ((cad <= tol) & ~cert.abstain).mean(axis=0)
        np.testing.assert_allclose(ln.get_ydata(), expected)
        assert ln.get_ydata()[-1] == 0.0  # abstained radius: nothing certified
        assert np.all(np.diff(ln.get_ydata()) <= 0)  # larger radius, fewer scenes certified
    # the curves are not trivial on these scenes: some scene is certified and some is not
    assert 0 < lines[1].get_ydata()[0] <= 1 and lines[0].get_ydata()[2] < 1
    # a finite bound flagged as abstention does not count
    flagged = np.zeros_like(cert.abstain)
    flagged[:, 0] = True
    fig = plots.plot_certified_accuracy(cert.radii, cad, (100.0,), abstain=flagged)
    np.testing.assert_allclose(fig.axes[0].get_lines()[0].get_ydata(), [0, 1, 1, 1, 0])
    with pytest.raises(ValueError, match="tolerances"):
        plots.plot_certified_accuracy(cert.radii, cad, (0.0,))


# ---------------------------------------------------------------------------------- study lines
def test_ade_vs_dmax_one_line_per_setting(run):
    scenes, noise = run["scenes"], run["noise"]
    g = torch.Generator().manual_seed(7)
    rows = []
    for model_name, base in (("cv", ConstantVelocity(0.0)), ("cv-spread", ConstantVelocity(0.3))):
        smoothed = SmoothedPredictor(base, noise, n=8)
        for d_max in (0.0, 0.25, 0.5):
            # the study's protocol: attack the base model, transfer to every setting
            attacked = ControlActionAttack(base, d_max=d_max, iterations=6, k=4, seed=0).run(scenes).scenes
            for smoothing, sigma, predictor in (("none", None, base), ("pos", SIGMA, smoothed)):
                value = ade(predictor.sample(attacked, 8, generator=g), attacked.target_future).mean()
                rows.append(
                    {
                        "model": model_name,
                        "smoothing": smoothing,
                        "sigma": sigma,
                        "applied": "eval",
                        "d_max": d_max,
                        "ade": float(value),
                    }
                )
    fig = plots.plot_ade_vs_dmax(rows[::-1])  # order of rows does not matter
    axes = fig.axes
    assert [ax.get_title() for ax in axes] == ["model = cv-spread", "model = cv"]
    for ax in axes:
        model = ax.get_title().split(" = ")[1]
        lines = {ln.get_label(): ln for ln in ax.get_lines()}
        assert set(lines) == {"no smoothing", "pos sigma=0.25 (eval)"}
        for label, smoothing in (("no smoothing", "none"), ("pos sigma=0.25 (eval)", "pos")):
            mine = sorted(
                (r["d_max"], r["ade"]) for r in rows if r["model"] == model and r["smoothing"] == smoothing
            )
            np.testing.assert_allclose(lines[label].get_xydata(), mine)
        assert (
            lines["no smoothing"].get_ydata()[-1] > lines["no smoothing"].get_ydata()[0]
        )  # the attack works
    with pytest.raises(ValueError, match=r"row 1: a second value"):
        plots.plot_ade_vs_dmax([rows[0], dict(rows[0])])
    with pytest.raises(ValueError, match=r"row 0: missing key\(s\) \['applied'\]"):
        plots.plot_ade_vs_dmax([{k: v for k, v in rows[0].items() if k != "applied"}])


# ---------------------------------------------------------------------------------- variance proxy
@pytest.fixture(scope="module")
def proxy(run):
    smoothed, scenes, g = run["smoothed"], run["scenes"], run["g"]
    attacked = run["adaptive"].scenes
    u_clean = variance_proxy(smoothed.draws(scenes, n=16, k=4, generator=g).detach())
    u_att = variance_proxy(smoothed.draws(attacked, n=16, k=4, generator=g).detach())
    return u_clean, run["smoothed_ade"](scenes), u_att, run["smoothed_ade"](attacked)


def test_variance_vs_error_scatter(proxy):
    u, err, ua, ea = proxy
    fig = plots.plot_variance_vs_error(u, err, attacked_u=ua, attacked_err=ea)
    ax = fig.axes[0]
    clean, attacked = [c for c in ax.collections if isinstance(c, PathCollection)]
    np.testing.assert_allclose(clean.get_offsets(), np.stack([u, err], 1))
    np.testing.assert_allclose(attacked.get_offsets(), np.stack([ua, ea], 1))
    rho = spearman_with_error(u, err).statistic
    assert clean.get_label() == f"clean (n=8, Spearman {rho:.2f})"
    assert attacked.get_label().startswith("attacked (n=8")
    values = np.concatenate([u, ua])
    assert ax.get_xscale() == ("log" if values.max() / values.min() > 20 else "linear")
    with pytest.raises(ValueError, match="both attacked_u and attacked_err"):
        plots.plot_variance_vs_error(u, err, attacked_u=ua)


def test_variance_roc_matches_mann_whitney(proxy):
    u, _, ua, _ = proxy
    fig = plots.plot_variance_roc(u, ua)
    ax = fig.axes[0]
    fpr, tpr, auc = plots.roc_curve(u, ua)
    (roc,) = [ln for ln in ax.get_lines() if ln.get_label().startswith("variance proxy")]
    np.testing.assert_allclose(roc.get_xydata(), np.stack([fpr, tpr], 1))
    assert fpr[0] == tpr[0] == 0 and fpr[-1] == tpr[-1] == 1
    assert np.all(np.diff(fpr) >= 0) and np.all(np.diff(tpr) >= 0)
    reference = auroc_attacked_vs_clean(u, ua).auroc
    assert auc == pytest.approx(reference, abs=1e-12)
    assert roc.get_label() == f"variance proxy (AUROC {reference:.3f})"
    assert "chance (AUROC 0.5)" in _legend_texts(ax)
    # ties (scores rounded to one significant digit) count 1/2, as in Mann-Whitney
    rc, ra = (
        np.round(u, 1 - int(np.floor(np.log10(u.max())))),
        np.round(ua, 1 - int(np.floor(np.log10(u.max())))),
    )
    assert len(np.intersect1d(rc, ra)) > 0
    u_stat = mannwhitneyu(ra, rc, alternative="two-sided").statistic
    assert plots.roc_curve(rc, ra)[2] == pytest.approx(u_stat / (rc.size * ra.size), abs=1e-12)
    with pytest.raises(ValueError, match="NaN"):
        plots.roc_curve([0.1, np.nan], [0.2])


def test_no_pyplot_state(run, proxy):
    # the figures are standalone: nothing registered with pyplot (no leaks across an audit)
    import matplotlib.pyplot as plt

    before = plt.get_fignums()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "More than 20 figures" or backend warnings
        for _ in range(21):
            plots.plot_variance_roc(proxy[0], proxy[2])
    assert plt.get_fignums() == before


def test_certified_ade_curve_keeps_its_axis_when_attacks_lie_far_beyond_the_grid():
    # issue 23 item 10: attack points at rho ~ 60 ran the x-axis to 60 and squeezed the certified
    # curve (rho 0-1) into a sliver, with the legend over the scatter
    radii = [0.0, 0.25, 0.5, 1.0]
    cad = np.tile(np.array([1.0, 1.2, 1.5, 2.5]), (6, 1))
    rho = np.array([0.1, 0.3, 0.8, 40.0, 60.0, np.inf])
    fig = plots.plot_certified_ade_curve(
        radii, cad, attack_points={"whitened_norm": rho, "ade": np.arange(6.0) + 1, "label": "adaptive"}
    )
    ax = fig.axes[0]
    x0, x1 = ax.get_xlim()
    assert x0 == 0 and x1 == pytest.approx(1.15)  # the curve spans 1 / 1.15 = 87% of its axis
    (median,) = [ln for ln in ax.get_lines() if ln.get_label().startswith("median certified ADE")]
    assert max(median.get_xdata()) / x1 > 0.85
    scatters = [c for c in ax.collections if isinstance(c, PathCollection)]
    near, far = scatters
    assert (
        near.get_label()
        == "adaptive (1 with infinite norm not shown; 2 beyond rho = 1.15 drawn at the edge (>))"
    )
    np.testing.assert_allclose(near.get_offsets()[:, 0], [0.1, 0.3, 0.8])
    np.testing.assert_allclose(far.get_offsets(), [[1.15, 4.0], [1.15, 5.0]])  # at the edge, their ADE kept
    legend = ax.get_legend()
    assert legend is not None and legend.get_bbox_to_anchor().y1 < ax.get_window_extent().y0 + 1  # below


def test_scene_legend_lists_only_what_is_in_view(run):
    scenes = run["scenes"]
    far = scenes.past.clone()
    others = [a for a in range(scenes.A) if a != int(scenes.target_index[0])]
    far[0, others] += 1000.0  # every other agent of scene 0 far outside the target's view
    import dataclasses

    fut = scenes.future.clone()
    fut[0, others] += 1000.0
    moved = dataclasses.replace(scenes, past=far, future=fut)
    labels = [t.get_text() for t in plots.plot_scene(moved, 0).axes[0].get_legend().get_texts()]
    assert "other agents (past / future)" not in labels and any(t.startswith("target past") for t in labels)
    labels = [t.get_text() for t in plots.plot_scene(scenes, 1).axes[0].get_legend().get_texts()]
    assert labels.count("other agents (past / future)") <= 1


def test_certified_accuracy_tolerances_are_where_the_bounds_are():
    from trajcert.studies.audit_figures import accuracy_tolerances

    cad = np.tile(np.array([3.0, 3.5, 4.5, np.inf]), (10, 1)) + np.linspace(0, 1, 10)[:, None]
    tols = accuracy_tolerances(cad)
    assert len(tols) == 3 and min(tols) >= 3.0 and max(tols) <= 5.5  # the fixed 0.5-2 m drew nothing
    fig = plots.plot_certified_accuracy([0.0, 0.25, 0.5, 1.0], cad, tolerances=tols)
    shares = [np.asarray(ln.get_ydata()) for ln in fig.axes[0].get_lines()]
    assert any(s.max() > 0 for s in shares)  # a curve that is not flat at 0
