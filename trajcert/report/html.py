"""The audit's HTML report (issue 6, item 4): one self-contained file, figures embedded.

:func:`render_report` returns one HTML5 document with inline CSS, every image embedded as a
base64 PNG ``data:`` URI and no script, stylesheet, font or image fetched from anywhere (no
``http(s)`` URL in any ``src`` or ``href``). Every piece of text that goes in (configuration,
names, table cells, captions) is HTML-escaped, so a config value such as ``<script>`` shows as
text. Sections, each with a stable ``id``:

``findings``       the verdict and the findings in plain words (first: what a reader needs)
``gate``           the deployment gate, one row per threshold: "measured 2.79x clean ADE, allowed <= 2x clean ADE: FAIL"
``summary``        the headline numbers (key -> value) and the summary tables
``figures``        the figures with captions
``worst-scenes``   the worst scenes, each with its details and scene plot (one link per scene)
``glossary``       every term the report uses, explained
``configuration``  the configuration actually used, verbatim (at the end and folded: it is reference material)
``versions``       the software versions (:func:`software_versions`)

and a footer with the date and the seed (pass ``date`` explicitly for a byte-identical report).
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import importlib.metadata
import io
import json
import math
import platform
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure

from trajcert.report.findings import gate_row_text

__all__ = [
    "GATE_KEYS",
    "NO_VALUE",
    "SOFTWARE",
    "figure_to_png_bytes",
    "render_report",
    "save_figures",
    "software_versions",
    "write_report",
]

#: keys every gate result must provide (a Mapping or an object with these attributes)
GATE_KEYS = ("name", "comparison", "threshold", "value", "passed")
#: distributions listed by :func:`software_versions` (python is added first)
SOFTWARE = ("torch", "numpy", "scipy", "statsmodels", "matplotlib", "cvxpy", "trajcert")

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")

_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 2em auto;
       max-width: 1100px; padding: 0 1em; color: #222; line-height: 1.4; }
h1 { border-bottom: 2px solid #444; padding-bottom: .2em; }
h2 { border-bottom: 1px solid #bbb; padding-bottom: .15em; margin-top: 2em; }
nav a { margin-right: 1em; white-space: nowrap; }
details > summary { cursor: pointer; color: #0645ad; margin: .4em 0; }
pre.config { background: #f5f5f5; border: 1px solid #ddd; padding: .8em; overflow-x: auto; font-size: 90%; }
table { border-collapse: collapse; margin: .6em 0 1.2em 0; font-size: 90%; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: left; vertical-align: top; }
th { background: #eee; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
.pass { background: #d8f5d8; color: #135e13; font-weight: bold; }
.fail { background: #fbdada; color: #8b1010; font-weight: bold; }
.verdict { display: inline-block; padding: .3em .8em; border-radius: .3em; font-size: 110%; }
figure { margin: 1em 0 2em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #ddd; }
figcaption { font-size: 90%; color: #444; margin-top: .3em; }
ul.findings li { margin-bottom: .4em; }
dl.glossary dt { font-weight: bold; margin-top: .4em; }
dl.glossary dd { margin-left: 1.5em; }
.scene-body { display: flex; flex-wrap: wrap; gap: 0 1em; align-items: flex-start; }
.scene-body figure { margin-top: .6em; flex: 1 1 600px; min-width: 0; }
footer { margin-top: 3em; border-top: 1px solid #bbb; padding-top: .5em; font-size: 85%; color: #555; }
""".strip()


# ---------------------------------------------------------------------------------- figures
def figure_to_png_bytes(fig: Figure, *, dpi: int = 110) -> bytes:
    """The figure rendered as PNG bytes (tight bounding box); the figure itself is unchanged."""
    if not isinstance(fig, Figure):
        raise ValueError(
            f"report.figure_to_png_bytes: expected a matplotlib Figure, got {type(fig).__name__}"
        )
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight", metadata={"Software": None})
    return buf.getvalue()


