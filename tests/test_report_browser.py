"""The audit report as a reader sees it in a real browser (issue 23, item 10).

A small real audit (two settings, constant-velocity model) is opened in headless Chromium. A copy of
the page gets one script that, after the page has loaded, measures what Chromium laid out (page
height, each image's rendered size, where each in-page link lands) and what it shows as text, and
writes that as JSON into the page; ``chromium --dump-dom`` returns it. The figures' own pixels are
read from the PNGs the page embeds (Chromium shows them 1:1; checked). Each check returns the
problems it finds, and every check is run once more on a deliberately broken copy of the report
(one mutation each) where it must find a problem: no assertion here is one that cannot fail.

Chromium is an optional system package (``apt-get install -y chromium``); without it (CI has none)
every test here is skipped.
"""

from __future__ import annotations

import base64
import io
import json
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.image import imread
from test_audit_report import TINY

from trajcert.cli import main
from trajcert.report.figure_base import TUBE_COLOR
from trajcert.report.figures import plot_certified_accuracy, plot_certified_ade_curve
from trajcert.report.tubes import plot_tube

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="no headless Chromium installed (apt-get install -y chromium)"
)

#: test_audit_report's tiny audit with a second setting (navigation by setting needs two)
CONFIG = TINY.replace("sigmas = [0.25]", "sigmas = [0.25, 0.5]")
assert CONFIG != TINY
SETTINGS = ("pos-0.25", "pos-0.5")
WINDOW = (1200, 900)  # --window-size; the page's viewport is somewhat smaller (measured, not assumed)

#: measured after the load event (images decoded): JSON in <pre id="__probe"> at the end of the body
PROBE = """
<script>
window.addEventListener('load', () => {
  const root = document.documentElement;
  const out = {height: root.scrollHeight, vw: innerWidth, vh: innerHeight,
               width: root.scrollWidth, max_scroll: root.scrollHeight - innerHeight, footer: '',
               cells: [], images: [], links: []};
  const footer = document.querySelector('footer');
  if (footer) out.footer = footer.innerText;
  for (const cell of document.querySelectorAll('td, th')) out.cells.push(cell.innerText);
  for (const img of document.images) {
    const r = img.getBoundingClientRect(), fig = img.closest('figure');
    out.images.push({id: fig ? fig.id : '', w: r.width, h: r.height, nw: img.naturalWidth, nh: img.naturalHeight});
  }
  for (const a of document.querySelectorAll('a[href^="#"]')) {
    const id = decodeURIComponent(a.getAttribute('href').slice(1)), target = document.getElementById(id);
    const link = {text: a.innerText, id: id, exists: target !== null};
    if (target) {
      location.hash = '#' + id;  // the browser's own jump to the fragment
      link.top = target.getBoundingClientRect().top;
      link.scroll = scrollY;
      scrollTo(0, 0);
    }
    out.links.push(link);
  }
  const pre = document.createElement('pre');
  pre.id = '__probe';
  pre.textContent = JSON.stringify(out);
  document.body.appendChild(pre);
});
</script>
"""


# ---------------------------------------------------------------------------------- the browser
def chromium(url: str, *args: str) -> str:
    """Headless Chromium on ``url`` with the window :data:`WINDOW` and ``args``; its stdout."""
    cmd = [
        str(CHROMIUM),
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--hide-scrollbars",
        f"--window-size={WINDOW[0]},{WINDOW[1]}",
        *args,
        url,
    ]
    return subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=180).stdout


def browse(html: str, tmp_path: Path, name: str = "page") -> dict[str, Any]:
    """What Chromium lays out and shows for the report text ``html`` (see :data:`PROBE`)."""
    page = tmp_path / f"{name}.html"
    page.write_text(html.replace("</body>", PROBE + "</body>"), encoding="utf-8")
    dom = chromium(page.as_uri(), "--virtual-time-budget=10000", "--dump-dom")
    m = re.search(r'<pre id="__probe">(.*?)</pre>', dom, re.S)
    assert m, f"the probe did not run: {dom[-500:]!r}"
    return json.loads(m.group(1).replace("&amp;", "&").replace("&lt;", "<").replace("&gt;", ">"))


