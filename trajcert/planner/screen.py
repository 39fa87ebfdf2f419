"""Which candidate episodes need the prediction: two closed-loop checks (no CommonRoad import here).

An episode shows what a wrong prediction costs only if (a) the planner *can* keep clear -- told
the truth (the ``oracle`` variant: the target's recorded future) the ego does not collide with
the target -- and (b) it *must* react -- ``blind`` (planning as if the target were not there) the
ego collides with the target or comes within ``near`` metres of it (the smallest distance between
the two rectangles over the episode). :func:`verdict` applies both to the two closed loops of a
candidate (records of :func:`trajcert.planner.study.run_cells`); :func:`screen_counts` says how
many candidates each check keeps, per data source.

Candidates (:func:`conflict_candidates`): lead-vehicle episodes (:mod:`trajcert.planner.lead`) from
DUT vehicle tracks, the CommonRoad files' obstacles, L-GAP's two agents and generated braking
highway leads; and crossing conflicts (:func:`trajcert.planner.episodes.critical` without its
braking heuristic: the oracle loop decides avoidability) from L-GAP's accepted gaps, DUT pairs and
pairs of a CommonRoad file's obstacles (``commonroad_crossing``; the files' leads never brake within
their 3.4-4 s, so no lead candidate of them needs the ego to react).
"""

from __future__ import annotations

import glob
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trajcert.planner.episodes import Episode, commonroad_pair_episodes, critical, dut_episodes, lgap_episodes
from trajcert.planner.lead import (
    FollowSettings,
    commonroad_lead_episodes,
    dut_lead_episodes,
    highway_lead_episodes,
    scenes_lead_episodes,
)
from trajectories.scene import Scenes

__all__ = ["ConflictSettings", "conflict_candidates", "screen_counts", "verdict"]


@dataclass(frozen=True)
class ConflictSettings:
    """Candidate counts per source (the first ``n`` of each, largest slowdown / tightest gap first)
    and the checks' distance ``near`` (m)."""

    near: float = 1.0
    dut_lead: int = 25
    commonroad_lead: int = 10
    lgap_lead: int = 30
    lgap_crossing: int = 20
    dut_crossing: int = 10
    highway_lead: int = 10
    smoke: bool = False
    follow: FollowSettings = FollowSettings()
    commonroad_crossing: int = 0

    def config(self) -> dict[str, Any]:
        """The settings for the run's fingerprint (``commonroad_crossing`` only where > 0: runs made
        before it existed keep their fingerprint)."""
        out: dict[str, Any] = {
            k: getattr(self, k)
            for k in self.__dataclass_fields__
            if k != "follow" and not (k == "commonroad_crossing" and not self.commonroad_crossing)
        }
        out["follow"] = self.follow.config()
        return out


def verdict(oracle: dict[str, Any], blind: dict[str, Any], near: float) -> dict[str, bool]:
    """The two checks on one candidate's ``oracle`` and ``blind`` closed-loop records:
    ``truth_clear`` (a), ``blind_conflict`` (b) and ``kept`` = both."""
    a = not bool(oracle["collision"])
    b = bool(blind["collision"]) or float(blind["min_distance"]) <= float(near)
    return {"truth_clear": a, "blind_conflict": b, "kept": a and b}


def screen_counts(
    candidates: Sequence[Episode], records: Sequence[dict[str, Any]], near: float
) -> dict[str, dict[str, int]]:
    """Per source (and ``"all"``): candidates, those passing (a), (b), both, and blind collisions."""
    by = {(r["episode"], r["variant"]): r for r in records if r.get("d_max") is None}
    out: dict[str, dict[str, int]] = {}
    for ep in candidates:
        o, b = by.get((ep.name, "oracle")), by.get((ep.name, "blind"))
        if o is None or b is None:
            continue
        v = verdict(o, b, near)
        kind = ep.info.get("kind", "crossing")
        for key in ("all", ep.source, f"{ep.source}/{kind}"):
            c = out.setdefault(
                key, {"candidates": 0, "truth_clear": 0, "blind_conflict": 0, "blind_collision": 0, "kept": 0}
            )
            c["candidates"] += 1
            c["truth_clear"] += v["truth_clear"]
            c["blind_conflict"] += v["blind_conflict"]
            c["blind_collision"] += bool(b["collision"])
            c["kept"] += v["kept"]
    return out


def _crossings(episodes: Sequence[Episode], count: int) -> list[Episode]:
    out = []
    for e in episodes:
        c = critical(e, check_brake=False)  # every shifted ego; the oracle loop decides
        if c is not None:
            c.info["kind"] = "crossing"
            out.append(c)
        if len(out) >= count:
            break
    return out


def conflict_candidates(cs: ConflictSettings, root: Path, lgap: Scenes | None) -> list[Episode]:
    """Every candidate episode (module docstring), names unique; ``cs.smoke``: one generated lead
    at 10 m/s that brakes at 7 m/s^2 0.5 s after the loop starts (no data needed)."""
    f = cs.follow
    if cs.smoke:
        return highway_lead_episodes(1, settings=f, speed=(10.0, 10.0), brake=(7.0, 7.0), brake_at=(0.5, 0.5))
    eps: list[Episode] = []
    if cs.dut_lead:
        eps += dut_lead_episodes(root / "dut", settings=f)[: cs.dut_lead]
    if cs.commonroad_lead:
        cr: list[Episode] = []
        for path in sorted(glob.glob(str(root / "commonroad" / "*.xml"))):
            cr += commonroad_lead_episodes(path, settings=f, min_drop=0.0, min_speed=0.5)
        cr.sort(key=lambda e: -float(e.info["drop"]))
        eps += cr[: cs.commonroad_lead]
    if lgap is not None and cs.lgap_lead:
        # the turning car as the lead: L-GAP's ego (30-38 m/s, 1 s headway = 30-38 m) cannot close
        # that gap within the recordings' 1.2-1.8 s, so its blind follower never comes near
        eps += scenes_lead_episodes(lgap, "lgap", agents=(1,), settings=f)[: cs.lgap_lead]
    if lgap is not None and cs.lgap_crossing:
        eps += _crossings(lgap_episodes(lgap, 10**6), cs.lgap_crossing)
    if cs.dut_crossing:
        pairs = dut_episodes(root / "dut", count=10**6, dt=0.1, past=f.past, near=math.inf)
        eps += _crossings(pairs, cs.dut_crossing)
    if cs.commonroad_crossing:
        pairs = []
        for path in sorted(glob.glob(str(root / "commonroad" / "*.xml"))):
            pairs += commonroad_pair_episodes(path, past=f.past)
        eps += _crossings(sorted(pairs, key=lambda e: e.info["closest"]), cs.commonroad_crossing)
    if cs.highway_lead:
        eps += highway_lead_episodes(cs.highway_lead, seed=0, settings=f)
    return eps