def save_figures(figs: Mapping[str, Figure], directory: str | Path, *, dpi: int = 110) -> dict[str, Path]:
    """Write each figure as ``directory/<name>.png``; returns name -> path.

    Names must be plain file stems (letters, digits, ``_ . -``), so nothing is written outside
    ``directory``.
    """
    out_dir = Path(directory)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    for name, fig in figs.items():
        if not _SAFE_NAME.match(str(name)):
            raise ValueError(
                f"report.save_figures: figure name {name!r}: expected letters, digits, '_', '.', '-'"
            )
        path = out_dir / f"{name}.png"
        path.write_bytes(figure_to_png_bytes(fig, dpi=dpi))
        paths[str(name)] = path
    return paths


def _png_bytes(item: Any, where: str) -> bytes:
    """PNG bytes of a Figure, a path to a PNG file, or PNG bytes."""
    if isinstance(item, Figure):
        return figure_to_png_bytes(item)
    if isinstance(item, (bytes, bytearray)):
        data = bytes(item)
    elif isinstance(item, (str, Path)):
        path = Path(item)
        if not path.is_file():
            raise ValueError(f"report: {where}: image file {str(path)!r} does not exist")
        data = path.read_bytes()
    else:
        raise ValueError(
            f"report: {where}: expected a matplotlib Figure, a PNG path or PNG bytes, "
            f"got {type(item).__name__}"
        )
    if not data.startswith(_PNG_MAGIC):
        raise ValueError(f"report: {where}: expected PNG data (only PNG images are embedded)")
    return data


def _img(item: Any, alt: str, where: str, cache: dict[int, bytes] | None = None) -> str:
    """An <img> with the PNG as a base64 data URI; ``cache`` renders a Figure used twice only once."""
    if cache is not None and isinstance(item, Figure):
        if id(item) not in cache:
            cache[id(item)] = _png_bytes(item, where)
        png = cache[id(item)]
    else:
        png = _png_bytes(item, where)
    data = base64.b64encode(png).decode("ascii")
    return f'<img src="data:image/png;base64,{data}" alt="{_e(alt)}">'


# ---------------------------------------------------------------------------------- text
def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _slug(x: Any) -> str:
    """An id-safe form of a name (letters, digits, ``-``, ``_``)."""
    return re.sub(r"[^A-Za-z0-9_-]+", "-", str(x)).strip("-") or "x"


def _plain(value: Any) -> Any:
    """Tensors and numpy values as Python scalars / lists."""
    if hasattr(value, "detach"):
        value = value.detach().cpu()
        return value.item() if value.numel() == 1 else value.tolist()
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return value.tolist()
    return value


#: a table cell without a value (NaN or None: nothing to measure there, e.g. no attacked scene inside the
#: radius grid); the glossary's entry of the same name says so
NO_VALUE = "\u2014"


def _fmt(value: Any) -> str:
    """A cell's text: floats to 4 significant digits, NaN / None as :data:`NO_VALUE` (a reader never
    sees Python's ``nan`` / ``None``), infinities as ``∞`` / ``-∞``, containers as compact JSON."""
    value = _plain(value)
    if value is None:
        return NO_VALUE
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return NO_VALUE
        if math.isinf(value):
            return "\u221e" if value > 0 else "-\u221e"
        return f"{value:.4g}"
    if isinstance(value, (list, tuple, dict)):
        try:
            return json.dumps(value, default=str)
        except (TypeError, ValueError):
            return str(value)
    return str(value)


def _cell(value: Any, tag: str = "td") -> str:
    value = _plain(value)
    numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
    cls = ' class="num"' if numeric else ""
    return f"<{tag}{cls}>{_e(_fmt(value))}</{tag}>"


def _table(rows: Sequence[Mapping[str, Any]], where: str) -> str:
    """A list of dicts as an HTML table; columns are the union of keys in first-seen order."""
    rows = list(rows)
    for i, row in enumerate(rows):
        if not isinstance(row, Mapping):
            raise ValueError(
                f"report: {where}: row {i}: expected a dict (column -> value), got {type(row).__name__}"
            )
    if not rows:
        return "<p><em>(no rows)</em></p>"
    columns = list(dict.fromkeys(k for row in rows for k in row))
    head = "".join(f"<th>{_e(c)}</th>" for c in columns)
    body = "\n".join("<tr>" + "".join(_cell(row.get(c, "")) for c in columns) + "</tr>" for row in rows)
    return f"<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n{body}\n</tbody>\n</table>"