def figure_png(html: str, figure_id: str) -> np.ndarray:
    """The PNG embedded in ``<figure id=figure_id>``, as an [H, W, 3] array in [0, 1]."""
    m = re.search(rf'<figure id="{re.escape(figure_id)}">\s*<img src="data:image/png;base64,([^"]+)"', html)
    assert m, f"no embedded PNG in figure {figure_id!r}"
    return imread(io.BytesIO(base64.b64decode(m.group(1))), format="png")[..., :3]


# ---------------------------------------------------------------------------------- pixel reading
def axes_frame(img: np.ndarray) -> tuple[int, int, int, int]:
    """(top, bottom, left, right) pixel rows / columns of the plot's frame: the black spines are the
    columns (left, right) and rows (top, bottom) with the most dark pixels (text and ticks have far
    fewer; markers drawn over a spine at the edge only shorten it a little)."""
    dark = img.max(axis=-1) < 0.5
    cols, rows = dark.sum(axis=0), dark.sum(axis=1)
    xs = np.flatnonzero(cols >= 0.6 * cols.max())
    ys = np.flatnonzero(rows >= 0.6 * rows.max())
    return int(ys.min()), int(ys.max()), int(xs.min()), int(xs.max())


def colour_mask(img: np.ndarray, colour: str, tol: float = 0.12) -> np.ndarray:
    return (np.abs(img - np.asarray(to_rgb(colour))) <= tol).all(axis=-1)


def certified_curve_problems(img: np.ndarray) -> list[str]:
    """The certified-ADE figure as a reader needs it: the plot is >= 300 px tall (its legend under
    it does not squeeze it), the median curve (TUBE_COLOR, opaque) spans most of the plot's width
    (>= 60%: the curve runs from rho = 0 to the largest grid radius, drawn at 1/1.15 of the axis),
    and the plotting area holds no text (legend under the axes, not over the
    attack scatter: legend text is the only dark ink a frame encloses, the data are coloured)."""
    top, bottom, left, right = axes_frame(img)
    problems = []
    if right - left < 0.4 * img.shape[1] or bottom - top < 0.3 * img.shape[0]:
        problems.append(f"no plot frame found (rows {top}-{bottom}, columns {left}-{right})")
        return problems
    inner = img[top + 3 : bottom - 2, left + 3 : right - 2]
    if bottom - top < 300:  # at the report's 110 dpi: ~2.7 inches on screen
        problems.append(f"the plot is {bottom - top} px tall (< 300: squeezed by its legend?)")
    cols = np.flatnonzero(colour_mask(inner, TUBE_COLOR).any(axis=0))
    span = (cols.max() - cols.min()) / inner.shape[1] if cols.size else 0.0
    if span < 0.6:
        problems.append(f"the certified curve spans {span:.0%} of its axis width (< 60%)")
    ink = int((inner.max(axis=-1) < 0.25).sum())
    if ink > 30:
        problems.append(f"{ink} pixels of text inside the plotting area (a legend over the data?)")
    return problems


def accuracy_problems(img: np.ndarray) -> list[str]:
    """The certified-accuracy panel is not empty: some tolerance's line runs above share 0.1 over at
    least a fifth of the plot's width (coloured pixels above the bottom tenth of the frame in >= 20%
    of its columns); and no legend inside the frame covers the lines (no text ink there)."""
    top, bottom, left, right = axes_frame(img)
    inner = img[top + 3 : bottom - 2, left + 3 : right - 2]
    coloured = (inner.max(axis=-1) - inner.min(axis=-1)) > 0.35  # saturated: the curves, not grey/black
    above = coloured[: int(0.9 * inner.shape[0])].any(axis=0).mean()
    problems = []
    if above < 0.2:
        problems.append(
            f"the certified-accuracy panel is empty: lines above share 0.1 in {above:.0%} of its width"
        )
    ink = int((inner.max(axis=-1) < 0.25).sum())
    if ink > 30:
        problems.append(f"{ink} pixels of text inside the plotting area (a legend over the lines?)")
    return problems


