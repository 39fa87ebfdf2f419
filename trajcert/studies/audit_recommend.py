"""The setting the audit recommends, and why (issue 19: "recommend one in the findings with the reason").

Every gate entry naming the setting ``"recommended"`` (the default gate's entries) is measured on
every smoothing setting of the run (:func:`trajcert.studies.audit_gate.gate_rows`). The recommended
setting is, in this order of preference:

1. the one that meets the most of those thresholds (all of them, where one does);
2. among those, the one with the smallest median certified ADE bound at the findings' radius
   (:func:`trajcert.studies.audit_derive.finding_radius_index`; an abstaining scene counts as an
   infinite bound, so a setting that abstains more ranks lower);
3. the first in the config's order.

The verdict and the exit status are the recommended setting's gate (with the user's entries that
name explicit settings): exit 1 means "no setting of the model you audited is fit", not "the first
setting is not". Without entries naming ``"recommended"`` (``[gate_options] replace = true`` with
the user's own), the ranking uses the default gate's entries for information only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from trajcert.studies.audit_config import RECOMMENDED, gate_entries
from trajcert.studies.audit_records import AuditData, GateRow

__all__ = ["Recommendation", "recommend"]


@dataclass(frozen=True)
class Recommendation:
    """``setting``: the recommended smoothing setting; ``rows[name]``: the rows of the entries naming
    ``"recommended"`` measured on setting ``name`` (in the config's setting order); ``bound[name]``:
    its median certified ADE bound (m) at ``radius`` (whitened; ``radius_m`` metres for position
    noise, else None); ``gated``: whether the gate itself names ``"recommended"`` (False: the rows
    are the default gate's, for information)."""

    setting: str
    rows: Mapping[str, list[GateRow]]
    bound: Mapping[str, float]
    radius: float
    radius_m: Mapping[str, float | None]
    gated: bool

    def failed(self, name: str) -> list[GateRow]:
        """The rows setting ``name`` fails."""
        return [r for r in self.rows[name] if not r.passed]

    @property
    def passes(self) -> bool:
        """Whether the recommended setting meets every threshold it was ranked by."""
        return not self.failed(self.setting)

    def summary(self) -> dict[str, Any]:
        """JSON-ready: the setting, whether it passes, and per setting its bound and failed thresholds."""
        return {
            "setting": self.setting,
            "passes": self.passes,
            "radius": self.radius,
            "ranked_by": "the default gate" if not self.gated else "the gate's 'recommended' entries",
            "settings": {
                name: {
                    "median_certified_ade_m": self.bound[name],
                    "thresholds": len(rows),
                    "failed": [r.name for r in rows if not r.passed],
                }
                for name, rows in self.rows.items()
            },
        }


def recommend(
    data: AuditData, cfg: dict[str, Any], derived: Mapping[str, Any], chosen: str | None = None
) -> Recommendation:
    """Rank every smoothing setting (see the module docstring) and return the recommendation;
    ``chosen``: the setting chosen elsewhere (on the selection scenes, :mod:`trajcert.studies.audit_select`),
    recommended as it is, with its rows and bound measured on ``data``."""
    from trajcert.studies.audit_derive import finding_radius_index
    from trajcert.studies.audit_gate import gate_rows

    entries = [g for g in gate_entries(cfg) if g.get("setting") == RECOMMENDED]
    gated = bool(entries)
    if not gated:
        entries = [g for g in cfg.get("default_gate", []) if g.get("setting") == RECOMMENDED]
        entries = [g for g in entries if _fits(g, cfg)]
    j = finding_radius_index(cfg)
    rows, bound, radius_m = {}, {}, {}
    for name, s in data.settings.items():
        rows[name] = gate_rows(data, cfg, dict(derived), entries, name)
        certified = np.where(s.certificate.abstain[:, j], math.inf, s.certified_ade[:, j])
        bound[name] = float(np.median(certified)) if certified.size else math.nan
        radii_m = s.certificate.radii_m
        radius_m[name] = None if radii_m is None else float(radii_m[j])

    def rank(item: tuple[int, str]) -> tuple[int, float, int]:
        i, name = item
        b = bound[name]
        return (sum(not r.passed for r in rows[name]), b if math.isfinite(b) else math.inf, i)

    best = chosen if chosen in data.settings else min(enumerate(data.settings), key=rank)[1]
    radius = float(cfg["certificate"]["radii"][j])
    return Recommendation(best, rows, bound, radius, radius_m, gated)


def _fits(g: Mapping[str, Any], cfg: dict[str, Any]) -> bool:
    """Whether a default-gate entry's radius / d_max are on this run's grids (unvalidated when the
    user replaced the gate)."""
    if "radius" in g and g["radius"] not in cfg["certificate"]["radii"]:
        return False
    return not ("d_max" in g and g["d_max"] not in cfg["attack"]["d_max"])
