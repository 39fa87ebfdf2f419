"""The experiment grid's results: one cell's row (:class:`CellResult`), the file ``results.csv``
(:func:`results_csv`, :func:`read_results`) and the study-shaped tables (:func:`render_table`,
Markdown or LaTeX)."""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from trajcert.studies.grid_cells import Cell, Setting, settings
from trajcert.studies.grid_config import ExperimentError

__all__ = [
    "DENOISED_FIELDS",
    "RESULT_FIELDS",
    "CellResult",
    "cv_baseline",
    "read_results",
    "render_table",
    "results_csv",
    "row_key",
]


@dataclass(frozen=True)
class CellResult:
    """One cell's result (one record of ``results.jsonl``, one row of ``results.csv``).

    The cell (protocol, model, smoothing, sigma (None without smoothing), applied ("" without),
    d_max in m); the means over the evaluated scenes of the ADE, minADE_6 and FDE (m); the attack's
    own achieved ADE on the model it attacked (None at d_max = 0), the per-step displacement of the
    perturbation (mean and max over scenes, m) and the counts of scenes whose perturbation was
    repaired (``n_violated``), reset (``n_reset``) or is infeasible (``n_infeasible``); the number of
    scenes, the K samples per scene and the cell's wall time (s); ``ade_se``, the ADE's standard error
    (m, CR1 cluster-robust over the ``n_groups`` independent units of the scenes, the targets' tracks
    where the loader names them: :func:`trajcert.studies.study_units.mean_se`; in ``results.jsonl``
    only, None in runs recorded before it, so ``results.csv`` keeps its columns).
    """

    protocol: str
    model: str
    smoothing: str
    sigma: float | None
    applied: str
    d_max: float
    ade: float
    min_ade_6: float
    fde: float
    attack_ade: float | None
    max_displacement_mean: float
    max_displacement_max: float
    n_violated: int
    n_reset: int
    n_infeasible: int
    n_scenes: int
    eval_k: int
    seconds: float
    ade_se: float | None = None
    n_groups: int | None = None
    denoiser: str = "none"

    def as_row(self) -> dict[str, Any]:
        """The record as a dict with the keys :data:`RESULT_FIELDS` (in that order), ``ade_se`` and
        ``n_groups`` where measured, and ``denoiser`` last for a denoised row (absent otherwise: the
        rows of runs without a denoiser are unchanged)."""
        row = asdict(self)
        if row["denoiser"] == "none":
            del row["denoiser"]
        for key in ("ade_se", "n_groups"):  # absent where not measured (rows read from results.csv)
            if row[key] is None:
                del row[key]
        return row

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> CellResult:
        """A row read back from ``results.jsonl`` or :func:`read_results` (extra keys refused)."""
        return cls(**row)


#: the fields of a result row, in file order (:class:`CellResult`); a run with a denoiser axis adds
#: the column ``denoiser`` (:data:`DENOISED_FIELDS`)
_JSONL_ONLY = ("denoiser", "ade_se", "n_groups")
RESULT_FIELDS = [f.name for f in fields(CellResult) if f.name not in _JSONL_ONLY]
DENOISED_FIELDS = [*RESULT_FIELDS, "denoiser"]
_FLOAT_FIELDS = {
    "sigma",
    "d_max",
    "ade",
    "min_ade_6",
    "fde",
    "attack_ade",
    "max_displacement_mean",
    "max_displacement_max",
    "seconds",
}
_INT_FIELDS = {"n_violated", "n_reset", "n_infeasible", "n_scenes", "eval_k"}


def row_key(row: dict) -> tuple[str, ...]:
    """The cell key (:attr:`Cell.key`) of a result row, as read back from a file."""
    sigma = "" if row["sigma"] in ("", None) else repr(float(row["sigma"]))
    key = (
        row["protocol"],
        row["model"],
        row["smoothing"],
        sigma,
        row["applied"] or "",
        repr(float(row["d_max"])),
    )
    denoiser = row.get("denoiser") or "none"
    return (*key, denoiser) if denoiser != "none" and row["smoothing"] != "none" else key