def legend_box_inside(inner: np.ndarray) -> bool:
    """Whether a framed legend lies inside the plotting area ``inner`` [h, w, 3]: matplotlib's legend
    edge (grey 0.8 at alpha 0.8: 0.87 on white) as a horizontal run >= 100 px (grid lines, 0.91, differ)."""
    edge = (np.abs(inner - 0.87) <= 0.015).all(axis=-1)
    run = np.zeros(edge.shape[0], dtype=int)
    best = 0
    for j in range(edge.shape[1]):
        run = np.where(edge[:, j], run + 1, 0)
        best = max(best, int(run.max()))
    return best >= 100


def scene_problems(img: np.ndarray) -> list[str]:
    """A worst scene shows its target, not a map: no legend box inside the plot, and the coloured
    drawing other than the ego's (the target's tube, even faintly tinted, its past, the attack and
    the predictions) spans >= 30% of the plot's width or height (issue 23 saw the ego's 40 m path
    squeeze the target into a few pixels, under a legend inside the axes)."""
    top, bottom, left, right = axes_frame(img)
    inner = img[top + 3 : bottom - 2, left + 3 : right - 2]
    problems = []
    if legend_box_inside(inner):
        problems.append("a legend box inside the scene's plot")
    r, g, b = inner[..., 0], inner[..., 1], inner[..., 2]
    saturated = (inner.max(axis=-1) - inner.min(axis=-1)) > 0.35
    tinted = (b - g > 0.02) & (r - g > 0.01)  # the tube's translucent purple boxes
    olive = (np.abs(r - g) < 0.08) & (
        b < r - 0.2
    )  # the ego (tubes.EGO_COLOR, tab:olive) and its antialiased edges
    ys, xs = np.nonzero((saturated | tinted) & ~olive)
    if not xs.size:
        return [*problems, "the scene shows no target"]
    share = max((xs.max() - xs.min()) / inner.shape[1], (ys.max() - ys.min()) / inner.shape[0])
    if share < 0.3:
        problems.append(f"the target's drawing spans {share:.0%} of the scene's frame (< 30%)")
    return problems


def scene_pngs(html: str) -> list[np.ndarray]:
    """The worst scenes' embedded PNGs."""
    section = re.search(r'<section id="worst-scenes">.*?</section>', html, re.S)
    assert section
    found = re.findall(r'<img src="data:image/png;base64,([^"]+)"', section.group(0))
    return [imread(io.BytesIO(base64.b64decode(b)), format="png")[..., :3] for b in found]


# ---------------------------------------------------------------------------------- page checks
def text_problems(probe: dict[str, Any]) -> list[str]:
    """No table cell shows Python's ``nan`` / ``None`` (or ``NaN`` / ``null``)."""
    bad = [c for c in probe["cells"] if re.search(r"\b(nan|NaN|None|null)\b", c)]
    return [f"table cells show {bad[:5]}"] if bad else []


def footer_problems(probe: dict[str, Any]) -> list[str]:
    """The footer names trajcert's version (digits) and the seed."""
    footer = probe["footer"]
    if not re.search(r"Generated by trajcert \d+\.\d+", footer) or "seed" not in footer:
        return [f"footer {footer!r} names no trajcert version or no seed"]
    return []


def navigation_problems(probe: dict[str, Any], settings: tuple[str, ...]) -> list[str]:
    """Every in-page link has its target and the browser's jump puts the target at the top of the
    screen (or scrolls to the end of the page where the target is on its last screen); each
    setting's certified-ADE figure is one such link."""
    problems = []
    for link in probe["links"]:
        if not link["exists"]:
            problems.append(f"link {link['text']!r} points to a missing #{link['id']}")
        elif abs(link["top"]) > 2 and abs(link["scroll"] - probe["max_scroll"]) > 2:
            problems.append(f"link {link['text']!r} lands {link['top']:.0f} px from the top of the screen")
    ids = {link["id"] for link in probe["links"] if link["exists"]}
    for s in settings:
        slug = re.sub(r"[^A-Za-z0-9_-]+", "-", f"certified_ade_{s}")
        if f"figure-{slug}" not in ids:
            problems.append(f"no link jumps to setting {s}'s certified-ADE figure")
    return problems


