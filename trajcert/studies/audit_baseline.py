"""The constant-velocity baseline of the audit: is the learned model better than the simplest one?

Constant velocity (:class:`trajectories.predictors.ConstantVelocity`: the target keeps its last
observed velocity) needs no training and no smoothing. On the audited scenes its clean ADE is
compared, paired per scene, with the unsmoothed model's and with every smoothing setting's clean
ADE (``diff = mean(model - cv)`` in metres, larger is worse; s.e. cluster-robust over the scenes'
independent groups where given, else std / sqrt(n)). The
verdict words are :func:`trajcert.report.findings.compare_verdict`'s (beyond 2 standard errors).
When the learned model is worse than constant velocity, the audit says so first.

:func:`data_scales` gives the audited data's length scales that a gate threshold may be relative to
(``[[gate]] relative_to``, :data:`trajcert.studies.audit_config.GATE_SCALES`): constant velocity's
mean clean ADE and the targets' median future displacement, both in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from trajcert.studies.audit_records import AuditData
from trajectories.metrics import ade as ade_metric
from trajectories.scene import Scenes

__all__ = ["BaselineComparison", "cv_ade", "cv_comparisons", "data_scales"]


@dataclass(frozen=True)
class BaselineComparison:
    """Clean ADE of ``who`` (``"base"``: the unsmoothed model, or a setting's name) against constant
    velocity on the same ``n`` scenes (metres): the means, their paired difference and its s.e."""

    who: str
    mean_model: float
    mean_cv: float
    diff: float
    se: float
    n: int
    groups: int = 0

    @property
    def verdict(self) -> str:
        """ "worse" / "better" / "not distinguishable" (the model against constant velocity)."""
        from trajcert.report.findings import compare_verdict

        return compare_verdict(self.diff, self.se)

    def summary(self) -> dict[str, Any]:
        return {
            "clean_ade_m": self.mean_model,
            "cv_clean_ade_m": self.mean_cv,
            "paired_difference_m": self.diff,
            "se_m": self.se,
            "n_scenes": self.n,
            "n_groups": self.groups,
            "verdict": self.verdict,
        }


def _compare(
    who: str, model_ade: np.ndarray, cv_ade: np.ndarray, groups: np.ndarray | None
) -> BaselineComparison:
    """The paired comparison over the scenes where both are finite (cluster-robust s.e. over
    ``groups`` [B] where given: :func:`certify.clustered.paired_difference`)."""
    from certify.clustered import paired_difference

    ok = np.isfinite(model_ade) & np.isfinite(cv_ade)
    n = int(ok.sum())
    if n == 0:
        return BaselineComparison(who, math.nan, math.nan, math.nan, math.nan, 0, 0)
    d = paired_difference(model_ade[ok], cv_ade[ok], None if groups is None else groups[ok])
    se = d.se if n >= 2 else math.nan
    return BaselineComparison(
        who, float(model_ade[ok].mean()), float(cv_ade[ok].mean()), d.mean, se, n, d.groups
    )


@torch.no_grad()
def cv_ade(audited: Scenes) -> np.ndarray:
    """Constant velocity's clean ADE per scene [B] (metres, float64)."""
    from trajectories.predictors import ConstantVelocity

    pred = ConstantVelocity().sample(audited, 1)  # deterministic: one sample is every sample
    return ade_metric(pred, audited.target_future).double().cpu().numpy()


def data_scales(audited: Scenes) -> dict[str, float]:
    """The audited scenes' length scales (metres) a gate threshold may be relative to:
    ``"cv_ade"``, constant velocity's mean clean ADE over the scenes (how hard the data are to
    predict without learning); ``"displacement"``, the median over the scenes of the straight-line
    distance from the target's last observed position to its last recorded future position (typical
    speed x horizon). NaN where no scene has a finite value."""
    cv = cv_ade(audited)
    fut = audited.target_future.detach().double().cpu().numpy()  # [B, T, 2], NaN where missing
    last = np.full(fut.shape[0], np.nan)
    for b in range(fut.shape[0]):
        ok = np.flatnonzero(np.isfinite(fut[b]).all(axis=-1))
        if ok.size:
            p0 = audited.target_past[b, -1].detach().double().cpu().numpy()
            last[b] = float(np.linalg.norm(fut[b, ok[-1]] - p0))
    return {
        "cv_ade": float(np.nanmean(cv)) if np.isfinite(cv).any() else math.nan,
        "displacement": float(np.nanmedian(last)) if np.isfinite(last).any() else math.nan,
    }


@torch.no_grad()
def cv_comparisons(
    data: AuditData, audited: Scenes, groups: np.ndarray | None = None
) -> dict[str, BaselineComparison]:
    """Constant velocity's clean ADE on ``audited`` (in the order of ``data.scene_ids``) against the
    unsmoothed model (key ``"base"``) and every setting's smoothed model (clean inputs); ``groups``
    [B]: the independent unit of each scene (cluster-robust s.e.; None: scenes independent)."""
    cv = cv_ade(audited)
    g = None if groups is None else np.asarray(groups)
    out = {"base": _compare("base", data.base_clean, cv, g)}
    for name, s in data.settings.items():
        out[name] = _compare(name, s.clean_ade, cv, g)
    return out
