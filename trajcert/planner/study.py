"""The closed-loop study (``trajcert plan``): the reactive planner drives on every variant's sets.

Episodes (:mod:`trajcert.planner.episodes`): L-GAP scenes with its ego (accepted gaps, tightest
first), DUT vehicle pairs, the CommonRoad files' planning problems; ``smoke`` uses one synthetic
gap-acceptance scene (no data needed); ``critical`` shifts every recorded ego along its path so
that it would meet the target (:func:`trajcert.planner.episodes.critical`; episodes without a
recorded ego or whose target never comes near the ego's path are left out). Cells: per episode the
clean plain prediction, the blind planner (no target) and the reachable set; per budget ``d_max`` the attacked plain prediction,
the certified tube at the threat set and the robust conformal tube (:mod:`trajcert.planner.sets`).
By default each attacked variant faces the attack aimed at it (:data:`STRONGEST`: the transferred
attack is white-box on the base model, the adaptive one on the smoothed model); ``attacks`` runs
every variant under each named attack instead. Each cell is one closed loop (:func:`trajcert.planner.closed_loop.run_episode`) scored by
:func:`trajcert.planner.metrics.episode_metrics` (and TTC*).

Output folder (the run store, :class:`trajcert.store.RunDir`): ``episodes.jsonl`` (one sealed
line per cell, appended as it finishes; ``--resume`` skips the cells it holds and refuses other
settings; ``reuse`` copies from finished runs the cells that do not depend on the smoothing
settings, :func:`reusable_records`), ``summary.json`` and ``summary.md`` (:func:`trajcert.planner.summary.summarise`).
The robust conformal tube is calibrated per data source on windows that no episode uses
(L-GAP: the other scenes; DUT: clips without an episode; CommonRoad: the files' other
obstacles), the same windows on every run (seeded).
"""

from __future__ import annotations

import glob
import math
import os
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from certify.conformal import RobustConformal
from smoothing.noise import PositionNoise
from trajcert.planner.closed_loop import LoopSettings, run_episode
from trajcert.planner.episodes import (
    Episode,
    commonroad_episodes,
    critical,
    dut_episodes,
    from_scenes,
    lgap_episodes,
)
from trajcert.planner.lead import highway_lead_episodes
from trajcert.planner.metrics import episode_metrics, ttc_star
from trajcert.planner.screen import ConflictSettings, conflict_candidates, screen_counts, verdict
from trajcert.planner.sets import SetSettings, episode_sets, smoothing_denoiser, threat_radius
from trajcert.seeds import derive_seed
from trajcert.store import RunDir, UsageError, scenes_hash
from trajectories.datasets.commonroad import load_commonroad
from trajectories.datasets.dut import load_dut
from trajectories.datasets.lgap import default_data_root, load_lgap
from trajectories.datasets.synthetic import gap_acceptance
from trajectories.predictors.constant_velocity import ConstantVelocity
from trajectories.scene import Scenes

__all__ = [
    "STRONGEST",
    "StudyConfig",
    "build_episodes",
    "calibrations",
    "cells",
    "run_cells",
    "reusable_records",
    "run_study",
    "smoke_config",
    "smoke_conflict_config",
    "conflict_calibration",
    "conflict_episodes",
]


@dataclass(frozen=True)
class StudyConfig:
    """What the study runs: episode counts per source, budgets, attacks and the two settings objects."""

    lgap: int = 20
    dut: int = 10
    commonroad: bool = True
    smoke: bool = False
    critical: bool = False
    d_max: tuple[float, ...] = (0.25, 0.5)
    attacks: tuple[str, ...] = ()
    sets: SetSettings = field(default_factory=SetSettings)
    loop: LoopSettings = field(default_factory=LoopSettings)
    calibration_scenes: int = 150
    seed: int = 0
    data_root: str | None = None
    conflict: ConflictSettings | None = None

    def fingerprint(self) -> dict[str, Any]:
        return {
            "study": "planner-closed-loop",
            "lgap": self.lgap,
            "dut": self.dut,
            "commonroad": self.commonroad,
            "smoke": self.smoke,
            **({"critical": True} if self.critical else {}),  # absent = False (runs from before the option)
            "d_max": list(self.d_max),
            "attacks": list(self.attacks),
            "sets": self.sets.config(),
            "loop": self.loop.config(),
            "calibration_scenes": self.calibration_scenes,
            "seed": self.seed,
            "model": "cv",
            **({"conflict": self.conflict.config()} if self.conflict is not None else {}),
        }


