"""The audit's deployment gate: each entry of the gate compared with its threshold (:func:`evaluate_gate`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from trajcert.studies.audit_config import (
    GATE_SCALES,
    METRIC_TEXT,
    METRIC_UNIT,
    RECOMMENDED,
    SE_METRICS,
    gate_entries,
)
from trajcert.studies.audit_derive import DERIVED_METRICS, gate_metric
from trajcert.studies.audit_records import AuditData, GateRow

__all__ = ["evaluate_gate", "gate_rows"]


def _values(values: np.ndarray, metric: str) -> float:
    return float(np.nanmax(values) if metric == "attacked_ade_max" else np.nanmean(values))


def _metric(data: AuditData, cfg: dict[str, Any], g: dict[str, Any]) -> float:
    metric = g["metric"]
    radii = cfg["certificate"]["radii"]
    if g["setting"] == "base":
        return _values(data.base_transfer[float(g["d_max"])], metric)
    s = data.settings[g["setting"]]
    if metric == "certified_ade_median":
        return float(np.median(s.certified_ade[:, radii.index(g["radius"])]))
    if metric == "abstention_rate":
        return float(s.certificate.abstain[:, radii.index(g["radius"])].mean())
    if metric in ("attacked_ade_max", "attacked_ade_mean"):
        return _values(s.attack(g["attack"], g["d_max"]).ade, metric)
    if metric == "inside_rate":
        which = g.get("attack", "all")
        rates = [
            a.check.inside_rate()
            for a in s.attacks.values()
            if (which == "all" or a.kind == which) and a.check.n_covered > 0
        ]
        return float(min(rates)) if rates else math.nan
    if metric == "auroc":
        from certify.uncertainty import auroc_attacked_vs_clean

        return float(auroc_attacked_vs_clean(s.clean_u, s.attack("adaptive", g["d_max"]).u).auroc)
    raise ValueError(f"gate: unknown metric {metric!r}")


def _threshold(data: AuditData, g: dict[str, Any], bound: float) -> tuple[float, str]:
    """An entry's threshold in the metric's unit and, for ``relative_to``, the words saying what it is
    relative to: ``bound`` x the audited data's scale (:attr:`AuditData.scale`; NaN where not
    measured, and a NaN threshold never passes)."""
    rel = g.get("relative_to")
    if rel is None:
        return bound, ""
    scale = (data.scale or {}).get(rel, math.nan)
    threshold = bound * scale
    return threshold, f"; threshold {bound:g} x {GATE_SCALES[rel]} ({scale:.3g} m) = {threshold:.3g} m"


def evaluate_gate(
    data: AuditData,
    cfg: dict[str, Any],
    derived: dict[str, Any] | None = None,
    recommended: str | None = None,
) -> list[GateRow]:
    """One :class:`GateRow` per entry of the gate (:func:`trajcert.studies.audit_config.gate_entries`:
    the default gate and the user's entries; NaN never passes), the entries naming ``"recommended"``
    evaluated on the setting ``recommended`` (:mod:`trajcert.studies.audit_recommend`; without it,
    the first setting), plus a failing row when an attack ran no optimisation step
    (``attack.iterations`` or ``attack.pgd_steps`` 0): it measured nothing. ``derived``
    (:func:`trajcert.studies.audit_derive.derive`) holds what the conformal, collision and
    variance-proxy metrics rest on; without it those metrics are NaN (and fail). A threshold of
    :data:`~trajcert.studies.audit_config.SE_METRICS` fails with fewer than
    ``gate_options.min_scenes`` audited scenes (its standard error makes it easier, not harder)."""
    name = recommended if recommended is not None else next(iter(data.settings))
    results = gate_rows(data, cfg, derived, gate_entries(cfg), name)
    if data.attacks_not_run:  # an attack that ran no step measured nothing: never read it as robustness
        results.append(
            GateRow(
                name="every attack ran at least one optimisation step",
                metric="attacks_ran",
                comparison="==",
                threshold=0.0,
                value=float(len(data.attacks_not_run)),
                passed=False,
                description=f"attacks that ran 0 iterations / steps: {', '.join(data.attacks_not_run)} "
                "(attack.iterations or attack.pgd_steps is 0)",
            )
        )
    return results


def gate_rows(
    data: AuditData,
    cfg: dict[str, Any],
    derived: dict[str, Any] | None,
    entries: Sequence[dict[str, Any]],
    recommended: str,
) -> list[GateRow]:
    """The rows of gate ``entries``, those naming ``"recommended"`` measured on setting ``recommended``."""
    results = []
    n_scenes = len(data.scene_ids)
    min_scenes = cfg["gate_options"]["min_scenes"]
    for entry in entries:
        g = {**entry, "setting": recommended} if entry.get("setting") == RECOMMENDED else entry
        if g["metric"] in DERIVED_METRICS:
            value = gate_metric(data, derived, cfg, g)
        elif g["metric"] == "auroc" and derived is not None and derived[g["setting"]].proxy is not None:
            value = float(derived[g["setting"]].proxy.auroc.auroc)  # u from proxy.n_draws draws
        else:
            value = _metric(data, cfg, g)
        bound = float(g["max"] if "max" in g else g["min"])
        threshold, relative = _threshold(data, g, bound)
        if "max" in g:
            comparison, passed = "<=", value <= threshold
        else:
            comparison, passed = ">=", value >= threshold
        desc = ", ".join(f"{k}={g[k]}" for k in ("setting", "radius", "attack", "d_max") if k in g)
        if entry.get("setting") == RECOMMENDED:
            desc += " (the recommended setting)"
        few = g["metric"] in SE_METRICS and n_scenes < min_scenes
        results.append(
            GateRow(
                name=g["name"],
                metric=g["metric"],
                comparison=comparison,
                threshold=threshold,
                value=value,
                passed=bool(passed and not math.isnan(value) and not few),
                description=f"{METRIC_TEXT[g['metric']]} ({desc})"
                + relative
                + (" — not measurable" if math.isnan(value) or math.isnan(threshold) else "")
                + (
                    f" — {n_scenes} scenes: a PASS needs at least {min_scenes} (gate_options.min_scenes), "
                    "since fewer scenes widen the standard error and make this threshold easier"
                    if few
                    else ""
                ),
                setting=str(g["setting"]),
                unit=METRIC_UNIT[g["metric"]],
            )
        )
    return results
