"""The audit's planner section: a CommonRoad reactive planner driving on the audited model's sets.

Where the ``planner`` extra (CommonRoad) is installed and ``[planner] enabled`` is ``"auto"`` or
``true``, :func:`planner_report` runs :func:`trajcert.planner.audit_section.planner_section` on the
audited scenes with the recommended setting's model (its position noise sigma and denoiser), the
held-out calibration scenes for the robust conformal tube, budgets ``planner.d_max`` (empty: the
audit's ``attack.d_max``) and ``planner.n`` certificate draws per planning step, and returns its
words, its table rows and what goes under ``planner`` in ``summary.json``. Episodes
(``planner.episodes``): ``"conflict"`` -- the ego follows each audited target on its recorded
path, kept only where told the truth the ego keeps clear and blind it collides or comes within
``planner.near`` m (the episodes where the ego must react); ``"replay"`` -- the recorded ego
replans along its recorded path (needs scenes with an ego).

Skipped, with one sentence saying why, where the extra is not installed (``"auto"``), where
``enabled = false``, or where the recommended setting does not smooth with position noise. CommonRoad
is looked up with :func:`importlib.util.find_spec` (:func:`trajcert.planner.extra_installed`) and
imported only inside the modules of :mod:`trajcert.planner`: the core packages and an audit without the extra never import it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from trajcert.planner import extra_installed
from trajcert.studies.audit_config import settings_of
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = ["planner_report", "planner_skipped"]

#: the report table's columns (from the planner summary's rows)
_COLUMNS = {
    "label": "variant",
    "episodes": "episodes",
    "ego_caused": "ego-caused collisions",
    "progress_ratio_of_sums": "progress vs clean plain",
    "min_distance_median": "median min distance (m)",
    "fallback_share_mean": "emergency-brake share",
}


def planner_skipped(cfg: dict[str, Any], setting: str) -> str | None:
    """Why the planner section is left out of this audit (one sentence), or None where it runs."""
    enabled = cfg["planner"]["enabled"]
    if enabled is False:
        return "The planner section was not run ([planner] enabled = false)."
    if not extra_installed():
        if enabled is True:  # validate() refuses this at config time; kept for a changed environment
            raise RuntimeError("[planner] enabled = true but the planner extra is not installed")
        return (
            "The planner section was skipped: the planner extra (CommonRoad) is not installed "
            "(pip install -e '.[planner]' in its own environment, see docs/audit.md)."
        )
    kind = settings_of(cfg)[setting][0]
    if kind != "pos":
        return (
            f"The planner section was skipped: the recommended setting {setting} smooths with {kind} "
            "noise; the planner's certified sets use position noise."
        )
    return None


def _finite(v: Any) -> Any:
    return v if not isinstance(v, float) or math.isfinite(v) else None


def planner_report(
    cfg: dict[str, Any],
    test: Scenes,
    calibration: Scenes | None,
    model: Predictor,
    setting: str,
    log: Callable[[str], None] = print,
    progress: bool = False,
) -> dict[str, Any]:
    """The planner section for ``setting`` (the recommended one) smoothing ``model`` (its unsmoothed
    base model) on the audited scenes ``test`` [B, A, H, 2] / [B, A, T, 2]: ``{"status": "ran" |
    "skipped", "text": words first, "rows": table rows, "summary": for summary.json}``. The planned
    and predicted horizon is the scenes' ``T`` steps (the model's own horizon)."""
    reason = planner_skipped(cfg, setting)
    if reason is not None:
        return {
            "status": "skipped",
            "text": reason,
            "rows": [],
            "summary": {"status": "skipped", "reason": reason},
        }
    import time

    from trajcert.planner.audit_section import planner_section

    p = cfg["planner"]
    _kind, sigma, spec = settings_of(cfg)[setting]
    d_max = [float(d) for d in (p["d_max"] or cfg["attack"]["d_max"])]
    conflict = p["episodes"] == "conflict"
    if not conflict and test.ego is None:
        reason = (
            "The planner section was skipped: planner.episodes = 'replay' needs audited scenes with an ego."
        )
        return {
            "status": "skipped",
            "text": reason,
            "rows": [],
            "summary": {"status": "skipped", "reason": reason},
        }
    log(
        f"audit: planner section ({p['episodes']} episodes, up to {p['max_scenes']} scenes, setting {setting})"
    )
    t0 = time.process_time()
    sec = planner_section(
        test,
        model,
        sigma=float(sigma),
        denoiser=spec,
        d_max=d_max,
        calibration=calibration,
        max_scenes=int(p["max_scenes"]),
        n=int(p["n"]),
        horizon=int(test.T),
        seed=int(cfg["seed"]),
        conflict=conflict,
        near=float(p["near"]),
    )
    cpu = time.process_time() - t0  # logged, not stored: a resumed audit writes the same files
    log(f"audit: planner section: {sec['summary']['episodes']} episode(s) driven, {cpu:.1f} s CPU")
    s = sec["summary"]
    rows = [{col: _finite(r.get(key)) for key, col in _COLUMNS.items()} for r in s["rows"]]
    summary = {
        "status": "ran",
        "text": sec["text"],
        "setting": setting,
        "episodes_kind": p["episodes"],
        "episodes": s["episodes"],
        "d_max": d_max,
        "n": int(p["n"]),
        "rows": [{k: _finite(v) for k, v in r.items() if not isinstance(v, dict)} for r in s["rows"]],
        **({"screen": s["screen"]} if "screen" in s else {}),
    }
    return {"status": "ran", "text": sec["text"], "rows": rows, "summary": summary}