def read_results(path: str | os.PathLike) -> list[dict]:
    """Rows of ``results.csv`` with numbers parsed (``sigma`` None for no smoothing); [] when absent.

    The file is written atomically from ``results.jsonl`` after every cell, so it is always
    complete: a malformed line is an :class:`ExperimentError` naming the file and the line.
    """
    path = Path(path)
    if not path.exists():
        return []
    lines = path.read_text().splitlines(keepends=True)
    names = {",".join(RESULT_FIELDS): RESULT_FIELDS, ",".join(DENOISED_FIELDS): DENOISED_FIELDS}
    if not lines or lines[0].strip() not in names:
        raise ExperimentError(
            f"{path}: unexpected header; expected {','.join(RESULT_FIELDS)} (and ',denoiser')"
        )
    header = names[lines[0].strip()]
    rows = []
    for number, line in enumerate(lines[1:], start=2):
        values = next(csv.reader([line]), [])
        if not line.endswith("\n") or len(values) != len(header):
            raise ExperimentError(
                f"{path}, line {number}: expected {len(header)} fields and a newline; "
                "the file was changed (rerun the experiment with --resume to rewrite it)"
            )
        row: dict[str, Any] = dict(zip(header, values))
        if row.get("denoiser") == "none":
            del row["denoiser"]
        try:
            for k in _FLOAT_FIELDS:
                row[k] = None if row[k] == "" else float(row[k])
            for k in _INT_FIELDS:
                row[k] = int(row[k])
        except ValueError as err:
            raise ExperimentError(f"{path}, line {number}: {err}") from None
        rows.append(row)
    return rows


def results_csv(rows: list[dict]) -> str:
    """The text of ``results.csv``: the header and one line per row (the column ``denoiser`` only
    when a row has one)."""
    header = DENOISED_FIELDS if any(r.get("denoiser", "none") != "none" for r in rows) else RESULT_FIELDS
    return ",".join(header) + "\n" + "".join(_format_csv_row(r, header) for r in rows)


def _format_csv_row(row: dict, header: list[str]) -> str:
    buf = io.StringIO()
    values = []
    for k in header:
        v = row.get(k, "none") if k == "denoiser" else row[k]
        values.append("" if v is None else (repr(float(v)) if k in _FLOAT_FIELDS else str(v)))
    csv.writer(buf, lineterminator="\n").writerow(values)
    return buf.getvalue()


# ---------------------------------------------------------------------------- tables
def _model_label(name: str) -> str:
    from trajectories.predictors import REGISTRY

    cls = REGISTRY.get(name)
    return cls.__name__ if cls is not None else name


def cv_baseline(test: Any) -> str:
    """The constant-velocity baseline on the evaluated scenes ``test``, for the tables' captions:
    its clean ADE (m, mean over scenes) with its standard error over the scenes' independent units
    (the targets' tracks where the loader names them, else the scenes:
    :func:`certify.clustered.cluster_mean` over
    :func:`trajcert.studies.audit_guarantees.independent_groups`). A learned model whose clean ADE
    is above it does worse than extrapolating the last velocity."""
    from trajcert.studies.study_units import mean_se, study_units
    from trajectories.metrics import ade
    from trajectories.predictors import ConstantVelocity

    pred = ConstantVelocity(horizon=test.T).sample(test, 1)
    c = mean_se(ade(pred, test.target_future).double().cpu().numpy(), test)
    units = study_units(test).units_text()
    return (
        f"Constant velocity (no learning) on the same scenes: clean ADE {c.mean:.3f} m "
        f"(s.e. {c.se:.3f} m over {units})."
    )


def _se_range(rows: list[dict]) -> str:
    """The caption's sentence on the entries' standard errors (``ade_se``, cluster-robust over the
    ``n_groups`` units), "" where no row has one (runs recorded before it)."""
    se = [float(r["ade_se"]) for r in rows if r.get("ade_se") is not None and math.isfinite(r["ade_se"])]
    if not se:
        return ""
    groups = sorted({int(r["n_groups"]) for r in rows if r.get("n_groups") is not None})
    units = "/".join(str(g) for g in groups)
    return (
        f" Standard error of an entry {min(se):.3f} to {max(se):.3f} m (cluster-robust over the {units} "
        "independent units of the scenes; results.jsonl ade_se)."
    )