def smoke_config() -> StudyConfig:
    """One synthetic episode, the attacks at 0.25 m, few draws and a short horizon (seconds)."""
    return StudyConfig(
        lgap=1,
        dut=0,
        commonroad=False,
        smoke=True,
        d_max=(0.25,),
        sets=replace(SetSettings(), future=15, n=300, attack_iterations=5, eot_draws=2),
        loop=replace(LoopSettings(), horizon=15, replan=4, sampling_levels=2),
        calibration_scenes=40,
    )


def smoke_conflict_config() -> StudyConfig:
    """The smoke run of the conflict study: one generated braking highway lead (no data needed)."""
    base = smoke_config()
    cs = ConflictSettings(smoke=True)
    return replace(base, lgap=0, conflict=replace(cs, follow=replace(cs.follow, steps=25)))


def _root(cfg: StudyConfig) -> Path:
    return Path(cfg.data_root) if cfg.data_root else default_data_root()


def build_episodes(cfg: StudyConfig) -> tuple[list[Episode], dict[str, Scenes]]:
    """The episodes and, per source, the calibration windows of the robust conformal tube."""
    s = cfg.sets
    episodes: list[Episode] = []
    calib: dict[str, Scenes] = {}
    offsets = range(0, 12, cfg.loop.replan)

    def windows(eps: Sequence[Episode]) -> Scenes:
        return Scenes.cat(
            [e.scenes([e.start + o for o in offsets if o < e.steps], s.past, s.future) for e in eps]
        )

    if cfg.smoke:
        scenes = gap_acceptance(cfg.calibration_scenes + 20, seed=cfg.seed)
        eps = lgap_episodes(scenes, cfg.lgap)
        used = {e.info["scene"] for e in eps}
        episodes += eps
        calib["lgap"] = windows(
            [from_scenes(scenes, i) for i in range(scenes.B) if i not in used][: cfg.calibration_scenes]
        )
        return episodes, calib
    root = _root(cfg)
    if cfg.lgap:
        lg = load_lgap()
        eps = lgap_episodes(lg, cfg.lgap)
        used = {e.info["scene"] for e in eps}
        rest = [i for i in np.random.default_rng(cfg.seed).permutation(lg.B) if int(i) not in used]
        episodes += eps
        calib["lgap"] = windows([from_scenes(lg, int(i)) for i in rest[: cfg.calibration_scenes]])
    if cfg.dut:
        if cfg.critical:  # every pair whose shifted ego meets its target and could stop before it
            every = dut_episodes(root / "dut", count=10**6, dt=0.1, past=s.past, near=math.inf)
            eps = [e for e in every if critical(e) is not None][: cfg.dut]
        else:
            eps = dut_episodes(root / "dut", count=cfg.dut, dt=0.1, past=s.past)
        episodes += eps
        clips = sorted({e.info["clip"] for e in eps})
        dut = load_dut(root / "dut", target_types="veh", past=s.past, future=s.future, stride=10)
        names = dut.meta["scene_names"]
        keep = [j for j in range(dut.B) if names[int(dut.info["scene"][j])] not in clips] if dut.info else []
        pick = np.random.default_rng(cfg.seed).permutation(keep)[: cfg.calibration_scenes * 2]
        calib["dut"] = dut[np.sort(pick).tolist()]
    if cfg.commonroad:
        parts = []
        for path in sorted(glob.glob(str(root / "commonroad" / "*.xml"))):
            eps = commonroad_episodes(path, past=s.past)
            episodes += eps
            targets = {e.info["obstacle_id"] for e in eps}
            sc = load_commonroad(path, past=s.past, future=s.future, stride=3)
            others = (
                [j for j in range(sc.B) if int(sc.info["obstacle_id"][j]) not in targets] if sc.info else []
            )
            parts.append(sc[others])
        if parts:
            calib["commonroad"] = Scenes.cat(parts)
    if cfg.critical:  # shift each recorded ego so that it would meet the target (episodes.critical)
        shifted = [critical(e) for e in episodes]
        episodes = [e for e in shifted if e is not None]
    if not episodes:
        raise UsageError("trajcert plan: no episode (pass --lgap N, --dut N or --commonroad, or --smoke)")
    return episodes, calib


