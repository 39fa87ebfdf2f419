"""Choose the conflict study's certified setting on VALIDATION episodes (not the study's test ones).

The test episodes of ``trajcert plan --conflict`` are the first ``n`` candidates of each source
(ConflictSettings' counts: DUT leads 25, L-GAP leads 30, L-GAP crossings 20, DUT crossings 10,
generated highway leads 10 of seed 0). The validation candidates here are the next ones of each
source (DUT leads 25.., L-GAP leads 30.., L-GAP crossings 20.., DUT crossings 10..: the DUT and L-GAP
leads are all in the test set, so validation has L-GAP crossings, a DUT crossing and highway leads),
generated highway leads of another seed (7; the robust calibration uses seed 1) and DUT tracks that
slow down by 0.2-0.5 m/s (other tracks than the test set's; none passes the screening, so they serve
``--include dut-val`` runs: progress only). They are screened like the
study's (told the truth the ego keeps clear; blind it collides or comes within 1 m), then every
candidate setting (sigma, denoiser) drives the ``certified`` variant under its aimed attacks
(adaptive, adaptive-hide) at each d_max, and ``reference`` drives the clean plain planner (the
progress reference). One JSON line per closed loop, appended to ``OUT/validation.jsonl``
(resumable: done loops are skipped); ``report`` prints each setting's collisions and progress
(docs/results.md, "A planner in the loop", third round)::

    OMP_NUM_THREADS=1 nice -n 10 .venv-planner/bin/python tools/planner_validation.py screen OUT
    OMP_NUM_THREADS=1 nice -n 10 .venv-planner/bin/python tools/planner_validation.py reference OUT
    OMP_NUM_THREADS=1 nice -n 10 .venv-planner/bin/python tools/planner_validation.py run OUT \
        --setting 1.0:projection:1 --setting 1.0:projection:2:4 --d-max 0.25 0.5
    .venv-planner/bin/python tools/planner_validation.py report OUT
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Any

from trajcert.planner.episodes import Episode, dut_episodes, lgap_episodes
from trajcert.planner.lead import dut_lead_episodes, highway_lead_episodes, scenes_lead_episodes
from trajcert.planner.screen import ConflictSettings, _crossings, verdict
from trajcert.planner.study import StudyConfig, run_cells
from trajectories.datasets.lgap import default_data_root, load_lgap
from trajectories.predictors.constant_velocity import ConstantVelocity

COUNTS = {
    "dut_lead": 8,
    "lgap_lead": 10,
    "lgap_crossing": 12,
    "dut_crossing": 8,
    "highway_lead": 10,
    "dut_slow_lead": 12,
}


def candidates() -> list[Episode]:
    cs, root = ConflictSettings(), default_data_root()
    f = cs.follow
    lgap = load_lgap(future_steps=18)
    # DUT leads: the test set takes all 25 tracks that slow down by >= 0.5 m/s (none left over)
    eps = dut_lead_episodes(root / "dut", settings=f)[cs.dut_lead : cs.dut_lead + COUNTS["dut_lead"]]
    eps += scenes_lead_episodes(lgap, "lgap", agents=(1,), settings=f)[
        cs.lgap_lead : cs.lgap_lead + COUNTS["lgap_lead"]
    ]
    eps += _crossings(lgap_episodes(lgap, 10**6), cs.lgap_crossing + COUNTS["lgap_crossing"])[
        cs.lgap_crossing :
    ]
    pairs = dut_episodes(root / "dut", count=10**6, dt=0.1, past=f.past, near=math.inf)
    eps += _crossings(pairs, cs.dut_crossing + COUNTS["dut_crossing"])[cs.dut_crossing :]
    eps += dut_slow_leads(COUNTS["dut_slow_lead"])
    hw = highway_lead_episodes(COUNTS["highway_lead"], seed=7, settings=f)
    for e in hw:
        e.name = e.name.replace("highway-lead-", "highway-val-")
    return eps + hw


def dut_slow_leads(count: int) -> list[Episode]:
    """DUT vehicle tracks that slow down by 0.2-0.5 m/s (the test set takes every track slowing by
    >= 0.5 m/s, so these are other tracks), as lead episodes; tracks that do not move are skipped."""
    from trajcert.planner.lead import _candidate, dut_vehicle_tracks

    s, dt, out = ConflictSettings().follow, 0.1, []
    for clip, vid, track in dut_vehicle_tracks(default_data_root() / "dut", dt, s.past + s.min_steps):
        try:
            c = _candidate(track, dt, f"dut-val-{clip}-{vid}", "dut", s, 0.2, info={"clip": clip})
        except ValueError:
            continue
        if c is not None and c[1].ego_speed >= 1.5 and c[0] < 0.5:
            out.append(c)
    out.sort(key=lambda c: -c[0])
    return [ep for _, ep in out][:count]


def config_for(spec: str, base: StudyConfig) -> StudyConfig:
    """``base`` with the setting ``SIGMA:DENOISER[@N][+linear][/hH]``: position noise SIGMA metres, the
    denoiser spec, N Monte Carlo samples (default: base's), the exact linear tube
    (trajcert.planner.linear_tube), the planner's horizon and the sets' length H steps."""
    sigma, den = spec.split(":", 1)
    den, _, h = den.partition("/h")
    den, _, tube = den.partition("+")
    den, _, n = den.partition("@")
    sets = replace(base.sets, sigma=float(sigma), denoiser=den, tube=tube or "percentile")  # type: ignore[arg-type]
    cfg = replace(base, sets=replace(sets, n=int(n)) if n else sets)
    if h:
        cfg = replace(cfg, sets=replace(cfg.sets, future=int(h)), loop=replace(cfg.loop, horizon=int(h)))
    return cfg


def _done(out: Path) -> dict[tuple, dict[str, Any]]:
    path = out / "validation.jsonl"
    recs = [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []
    return {(r["episode"], r["setting"], r["variant"], r.get("d_max"), r.get("attack")): r for r in recs}


def _append(out: Path, rec: dict[str, Any]) -> None:
    with open(out / "validation.jsonl", "a") as fh:
        fh.write(json.dumps(rec) + "\n")


def screen(out: Path) -> None:
    done = _done(out)
    eps = candidates()
    cfg = StudyConfig(conflict=ConflictSettings())
    by = {e.name: e for e in eps}
    print(f"validation: {len(eps)} candidates", file=sys.stderr, flush=True)
    for e in eps:
        todo = [
            (e.name, v, None, None) for v in ("oracle", "blind") if (e.name, "-", v, None, None) not in done
        ]
        if not todo:
            continue
        try:
            for rec in run_cells(by, todo, ConstantVelocity(), cfg, {}):
                _append(out, {**rec, "setting": "-"})
        except Exception as err:  # noqa: BLE001 - a path the planner's frame rejects
            _append(
                out, {"episode": e.name, "setting": "-", "variant": "screen-error", "error": str(err)[:200]}
            )
        print(f"screened {e.name}", file=sys.stderr, flush=True)


def kept(out: Path) -> list[str]:
    done = _done(out)
    names = dict.fromkeys(k[0] for k in done if k[1] == "-")
    return [
        n
        for n in names
        if (n, "-", "oracle", None, None) in done
        and (n, "-", "blind", None, None) in done
        and verdict(done[(n, "-", "oracle", None, None)], done[(n, "-", "blind", None, None)], 1.0)["kept"]
    ]


def _screened(out: Path, prefix: str) -> list[str]:
    done = _done(out)
    return list(dict.fromkeys(k[0] for k in done if k[1] == "-" and k[0].startswith(prefix)))


def run(
    out: Path, settings: list[str], d_max: list[float], part: tuple[int, int] = (0, 1), include: str = ""
) -> None:
    """Episode by episode (``part`` = (i, k): every k-th kept episode from the i-th), every setting;
    ``include``: also the screened episodes whose name starts with it, kept or not (progress only)."""
    names = kept(out) if not include else [n for n in _screened(out, include) if n not in kept(out)]
    names = names[part[0] :: part[1]]
    by = {e.name: e for e in candidates() if e.name in names}
    print(f"validation: {len(names)} kept episodes: {names}", file=sys.stderr, flush=True)
    for name in names:
        for spec in settings:
            cfg = config_for(spec, StudyConfig(conflict=ConflictSettings()))
            done = _done(out)
            todo = [
                (name, "certified", float(d), a)
                for d in d_max
                for a in ("adaptive", "adaptive-hide")
                if (name, spec, "certified", float(d), a) not in done
            ]
            for rec in run_cells(by, todo, ConstantVelocity(), cfg, {}):
                _append(out, {**rec, "setting": spec})
            print(f"{spec} {name} done", file=sys.stderr, flush=True)


def reference(out: Path, include: str = "") -> None:
    """The clean plain planner on every kept episode (and the ``include`` ones): the progress reference."""
    names = kept(out) + ([n for n in _screened(out, include) if n not in kept(out)] if include else [])
    by = {e.name: e for e in candidates() if e.name in names}
    cfg = StudyConfig(conflict=ConflictSettings())
    done = _done(out)
    todo = [(n, "plain-clean", None, None) for n in names if (n, "-", "plain-clean", None, None) not in done]
    for rec in run_cells(by, todo, ConstantVelocity(), cfg, {}):
        _append(out, {**rec, "setting": "-"})


def report(out: Path, include: str = "") -> None:
    """Per setting and budget: ego-caused collisions and progress on the kept episodes, or with
    ``include`` on the screened episodes of that prefix that were not kept (they need no reaction:
    progress only)."""
    done = _done(out)
    names = kept(out) if not include else [n for n in _screened(out, include) if n not in kept(out)]
    clean = {n: done.get((n, "-", "plain-clean", None, None)) for n in names}
    ref = {n: done[(n, "-", "oracle", None, None)] for n in names}
    hits = sorted(n for n, r in clean.items() if r is not None and r["ego_caused"])
    print(f"plain-clean: ego-caused {len(hits)} of {sum(r is not None for r in clean.values())} {hits}")
    specs = sorted({k[1] for k in done if k[1] != "-"})
    print(f"{len(names)} {'kept' if not include else 'not kept (' + include + '*)'} validation episodes")
    for spec in specs:
        for d in sorted({k[3] for k in done if k[1] == spec}):
            rows = [r for k, r in done.items() if k[1] == spec and k[3] == d and k[0] in ref]
            if not rows:
                continue
            eps = {r["episode"] for r in rows}
            worst: dict[str, bool] = {}
            for r in rows:
                worst[r["episode"]] = worst.get(r["episode"], False) or bool(r["ego_caused"])
            prog = sum(r["progress"] for r in rows) / max(1, sum(ref[r["episode"]]["progress"] for r in rows))
            with_clean = [r for r in rows if clean.get(r["episode"]) is not None]
            vs = sum(r["progress"] for r in with_clean) / max(
                1e-9, sum(clean[r["episode"]]["progress"] for r in with_clean)
            )
            hit = sorted(e for e, c in worst.items() if c)
            print(
                f"{spec} d={d}: {len(eps)} episodes, ego-caused (worst of 2 attacks) {len(hit)}, "
                f"progress / oracle's {prog:.3f}, / clean plain's {vs:.3f} ({len(with_clean)} loops)  {hit}"
            )


def main() -> None:
    warnings.filterwarnings("ignore")
    p = argparse.ArgumentParser()
    p.add_argument("what", choices=["screen", "reference", "run", "report"])
    p.add_argument("out")
    p.add_argument("--setting", action="append", default=[], help="SIGMA:DENOISER_SPEC[@N][+linear]")
    p.add_argument("--d-max", nargs="+", type=float, default=[0.25, 0.5])
    p.add_argument(
        "--part", nargs=2, type=int, default=[0, 1], metavar=("I", "K"), help="every K-th episode from I"
    )
    p.add_argument("--include", default="", help="episodes named PREFIX* that were not kept (progress only)")
    a = p.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    if a.what == "screen":
        screen(out)
    elif a.what == "reference":
        reference(out, a.include)
    elif a.what == "run":
        run(out, a.setting, a.d_max, (a.part[0], a.part[1]), a.include)
    else:
        report(out, a.include)


if __name__ == "__main__":
    main()
