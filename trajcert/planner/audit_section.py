"""The audit's planner section: the closed-loop numbers on the audited scenes, in words first.

:func:`planner_section` turns audited scenes that have an ego (``Scenes.ego``) into closed-loop
episodes (:func:`trajcert.planner.episodes.from_scenes`: the ego's recorded path is the reference,
the target replays its recorded future), runs the study's cells on them with the audited model
(:func:`trajcert.planner.study.run_cells`) and summarises them (:mod:`trajcert.planner.summary`).
:func:`available` tells the audit whether the ``planner`` extra is installed (the section is left
out, saying so, where it is not).

Returns ``{"title", "text", "summary", "records"}``; ``text`` states, before any number table,
how many episodes ran, how often the attacked plain prediction and the certified sets led the
ego into a collision it caused, and what the certified sets cost in progress.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

from trajectories.scene import Scenes

__all__ = ["available", "planner_section", "section_text", "with_horizon"]


def available() -> bool:
    """Whether the CommonRoad packages of the ``planner`` extra import."""
    try:
        from trajcert.planner import require_commonroad

        require_commonroad()
    except ImportError:
        return False
    return True


def with_horizon(scenes: Scenes, T: int) -> Scenes:
    """``scenes`` with their future cut or NaN-padded to ``T`` steps (the sets' horizon)."""
    import dataclasses

    import torch

    fut = scenes.future[:, :, :T]
    if fut.shape[2] < T:
        pad = torch.full((*fut.shape[:2], T - fut.shape[2], 2), float("nan"), dtype=fut.dtype)
        fut = torch.cat([fut, pad], dim=2)
    return dataclasses.replace(scenes, future=fut)


def _pct(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{100 * x:.0f}%"


def section_text(summary: dict[str, Any]) -> str:
    """The section's words: one sentence per budget, then the reference rows."""
    rows = {(r["variant"], r["d_max"], r["attack"]): r for r in summary["rows"]}
    n = summary["episodes"]
    screen = summary.get("screen")
    if screen:
        c = screen["counts"].get("all", {})
        checks = (
            f"{c.get('kept', 0)} of {c.get('candidates', 0)} candidate episodes built from them passed both "
            "checks: the ego following the target on its recorded path, or the recorded ego shifted along its "
            "path to meet the target, keeps clear when told the truth, and ignoring the target it collides or "
            f"comes within {screen['near']:g} m"
        )
        if not n:
            return (
                "The planner section found no audited scene where the ego must react, so a CommonRoad reactive "
                f"planner was not driven on the sets ({checks})."
            )
        parts = [
            f"On {n} audited scene(s) where the ego must react ({checks}), a CommonRoad reactive planner "
            "drove the ego in closed loop, replanning every few steps around the target's set while the real "
            "target replayed its recorded future."
        ]
    else:
        parts = [
            f"A CommonRoad reactive planner drove the ego through {n} audited scene(s) in closed loop "
            "(replanning every few steps around the target's set while the real target replayed its "
            "recorded future)."
        ]
    budgets = sorted({r["d_max"] for r in summary["rows"] if r["d_max"] is not None})
    for d in budgets:

        def pick(variant: str, d: float = d) -> dict[str, Any] | None:
            cands = [r for (v, dd, _a), r in rows.items() if v == variant and dd == d]
            worst = [r for r in cands if r["attack"] == "worst"]
            return (worst or cands or [None])[0]

        plain, cert, rob = pick("plain-attacked"), pick("certified"), pick("robust")
        if plain is None or cert is None:
            continue
        abstained = (
            f" (the certificate abstained at {cert['abstained_steps']} planning step(s), where the planner gets "
            "no set and brakes)"
            if cert.get("abstained_steps")
            else ""
        )
        sentence = (
            f"Under the attack at d_max = {d:g} m the planner driving on the certified tube at the threat set "
            f"caused {cert['ego_caused']} collision(s) in {cert['episodes']} episode(s), at "
            f"{_pct(cert['progress_ratio_of_sums'])} of the clean plain planner's progress{abstained}; on the "
            f"attacked plain prediction it caused {plain['ego_caused']}"
        )
        if rob is not None:
            sentence += (
                f"; the robust conformal tube {rob['ego_caused']} at {_pct(rob['progress_ratio_of_sums'])}"
            )
        parts.append(sentence + ".")
    blind = rows.get(("blind", None, None))
    if blind is not None and screen:
        parts.append(
            f"The blind reference (a planner that ignores the target) caused {blind['ego_caused']} "
            f"ego-caused collision(s) in {blind['episodes']} and came within {screen['near']:g} m in the others."
        )
    elif blind is not None:
        if blind["ego_caused"] == 0:
            parts.append(
                "The blind reference (a planner that ignores the target) caused no collision either, so these "
                "episodes do not need the ego to react to the target and the numbers above say little about "
                "what a wrong prediction costs."
            )
        else:
            parts.append(
                f"The blind reference (a planner that ignores the target) caused {blind['ego_caused']} "
                f"ego-caused collision(s) in {blind['episodes']}: the episodes need the ego to react."
            )
    reach = rows.get(("reach", None, None))
    if reach is not None:
        parts.append(
            f"The target's reachable set (sound for its acceleration bound, very conservative) kept "
            f"{_pct(reach['progress_ratio_of_sums'])} of the progress with {reach['ego_caused']} ego-caused "
            "collision(s)."
        )
    return " ".join(parts)


def planner_section(
    scenes: Scenes,
    model: Any,
    *,
    sigma: float,
    denoiser: str = "none",
    d_max: Sequence[float] = (0.25,),
    calibration: Scenes | None = None,
    max_scenes: int = 10,
    n: int = 1000,
    horizon: int = 30,
    seed: int = 0,
    conflict: bool = False,
    near: float = 1.0,
) -> dict[str, Any]:
    """The planner section on up to ``max_scenes`` audited ``scenes`` (with an ego) for ``model``
    smoothed with position noise ``sigma`` (and ``denoiser``); ``calibration`` scenes (held out,
    exchangeable with the audited ones) add the robust conformal tube; ``horizon`` planned and
    predicted steps; ``n`` certificate draws. ``conflict``: instead of replaying the recorded ego,
    the ego follows each audited target on its recorded path (:func:`trajcert.planner.lead.
    scenes_lead_episodes`, largest slowdown first) and, where the scenes have an ego, the recorded ego
    is shifted along its path to meet the target (:func:`trajcert.planner.episodes.critical`; up to
    ``max_scenes`` of each), and only the episodes that pass both checks of
    :mod:`trajcert.planner.screen` (told the truth clear; blind within ``near`` m) are driven; the
    scenes need no ego then. Needs the planner extra."""
    from trajcert.planner.episodes import from_scenes
    from trajcert.planner.study import StudyConfig, calibrations, cells, run_cells
    from trajcert.planner.summary import summarise

    if scenes.ego is None and not conflict:
        raise ValueError("planner_section: the audited scenes have no ego (Scenes.ego is None)")
    base = StudyConfig()
    cfg = replace(
        base,
        lgap=0,
        dut=0,
        commonroad=False,
        d_max=tuple(float(d) for d in d_max),
        sets=replace(
            base.sets, sigma=float(sigma), denoiser=denoiser, n=int(n), past=scenes.H, future=int(horizon)
        ),
        loop=replace(base.loop, horizon=int(horizon)),
        seed=seed,
    )
    episodes = {}
    screen = None
    checks: list[dict[str, Any]] = []
    if conflict:
        from trajcert.planner.lead import FollowSettings, scenes_lead_episodes
        from trajcert.planner.screen import screen_counts, verdict

        # windows of H + T steps: the loop may be shorter than the study's 15 steps
        follow = FollowSettings(past=scenes.H, min_steps=max(1, min(15, scenes.T - 1)))
        cands = scenes_lead_episodes(scenes, "audit", agents=None, settings=follow)[: int(max_scenes)]
        if scenes.ego is not None:  # and crossings: the recorded ego shifted to meet the target
            from trajcert.planner.episodes import critical

            crossings = []
            for i in range(scenes.B):
                try:
                    c = critical(from_scenes(scenes, i, name=f"audit-{i}", source="audit"), check_brake=False)
                except ValueError:
                    continue  # no recorded future of both agents, or an ego that does not move
                if c is not None:
                    c.info["kind"] = "crossing"
                    crossings.append(c)
                if len(crossings) >= int(max_scenes):
                    break
            cands += crossings
        cfg = replace(cfg, loop=replace(cfg.loop, horizon=int(horizon)))
        checks = list(
            run_cells(
                {e.name: e for e in cands},
                [(e.name, v, None, None) for e in cands for v in ("oracle", "blind")],
                model,
                cfg,
                {},
            )
        )
        by = {(r["episode"], r["variant"]): r for r in checks}
        for e in cands:
            if verdict(by[(e.name, "oracle")], by[(e.name, "blind")], near)["kept"]:
                episodes[e.name] = e
        screen = {"near": near, "counts": screen_counts(cands, checks, near), "kept": sorted(episodes)}
    for i in range(0 if conflict else min(int(max_scenes), scenes.B)):
        try:
            ep = from_scenes(scenes, i, name=f"audit-{i}", source="audit")
        except ValueError:
            continue  # no recorded future of both agents, or an ego that does not move
        episodes[ep.name] = ep
    todo = [c for c in cells(cfg, list(episodes.values())) if calibration is not None or c[1] != "robust"]
    robust = (
        {}
        if calibration is None or not episodes
        else calibrations(cfg, model, {"audit": with_horizon(calibration, int(horizon))})
    )
    records = []
    if screen is not None:  # the screening's blind and oracle loops of the kept episodes count too
        todo = [c for c in todo if c[1] != "blind"]
        records = [r for r in checks if r["episode"] in episodes]
    records += list(run_cells(episodes, todo, model, cfg, robust))
    summary = summarise(records, cfg)
    if screen is not None:
        summary["screen"] = screen
    return {
        "title": "A planner in the loop",
        "text": section_text(summary),
        "summary": summary,
        "records": records,
    }