def render_table(
    rows: list[dict],
    config: dict,
    protocol: str,
    fmt: str = "md",
    n_scenes: int | None = None,
    baseline: str | None = None,
) -> str:
    """The study-shaped table of ``protocol`` from result rows, as Markdown (``md``) or LaTeX (``tex``).

    Rows: smoothing / sigma / applied; columns: d_max per model; entries: ADE in metres (mean
    over samples); the lowest value of each column in bold (ties: all of them). Missing cells: "–".
    ``baseline``: a sentence ending the caption (:func:`cv_baseline`).
    """
    if fmt not in ("md", "tex"):
        raise ValueError(f"render_table: fmt must be 'md' or 'tex', got {fmt!r}")
    models = config["models"]["names"]
    d_maxes = [float(d) for d in config["grid"]["d_max"]]
    rows_by_key = {row_key(r): r for r in rows if r["protocol"] == protocol}
    table_rows = settings(config)
    values: dict[tuple[int, int], float] = {}
    columns = [(m, d) for m in models for d in d_maxes]
    for i, s in enumerate(table_rows):
        for j, (m, d) in enumerate(columns):
            r = rows_by_key.get(Cell(protocol, m, s, d).key)
            if r is not None and r["ade"] is not None and math.isfinite(r["ade"]):
                values[i, j] = r["ade"]
    best = {}
    for j in range(len(columns)):
        col = [values[i, j] for i in range(len(table_rows)) if (i, j) in values]
        if col:
            best[j] = min(col)

    def cell(i: int, j: int) -> str:
        if (i, j) not in values:
            return "–" if fmt == "md" else "--"
        text = f"{values[i, j]:.3f}"
        if values[i, j] == best[j]:
            return f"**{text}**" if fmt == "md" else f"\\textbf{{{text}}}"
        return text

    k = config["eval"]["k"]
    what = (
        "attacks computed on the unsmoothed base model and transferred to every model (the study's protocol)"
        if protocol == "transfer"
        else "attacks computed on each evaluated (smoothed) model itself: adaptive, EOT"
    )
    data = config["data"]
    split = "held-out groups (subjects)" if data["split"] == "group" else "the training data (no split)"
    scenes = f"{n_scenes} scenes" if n_scenes is not None else "scenes"
    caption = (
        f"{config['name']}: ADE in m (mean over K={k} samples and future steps, then over {scenes} "
        f"of {data['name']} {split}) under the control-action attack with budget d_max (m); "
        f"{what}. d_max = 0 is the clean ADE. Smoothing with n={config['smoothing']['n']} draws "
        f"({config['smoothing']['aggregate']}). Bold: lowest per column."
        + _se_range(list(rows_by_key.values()))
        + (f" {baseline}" if baseline else "")
    )
    denoised = any(s.denoised for s in table_rows)  # a denoiser column only where the grid has one

    def labels(s: Setting) -> list[str]:
        return [*s.labels(), (s.denoiser if s.denoised else "–")] if denoised else list(s.labels())

    n_labels = 4 if denoised else 3
    if fmt == "md":
        head = (
            ["smoothing", "σ (m)", "applied"]
            + (["denoiser"] if denoised else [])
            + [f"{_model_label(m)} d={d:g}" for m, d in columns]
        )
        lines = [
            f"_{caption}_",
            "",
            "| " + " | ".join(head) + " |",
            "|" + "|".join([":--"] * n_labels + ["--:"] * len(columns)) + "|",
        ]
        for i, s in enumerate(table_rows):
            lines.append("| " + " | ".join(labels(s) + [cell(i, j) for j in range(len(columns))]) + " |")
        return "\n".join(lines) + "\n"
    spec = "l" * n_labels + "|" + "|".join("r" * len(d_maxes) for _ in models)
    lines = [
        "% generated by trajcert experiment (needs \\usepackage{booktabs})",
        "\\begin{table}[t]",
        "\\centering",
        f"\\caption{{{_tex_escape(caption)}}}",
        f"\\label{{tab:{protocol}}}",
        f"\\begin{{tabular}}{{{spec}}}",
        "\\toprule",
        " & " * n_labels
        + " & ".join(f"\\multicolumn{{{len(d_maxes)}}}{{c}}{{{_model_label(m)}}}" for m in models)
        + " \\\\",
        "smoothing & $\\sigma$ (m) & applied & "
        + ("denoiser & " if denoised else "")
        + " & ".join(f"{d:g}" for _, d in columns)
        + " \\\\",
        "\\midrule",
    ]
    for i, s in enumerate(table_rows):
        texts = [_tex_escape(x.replace("–", "--")) for x in labels(s)]
        lines.append(" & ".join(texts + [cell(i, j) for j in range(len(columns))]) + " \\\\")
    lines += ["\\bottomrule", "\\end{tabular}", "\\end{table}"]
    return "\n".join(lines) + "\n"


def _tex_escape(s: str) -> str:
    for a, b in (("&", "\\&"), ("%", "\\%"), ("_", "\\_"), ("#", "\\#"), ("σ", "$\\sigma$")):
        s = s.replace(a, b)
    return s
