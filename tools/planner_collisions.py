"""Every collision of ``trajcert plan --conflict`` runs, classified (needs the planner extra).

The run store keeps per closed loop whether and when it collided, not the ego's states, so each
colliding cell of the kept episodes is run again with the run's own settings (same seeds: the same
loop) and its first collision step classified by :func:`trajcert.planner.fault.classify` (nuPlan's
at-fault taxonomy beside the study's rule, where on the ego, both speeds). ``same`` says whether the
rerun collided at the recorded step. For the L-GAP crossings (the recorded ego shifted along its
path to meet the left-turning car, :func:`trajcert.planner.episodes.critical`) the line also
carries the recorded timing: when the recorded (unshifted) ego passed the conflict point relative to
the turning car (the gap its human driver accepted) and the shift in metres and seconds. One JSON line per
loop appended to OUT (resumable)::

    OMP_NUM_THREADS=1 nice -n 10 .venv-planner/bin/python tools/planner_collisions.py OUT.jsonl \
        runs/conflict3-A runs/conflict3-B [--part I K] [--variants certified robust ...]
    .venv-planner/bin/python tools/planner_collisions.py OUT.jsonl --report [RUN ...]

(``--report RUN ...`` adds the collisions of runs whose records carry their own ``fault``.)
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections import Counter, defaultdict
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from trajcert.planner.closed_loop import LoopSettings
from trajcert.planner.episodes import Episode, lgap_episodes
from trajcert.planner.screen import ConflictSettings
from trajcert.planner.sets import SetSettings
from trajcert.planner.study import (
    StudyConfig,
    calibrations,
    conflict_calibration,
    conflict_episodes,
    run_cells,
)
from trajcert.store.runfile import read_run
from trajectories.datasets.lgap import load_lgap
from trajectories.predictors.constant_velocity import ConstantVelocity

ORDER = ("certified", "robust", "plain-clean", "reach", "reach-cr", "blind", "plain-attacked")


def _config(fp: dict[str, Any]) -> StudyConfig:
    conflict = dict(fp["conflict"])
    follow = conflict.pop("follow")
    cs = replace(ConflictSettings(), **conflict)
    cs = replace(cs, follow=replace(cs.follow, **follow))
    sets = {k: tuple(v) if isinstance(v, list) else v for k, v in fp["sets"].items()}
    loop = {k: tuple(v) if isinstance(v, list) else v for k, v in fp["loop"].items()}
    return StudyConfig(
        conflict=cs,
        d_max=tuple(fp["d_max"]),
        sets=replace(SetSettings(), **sets),
        loop=replace(LoopSettings(), **loop),
        calibration_scenes=int(fp["calibration_scenes"]),
        seed=int(fp["seed"]),
    )


def _recorded_timing(ep: Episode, originals: dict[str, Episode]) -> dict[str, Any]:
    """The unshifted recorded ego's passage of the conflict point relative to the target's."""
    orig = originals.get(ep.name.removesuffix("-critical"))
    j = int(ep.info["conflict_step"])
    if orig is None:
        return {}
    point = orig.target[j]
    d = np.linalg.norm(orig.ego - point, axis=1)
    a = int(np.nanargmin(d))
    speed = float(ep.ego_speed)
    return {
        "target_at_conflict_s": round(j * ep.dt, 2),
        "recorded_ego_nearest_s": round(a * ep.dt, 2),
        "recorded_ego_nearest_m": round(float(d[a]), 2),
        "recorded_gap_s": round((a - j) * ep.dt, 2),
        "shift_m": round(float(ep.info["shift"]), 2),
        "shift_s": round(float(ep.info["shift"]) / max(speed, 1e-9), 2),
        "ego_start_speed": round(speed, 2),
        "start_step": int(ep.start),
        "steps": int(ep.steps),
        "target_size": list(ep.target_size),
    }


def run(out: Path, folders: list[str], part: tuple[int, int], variants: list[str]) -> None:
    done = set()
    if out.exists():
        for line in out.read_text().splitlines():
            r = json.loads(line)
            done.add((r["folder"], r["episode"], r["variant"], r["d_max"], r["attack"]))
    model = ConstantVelocity()
    for folder in folders:
        header, recs, _ = read_run(Path(folder) / "episodes.jsonl")
        fp = header["fingerprint"]
        cfg = _config(fp)
        kept = {r["episode"] for r in recs if r.get("variant") == "certified"}
        hits = [
            r
            for r in recs
            if r.get("collision") and r["episode"] in kept and (not variants or r["variant"] in variants)
        ]
        hits.sort(
            key=lambda r: ("lgap" not in r["episode"] or "-lead-" in r["episode"], ORDER.index(r["variant"]))
        )
        hits = hits[part[0] :: part[1]]
        hits = [r for r in hits if (folder, r["episode"], r["variant"], r["d_max"], r["attack"]) not in done]
        if not hits:
            continue
        eps = {e.name: e for e in conflict_episodes(cfg) if e.name in kept}
        originals: dict[str, Episode] = {}
        if any(e.source == "lgap" and "-lead-" not in e.name for e in eps.values()):
            originals = {e.name: e for e in lgap_episodes(load_lgap(future_steps=18), 10**6)}
        robust = {}
        if any(r["variant"] == "robust" for r in hits):
            robust = calibrations(cfg, model, conflict_calibration(cfg, list(eps.values())))
        print(f"{folder}: {len(hits)} colliding loops to rerun", file=sys.stderr, flush=True)
        for r in hits:
            cell = (r["episode"], r["variant"], r["d_max"], r["attack"])
            (new,) = list(run_cells(eps, [cell], model, cfg, robust))
            ep = eps[r["episode"]]
            line = {
                "folder": folder,
                "episode": r["episode"],
                "source": r["source"],
                "kind": "follow" if "-lead-" in r["episode"] else "crossing",
                "variant": r["variant"],
                "d_max": r["d_max"],
                "attack": r["attack"],
                "recorded": {"collision_step": r["collision_step"], "ego_caused": r["ego_caused"]},
                "rerun": {
                    k: new[k] for k in ("collision", "collision_step", "ego_caused", "fault", "min_distance")
                },
                "same": bool(new["collision"]) and new["collision_step"] == r["collision_step"],
                "sets": {k: fp["sets"][k] for k in ("sigma", "denoiser")},
            }
            if ep.source == "lgap" and "-lead-" not in ep.name:
                line["timing"] = _recorded_timing(ep, originals)
            with open(out, "a") as fh:
                fh.write(json.dumps(line) + "\n")
            f = new["fault"] or {}
            print(
                f"{r['episode']} {r['variant']} {r['d_max']} {r['attack']}: {f.get('type')} "
                f"at fault {f.get('at_fault_nuplan')} rule {f.get('ego_caused_rule')} same {line['same']}",
                file=sys.stderr,
                flush=True,
            )


def _rows(out: Path, folders: list[str]) -> list[dict[str, Any]]:
    """The classified collisions: OUT's lines, plus the colliding records of ``folders`` that carry
    their own ``fault`` (runs made after trajcert.planner.fault existed), kept episodes only."""
    lines = [json.loads(s) for s in out.read_text().splitlines()] if out.exists() else []
    rows = [{**r, "fault": r["rerun"]["fault"]} for r in lines]
    for folder in folders:
        _, recs, _ = read_run(Path(folder) / "episodes.jsonl")
        kept = {r["episode"] for r in recs if r.get("variant") == "certified"}
        for r in recs:
            if r.get("collision") and r["episode"] in kept and r.get("fault") is not None:
                rows.append(
                    {**r, "folder": folder, "kind": "follow" if "-lead-" in r["episode"] else "crossing"}
                )
    return rows


def report(out: Path, folders: list[str]) -> None:
    """Per row (variant, budget; the two attacks of an attacked variant pooled per episode, as the
    study's ``worst`` rows) and source: episodes with a collision, those ego-caused by the study's
    rule and those at fault by nuPlan's, and the collisions (loops) per nuPlan type."""
    rows = _rows(out, folders)
    eps: dict[tuple[str, str], dict[str, dict[str, bool]]] = defaultdict(dict)
    types: dict[tuple[str, str], Counter] = defaultdict(Counter)
    for r in rows:
        f = r["fault"]
        label = r["variant"] if r["d_max"] is None else f"{r['variant']} @ {r['d_max']:g} m"
        for src in (r["source"], "all"):
            e = eps[(label, src)].setdefault(r["episode"], {"rule": False, "nuplan": False})
            e["rule"] |= bool(f["ego_caused_rule"])
            e["nuplan"] |= bool(f["at_fault_nuplan"])
            types[(label, src)][f["type"]] += 1
    same = sum(bool(r.get("same", True)) for r in rows)
    print(f"{len(rows)} collisions ({same} reran at the recorded step or carry their own classification)")
    for (label, src), e in sorted(eps.items(), key=lambda kv: (kv[0][1] != "all", kv[0][1], kv[0][0])):
        t = types[(label, src)]
        print(
            f"{src:8s} {label:28s} episodes {len(e):2d}, ego-caused (rule) {sum(v['rule'] for v in e.values()):2d}, "
            f"at fault (nuPlan) {sum(v['nuplan'] for v in e.values()):2d} | loops: "
            + ", ".join(f"{k} {v}" for k, v in sorted(t.items()))
        )


def main() -> None:
    warnings.filterwarnings("ignore")
    p = argparse.ArgumentParser()
    p.add_argument("out")
    p.add_argument("folders", nargs="*")
    p.add_argument("--part", nargs=2, type=int, default=[0, 1], metavar=("I", "K"))
    p.add_argument("--variants", nargs="*", default=[])
    p.add_argument("--report", action="store_true")
    a = p.parse_intermixed_args()  # OUT --report RUN ...: the runs after the flag are positionals too
    if a.report:
        report(Path(a.out), a.folders)
    else:
        run(Path(a.out), a.folders, (a.part[0], a.part[1]), a.variants)


if __name__ == "__main__":
    main()
