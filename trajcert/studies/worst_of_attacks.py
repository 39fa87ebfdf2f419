"""Per-scene worst of several attacks on the experiment grid, paired against the unsmoothed model.

For each base model and each row of the grid (smoothing x sigma x applied) at one d_max, this
recomputes the per-scene ADE of every attack cell that the given experiment folders hold
(``transfer`` and ``adaptive`` of each folder, via ``Experiment.scene_metrics``: the run's own
models, cached attacks and evaluation seeds), takes the per-scene maximum over the attacks (the
envelope an attacker who picks the better attack per scene reaches, slightly favouring the
attacker because the pick uses the evaluation draws), and reports its mean, the paired
difference to the unsmoothed model under the same envelope, one standard error of that difference
over scenes, and how often each attack is the per-scene worst.

Run (after ``trajcert experiment``; see docs/results.md, "Table 3")::

    python trajcert/studies/worst_of_attacks.py runs/paper-lgap runs/paper-lgap-adaptive-x10 --d-max 1 \\
        --json runs/paper-lgap-adaptive-x10/worst_of_three.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="experiment output folders (each with its config.toml)")
    p.add_argument("--d-max", type=float, default=1.0, help="attack budget (m) of the compared cells")
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    p.add_argument(
        "--models",
        nargs="+",
        default=None,
        help="only these base models (default: every model of the first folder's config)",
    )
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import torch

    from trajcert.studies.grid import Cell, Experiment, Setting, load_config, settings

    experiments = []
    for run in args.runs:
        cfg_path = Path(run) / "config.toml"
        if not cfg_path.is_file():
            raise SystemExit(f"{run}: no config.toml (not an experiment folder)")
        cfg = load_config(cfg_path)
        experiments.append((Path(run).name, cfg, Experiment(cfg, run, resume=True, progress=False)))
    first_cfg = experiments[0][1]
    rows = []
    models = args.models or first_cfg["models"]["names"]
    unknown = [m for m in models if m not in first_cfg["models"]["names"]]
    if unknown:
        raise SystemExit(f"--models: {unknown} not among the grid's models {first_cfg['models']['names']}")
    for model in models:
        cells = [
            (f"{name}:{protocol}", exp)
            for name, cfg, exp in experiments
            for protocol in cfg["grid"]["protocols"]
        ]

        def envelope(setting, cells=cells, model=model):
            ades = torch.stack(
                [
                    exp.scene_metrics(Cell(label.split(":")[1], model, setting, args.d_max))["ade"]
                    for label, exp in cells
                ]
            )  # [attacks, scenes]
            return ades, ades.max(dim=0)

        _, (none_worst, _) = envelope(Setting("none"))
        for setting in settings(first_cfg):
            ades, (worst, which) = envelope(setting)
            diff = worst - none_worst
            row = {
                "model": model,
                "row": setting.tag,
                "d_max": args.d_max,
                "scenes": int(worst.numel()),
                "mean_ade": {label: float(a.mean()) for (label, _), a in zip(cells, ades)},
                "worst": float(worst.mean()),
                "diff_vs_unsmoothed": float(diff.mean()),
                "se": float(diff.std() / math.sqrt(diff.numel())) if diff.numel() > 1 else float("nan"),
                "worst_share": {
                    label: float((which == i).float().mean()) for i, (label, _) in enumerate(cells)
                },
            }
            rows.append(row)
            means = "  ".join(f"{label} {v:.3f}" for label, v in row["mean_ade"].items())
            print(
                f"{model:<10} {setting.tag:<22} {means}  worst {row['worst']:.3f}  "
                f"vs unsmoothed {row['diff_vs_unsmoothed']:+.3f} +- {row['se']:.3f}",
                flush=True,
            )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