def _kv_table(mapping: Mapping[str, Any]) -> str:
    if not mapping:
        return "<p><em>(empty)</em></p>"
    body = "\n".join(f"<tr><th>{_e(k)}</th>{_cell(v)}</tr>" for k, v in mapping.items())
    return f"<table>\n<tbody>\n{body}\n</tbody>\n</table>"


def _number(x: Any) -> float:
    """A gate value as a float (NaN where it is not a number)."""
    try:
        return float(_plain(x))
    except (TypeError, ValueError):
        return math.nan


def _gate_entry(item: Any, i: int) -> dict[str, Any]:
    if isinstance(item, Mapping):
        missing = [k for k in GATE_KEYS if k not in item]
        get = item.get
    else:
        missing = [k for k in GATE_KEYS if not hasattr(item, k)]

        def get(k: str, default: Any = None) -> Any:
            return getattr(item, k, default)

    if missing:
        raise ValueError(f"report: gate_results[{i}]: missing {missing}; expected {list(GATE_KEYS)}")
    entry = {k: get(k) for k in GATE_KEYS}
    entry["passed"] = bool(entry["passed"])
    entry["description"] = get("description", "")
    entry["unit"] = get("unit", "") or ""
    return entry


# ---------------------------------------------------------------------------------- versions
def software_versions() -> dict[str, str]:
    """Versions of python and of :data:`SOFTWARE` (``"not installed"`` where absent), from metadata."""
    out = {"python": platform.python_version()}
    for dist in SOFTWARE:
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


# ---------------------------------------------------------------------------------- sections
def _findings_section(gates: list[dict[str, Any]], findings: Sequence[str]) -> list[str]:
    out = ['<section id="findings">', "<h2>Verdict and findings</h2>"]
    if gates:
        ok = all(g["passed"] for g in gates)
        n_fail = sum(not g["passed"] for g in gates)
        verdict = "PASS" if ok else f"FAIL ({n_fail} of {len(gates)} thresholds)"
        out.append(
            f'<p>Deployment gate: <span class="verdict {"pass" if ok else "fail"}">{_e(verdict)}</span></p>'
        )
    if findings:
        out += ['<ul class="findings">', *(f"<li>{_e(sentence)}</li>" for sentence in findings), "</ul>"]
    elif not gates:
        out.append("<p><em>No verdict and no findings given.</em></p>")
    return [*out, "</section>"]


def _gate_section(gates: list[dict[str, Any]]) -> list[str]:
    out = ['<section id="gate">', "<h2>Deployment gate</h2>"]
    if not gates:
        return [*out, "<p><em>No thresholds configured.</em></p>", "</section>"]
    out += [
        "<table>",
        "<thead><tr><th>threshold</th><th>result</th><th>description</th></tr></thead>",
        "<tbody>",
    ]
    for g in gates:
        cls = "pass" if g["passed"] else "fail"
        text = gate_row_text(
            _number(g["value"]), str(g["comparison"]), _number(g["threshold"]), g["passed"], g["unit"]
        )
        out.append(
            f'<tr><td>{_e(g["name"])}</td><td class="{cls}">{_e(text)}</td><td>{_e(g["description"])}</td></tr>'
        )
    return [*out, "</tbody>", "</table>", "</section>"]


def _glossary_section(glossary: Mapping[str, str] | None) -> list[str]:
    out = ['<section id="glossary">', "<h2>Glossary</h2>"]
    if glossary:
        out += [
            '<dl class="glossary">',
            *(f"<dt>{_e(t)}</dt><dd>{_e(d)}</dd>" for t, d in glossary.items()),
            "</dl>",
        ]
    else:
        out.append("<p><em>No glossary given.</em></p>")
    return [*out, "</section>"]


