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


def keep_ids(nb, path: Path) -> None:
    """Give the cells of ``nb`` the ids of the cells with the same type and source in the notebook
    already at ``path`` (nbformat draws new random ids), so that regenerating changes only edited cells."""
    if not path.exists():
        return
    old = {}
    for cell in nbformat.read(path, as_version=4).cells:
        old.setdefault((cell.cell_type, cell.source), cell.get("id"))
    used = set()
    for cell in nb.cells:
        cid = old.get((cell.cell_type, cell.source))
        if cid and cid not in used:
            cell["id"] = cid
            used.add(cid)


HERE = Path(__file__).resolve().parents[1] / "notebooks"

SMALL = """%matplotlib inline
import os
SMALL = os.environ.get("TRAJCERT_NOTEBOOK_SMALL") == "1"  # the test suite runs the notebooks small
import torch
torch.manual_seed(0)"""

quickstart = [
    new_markdown_cell(
        "# 01 — Quickstart: certify one scene and draw its certified tube\n\n"
        "We train a small CVAE on the built-in synthetic left-turn scenes, smooth it with "
        "position noise (sigma = 0.25 m) and compute a percentile-smoothing certificate "
        "(Chiang et al. 2020) for one held-out scene: a box per future step that contains "
        "the smoothed median prediction for *every* perturbation of the target's past "
        "within whitened radius rho, with probability >= 1 - alpha over the noise draws."
    ),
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
    new_markdown_cell(
        "# 02 — The seed study's experiment grid\n\n"
        "`trajcert experiment` runs smoothing {none, pos, ctrl} x sigma x applied {eval, train & eval} "
        "x d_max for the CVAE and MultiModal models, with attacks transferred from the base "
        "model (the study's protocol) and adaptive attacks on each smoothed model. Here we run "
        "the `smoke` config (synthetic data, tiny models); `--config paper-lgap` is the real one."
    ),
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
    new_markdown_cell(
        "# 03 — Auditing a model: certified versus empirical, and the variance proxy\n\n"
        "`trajcert audit` runs attacks (transfer and adaptive), certificates and the variance "
        "proxy, applies a deployment gate and writes `audit-report/report.html`. Here we call "
        "the same function from Python with a small configuration and look at its curves."
    ),
    new_code_cell(SMALL),
    new_code_cell("""import tempfile
from pathlib import Path
from trajcert.studies.audit import run_audit
from trajcert.studies.audit_config import load_audit_config

overrides = {"data": {"n_synthetic": 160, "max_scenes": 4 if SMALL else 16},
             "model": {"epochs": 1 if SMALL else 8},
             "smoothing": {"sigmas": [0.25], "denoisers": ["none"], "n_eval": 8 if SMALL else 20},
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
    new_code_cell(
        """next(rows for title, rows in summary["tables"].items() if title.startswith("Variance proxy"))"""
    ),
]

own = [
    new_markdown_cell(
        "# 04 — Your own data and your own model\n\n"
        "An auditor brings their own track table and their own predictor. Here: the DUT campus "
        "vehicles (drone video at 23.98 frames/s, resampled to 0.1 s; `../shared/data/dut`, see "
        "`docs/own-data.md`), and a predictor written as a plain torch function (no trajcert "
        "class), wrapped by `trajectories.predictors.from_callable`. We smooth it, attack it and "
        "certify it through the API, then run the same function through the CLI with "
        "`--model MODULE:FACTORY` (which imports and runs your module: an explicit opt-in). "
        "Without `../shared/data` the notebook uses a small generated track table instead."
    ),
    new_code_cell(SMALL),
    new_code_cell("""from pathlib import Path
import tempfile
import numpy as np
import pandas as pd
from trajectories.datasets import default_data_root, load_dut, load_tracks, split_by_group

workdir = Path(tempfile.mkdtemp())
DUT = default_data_root() / "dut"
if DUT.is_dir():
    DATA, LOADING = DUT, ["--target-types", "veh"]
    scenes = load_dut(DUT, target_types="veh", stride=5 if SMALL else 1)   # one group per clip
else:
    print(f"{DUT} not found (../shared/data is absent): using a small generated track table instead")
    rng = np.random.default_rng(0)
    t = np.arange(0, 8, 1 / 23.98)                      # 8 s at the DUT frame rate
    rows = []
    for clip in range(4):
        for vid in range(3):
            speed, turn = rng.uniform(2, 8), rng.uniform(-0.15, 0.15)   # m/s, rad/s
            heading = rng.uniform(-np.pi, np.pi) + turn * t
            xy = np.cumsum(speed / 23.98 * np.stack([np.cos(heading), np.sin(heading)], 1), 0)
            rows.append(pd.DataFrame({"clip": f"c{clip}", "id": vid, "t": t, "x": xy[:, 0] + 50 * clip,
                                      "y": xy[:, 1], "label": "veh"}))
    DATA = workdir / "tracks.csv"
    pd.concat(rows).to_csv(DATA, index=False)
    columns = {"scene": "clip", "track": "id", "time": "t", "x": "x", "y": "y", "type": "label"}
    LOADING = ["--columns", ",".join(f"{k}={v}" for k, v in columns.items()), "--dt", "0.1",
               "--group-by", "scene"]
    scenes = load_tracks(DATA, columns=columns, dt=0.1, stride=5, group_by="scene")
train, test = split_by_group(scenes, seed=0)              # held-out clips
speed = (scenes.target_past[:, -1] - scenes.target_past[:, -2]).norm(dim=-1) / scenes.dt
print(f"{scenes.B} windows, H = {scenes.H}, T = {scenes.T}, dt = {scenes.dt} s; "
      f"{train.B} train / {test.B} test; target speed median {speed.median():.2f} m/s, max {speed.max():.2f}")"""),
    new_markdown_cell(
        "## A predictor of your own\n\n"
        "Any function (or `torch.nn.Module`) from the targets' pasts `[B, H, 2]` (scene-local "
        "metres) to futures `[B, T, 2]` or `[B, K, T, 2]`. Asking for `dt` (a parameter of that "
        "name) gets the time step. Written with torch operations, gradients flow to the past, so "
        "the gradient attacks work on it."
    ),
    new_code_cell("""import torch

def my_predictor(past, dt, horizon=18):
    \"\"\"past [B, H, 2] -> three futures [B, 3, T, 2]: the last 0.5 s's mean velocity, kept
    constant, and the same path 30% slower (braking) and 30% faster.\"\"\"
    lag = min(5, past.shape[1] - 1)
    v = (past[:, -1] - past[:, -1 - lag]) / (lag * dt)                 # [B, 2] m/s
    t = dt * torch.arange(1, horizon + 1, dtype=past.dtype)            # [T] s
    scale = torch.tensor([0.7, 1.0, 1.3], dtype=past.dtype)            # [K]
    return past[:, -1, None, None] + scale[None, :, None, None] * t[None, None, :, None] * v[:, None, None]

from trajectories.predictors import from_callable
from trajectories.training import evaluate

model = from_callable(my_predictor, horizon=scenes.T, name="my_predictor")   # dt is passed (asked for)
evaluate(model, test, k=3)"""),
    new_markdown_cell(
        "## Smooth, attack, certify (the API)\n\n"
        "Position noise sigma = 0.1 m on the target's past; the smoothed predictor averages the "
        "model over noise draws. The whitened-L2 PGD attacks the smoothed model itself (EOT "
        "over its draws) within whitened radius rho = 1 (0.1 m in L2 over the whole past); the "
        "percentile certificate bounds the smoothed median for every perturbation within each "
        "radius, with probability >= 1 - alpha over the noise draws. (The attack's ADE averages the "
        "errors of the three futures; the certificate bounds the median of their mean, the "
        "constant-velocity path, so the two numbers measure different things.)"
    ),
    new_code_cell("""from smoothing import PositionNoise, SmoothedPredictor
from attacks import WhitenedL2PGD
from certify.percentile import percentile_certificate

moving = (test.target_past[:, -1] - test.target_past[:, -2]).norm(dim=-1) / test.dt > 1.0
batch = test[torch.nonzero(moving)[:, 0][: 4 if SMALL else 32]]           # moving vehicles only
noise = PositionNoise(0.1)
smoothed = SmoothedPredictor(model, noise, n=8 if SMALL else 32)
attack = WhitenedL2PGD(smoothed, noise, rho=1.0, steps=5 if SMALL else 40, eot_draws=2 if SMALL else 8, k=3, seed=0)
result = attack.run(batch)
summary = result.to_dict()
print(f"{batch.B} scenes: smoothed ADE {summary['clean_ade_mean']:.3f} m clean -> {summary['ade_mean']:.3f} m "
      f"attacked (whitened norm max {summary['whitened_norm_max']:.3f}, radius 1)")

radii = [0.0, 0.5, 1.0]
cert = percentile_certificate(model, batch, noise, radii=radii, n=200 if SMALL else 2000, alpha=0.05,
                              band="dkw", k=3, seed=0)
bound = cert.certified_ade(batch.target_future)                            # [B, R], inf = abstained
print(cert.statement)
for r, b in zip(radii, bound.T):
    print(f"rho = {r}: median certified ADE bound {np.median(b):.3f} m, abstained on {np.isinf(b).sum()} scenes")"""),
    figure_cell("""from trajcert.report import figures as plots

with torch.no_grad():
    g = torch.Generator().manual_seed(0)
    base_pred = model.sample(batch[:1], 3, generator=g)[0]
    smoothed_pred = smoothed.sample(batch[:1], 3, generator=g)[0]
fig = plots.plot_scene(batch, 0, base_pred=base_pred, smoothed_pred=smoothed_pred, attacked_past=result,
                       certificate=cert, radius_index=2, title="my_predictor, smoothed: tube at rho = 1, PGD attack")
fig"""),
    new_markdown_cell(
        "## The same function through the CLI: `--model MODULE:FACTORY`\n\n"
        "`trajcert certify --model my_module:make --data PATH` **imports `my_module` and runs "
        "`make()`**: use it only with code you trust (it is never triggered by a data or "
        "checkpoint file). A factory with a `horizon` parameter gets the data's number of future "
        "steps; it returns a Predictor, a module or function with `.horizon`, or `(fn, horizon)`."
    ),
    new_code_cell("""import inspect, json, sys
from trajcert.cli import main

source = "import torch\\n\\n\\n" + inspect.getsource(my_predictor) + \"\"\"

def make(horizon):
    def predict(past, dt):
        return my_predictor(past, dt, horizon)
    return predict, horizon
\"\"\"
(workdir / "my_module.py").write_text(source)
sys.path.insert(0, str(workdir))                        # where MODULE is imported from
out = workdir / "certificates.jsonl"
rc = main(["certify", "--model", "my_module:make", "--data", str(DATA), *LOADING, "--max-scenes", "2",
           "--noise", "pos", "--sigma", "0.1", "--radii", "0", "0.5", "1", "--k", "3",
           "--n", "200" if SMALL else "1000", "--out", str(out), "--quiet"])
lines = [json.loads(line) for line in out.read_text().splitlines()]
print("exit status", rc, "| data:", lines[0]["fingerprint"]["data"]["name"],
      "| scenes:", [line["scene_id"] for line in lines[1:]])"""),
    new_markdown_cell(
        "## An audit with a gate of your own\n\n"
        "`trajcert audit` takes the same `--data`, loading options and `--model MODULE:FACTORY`. "
        "Its default gate is written for L-GAP (sigma 0.25 m, collision checks against an ego "
        "agent, which DUT windows do not have), so here a small configuration replaces it with "
        "one threshold of our own (`[gate_options] replace = true`, see `docs/audit.md`)."
    ),
    new_code_cell("""config = workdir / "audit.toml"
config.write_text(f\"\"\"
[data]
max_scenes = {4 if SMALL else 12}
[smoothing]
noises = ["pos"]
sigmas = [0.1]
n_eval = {4 if SMALL else 16}
k = 3
[attack]
d_max = [0.25]
iterations = {3 if SMALL else 20}
eot_draws = 2
pgd_steps = {2 if SMALL else 10}
[certificate]
n = {150 if SMALL else 1000}
n_check = 50
k = 3
[conformal]
calibration_scenes = 12
[report]
worst_scenes = 1
chunk_scenes = 4
[gate_options]
replace = true
[[gate]]
name = "certified ADE bound at rho = 0.5 at most three times the clean ADE"
metric = "certified_ade_ratio"
setting = "pos-0.1"
radius = 0.5
max = 3.0
\"\"\")
report = workdir / "audit-report"
rc = main(["audit", "--config", str(config), "--model", "my_module:make", "--data", str(DATA), *LOADING,
           "--out", str(report), "--quiet"])
print("exit status", rc, "(0: every threshold of the gate passed, 1: one failed)")
print(json.loads((report / "summary.json").read_text())["findings"][0])"""),
]

for name, cells in (
    ("01_quickstart", quickstart),
    ("02_study_experiment", study),
    ("03_audit", audit),
    ("04_own_data_and_model", own),
):
    nb = new_notebook(
        cells=cells,
        metadata={"kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"}},
    )
    keep_ids(nb, HERE / f"{name}.ipynb")
    nbformat.write(nb, HERE / f"{name}.ipynb")
    print("wrote", HERE / f"{name}.ipynb")
