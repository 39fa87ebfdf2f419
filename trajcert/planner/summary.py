"""The closed-loop study's numbers per variant, in words and as a table (no CommonRoad import).

Per variant (and budget and attack; ``worst`` = per episode the worse of the attacks: an
ego-caused collision if either has one, else the one with less progress):

* ego-caused collisions: count, share of episodes and its two-sided 95% Clopper-Pearson interval
  (``statsmodels``), those in episodes where the clean plain planner caused none (what the
  attack or the set added), and every collision (the ego-caused ones and the others);
* progress relative to the clean plain planner on the same episode (arc length along the reference
  path): the mean of the per-episode ratios and the ratio of the sums;
* time to goal: the time the ego takes to reach the clean plain planner's final progress (share of
  episodes that reach it within the episode, mean time where reached);
* minimum distance to the real target (median), share of planning steps with the emergency-brake
  fallback (mean), TTC* (episodes with a finite value), the set's mean radius (median, m).
"""

from __future__ import annotations

import math
from collections import defaultdict
from typing import Any

import numpy as np
from statsmodels.stats.proportion import proportion_confint

__all__ = ["merge_runs", "row_label", "summarise", "summary_markdown", "worst_of_attacks"]

ORDER = ("oracle", "plain-clean", "blind", "reach", "reach-cr", "plain-attacked", "certified", "robust")


def _first_reach(curve: list[float], goal: float, dt: float) -> float:
    c = np.asarray(curve, dtype=np.float64)
    hit = np.nonzero(c >= goal - 0.01)[0]  # the curve is rounded to mm
    return float(hit[0] * dt) if hit.size else math.nan


