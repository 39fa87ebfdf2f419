"""The audit's HTML report: valid, self-contained, complete and escaped (issue 6, item 4)."""

from __future__ import annotations

import base64
import html
import re

import html5lib
import numpy as np
import pytest
import torch
from matplotlib.figure import Figure

from trajcert.report import figures as plots
from trajcert.report import html as report
from trajectories.predictors.constant_velocity import ConstantVelocity
from trajectories.scene import Scenes

NS = "{http://www.w3.org/1999/xhtml}"
MALICIOUS = "name = \"</pre><script>alert('x')</script><img src=https://evil.example/x.png>\" # & <b>"
SECTIONS = ("findings", "gate", "summary", "figures", "worst-scenes", "glossary", "configuration", "versions")


def _scenes(B: int = 3, H: int = 8, T: int = 6) -> Scenes:
    g = torch.Generator().manual_seed(1)
    t = torch.arange(H + T, dtype=torch.float32) * 0.1
    tar = torch.stack([4 * t, 0.3 * t**2], -1) + 0.05 * torch.randn(B, H + T, 2, generator=g)
    ego = torch.stack([15 - 6 * t, torch.full_like(t, 2.0)], -1).expand(B, -1, -1)
    traj = torch.stack([ego, tar], 1)
    return Scenes(
        past=traj[:, :, :H], future=traj[:, :, H:], dt=0.1, target=1, ego=0, agent_names=("ego", "tar")
    )


@pytest.fixture(scope="module")
def parts():
    scenes = _scenes()
    cv = ConstantVelocity(spread=0.4)
    g = torch.Generator().manual_seed(0)
    draws = cv.sample(scenes, 16, generator=g)  # [B, K, T, 2]
    u = draws.var(dim=1).sum(-1).mean(-1).numpy()
    err = torch.linalg.vector_norm(draws.mean(1) - scenes.target_future, dim=-1).mean(-1).numpy()
    figs = {
        "scene": plots.plot_scene(scenes, 0, base_pred=draws[0]),
        "variance": plots.plot_variance_vs_error(u, err),
    }
    gates = [
        {
            "name": "certified_ade_at_rho_0.5",
            "comparison": "<=",
            "threshold": 2.0,
            "value": 1.25,
            "passed": True,
        },
        {
            "name": "abstention_rate",
            "comparison": "<=",
            "threshold": 0.1,
            "value": 0.4,
            "passed": False,
            "description": "share of scenes without a certificate <b>",
        },
    ]
    return {"figs": figs, "gates": gates, "u": u, "err": err}


def _render(parts, tmp_path, **overrides):
    figs, gates, u, err = parts["figs"], parts["gates"], parts["u"], parts["err"]
    png = report.save_figures({"variance_png": figs["variance"]}, tmp_path)["variance_png"]
    kwargs = dict(  # noqa: C408 (keyword arguments of render_report)
        title="audit <of> model & co",
        config_text=MALICIOUS,
        gate_results=gates,
        tables={
            "attacks <table>": [
                {"attack": "transfer", "ade": 1.5, "rate": 0.97},
                {"attack": "adaptive", "ade": float("inf"), "extra": "<i>x</i>"},
            ]
        },
        worst_scenes=[
            {"title": "scene 0 <worst>", "figure": figs["scene"], "details": {"ade": float(err[0])}}
        ],
        captions={"scene": "a scene <with> tube", "from_file": "loaded from a PNG file"},
        findings=["Smoothing is worse than no smoothing <here>.", "The proxy is no better than chance."],
        glossary={"rho": "a whitened radius", "<term>": "escaped & shown"},
        extra_configs={"model <training> config": '{"epochs": 8}'},
        seed=123,
        date="2024-01-02T03:04:05+00:00",
    )
    kwargs.update(overrides)
    return report.render_report(
        {"n_scenes": 3, "mean u": np.float32(u.mean()), "note": "<ok>", "rates": torch.tensor([0.5, 1.0])},
        {"scene": figs["scene"], "from_file": png, "from bytes <raw>": png.read_bytes()},
        **kwargs,
    )


@pytest.fixture(scope="module")
def rendered(parts, tmp_path_factory):
    return _render(parts, tmp_path_factory.mktemp("report"))