def _windows(cfg: StudyConfig, eps: Sequence[Episode]) -> Scenes:
    offsets = range(0, 12, cfg.loop.replan)
    return Scenes.cat(
        [e.scenes([e.start + o for o in offsets if o < e.steps], cfg.sets.past, cfg.sets.future) for e in eps]
    )


def conflict_episodes(cfg: StudyConfig) -> list[Episode]:
    """The conflict study's candidates (:func:`trajcert.planner.screen.conflict_candidates`)."""
    assert cfg.conflict is not None
    lgap = None
    if not cfg.conflict.smoke and (cfg.conflict.lgap_lead or cfg.conflict.lgap_crossing):
        lgap = load_lgap(future_steps=18)
    eps = conflict_candidates(cfg.conflict, _root(cfg), lgap)
    if cfg.smoke and not eps:
        raise UsageError("trajcert plan: the smoke conflict study found no candidate")
    return eps


def conflict_calibration(cfg: StudyConfig, kept: Sequence[Episode]) -> dict[str, Scenes]:
    """Calibration windows of the robust conformal tube per source of the kept episodes, from
    recordings no kept episode uses: L-GAP's other scenes, DUT clips without a kept episode, the
    CommonRoad files' other obstacles, generated highway leads of another seed."""
    s, root = cfg.sets, _root(cfg)
    sources = {e.source for e in kept}
    calib: dict[str, Scenes] = {}
    if "lgap" in sources:
        lg = load_lgap()
        used = {int(e.info["scene"]) for e in kept if e.source == "lgap"}
        rest = [int(i) for i in np.random.default_rng(cfg.seed).permutation(lg.B) if int(i) not in used]
        calib["lgap"] = _windows(cfg, [from_scenes(lg, i) for i in rest[: cfg.calibration_scenes]])
    if "dut" in sources:
        clips = {e.info["clip"] for e in kept if e.source == "dut"}
        dut = load_dut(root / "dut", target_types="veh", past=s.past, future=s.future, stride=10)
        names = dut.meta["scene_names"]
        keep = [j for j in range(dut.B) if names[int(dut.info["scene"][j])] not in clips] if dut.info else []
        pick = np.random.default_rng(cfg.seed).permutation(keep)[: cfg.calibration_scenes * 2]
        calib["dut"] = dut[np.sort(pick).tolist()]
    if "commonroad" in sources:
        parts = []
        for path in sorted(glob.glob(str(root / "commonroad" / "*.xml"))):
            targets = {
                int(e.info[key])
                for e in kept
                if e.source == "commonroad" and e.info.get("file") == Path(path).name
                for key in ("obstacle_id", "ego_id")
                if key in e.info
            }
            sc = load_commonroad(path, past=s.past, future=s.future, stride=3)
            others = (
                [j for j in range(sc.B) if int(sc.info["obstacle_id"][j]) not in targets] if sc.info else []
            )
            parts.append(sc[others])
        calib["commonroad"] = Scenes.cat(parts)
    if "highway" in sources:
        follow = cfg.conflict.follow if cfg.conflict is not None else None
        calib["highway"] = _windows(cfg, highway_lead_episodes(50, seed=cfg.seed + 1, settings=follow))
    return calib