def _config_section(config_text: str, extra_configs: Mapping[str, str] | None) -> list[str]:
    """Reference material, so each text is folded (``<details>``, one click opens it; its lines counted)."""

    def folded(what: str, text: str) -> str:
        n = text.count("\n") + 1 if text else 0
        body = _e(text) if text else "(none given)"
        return f'<details><summary>{_e(what)} ({n} lines)</summary><pre class="config">{body}</pre></details>'

    out = [
        '<section id="configuration">',
        "<h2>Configuration</h2>",
        "<p>The exact configuration of this run:</p>",
        folded("the configuration", config_text),
    ]
    for name, text in (extra_configs or {}).items():
        out += [f"<h3>{_e(name)}</h3>", folded(name, text)]
    return [*out, "</section>"]


# ---------------------------------------------------------------------------------- document
def render_report(
    summary: Mapping[str, Any],
    figures: Mapping[str, Any],
    *,
    title: str = "trajcert audit report",
    config_text: str = "",
    gate_results: Sequence[Any] = (),
    tables: Mapping[str, Sequence[Mapping[str, Any]]] | None = None,
    worst_scenes: Sequence[Mapping[str, Any]] = (),
    versions: Mapping[str, str] | None = None,
    captions: Mapping[str, str] | None = None,
    seed: int | None = None,
    date: str | _dt.datetime | None = None,
    findings: Sequence[str] = (),
    glossary: Mapping[str, str] | None = None,
    extra_configs: Mapping[str, str] | None = None,
) -> str:
    """One self-contained HTML5 document (a ``str``); see the module docstring for its sections.

    Parameters
    ----------
    summary : headline numbers, key -> value (a two-column table).
    figures : name -> Figure, path to a PNG file, or PNG bytes; embedded in order as data URIs.
    title : the page title and heading.
    config_text : the exact configuration used (e.g. the TOML file's text), shown verbatim.
    gate_results : per threshold a dict (or object) with ``name, comparison, threshold, value,
        passed`` (and optionally ``description``); the overall verdict is PASS when all pass.
    tables : table title -> list of dicts (rows; columns = union of keys in first-seen order).
    worst_scenes : per scene a dict with ``title`` (str), ``figure`` (Figure / PNG path / bytes,
        optional) and ``details`` (dict of key -> value, optional).
    versions : software versions; default :func:`software_versions`.
    captions : figure name -> caption (default: the name).
    seed : the audit's seed, stated in the footer.
    date : shown in the footer; default now (UTC, ISO 8601). Fix it to make the output reproducible
        (``""``: the footer says the date is not recorded, and why).
    findings : plain-words sentences (e.g. :mod:`trajcert.report.findings`), listed right after the verdict.
    glossary : term -> definition, shown as a definition list.
    extra_configs : title -> text of further configurations actually used (e.g. a loaded model's own
        training configuration), shown verbatim after ``config_text``.
    """
    if not isinstance(summary, Mapping):
        raise ValueError(f"report: summary: expected a dict of key -> value, got {type(summary).__name__}")
    if not isinstance(figures, Mapping):
        raise ValueError(
            f"report: figures: expected a dict of name -> Figure or PNG path, got {type(figures).__name__}"
        )
    captions = dict(captions or {})
    unknown = sorted(set(captions) - set(figures))
    if unknown:
        raise ValueError(f"report: captions for unknown figures {unknown}; figures are {list(figures)}")
    versions = dict(software_versions() if versions is None else versions)
    if date is None:
        date = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0)
    date_text = date.isoformat() if isinstance(date, _dt.datetime) else str(date)
    gates = [_gate_entry(g, i) for i, g in enumerate(gate_results)]
    png_cache: dict[int, bytes] = {}  # figures are alive for the whole call, so ids are stable

    parts: list[str] = []
    add = parts.append
    add("<!DOCTYPE html>")
    add('<html lang="en">')
    add("<head>")
    add('<meta charset="utf-8">')
    add('<meta name="viewport" content="width=device-width, initial-scale=1">')
    add(f"<title>{_e(title)}</title>")
    add(f"<style>\n{_CSS}\n</style>")
    add("</head>")
    add("<body>")
    add(f"<h1>{_e(title)}</h1>")
    sections = [
        ("findings", "Verdict and findings"),
        ("gate", "Deployment gate"),
        ("summary", "Summary"),
        ("figures", "Figures"),
        ("worst-scenes", "Worst scenes"),
        ("glossary", "Glossary"),
        ("configuration", "Configuration"),
        ("versions", "Software versions"),
    ]
    add("<nav>" + " ".join(f'<a href="#{sid}">{_e(name)}</a>' for sid, name in sections) + "</nav>")

    parts += _findings_section(gates, findings)
    parts += _gate_section(gates)

    add('<section id="summary">')
    add("<h2>Summary</h2>")
    add(_kv_table(summary))
    for name, rows in (tables or {}).items():
        add(f"<h3>{_e(name)}</h3>")
        add(_table(rows, f"tables[{name!r}]"))
    add("</section>")

    add('<section id="figures">')
    add("<h2>Figures</h2>")
    if not figures:
        add("<p><em>No figures.</em></p>")
    else:  # a long page: one link per figure, so that a reader jumps to a setting's figures
        add(
            '<nav class="figures">'
            + " ".join(f'<a href="#figure-{_slug(name)}">{_e(name)}</a>' for name in figures)
            + "</nav>"
        )
    for name, item in figures.items():
        caption = captions.get(name, name)
        add(f'<figure id="figure-{_slug(name)}">')
        add(_img(item, caption, f"figures[{name!r}]", png_cache))
        add(f"<figcaption>{_e(caption)}</figcaption>")
        add("</figure>")
    add("</section>")

    add('<section id="worst-scenes">')
    add("<h2>Worst scenes</h2>")
    if not worst_scenes:
        add("<p><em>No scenes listed.</em></p>")
    for i, scene in enumerate(worst_scenes):
        if not isinstance(scene, Mapping):
            raise ValueError(
                f"report: worst_scenes[{i}]: expected a dict with 'title', 'figure', 'details', "
                f"got {type(scene).__name__}"
            )
    headings = [str(scene.get("title", f"scene {i}")) for i, scene in enumerate(worst_scenes)]
    if len(headings) > 1:  # one link per scene, like the figures'
        add(
            '<nav class="scenes">'
            + " ".join(f'<a href="#scene-{i}-{_slug(h)}">{_e(h)}</a>' for i, h in enumerate(headings))
            + "</nav>"
        )
    for i, scene in enumerate(worst_scenes):
        heading = headings[i]
        add(f'<div class="scene" id="scene-{i}-{_slug(heading)}">')
        add(f"<h3>{_e(heading)}</h3>")
        add('<div class="scene-body">')  # the details beside the picture (stacked on a narrow screen)
        if scene.get("details"):
            add(_kv_table(scene["details"]))
        if scene.get("figure") is not None:
            add("<figure>")
            add(_img(scene["figure"], str(heading), f"worst_scenes[{i}].figure", png_cache))
            add(f"<figcaption>{_e(heading)}</figcaption>")
            add("</figure>")
        add("</div>")
        add("</div>")
    add("</section>")

    parts += _glossary_section(glossary)
    parts += _config_section(config_text, extra_configs)

    add('<section id="versions">')
    add("<h2>Software versions</h2>")
    add(_kv_table(versions))
    add("</section>")

    seed_text = "not given" if seed is None else str(seed)
    when = (
        f"on {date_text}"
        if date_text
        else "(date not recorded, so that two runs of one audit give the same bytes)"
    )
    version = versions.get("trajcert", "")
    add(f"<footer>Generated by trajcert {_e(version)} {_e(when)}; seed {_e(seed_text)}.</footer>")
    add("</body>")
    add("</html>")
    return "\n".join(parts) + "\n"


def write_report(
    path: str | Path, summary: Mapping[str, Any], figures: Mapping[str, Any], **kwargs: Any
) -> Path:
    """:func:`render_report` written to ``path`` (UTF-8; parent folders created); returns the path."""
    path = Path(path)
    text = render_report(summary, figures, **kwargs)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path