def layout_problems(probe: dict[str, Any], n_settings: int) -> list[str]:
    """Every image fits one screen (width and height), no figure is squeezed below 90% of its
    natural width, the page never scrolls sideways (a row of links that cannot wrap did), and it is
    at most 9 screens per audited setting plus 9 for the rest."""
    problems = []
    for im in probe["images"]:
        if im["w"] > probe["vw"] or im["h"] > probe["vh"]:
            problems.append(
                f"image {im['id'] or '(scene)'} is {im['w']:.0f}x{im['h']:.0f} px, larger than the screen"
            )
        if im["nw"] and im["w"] < 0.9 * im["nw"]:
            problems.append(f"image {im['id']} shown at {im['w']:.0f} of its {im['nw']} px")
    if probe["width"] > probe["vw"]:
        problems.append(f"the page is {probe['width']} px wide: it scrolls sideways (> {probe['vw']})")
    screens = probe["height"] / probe["vh"]
    if screens > 9 * (n_settings + 1):
        problems.append(f"the page is {screens:.1f} screens long (> 9 per setting + 9)")
    return problems


# ---------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, dict[str, Any], Path]:
    """The report of a small real audit (two settings), what Chromium shows of it, and its path."""
    tmp = tmp_path_factory.mktemp("browser")
    cfg = tmp / "audit.toml"
    cfg.write_text(CONFIG)
    code = main(["audit", "--config", str(cfg), "--out", str(tmp / "out"), "--quiet"])
    assert code in (0, 1)
    path = tmp / "out" / "report.html"
    html = path.read_text(encoding="utf-8")
    return html, browse(html, tmp), path


def _png(fig: Figure) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _swap_figure(html: str, figure_id: str, fig: Figure) -> str:
    pattern = rf'(<figure id="{re.escape(figure_id)}">\s*<img src="data:image/png;base64,)[^"]+'
    out, n = re.subn(pattern, lambda m: m.group(1) + _png(fig), html)
    assert n == 1
    return out


def _broken_curves() -> tuple[Figure, Figure]:
    """The two failures issue 23 saw: an x-axis run to rho = 60 by far attack points, and a legend
    drawn over the scatter."""
    radii = np.array([0.0, 0.25, 0.5])
    bounds = np.array([[1.0, 1.5, 2.0], [1.2, 1.7, 2.4], [0.9, 1.4, 1.9]])
    points = {"whitened_norm": np.array([0.1, 0.3, 0.45]), "ade": np.array([0.5, 0.9, 1.1]), "label": "pgd"}
    wide = plot_certified_ade_curve(radii, bounds, attack_points=points)
    wide.axes[0].set_xlim(0, 60)
    legend_over = plot_certified_ade_curve(radii, bounds, attack_points=points)
    legend_over.axes[0].legend(loc="center", fontsize=8)
    return wide, legend_over


# ---------------------------------------------------------------------------------- tests
def test_the_certified_ade_curve_spans_its_axis_and_no_legend_covers_the_attacks(report) -> None:
    html, probe, _ = report
    for s in SETTINGS:
        fid = "figure-" + re.sub(r"[^A-Za-z0-9_-]+", "-", f"certified_ade_{s}")
        shown = next(im for im in probe["images"] if im["id"] == fid)
        assert shown["w"] >= 0.95 * shown["nw"], (
            "the figure is scaled: its pixels are not what the reader sees"
        )
        assert certified_curve_problems(figure_png(html, fid)) == [], s
    # mutations: the report with each of the two broken drawings in place of the first setting's
    # figure; the same reading must fail, each for its own reason
    fid = "figure-certified_ade_pos-0-25"
    wide, legend_over = _broken_curves()
    assert any("spans" in p for p in certified_curve_problems(figure_png(_swap_figure(html, fid, wide), fid)))
    assert any(
        "text inside" in p
        for p in certified_curve_problems(figure_png(_swap_figure(html, fid, legend_over), fid))
    )
    squeezed, _ = _broken_curves()
    squeezed.axes[0].set_xlim(0, 0.55)  # a good axis, but a figure too short for its legend
    squeezed.set_size_inches(6.4, 4.0)
    problems = certified_curve_problems(figure_png(_swap_figure(html, fid, squeezed), fid))
    assert problems and all("px tall" in p for p in problems), problems


