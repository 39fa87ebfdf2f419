"""Write notebooks/*.ipynb (without outputs) from the cell sources below.

Run ``python tools/make_notebooks.py`` after editing; the notebooks are committed as written.
Each notebook reads ``TRAJCERT_NOTEBOOK_SMALL=1`` (set by tests/test_notebooks.py) to run with
small settings.
"""

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook


def figure_cell(source: str):
    """A code cell that must show at least one figure (tests/test_notebooks.py checks the image)."""
    return new_code_cell(source, metadata={"tags": ["figure"]})

HERE = Path(__file__).resolve().parents[1] / "notebooks"

SMALL = """%matplotlib inline
import os
SMALL = os.environ.get("TRAJCERT_NOTEBOOK_SMALL") == "1"  # the test suite runs the notebooks small
import torch
torch.manual_seed(0)"""

quickstart = [
    new_markdown_cell("# 01 — Quickstart: certify one scene and draw its certified tube\n\n"
                      "We train a small CVAE on the built-in synthetic left-turn scenes, smooth it with "
                      "position noise (sigma = 0.25 m) and compute a percentile-smoothing certificate "
                      "(Chiang et al. 2020) for one held-out scene: a box per future step that contains "
                      "the smoothed median prediction for *every* perturbation of the target's past "
                      "within whitened radius rho, with probability >= 1 - alpha over the noise draws."),
    new_code_cell(SMALL),
    new_code_cell("""from trajectories.datasets import default_data
from trajectories.predictors import CVAE
from trajectories.training import build_model, train, evaluate

train_scenes, test_scenes = default_data("synthetic", seed=0, n_synthetic=200 if SMALL else 1024)
model = build_model("cvae", seed=0)
history = train(model, train_scenes, epochs=1 if SMALL else 10, progress=False, seed=0)
model.eval()
evaluate(model, test_scenes, k=6)"""),
    new_code_cell("""from smoothing import PositionNoise
from certify.percentile import percentile_certificate

scene = test_scenes[0]
noise = PositionNoise(0.25)
cert = percentile_certificate(model, scene, noise, radii=[0.0, 0.25, 0.5, 1.0],
                              n=300 if SMALL else 5000, alpha=0.05, band="dkw", seed=0)
print(cert.statement)
print("radii (whitened):", cert.radii, " in metres:", cert.radii_m)
print("certified ADE bound per radius [m]:", cert.certified_ade(scene.target_future)[0])
print("abstains:", cert.abstain[0])"""),
    figure_cell("""from trajcert.report import figures as plots
from smoothing import SmoothedPredictor

with torch.no_grad():
    g = torch.Generator().manual_seed(0)
    base_pred = model.sample(scene, 6, generator=g)[0]
    smoothed_pred = SmoothedPredictor(model, noise, n=20).sample(scene, 6, generator=g)[0]
fig = plots.plot_scene(scene, 0, base_pred=base_pred, smoothed_pred=smoothed_pred,
                       certificate=cert, radius_index=2, title="certified tube at rho = 0.5")
fig"""),
    new_code_cell("""# Certificates serialise to one JSON line per scene
import io
from certify.certificate import read_jsonl
buf = io.StringIO(); cert.to_jsonl(buf); buf.seek(0)
again = read_jsonl(buf)
assert (again.upper == cert.upper).all()
len(buf.getvalue())"""),
]

study = [
    new_markdown_cell("# 02 — The seed study's experiment grid\n\n"
                      "`trajcert experiment` runs smoothing {none, pos, ctrl} x sigma x applied {eval, train & eval} "
                      "x d_max for the CVAE and MultiModal models, with attacks transferred from the base "
                      "model (the study's protocol) and adaptive attacks on each smoothed model. Here we run "
                      "the `smoke` config (synthetic data, tiny models); `--config paper-lgap` is the real one."),
    new_code_cell(SMALL),
    new_code_cell("""import tempfile
from pathlib import Path
from trajcert.studies.grid import Experiment, load_config, read_results

out = Path(tempfile.mkdtemp()) / "smoke"
config = load_config("smoke")
stats = Experiment(config, out, resume=False, progress=False).run()
stats"""),
    new_code_cell("""print((out / "table_transfer.md").read_text())"""),
    new_code_cell("""print((out / "table_adaptive.md").read_text())"""),
    figure_cell("""from trajcert.report import figures as plots
rows = [r for r in read_results(out / "results.csv") if r["protocol"] == "transfer"]
fig = plots.plot_ade_vs_dmax(rows)
fig"""),
]

audit = [
    new_markdown_cell("# 03 — Auditing a model: certified versus empirical, and the variance proxy\n\n"
                      "`trajcert audit` runs attacks (transfer and adaptive), certificates and the variance "
                      "proxy, applies a deployment gate and writes `audit-report/report.html`. Here we call "
                      "the same function from Python with a small configuration and look at its curves."),
    new_code_cell(SMALL),
    new_code_cell("""import tempfile
from pathlib import Path
from trajcert.studies.audit import run_audit
from trajcert.studies.audit_config import load_audit_config

overrides = {"data": {"n_synthetic": 160, "max_scenes": 4 if SMALL else 16},
             "model": {"epochs": 1 if SMALL else 8},
             "smoothing": {"sigmas": [0.25], "n_eval": 8 if SMALL else 20},
             "attack": {"iterations": 3 if SMALL else 20, "eot_draws": 2, "pgd_steps": 2 if SMALL else 8},
             "certificate": {"n": 150 if SMALL else 400}, "report": {"worst_scenes": 1}}
cfg = load_audit_config(overrides=overrides)
out = Path(tempfile.mkdtemp()) / "audit-report"
outcome = run_audit(cfg, out, progress=False, log=lambda m: None)
for g in outcome.gate:
    print("PASS" if g["passed"] else "FAIL", g["name"], round(g["value"], 3))"""),
    new_code_cell("""import json
summary = json.loads((out / "summary.json").read_text())
print("\\n\\n".join(summary["findings"]))  # the report opens with these sentences"""),
    figure_cell("""from IPython.display import Image, display
for name in ("certified_ade_pos-0.25", "certified_accuracy_pos-0.25", "ade_vs_dmax", "variance_vs_error_pos-0.25",
             "variance_roc_pos-0.25"):
    display(Image(filename=str(out / f"{name}.png")))"""),
    new_code_cell("""next(rows for title, rows in summary["tables"].items() if title.startswith("Variance proxy"))"""),
]

for name, cells in (("01_quickstart", quickstart), ("02_study_experiment", study), ("03_audit", audit)):
    nb = new_notebook(cells=cells, metadata={"kernelspec": {"name": "python3", "display_name": "Python 3",
                                                            "language": "python"}})
    nbformat.write(nb, HERE / f"{name}.ipynb")
    print("wrote", HERE / f"{name}.ipynb")