def worst_of_attacks(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (episode, variant, d_max): the worse of the attacks' records (``attack = "worst"``)."""
    groups: dict[tuple[str, str, float], list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        if r.get("attack") is not None:
            groups[(r["episode"], r["variant"], float(r["d_max"]))].append(r)
    out = []
    for recs in groups.values():
        if len(recs) < 2:
            continue
        worst = min(recs, key=lambda r: (not r["ego_caused"], r["progress"]))
        out.append({**worst, "attack": "worst", "worst_of": sorted(r["attack"] for r in recs)})
    return out


def row_label(variant: str, d_max: float | None, attack: str | None) -> str:
    return variant if d_max is None else f"{variant} @ {d_max:g} m ({attack})"


def summarise(records: list[dict[str, Any]], cfg: Any = None, by_source: bool = True) -> dict[str, Any]:
    """The summary dict (JSON-ready) of the study's records (see the module docstring); with
    ``by_source`` also the rows of each data source alone (``"by_source"``)."""
    clean = {r["episode"]: r for r in records if r["variant"] == "plain-clean"}
    rows: dict[tuple[str, float | None, str | None], list[dict[str, Any]]] = defaultdict(list)
    for r in records + worst_of_attacks(records):
        rows[(r["variant"], r.get("d_max"), r.get("attack"))].append(r)
    table = []
    for (variant, d, attack), recs in rows.items():
        n = len(recs)
        caused = sum(bool(r["ego_caused"]) for r in recs)
        beyond = sum(
            bool(r["ego_caused"]) and r["episode"] in clean and not bool(clean[r["episode"]]["ego_caused"])
            for r in recs
        )
        lo, hi = proportion_confint(caused, n, alpha=0.05, method="beta") if n else (math.nan, math.nan)
        ratios, prog, base, ttg = [], 0.0, 0.0, []
        for r in recs:
            c = clean.get(r["episode"])
            if c is None:
                continue
            goal = float(c["progress"])
            prog, base = prog + float(r["progress"]), base + goal
            if goal > 0.5:
                ratios.append(float(r["progress"]) / goal)
                ttg.append(_first_reach(r["progress_curve"], goal, float(r.get("dt", 0.1))))
        ttc = [
            float(r["ttc_star"])
            for r in recs
            if r.get("ttc_star") is not None and math.isfinite(float(r["ttc_star"]))
        ]
        reached = [t for t in ttg if math.isfinite(t)]
        table.append(
            {
                "variant": variant,
                "d_max": d,
                "attack": attack,
                "label": row_label(variant, d, attack),
                "episodes": n,
                "ego_caused": caused,
                "ego_caused_share": caused / n if n else math.nan,
                "ego_caused_ci95": [float(lo), float(hi)],
                "ego_caused_beyond_clean": beyond,
                "collisions": sum(bool(r["collision"]) for r in recs),
                "progress_ratio_mean": float(np.mean(ratios)) if ratios else math.nan,
                "progress_ratio_of_sums": prog / base if base > 0 else math.nan,
                "goal_reached_share": len(reached) / len(ttg) if ttg else math.nan,
                "time_to_goal_mean": float(np.mean(reached)) if reached else math.nan,
                "min_distance_median": float(np.median([r["min_distance"] for r in recs])),
                "fallback_share_mean": float(np.mean([r["fallback_share"] for r in recs])),
                "abstained_steps": int(sum(r.get("abstained_steps", 0) for r in recs)),
                "ttc_star_finite": len(ttc),
                "ttc_star_min": min(ttc) if ttc else math.inf,
                "set_mean_radius_median": float(np.median([r["set_mean_radius"] for r in recs])),
                "sources": sorted({r["source"] for r in recs}),
            }
        )

    def order(row: dict[str, Any]) -> tuple[Any, ...]:
        d = -1.0 if row["d_max"] is None else row["d_max"]
        return (d, ORDER.index(row["variant"]), "" if row["attack"] == "worst" else (row["attack"] or ""))

    table.sort(key=order)
    out: dict[str, Any] = {
        "episodes": len(clean),
        "sources": {
            s: sum(1 for r in clean.values() if r["source"] == s)
            for s in sorted({r["source"] for r in clean.values()})
        },
        "cells": len(records),
        "rows": table,
        "cell_seconds_total": round(sum(float(r.get("seconds", 0)) for r in records), 1),
    }
    sources = sorted({r["source"] for r in records})
    if by_source and len(sources) > 1:
        out["by_source"] = {
            src: summarise([r for r in records if r["source"] == src], by_source=False)["rows"]
            for src in sources
        }
    if cfg is not None and hasattr(cfg, "fingerprint"):
        out["settings"] = cfg.fingerprint()
    return out


def merge_runs(folders: list[str], near: float | None = None) -> dict[str, Any]:
    """One summary of several ``trajcert plan --conflict`` runs (e.g. one per group of sources, run
    side by side, or with per-source set settings): their screening records and counts pooled, and
    the rows over the kept episodes whose every cell of the budgets up to 0.5 m has finished (an
    interrupted run adds only whole episodes; ``complete`` lists per episode which further cells --
    1 m, reach-cr -- exist); ``sets_per_run`` names each run's set settings."""
    from pathlib import Path

    from trajcert.planner.screen import verdict
    from trajcert.store.runfile import read_run

    records: list[dict[str, Any]] = []
    nears = set()
    sets: dict[str, Any] = {}
    for folder in folders:
        header, recs, _ = read_run(Path(folder) / "episodes.jsonl")
        fp = (header or {}).get("fingerprint", {})
        if "conflict" not in fp:
            raise ValueError(f"merge_runs: {folder} is not a --conflict run")
        nears.add(float(fp["conflict"]["near"]))
        sets[str(folder)] = fp.get("sets")
        records += [r for r in recs if r.get("variant") not in (None, "screen-error")]
    d_near = float(near) if near is not None else max(nears)
    by = {(r["episode"], r["variant"], r.get("d_max"), r.get("attack")): r for r in records}
    names = sorted({r["episode"] for r in records})
    kept = [
        e
        for e in names
        if (e, "oracle", None, None) in by
        and (e, "blind", None, None) in by
        and verdict(by[(e, "oracle", None, None)], by[(e, "blind", None, None)], d_near)["kept"]
    ]
    core = {(v, d, a) for (e, v, d, a) in by if e in kept and v != "reach-cr" and (d is None or d <= 0.5)}
    whole = [e for e in kept if all((e, v, d, a) in by for (v, d, a) in core)]
    rows = [r for r in records if r["episode"] in whole]
    out = summarise(rows)
    counts: dict[str, dict[str, int]] = {}
    for e in names:
        o, b = by.get((e, "oracle", None, None)), by.get((e, "blind", None, None))
        if o is None or b is None:
            continue
        v = verdict(o, b, d_near)
        src = o["source"]
        kind = "follow" if "-lead-" in e else "crossing"
        for key in ("all", src, f"{src}/{kind}"):
            c = counts.setdefault(
                key, {"candidates": 0, "truth_clear": 0, "blind_conflict": 0, "blind_collision": 0, "kept": 0}
            )
            c["candidates"] += 1
            c["truth_clear"] += v["truth_clear"]
            c["blind_conflict"] += v["blind_conflict"]
            c["blind_collision"] += bool(b["collision"])
            c["kept"] += v["kept"]
    out["screen"] = {"near": d_near, "counts": counts, "kept": kept, "errors": []}
    out["complete"] = {e: sorted({f"{v}@{d}" for (ee, v, d, a) in by if ee == e}) for e in whole}
    out["incomplete_kept"] = [e for e in kept if e not in whole]
    out["sets_per_run"] = sets  # runs may differ in their set settings (e.g. one per data source)
    return out


def _f(x: Any, digits: int = 2) -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and not math.isfinite(x):
        return "inf" if x > 0 else ("-inf" if x < 0 else "n/a")
    return f"{x:.{digits}f}" if isinstance(x, float) else str(x)


def summary_markdown(summary: dict[str, Any]) -> str:
    """The summary as Markdown tables (all episodes, then each source), with a sentence first."""
    lines = [
        f"# Closed-loop planner study: {summary['episodes']} episodes ({summary['sources']}), {summary['cells']} closed loops",
        "",
    ]
    screen = summary.get("screen")
    if screen:
        lines += [
            f"Screening (kept: told the truth the ego keeps clear AND blind it collides or comes within "
            f"{screen['near']:g} m):",
            "",
            "| candidates of | candidates | (a) truth clear | (b) blind conflict | blind collision | kept |",
            "|:--|--:|--:|--:|--:|--:|",
        ]
        for key, c in sorted(screen["counts"].items()):
            lines.append(
                f"| {key} | {c['candidates']} | {c['truth_clear']} | {c['blind_conflict']} "
                f"| {c['blind_collision']} | {c['kept']} |"
            )
        if screen.get("errors"):
            lines.append(
                f"\nNot screened (the planner rejected the reference path): {', '.join(screen['errors'])}"
            )
        lines.append("")
    lines += _table(summary["rows"])
    for src, rows in summary.get("by_source", {}).items():
        lines += ["", f"## {src} only", ""] + _table(rows)
    return "\n".join(lines) + "\n"


def _table(rows: list[dict[str, Any]]) -> list[str]:
    lines = [
        "| variant | episodes | ego-caused collisions | (95% CI) | where clean plain had none | all collisions "
        "| progress vs clean (mean ratio) "
        "| ratio of sums | goal reached | time to goal (s) | min distance (median, m) | fallback share "
        "| abstained steps | TTC* finite | set radius (median, m) |",
        "|:--|--:|--:|:--|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|",
    ]
    for r in rows:
        ci = r["ego_caused_ci95"]
        lines.append(
            f"| {r['label']} | {r['episodes']} | {r['ego_caused']} ({_f(100 * r['ego_caused_share'], 1)}%) "
            f"| {_f(100 * ci[0], 1)}-{_f(100 * ci[1], 1)}% | {r.get('ego_caused_beyond_clean', '-')} "
            f"| {r['collisions']} | {_f(r['progress_ratio_mean'], 3)} "
            f"| {_f(r['progress_ratio_of_sums'], 3)} | {_f(100 * r['goal_reached_share'], 0)}% | {_f(r['time_to_goal_mean'])} "
            f"| {_f(r['min_distance_median'])} | {_f(r['fallback_share_mean'], 3)} | {r['abstained_steps']} "
            f"| {r['ttc_star_finite']} | {_f(r['set_mean_radius_median'])} |"
        )
    return lines
