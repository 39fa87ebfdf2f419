"""Execute each notebook with small settings (nbclient): no cell may fail, and every figure renders.

A cell tagged ``figure`` (``tools/make_notebooks.py``) must show an ``image/png`` output; and no cell
may show a matplotlib figure only as its text repr (``<Figure size 640x480 with 1 Axes>``), which is
what a figure looks like when the notebook has no image formatter for it.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
FIGURE_REPR = re.compile(r"<Figure size \d+x\d+ with \d+ Axes>")


def figure_problems(nb: nbformat.NotebookNode) -> list[str]:
    """Cells of an executed notebook whose figures did not render, as ``"cell i: why"`` strings."""
    problems = []
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        outputs = cell.get("outputs", [])
        has_image = any("image/png" in o.get("data", {}) for o in outputs)
        texts = [o.get("data", {}).get("text/plain", "") for o in outputs] + [
            o.get("text", "") for o in outputs
        ]
        if any(FIGURE_REPR.search(t if isinstance(t, str) else "".join(t)) for t in texts) and not has_image:
            problems.append(f"cell {i}: a figure shown as its text repr, not as an image")
        if "figure" in cell.get("metadata", {}).get("tags", []) and not has_image:
            problems.append(f"cell {i}: tagged 'figure' but has no image/png output")
    return problems


def test_notebooks_exist() -> None:
    assert [p.stem for p in NOTEBOOKS][:3] == ["01_quickstart", "02_study_experiment", "03_audit"]


def test_figure_check_catches_a_figure_shown_as_text() -> None:
    nb = nbformat.v4.new_notebook()
    bad = nbformat.v4.new_code_cell("fig", metadata={"tags": ["figure"]})
    bad.outputs = [
        nbformat.v4.new_output("execute_result", data={"text/plain": "<Figure size 640x480 with 1 Axes>"})
    ]
    good = nbformat.v4.new_code_cell("fig", metadata={"tags": ["figure"]})
    good.outputs = [
        nbformat.v4.new_output("display_data", data={"image/png": "iVBOR", "text/plain": "<Figure>"})
    ]
    nb.cells = [bad, good]
    problems = figure_problems(nb)
    assert len(problems) == 2 and all(p.startswith("cell 0") for p in problems)


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_and_its_figures_render(
    path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    nb = nbformat.read(path, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), "stored with outputs"
    assert any("figure" in c.get("metadata", {}).get("tags", []) for c in nb.cells), "no figure cell tagged"
    monkeypatch.setenv("TRAJCERT_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("OMP_NUM_THREADS", os.environ.get("OMP_NUM_THREADS", "2"))
    client = NotebookClient(
        nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    assert figure_problems(nb) == []
