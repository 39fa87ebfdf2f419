"""The certified cells of a finished ``trajcert plan --conflict`` run, re-driven with another setting.

For a setting that changes what every variant would see (e.g. the planner's horizon), a whole
study rerun repeats every cell; this drives only the ``certified`` variant (both aimed attacks, each
d_max) on the run's kept episodes with the setting ``SIGMA:DENOISER[@N][+linear][/hH]`` (the grammar
of ``tools/planner_validation.py``) and compares it with the run's own clean plain planner, as
the validation report does. One JSON line per loop appended to OUT (resumable)::

    OMP_NUM_THREADS=1 nice -n 10 .venv-planner/bin/python tools/planner_test_cells.py run OUT.jsonl RUN \
        --setting 2.0:projection:2:4/h20 [--part I K]
    .venv-planner/bin/python tools/planner_test_cells.py report OUT.jsonl RUN [RUN ...]
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path
from typing import Any

from trajcert.planner.study import conflict_episodes, run_cells
from trajcert.store.runfile import read_run
from trajectories.predictors.constant_velocity import ConstantVelocity


def run(out: Path, folder: str, spec: str, part: tuple[int, int]) -> None:
    from planner_collisions import _config  # tools/ is on sys.path when run as a script
    from planner_validation import config_for

    header, recs, _ = read_run(Path(folder) / "episodes.jsonl")
    cfg = config_for(spec, _config(header["fingerprint"]))
    kept = sorted({r["episode"] for r in recs if r.get("variant") == "certified"})[part[0] :: part[1]]
    done = set()
    if out.exists():
        done = {
            (r["episode"], r["d_max"], r["attack"], r["setting"])
            for r in map(json.loads, out.read_text().splitlines())
        }
    eps = {e.name: e for e in conflict_episodes(cfg) if e.name in kept}
    for name in kept:
        todo = [
            (name, "certified", float(d), a)
            for d in cfg.d_max
            for a in ("adaptive", "adaptive-hide")
            if (name, float(d), a, spec) not in done
        ]
        for rec in run_cells(eps, todo, ConstantVelocity(), cfg, {}):
            with open(out, "a") as fh:
                fh.write(json.dumps({**rec, "setting": spec, "folder": folder}) + "\n")
        print(f"{spec} {name} done", file=sys.stderr, flush=True)


def report(out: Path, folders: list[str]) -> None:
    """Per budget, for each setting and source and for all lines pooled: per episode the worse of the
    two attacks (an ego-caused collision if either has one, else less progress; the study's
    ``worst`` rows), episodes with an ego-caused collision and progress vs the runs' clean plain
    planner (ratio of sums)."""
    clean: dict[str, dict[str, Any]] = {}
    for folder in folders:
        _, recs, _ = read_run(Path(folder) / "episodes.jsonl")
        clean.update({r["episode"]: r for r in recs if r.get("variant") == "plain-clean"})
    rows = [json.loads(s) for s in out.read_text().splitlines()]
    groups = sorted({(r["setting"], r["source"]) for r in rows}) + [("all settings", "all")]
    for d in sorted({r["d_max"] for r in rows}):
        for spec, src in groups:
            worst: dict[str, dict[str, Any]] = {}
            for r in rows:
                if r["d_max"] != d or (src != "all" and (r["setting"], r["source"]) != (spec, src)):
                    continue
                w = worst.get(r["episode"])
                if w is None or (not r["ego_caused"], r["progress"]) < (not w["ego_caused"], w["progress"]):
                    worst[r["episode"]] = r
            hit = sorted(e for e, r in worst.items() if r["ego_caused"])
            vs = sum(r["progress"] for r in worst.values()) / max(
                1e-9, sum(clean[e]["progress"] for e in worst)
            )
            print(
                f"d={d:g} {spec} {src}: {len(worst)} episodes, ego-caused {len(hit)}, progress vs clean plain {vs:.3f} {hit}"
            )


def main() -> None:
    warnings.filterwarnings("ignore")
    p = argparse.ArgumentParser()
    p.add_argument("what", choices=["run", "report"])
    p.add_argument("out")
    p.add_argument("folders", nargs="+")
    p.add_argument("--setting", default="")
    p.add_argument("--part", nargs=2, type=int, default=[0, 1], metavar=("I", "K"))
    a = p.parse_args()
    if a.what == "run":
        run(Path(a.out), a.folders[0], a.setting, (a.part[0], a.part[1]))
    else:
        report(Path(a.out), a.folders)


if __name__ == "__main__":
    main()
