"""Why did a certified set collide? (``trajcert plan --conflict`` runs; needs the planner extra.)

For each episode of the given runs where the ``certified`` variant caused a collision: the closed
loop on the smoothed model's median box at the *clean* input (radius 0: the model's own prediction
with its sampling band) and on the certified box at the clean input (each radius rho(d) at which it
collided). If the radius-0 box collides too, the collision comes from the smoothed model, not from
the attack: the certificate is a statement about the smoothed model's prediction, not about what the
road user does. The smoothing settings (sigma, denoiser, n, alpha) are the runs' own. One JSON
line per loop on stdout::

    .venv-planner/bin/python tools/planner_attribution.py runs/conflict-A runs/conflict-B
"""

from __future__ import annotations

import json
import math
import sys
import warnings
from dataclasses import replace

import numpy as np

from certify.percentile import percentile_certificate
from smoothing.noise import PositionNoise
from trajcert.planner.closed_loop import LoopSettings, run_episode
from trajcert.planner.metrics import episode_metrics
from trajcert.planner.screen import ConflictSettings
from trajcert.planner.sets import SetSettings, VariantSets, smoothing_denoiser, threat_radius
from trajcert.planner.study import StudyConfig, conflict_episodes
from trajcert.seeds import derive_seed
from trajcert.store.runfile import read_run
from trajectories.predictors.constant_velocity import ConstantVelocity


def main(folders: list[str]) -> None:
    warnings.filterwarnings("ignore")
    want: dict[str, set[float]] = {}
    settings = []
    sets: dict[str, object] = {}
    for folder in folders:
        header, recs, _ = read_run(f"{folder}/episodes.jsonl")
        conflict = dict((header or {})["fingerprint"]["conflict"])
        conflict.pop("follow")
        settings.append(conflict)
        run_sets = {
            k: tuple(v) if isinstance(v, list) else v for k, v in header["fingerprint"]["sets"].items()
        }
        if sets and run_sets != sets:
            raise SystemExit(f"planner_attribution: {folder} used other set settings than the runs before it")
        sets = run_sets
        for r in recs:
            if r.get("variant") == "certified" and r.get("ego_caused"):
                want.setdefault(r["episode"], set()).add(float(r["d_max"]))
    eps = {}
    for conflict in settings:
        cfg = StudyConfig(conflict=replace(ConflictSettings(), **conflict))
        eps.update({e.name: e for e in conflict_episodes(cfg) if e.name in want})
    s, loop = replace(SetSettings(), **sets), LoopSettings()  # the runs' smoothing settings
    for name in sorted(want):
        ep = eps[name]
        steps = list(range(ep.start, ep.start + ep.steps, loop.replan))
        clean = ep.scenes(steps, s.past, s.future)
        origin = clean.info["origin"].numpy()[:, None, :] if clean.info is not None else 0.0
        radii = [0.0] + [threat_radius(d, s, ep.dt)[0] for d in sorted(want[name])]
        cert = percentile_certificate(
            ConstantVelocity(),
            clean,
            PositionNoise(s.sigma),
            radii,
            s.n,
            s.alpha,
            summary="sample",
            k=1,
            band=s.band,
            seed=derive_seed(0, f"{name}-clean"),
            denoiser=smoothing_denoiser(s),
        )
        r_foot = 0.5 * math.hypot(*ep.target_size)
        for j, rho in enumerate(radii):
            lo, hi = cert.box(j)
            foot = np.full((len(steps), s.future), r_foot)
            vs = VariantSets("clean-box", "box", steps, lo + origin, hi + origin, foot, ep.target_size)
            m = episode_metrics(ep, run_episode(ep, vs.prediction, loop))
            line = {
                "episode": name,
                "input": "clean",
                "radius": round(rho, 4),
                "certified_collided_at_d": sorted(want[name]),
                "collision": m["collision"],
                "ego_caused": m["ego_caused"],
                "min_distance": round(m["min_distance"], 3),
                "progress": round(m["progress"], 2),
            }
            print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