def calibrations(cfg: StudyConfig, model: Any, calib: dict[str, Scenes]) -> dict[str, RobustConformal]:
    """The robust conformal calibration per source (seeded; :class:`certify.conformal.RobustConformal`)."""
    s = cfg.sets
    out = {}
    for source, scenes in calib.items():
        rc = RobustConformal(
            PositionNoise(s.sigma),
            n=s.n,
            alpha=s.conformal_alpha,
            alpha_c=s.alpha_c,
            summary="sample",
            k=1,
            band=s.band,
            seed=derive_seed(cfg.seed, f"calibration-{source}"),
            denoiser=smoothing_denoiser(s),
        )
        out[source] = rc.fit(model, scenes)
    return out


#: the attack each attacked variant faces by default: the one aimed at it (white-box on the base
#: model for its plain prediction, adaptive on the smoothed model for the certified sets)
STRONGEST = {"plain-attacked": "transfer", "certified": "adaptive", "robust": "adaptive"}
#: the conflict study's attacks per variant: the one aimed at it with each objective (the ADE to the
#: recorded future and the planner-aware along-track push that hides braking)
AIMED = {
    "plain-attacked": ("transfer", "transfer-hide"),
    "certified": ("adaptive", "adaptive-hide"),
    "robust": ("adaptive", "adaptive-hide"),
}


def cells(cfg: StudyConfig, episodes: Sequence[Episode]) -> list[tuple[str, str, float | None, str | None]]:
    """Every (episode, variant, d_max, attack) of the study, in run order. ``cfg.attacks`` empty:
    each attacked variant under :data:`STRONGEST`; otherwise every variant under every attack."""
    out: list[tuple[str, str, float | None, str | None]] = []
    for ep in episodes:
        base = (
            ("oracle", "blind", "plain-clean", "reach", "reach-cr")
            if cfg.conflict
            else ("plain-clean", "blind", "reach")
        )
        out += [(ep.name, v, None, None) for v in base]
        for d in cfg.d_max:
            for v in ("plain-attacked", "certified", "robust"):
                aimed = AIMED[v] if cfg.conflict else (STRONGEST[v],)
                out += [(ep.name, v, float(d), a) for a in (cfg.attacks or aimed)]
    return out


def _tier(cell: tuple[str, str, float | None, str | None]) -> int:
    if cell[1] == "reach-cr":
        return 2
    return 1 if cell[2] is not None and cell[2] > 0.5 else 0


def _key(rec: dict[str, Any]) -> tuple[str, str, float | None, str | None]:
    d = rec.get("d_max")
    return (rec["episode"], rec["variant"], None if d is None else float(d), rec.get("attack"))


def run_cells(
    episodes: dict[str, Episode],
    todo: Sequence[tuple[str, str, float | None, str | None]],
    model: Any,
    cfg: StudyConfig,
    robust: dict[str, RobustConformal],
) -> Iterator[dict[str, Any]]:
    """Run the cells ``todo`` (episode name, variant, d_max, attack), yielding one record per closed
    loop as it finishes: the sets of one (episode, d_max, attack) are computed together."""
    groups: dict[tuple[str, float | None, str | None], list[str]] = {}
    for name, variant, d, a in todo:
        groups.setdefault((name, d, a), []).append(variant)
    for (name, d, a), variants in groups.items():
        ep = episodes[name]
        steps = list(range(ep.start, ep.start + ep.steps, cfg.loop.replan))
        seed = derive_seed(cfg.seed, f"{name}-{d}-{a}")
        t0 = time.perf_counter()
        sets = episode_sets(
            ep,
            steps,
            model,
            cfg.sets,
            d_max=d,
            attack=a,
            robust=robust.get(ep.source),
            variants=variants,
            seed=seed,
        )
        t_sets = time.perf_counter() - t0
        for variant in variants:
            t1 = time.perf_counter()
            vs = sets[variant]
            trace = run_episode(ep, vs.prediction, cfg.loop)
            rho = (None, None) if d is None else threat_radius(d, cfg.sets, ep.dt)
            yield {
                "episode": name,
                "source": ep.source,
                "dt": ep.dt,
                "variant": variant,
                "d_max": d,
                "attack": a,
                "rho": rho[0],
                "rho_source": rho[1],
                "set_mean_radius": vs.mean_radius(),
                "abstained_steps": 0 if vs.abstained is None else int(vs.abstained.sum()),
                "planning_steps": len(steps),
                **(vs.attack_info or {}),
                **episode_metrics(ep, trace),
                "ttc_star": ttc_star(ep, trace),
                "seconds": round(time.perf_counter() - t1 + t_sets / len(variants), 2),
            }