def test_report_is_valid_self_contained_and_escaped(rendered):
    text = rendered
    # strict html5lib raises on any parse error
    tree = html5lib.HTMLParser(strict=True, namespaceHTMLElements=True).parse(text)

    ids = {el.get("id") for el in tree.iter() if el.get("id")}
    for section in SECTIONS:
        assert section in ids, f"section {section!r} missing"
    assert tree.find(f".//{NS}footer") is not None

    # every image is an embedded PNG; no external reference anywhere
    imgs = list(tree.iter(f"{NS}img"))
    assert len(imgs) == 4  # three figures + one worst scene
    for img in imgs:
        src = img.get("src")
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1]).startswith(b"\x89PNG\r\n\x1a\n")
    for el in tree.iter():
        for attr in ("src", "href"):
            value = el.get(attr)
            if value is not None:
                assert not re.match(r"\s*(https?:)?//", value, re.IGNORECASE), f"external reference {value!r}"
    assert not list(tree.iter(f"{NS}script"))
    assert not list(tree.iter(f"{NS}link"))
    assert "https://" not in text.replace(
        html.escape(MALICIOUS, quote=True), ""
    )  # only inside the config text

    # the malicious config is shown verbatim as text, not as markup
    pre = tree.find(f".//{NS}section[@id='configuration']//{NS}pre")
    assert pre.text == MALICIOUS
    assert "<script>" not in text and "&lt;script&gt;" in text
    assert tree.find(f".//{NS}title").text == "audit <of> model & co"


def test_gate_table_and_tables(parts, rendered):
    text = rendered
    tree = html5lib.HTMLParser(strict=True, namespaceHTMLElements=True).parse(text)
    gate = tree.find(f".//{NS}section[@id='gate']")
    rows = gate.findall(f".//{NS}tbody/{NS}tr")
    assert len(rows) == 2
    cells = [[("".join(td.itertext()), td.get("class")) for td in row] for row in rows]
    assert cells[0][0][0] == "certified_ade_at_rho_0.5"
    assert cells[0][1] == ("measured 1.25, allowed <= 2: PASS", "pass")
    assert cells[1][1] == ("measured 0.4, allowed <= 0.1: FAIL", "fail")
    assert cells[1][2][0] == "share of scenes without a certificate <b>"
    # overall verdict
    verdict = [s for s in tree.iter(f"{NS}span") if "verdict" in (s.get("class") or "")]
    assert len(verdict) == 1 and verdict[0].text.startswith("FAIL") and "fail" in verdict[0].get("class")
    all_pass = report.render_report({}, {}, gate_results=[dict(parts["gates"][0])])
    assert 'class="verdict pass">PASS<' in all_pass

    summary = tree.find(f".//{NS}section[@id='summary']")
    tables = summary.findall(f".//{NS}table")
    assert len(tables) == 2  # summary key/value + one table
    head = ["".join(th.itertext()) for th in tables[1].findall(f".//{NS}thead//{NS}th")]
    assert head == ["attack", "ade", "rate", "extra"]
    body = [["".join(td.itertext()) for td in tr] for tr in tables[1].findall(f".//{NS}tbody/{NS}tr")]
    assert body == [["transfer", "1.5", "0.97", ""], ["adaptive", "\u221e", "", "<i>x</i>"]]
    assert [h.text for h in summary.findall(f"{NS}h3")] == ["attacks <table>"]

    captions = [c.text for c in tree.find(f".//{NS}section[@id='figures']").iter(f"{NS}figcaption")]
    assert captions == ["a scene <with> tube", "loaded from a PNG file", "from bytes <raw>"]
    figure_ids = [f.get("id") for f in tree.find(f".//{NS}section[@id='figures']").iter(f"{NS}figure")]
    assert figure_ids == ["figure-scene", "figure-from_file", "figure-from-bytes-raw"]
    kv = {th.text: td for th, td in zip(tables[0].iter(f"{NS}th"), tables[0].iter(f"{NS}td"))}
    assert kv["mean u"].get("class") == "num" and float(kv["mean u"].text) == pytest.approx(
        float(parts["u"].mean()), rel=1e-3
    )
    assert kv["rates"].text == "[0.5, 1.0]" and kv["note"].text == "<ok>"
    versions = tree.find(f".//{NS}section[@id='versions']")
    names = [th.text for th in versions.iter(f"{NS}th")]
    assert names == ["python", "torch", "numpy", "scipy", "statsmodels", "matplotlib", "cvxpy", "trajcert"]
    footer = "".join(tree.find(f".//{NS}footer").itertext())
    assert "2024-01-02T03:04:05+00:00" in footer and "seed 123" in footer


