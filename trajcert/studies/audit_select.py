"""The recommendation's own scenes (issue 19): the setting the audit recommends is chosen on held-out
scenes that are neither audited nor calibrated on, so that the audited numbers reported for it carry
no selection over the settings.

:func:`selection_config` is the audit's config made cheaper for that choice: the control-action
attacks at the largest ``d_max`` only (the budget the default gate's worst-attack threshold reads),
no certificate-aimed statistic-PGD, no threat sets, no robust-tube certificates (there is no
calibration on these scenes), and ``gate_options.min_scenes = 0`` (on a handful of scenes every
threshold is read at face value: it ranks, it does not gate). :func:`choose` ranks the settings on
those scenes exactly as :func:`trajcert.studies.audit_recommend.recommend` ranks them (the most
thresholds met, then the smallest median certified ADE bound at the findings' radius); the
conformal thresholds cannot be measured without a calibration and count as missed for every
setting alike. The audit then reports the chosen setting's numbers on the audited scenes.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from trajcert.studies.audit_recommend import Recommendation
from trajectories.scene import Scenes

__all__ = ["Selection", "choose", "selection_config", "selection_sentence"]

#: the top-level config key that marks a selection run (read by the chunk work: no robust tubes)
SELECTION_KEY = "selection"


@dataclass(frozen=True)
class Selection:
    """The choice made on ``n_scenes`` selection scenes: ``setting`` and the ranking it came from
    (``ranking``: the recommendation measured there)."""

    setting: str
    n_scenes: int
    ranking: Recommendation

    def summary(self) -> dict[str, Any]:
        """JSON-ready: the setting, the scenes it was chosen on and what each setting met there."""
        return {
            "setting": self.setting,
            "selection_scenes": self.n_scenes,
            "settings": {
                name: {
                    "median_certified_ade_m": self.ranking.bound[name],
                    "failed": [r.name for r in rows if not r.passed],
                }
                for name, rows in self.ranking.rows.items()
            },
        }


def selection_config(cfg: dict[str, Any]) -> dict[str, Any]:
    """The config the selection scenes are computed with (see the module docstring)."""
    sel = copy.deepcopy(cfg)
    sel["attack"]["d_max"] = [max(cfg["attack"]["d_max"])]
    sel["attack"]["statistic_pgd_steps"] = 0
    sel.setdefault("threat", {})["enabled"] = False
    sel["gate_options"]["min_scenes"] = 0
    sel[SELECTION_KEY] = True
    return sel


def choose(
    chunks: Sequence[Mapping[str, Any]],
    sel_cfg: dict[str, Any],
    models: Mapping[str, Any],
    scenes: Scenes,
) -> Selection:
    """Rank the settings on the selection scenes ``scenes`` (their chunk records ``chunks``, computed
    with ``sel_cfg`` = :func:`selection_config`) and return the choice."""
    from trajcert.studies.audit_derive import derive
    from trajcert.studies.audit_guarantees import independent_groups
    from trajcert.studies.audit_recommend import recommend
    from trajcert.studies.audit_records import AuditData

    data = AuditData.from_chunks(list(chunks))
    data.groups = independent_groups(scenes)
    derived = derive(data, list(chunks), sel_cfg, models, scenes, None, log=lambda _m: None)
    ranking = recommend(data, sel_cfg, derived)
    return Selection(ranking.setting, len(data.scene_ids), ranking)


def selection_sentence(selection: Selection) -> str:
    """How the choice was made, for the headline."""
    n = len(selection.ranking.rows)
    return (
        f"The choice was made on {selection.n_scenes} other held-out scenes (neither audited nor calibrated "
        f"on) among {n} settings (the most thresholds met there, then the smallest median certified ADE "
        "bound), so the audited numbers above carry no selection over the settings."
    )