def test_certified_accuracy_panels_are_not_empty(report) -> None:
    html, _, _ = report
    for s in SETTINGS:
        fid = "figure-" + re.sub(r"[^A-Za-z0-9_-]+", "-", f"certified_accuracy_{s}")
        assert accuracy_problems(figure_png(html, fid)) == [], s
    # mutation: the tolerances issue 23 saw (0.5-2 m, every bound larger): an empty panel
    empty = plot_certified_accuracy(np.array([0.0, 0.25, 0.5]), np.full((4, 3), 5.0), tolerances=(0.5, 1.0))
    fid = "figure-certified_accuracy_pos-0-25"
    assert any("empty" in p for p in accuracy_problems(figure_png(_swap_figure(html, fid, empty), fid)))
    # mutation: the legend inside the axes, where issue 23 saw it ('best' placed it over the lines)
    inside = plot_certified_accuracy(
        np.array([0.0, 0.25, 0.5]), np.array([[0.3, 0.6, 0.9]] * 4), tolerances=(0.5, 1.0)
    )
    inside.axes[0].legend(loc="best", fontsize=8)
    assert any(
        "text inside" in p for p in accuracy_problems(figure_png(_swap_figure(html, fid, inside), fid))
    )


def test_no_table_shows_nan_or_none_and_the_footer_names_the_version(report, tmp_path) -> None:
    html, probe, _ = report
    assert text_problems(probe) == []
    assert footer_problems(probe) == []
    broken = html.replace("<td", "<td>nan</td><td", 1)
    broken = re.sub(
        r"<footer>.*?</footer>", "<footer>Generated by trajcert  on not recorded</footer>", broken
    )
    seen = browse(broken, tmp_path, "broken")
    assert text_problems(seen) != [] and footer_problems(seen) != []


def test_every_link_jumps_to_its_target_and_each_setting_is_one_click_away(report, tmp_path) -> None:
    html, probe, _ = report
    assert len(probe["links"]) >= 8 + len(SETTINGS) * 4  # the sections' and every figure's links
    assert navigation_problems(probe, SETTINGS) == []
    scene_links = [link for link in probe["links"] if link["id"].startswith("scene-")]
    assert len(scene_links) == len(scene_pngs(html)) == len(SETTINGS)  # worst_scenes = 1 per setting
    assert {
        s for s in SETTINGS if any(link["text"].startswith(f"{s}: scene") for link in scene_links)
    } == set(SETTINGS)
    # mutation: the second setting's certified-ADE figure loses its id (its link goes nowhere)
    broken = html.replace('<figure id="figure-certified_ade_pos-0-5">', "<figure>", 1)
    assert any("pos-0.5" in p for p in navigation_problems(browse(broken, tmp_path, "nav"), SETTINGS))


def test_every_figure_fits_one_screen_and_the_page_length_is_bounded(report, tmp_path) -> None:
    html, probe, _ = report
    assert layout_problems(probe, len(SETTINGS)) == []
    # mutation 1: figures forced to twice the screen's width (their aspect kept: taller than it too)
    broken = html.replace("</style>", "figure img { width: 2400px; max-width: none; }\n</style>", 1)
    problems = layout_problems(browse(broken, tmp_path, "wide"), len(SETTINGS))
    assert any("larger than the screen" in p for p in problems)
    # mutation: the links joined without spaces, as they were (nowrap links that cannot wrap)
    problems = layout_problems(browse(html.replace("</a> <a", "</a><a"), tmp_path, "nowrap"), len(SETTINGS))
    assert any("sideways" in p for p in problems), problems
    # mutation 2: the figures section repeated (the page grows by as many screens)
    figures = re.search(r'<section id="figures">.*?</section>', html, re.S)
    assert figures
    broken = html.replace(figures.group(0), figures.group(0) * 3, 1)
    problems = layout_problems(browse(broken, tmp_path, "long"), len(SETTINGS))
    assert any("screens long" in p for p in problems)


