"""What a study's numbers rest on (issue 20 items 2 and 5): the independent units of its evaluated
scenes, the share of stationary targets, and means with standard errors clustered over those units.

Windows cut from one track 0.1 s apart share almost all of their positions, so a study's mean over
its scenes is no more certain than the number of *tracks* they come from allows. Every study (grid,
certified, denoised, frontier; the audit's summary too) states, in its tables and on stderr, how
many independent units its scenes come from
(:func:`trajcert.studies.audit_guarantees.independent_groups`: the targets' tracks where the
loader names them, else every scene on its own) and how many of its targets are stationary
(slower than 0.5 m/s over the observed past, :func:`trajectories.datasets.summary.target_speed`:
a parked or waiting road user is easy to predict and pulls every mean down). Its headline means
carry the CR1 cluster-robust standard error over those units (:func:`mean_se`, the audit's
:func:`certify.clustered.cluster_mean`), its headline medians a bootstrap over the units
(:func:`median_se`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from certify.clustered import ClusterMean, cluster_mean
from trajectories.datasets.windows import STATIONARY_SPEED
from trajectories.scene import Scenes

__all__ = ["StudyUnits", "finite_or_none", "mean_se", "median_se", "study_units"]


@dataclass(frozen=True)
class StudyUnits:
    """The evaluated scenes' ``scenes`` count, their independent ``units`` (tracks where ``tracks``,
    else scenes) and the ``stationary`` targets among them (speed < ``speed`` m/s)."""

    scenes: int
    units: int
    tracks: bool
    stationary: int
    speed: float = STATIONARY_SPEED

    def units_text(self) -> str:
        """ "7 tracks" or "24 scenes" (the unit a standard error counts)."""
        return f"{self.units} tracks" if self.tracks else f"{self.units} scenes"

    def sentence(self) -> str:
        """One sentence for a table or stderr: the scenes, their independent units and the
        stationary share."""
        share = self.stationary / self.scenes if self.scenes else 0.0
        source = (
            f"come from {self.units} independent tracks (standard errors are cluster-robust over them)"
            if self.tracks
            else "are independent units (no tracks named)"
        )
        return (
            f"The {self.scenes} evaluated scenes {source}; stationary targets (< {self.speed:g} m/s "
            f"over the observed past): {self.stationary} ({share:.0%})."
        )

    def summary(self) -> dict[str, Any]:
        """JSON-ready: ``{"scenes", "independent_units", "units_are_tracks", "stationary",
        "stationary_share", "stationary_speed"}``."""
        return {
            "scenes": self.scenes,
            "independent_units": self.units,
            "units_are_tracks": self.tracks,
            "stationary": self.stationary,
            "stationary_share": self.stationary / self.scenes if self.scenes else 0.0,
            "stationary_speed": self.speed,
        }


def study_units(scenes: Scenes) -> StudyUnits:
    """The :class:`StudyUnits` of evaluated ``scenes`` [B]."""
    from trajcert.studies.audit_guarantees import independent_groups, track_keys
    from trajectories.datasets.summary import target_speed

    groups = independent_groups(scenes)
    speed = target_speed(scenes)
    return StudyUnits(
        scenes=int(scenes.B),
        units=int(len(np.unique(groups))) if scenes.B else 0,
        tracks=track_keys(scenes) is not None,
        stationary=int(np.count_nonzero(speed < STATIONARY_SPEED)),
    )


def mean_se(values: Any, scenes: Scenes) -> ClusterMean:
    """Mean of the finite per-scene ``values`` [B] of ``scenes`` and its CR1 standard error over their
    independent units (:func:`certify.clustered.cluster_mean`; NaN with fewer than 2 units)."""
    from trajcert.studies.audit_guarantees import independent_groups

    return cluster_mean(np.asarray(values, dtype=np.float64).reshape(-1), independent_groups(scenes))


#: stands in for an abstention (+inf) in :func:`median_se`'s resamples
_ABSTAIN = 1e12


def median_se(values: Any, scenes: Scenes, draws: int = 2000, seed: int = 0) -> float:
    """Standard error of the median over ``scenes`` of per-scene ``values`` [B] (+inf: abstained,
    counted as the largest), by a bootstrap over the scenes' independent units
    (:func:`certify.clustered.cluster_bootstrap_se`, seeded): NaN with fewer than 2 units, where
    the median itself abstains, or where it abstains in some resample (then it has no finite
    standard error)."""
    import math

    from certify.clustered import cluster_bootstrap_se
    from trajcert.studies.audit_guarantees import independent_groups

    v = np.asarray(values, dtype=np.float64).reshape(-1)
    v = np.where(np.isnan(v), np.nan, np.minimum(v, _ABSTAIN))
    kept = v[np.isfinite(v)]
    if kept.size == 0 or float(np.median(kept)) >= _ABSTAIN:  # the median itself abstains
        return math.nan
    se = cluster_bootstrap_se(v, independent_groups(scenes), statistic=np.median, draws=draws, seed=seed)
    return se if math.isfinite(se) and se < 1e-3 * _ABSTAIN else math.nan


def finite_or_none(x: Any) -> Any:
    """``x`` (a number or nested lists of them) with NaN / inf replaced by None, for JSON records."""
    import math

    if isinstance(x, (list, tuple)):
        return [finite_or_none(v) for v in x]
    return float(x) if math.isfinite(x) else None