#: variants whose closed loops do not depend on the smoothing settings (:data:`SMOOTHING_KEYS`):
#: the target's truth, nothing, the base model's prediction (clean or under the transferred
#: attacks, computed on the base model) and the two reachable sets
REUSABLE = ("oracle", "blind", "plain-clean", "plain-attacked", "reach", "reach-cr", "screen-error")
#: the set settings that only the certified and robust variants (and the adaptive attacks on the
#: smoothed model) read
SMOOTHING_KEYS = (
    "sigma",
    "denoiser",
    "n",
    "alpha",
    "band",
    "conformal_alpha",
    "alpha_c",
    "eot_draws",
    "tube",
)


def _without_smoothing(fp: dict[str, Any]) -> dict[str, Any]:
    out = dict(fp)
    out["sets"] = {k: v for k, v in dict(fp["sets"]).items() if k not in SMOOTHING_KEYS}
    return out


def reusable_records(fingerprint: dict[str, Any], folder: str | os.PathLike) -> list[dict[str, Any]]:
    """The records of the :data:`REUSABLE` variants in the finished run ``folder`` (its
    ``episodes.jsonl``), each marked ``reused_from``; refused (:class:`UsageError`) unless that run's
    fingerprint equals ``fingerprint`` once the :data:`SMOOTHING_KEYS` are left out of both (same
    episodes, budgets, attacks, planner and attack settings, seed)."""
    from trajcert.store.runfile import read_run

    path = Path(folder) / "episodes.jsonl"
    if not path.is_file():
        raise UsageError(f"trajcert plan --reuse: {path} does not exist")
    header, records, _ = read_run(path)
    theirs = (header or {}).get("fingerprint")
    if not isinstance(theirs, dict) or "sets" not in theirs:
        raise UsageError(f"trajcert plan --reuse: {path} has no planner study fingerprint")
    a, b = _without_smoothing(fingerprint), _without_smoothing(theirs)
    if a != b:
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        raise UsageError(
            f"trajcert plan --reuse: {folder} ran other settings than this run besides the smoothing ones "
            f"({', '.join(SMOOTHING_KEYS)}): they differ in {diff}"
        )
    # the robust tube does not read ``tube`` (only the certified variant does): where the two runs
    # differ in nothing else, its cells are reused too
    mine, other = dict(fingerprint["sets"]), dict(theirs["sets"])
    mine.pop("tube", None), other.pop("tube", None)
    also = ("robust",) if mine == other else ()
    return [{**r, "reused_from": str(folder)} for r in records if r.get("variant") in REUSABLE + also]