def test_report_is_reproducible_and_written(parts, rendered, tmp_path):
    assert _render(parts, tmp_path) == rendered  # fixed date and seed: byte-identical
    figs = parts["figs"]
    path = report.write_report(
        tmp_path / "out" / "report.html",
        {"k": 1},
        {"scene": figs["scene"]},
        config_text="x = 1",
        date="today",
    )
    text = path.read_text(encoding="utf-8")
    html5lib.HTMLParser(strict=True).parse(text)
    assert 'id="worst-scenes"' in text and "No thresholds configured" in text


def test_software_versions_and_figure_helpers(parts, tmp_path):
    versions = report.software_versions()
    assert list(versions) == ["python", *report.SOFTWARE]
    assert versions["numpy"] == np.__version__ and versions["torch"] == torch.__version__
    fig = parts["figs"]["scene"]
    png = report.figure_to_png_bytes(fig)
    assert png.startswith(b"\x89PNG") and png == report.figure_to_png_bytes(fig)
    paths = report.save_figures(parts["figs"], tmp_path / "figs")
    assert sorted(p.name for p in paths.values()) == ["scene.png", "variance.png"]
    with pytest.raises(ValueError, match="figure name"):
        report.save_figures({"../escape": fig}, tmp_path)
    with pytest.raises(ValueError, match="PNG"):
        report.render_report({}, {"f": b"GIF89a not a png"})
    with pytest.raises(ValueError, match="does not exist"):
        report.render_report({}, {"f": tmp_path / "missing.png"})
    with pytest.raises(ValueError, match=r"gate_results\[0\].*passed"):
        report.render_report(
            {}, {}, gate_results=[{"name": "x", "comparison": "<=", "threshold": 1, "value": 2}]
        )
    with pytest.raises(ValueError, match="captions for unknown figures"):
        report.render_report({}, {}, captions={"nope": "x"})
    assert isinstance(fig, Figure)


def test_verdict_and_findings_come_first_configuration_last(rendered):
    tree = html5lib.HTMLParser(strict=True, namespaceHTMLElements=True).parse(rendered)
    order = [el.get("id") for el in tree.iter(f"{NS}section")]
    assert order == list(SECTIONS)
    body = tree.find(f".//{NS}body")
    seen = [
        el
        for el in body.iter()
        if el.get("id") in ("findings", "configuration") or "verdict" in (el.get("class") or "")
    ]
    assert [el.get("id") or "verdict" for el in seen] == ["findings", "verdict", "configuration"]
    items = ["".join(li.itertext()) for li in tree.find(f".//{NS}section[@id='findings']").iter(f"{NS}li")]
    assert items == ["Smoothing is worse than no smoothing <here>.", "The proxy is no better than chance."]
    glossary = tree.find(f".//{NS}section[@id='glossary']")
    assert [dt.text for dt in glossary.iter(f"{NS}dt")] == ["rho", "<term>"]
    assert [dd.text for dd in glossary.iter(f"{NS}dd")] == ["a whitened radius", "escaped & shown"]
    config = tree.find(f".//{NS}section[@id='configuration']")
    assert [h.text for h in config.iter(f"{NS}h3")] == ["model <training> config"]
    assert [pre.text for pre in config.iter(f"{NS}pre")][1] == '{"epochs": 8}'
    # reference material: each text folded (one click opens it), its lines counted
    folds = list(config.iter(f"{NS}details"))
    assert len(folds) == 2 and all(d.get("open") is None for d in folds)
    assert [d.find(f"{NS}summary").text for d in folds][1] == "model <training> config (1 lines)"


def test_cells_without_a_value_show_a_dash_never_nan_or_none():
    """Issue 23 item 10: a table cell holding NaN or None shows the glossary's dash (no value), an
    infinity shows as ∞; the summary's key-value table likewise."""
    page = report.render_report(
        {"bound": float("nan"), "seed": None},
        {},
        tables={"t": [{"rate": float("nan"), "s.e.": None, "bound": float("-inf"), "n": 0}]},
    )
    tree = html5lib.HTMLParser(strict=True, namespaceHTMLElements=True).parse(page)
    cells = ["".join(td.itertext()) for td in tree.iter("{http://www.w3.org/1999/xhtml}td")]
    assert cells[:6] == [report.NO_VALUE, report.NO_VALUE, report.NO_VALUE, report.NO_VALUE, "-\u221e", "0"]
    assert not re.search(r"\b(nan|None)\b", " ".join(cells[:6]))