def test_the_first_screen_shows_the_verdict_not_the_configuration(report, tmp_path) -> None:
    """The first screen (a screenshot) holds the verdict badge (PASS green / FAIL red) and the
    findings' text, not the configuration's grey block (a report that opens with its configuration
    has rows of more than 90% grey there)."""
    html, _, path = report

    def problems(page: Path) -> list[str]:
        shot = tmp_path / "first_screen.png"
        chromium(page.as_uri(), f"--screenshot={shot}")
        img = imread(shot)[..., :3]  # [900, 1200, 3] in [0, 1]
        assert img.shape[:2] == (WINDOW[1], WINDOW[0])
        out = []
        top = img[:300]
        badge = max(_share((0xD8, 0xF5, 0xD8), top), _share((0xFB, 0xDA, 0xDA), top))  # .pass / .fail
        if badge <= 1e-4:
            out.append("no verdict badge on the first screen")
        grey = (np.abs(img * 255 - 0xF5) <= 3).all(axis=-1)  # the configuration's <pre> background
        if grey.mean(axis=1).max() >= 0.5:
            out.append("the configuration block is on the first screen")
        if (img.mean(axis=-1) < 0.5).mean() <= 0.01:  # dark pixels: the findings' text
            out.append("no text on the first screen")
        return out

    assert problems(path) == []
    # mutation: the configuration moved to the top of the page, in place of the verdict and findings
    config = re.search(r'<section id="configuration">.*?</section>', html, re.S)
    findings = re.search(r'<section id="findings">.*?</section>', html, re.S)
    assert config and findings
    broken = tmp_path / "config_first.html"
    opened = config.group(0).replace("<details>", "<details open>")  # unfolded, as it was before
    broken.write_text(html.replace(findings.group(0), opened, 1), encoding="utf-8")
    assert {"no verdict badge on the first screen", "the configuration block is on the first screen"} <= set(
        problems(broken)
    )


def _share(rgb: tuple[int, int, int], region: np.ndarray) -> float:
    return float((np.abs(region * 255 - np.asarray(rgb)) <= 3).all(axis=-1).mean())


def test_the_worst_scenes_show_their_target_not_the_egos_whole_path(report, tmp_path) -> None:
    html, _, _ = report
    scenes = scene_pngs(html)
    assert scenes and all(scene_problems(img) == [] for img in scenes)
    # mutation: a scene drawn at the whole ego path's scale (the view before the fix): a 1 m target
    # near the origin, an ego 40 m away
    from test_tubes import _cert

    from trajectories.scene import Scenes

    past = np.zeros((1, 2, 4, 2))
    past[0, 1, :, 0] = np.linspace(0, 1, 4)
    future = np.zeros((1, 2, 3, 2))
    future[0, 1, :, 0] = 1 + np.linspace(0.3, 1, 3)
    sc = Scenes(past=past, future=future, dt=0.1, target=1, ego=0, scene_id=np.arange(1))
    centre = future[:, 1]
    cert = _cert((centre - 0.3)[:, None], (centre + 0.3)[:, None], radii=[0.5])
    ego = np.stack([np.linspace(-40, -30, 3), np.full(3, -2.0)], -1)[None]
    fig = plot_tube(sc, 0, cert, ego_future=ego, r_ego=1.0)
    assert scene_problems(_rgb(fig)) == []  # the view the report draws
    fig.axes[0].update_datalim(ego[0])  # the whole ego path in view, as before the fix
    fig.axes[0].autoscale_view()
    assert any("spans" in p for p in scene_problems(_rgb(fig)))
    # mutation: the legend inside the axes, as the worst scenes had it ('best' placed it over the data)
    fig = plot_tube(sc, 0, cert, ego_future=ego, r_ego=1.0)
    fig.axes[0].legend(fontsize=7, loc="best")
    assert "a legend box inside the scene's plot" in scene_problems(_rgb(fig))


def _rgb(fig: Figure) -> np.ndarray:
    return imread(io.BytesIO(base64.b64decode(_png(fig))), format="png")[..., :3]