def run_study(
    cfg: StudyConfig,
    out: str | os.PathLike,
    *,
    resume: bool = False,
    force: bool = False,
    progress: bool = True,
    log: Callable[[str], None] = print,
    reuse: Sequence[str | os.PathLike] = (),
) -> dict[str, Any]:
    """Run every cell not yet in ``out/episodes.jsonl``; write the summary; return it. ``reuse``:
    finished runs of the same study with other smoothing settings whose :data:`REUSABLE` cells are
    copied in first (their ``rho`` recomputed for this run's settings) instead of run again."""
    from tqdm import tqdm

    from trajcert.planner.summary import summarise, summary_markdown

    t_start = time.perf_counter()
    warnings.filterwarnings("ignore", module="commonroad.*")
    warnings.filterwarnings("ignore", module="scipy.*")
    model = ConstantVelocity()
    calib: dict[str, Scenes] = {}
    if cfg.conflict is not None:
        episodes = conflict_episodes(cfg)
    else:
        episodes, calib = build_episodes(cfg)
    by_name = {e.name: e for e in episodes}
    if len(by_name) != len(episodes):
        raise UsageError("trajcert plan: two episodes share a name")
    fp = cfg.fingerprint()
    fp["episodes"] = sorted(by_name)
    if cfg.conflict is None:
        fp["calibration"] = {k: scenes_hash(v) for k, v in calib.items()}
    with RunDir(
        out, fp, kind="plan", resume=resume, force=force, outputs=["episodes.jsonl", "summary.json"]
    ) as run:
        store = run.jsonl("episodes.jsonl", kind="plan-episodes")
        done = {_key(r) for r in store.records}
        for folder in reuse:
            copied = 0
            for rec in reusable_records(fp, folder):
                if rec["episode"] in by_name and _key(rec) not in done:
                    if rec.get("d_max") is not None:
                        rho = threat_radius(float(rec["d_max"]), cfg.sets, float(rec["dt"]))
                        rec = {**rec, "rho": rho[0], "rho_source": rho[1]}
                    store.append(rec)
                    done.add(_key(rec))
                    copied += 1
            log(f"trajcert plan: reused {copied} cells of {folder}")
        screen: dict[str, Any] | None = None
        if cfg.conflict is not None:  # (a) told the truth clear, (b) blind collides or comes near
            checks = [(e.name, v, None, None) for e in episodes for v in ("oracle", "blind")]
            to_screen = [c for c in checks if c not in done]
            log(f"trajcert plan: screening {len(episodes)} candidates ({len(to_screen)} closed loops to run)")
            bar = tqdm(total=len(to_screen), disable=not progress, desc="screening", unit="loop")
            for name in dict.fromkeys(c[0] for c in to_screen):
                mine = [c for c in to_screen if c[0] == name]
                try:
                    for rec in run_cells(by_name, mine, model, cfg, {}):
                        store.append(rec)
                        bar.update(1)
                except Exception as err:  # noqa: BLE001 - e.g. a reference path the planner's frame rejects
                    store.append(
                        {
                            "episode": name,
                            "source": by_name[name].source,
                            "variant": "screen-error",
                            "d_max": None,
                            "attack": None,
                            "error": f"{type(err).__name__}: {err}"[:200],
                        }
                    )
                    bar.update(len(mine))
            bar.close()
            recs = {_key(r): r for r in store.records}
            near = cfg.conflict.near
            kept = [
                e
                for e in episodes
                if (e.name, "oracle", None, None) in recs
                and (e.name, "blind", None, None) in recs
                and verdict(recs[(e.name, "oracle", None, None)], recs[(e.name, "blind", None, None)], near)[
                    "kept"
                ]
            ]
            screen = {
                "near": near,
                "counts": screen_counts(episodes, list(recs.values()), near),
                "errors": sorted(k[0] for k in recs if k[1] == "screen-error"),
                "kept": [e.name for e in kept],
            }
            log(
                f"trajcert plan: {len(kept)} of {len(episodes)} candidates kept ({screen['counts'].get('all')})"
            )
            episodes = kept
            calib = conflict_calibration(cfg, kept) if kept else {}
            done = {_key(r) for r in store.records}
        todo = cells(cfg, episodes)
        # the budgets up to 0.5 m first (every episode), then larger budgets, then commonroad-reach's
        # sets (slow: a reachable-set computation per planning step); episode order within each
        left = sorted((c for c in todo if c not in done), key=_tier)
        log(
            f"trajcert plan: {len(episodes)} episodes, {len(todo)} cells ({len(todo) - len(left)} done), out {out}"
        )
        robust = calibrations(cfg, model, calib) if any(c[1] == "robust" for c in left) else {}
        bar = tqdm(total=len(left), disable=not progress, desc="closed loops", unit="loop")
        for rec in run_cells(by_name, left, model, cfg, robust):
            store.append(rec)
            bar.update(1)
        bar.close()
        names = {e.name for e in episodes}
        records = [r for r in store.records if r["episode"] in names and r["variant"] != "screen-error"]
        store.close()
        summary = summarise(records, cfg)
        if screen is not None:
            summary["screen"] = screen
        summary["wall_seconds_this_run"] = round(time.perf_counter() - t_start, 1)
        from trajcert.store import dumps

        run.write_text("summary.json", dumps(summary, indent=2) + "\n")
        run.write_text("summary.md", summary_markdown(summary))
    return summary
