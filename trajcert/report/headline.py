"""The audit's headline: which setting to deploy and why, in one paragraph (issue 19).

It is the first finding after the verdict (after the constant-velocity warning, where the learned
model is worse than constant velocity). Every clause states the numbers it rests on, so a test
can read them back:

* the guarantee: the certified ADE bound that a share of the scenes stays within for every
  perturbation of the threat (the threat-set statement of :mod:`certify.threat_statement` where
  the audit has one, else the whitened ball of the findings' radius);
* under the worst attack: smoothing against no smoothing, paired over scenes
  (:func:`trajcert.report.findings.compare_verdict`);
* against constant velocity: the clean ADE, paired over scenes;
* the gate: whether the setting meets every threshold it was ranked by, or which it misses;
* the selection: the choice among several settings was made on the audited scenes themselves.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from trajcert.report.findings import _radius, _signed, compare_verdict, num, pct

__all__ = ["RECOMMEND_PREFIX", "headline_finding", "not_recommended_finding", "baseline_warning"]

#: how the headline begins (the tests and the terminal find it by this)
RECOMMEND_PREFIX = "Recommended: deploy "


def headline_finding(
    *,
    setting: str,
    description: str,
    guarantee: str | None,
    radius: float,
    radius_m: float | None,
    bound: float,
    share: float,
    n_scenes: int,
    alpha: float,
    d_max: float,
    diff: float,
    se: float,
    n_paired: int,
    cv_model: float,
    cv_baseline: float,
    cv_diff: float,
    cv_se: float,
    passes: bool,
    failed: Sequence[str],
    n_thresholds: int,
    others: Sequence[str],
) -> str:
    """The headline (see the module docstring). ``guarantee``: the threat-set statement's sentence,
    used as it is where given; else the clause is built from ``bound`` (m), the certified ADE bound
    that ``share`` of the ``n_scenes`` scenes stay within at whitened ``radius`` (``radius_m`` m).
    ``diff``/``se`` (m): the worst-attack paired difference at ``d_max`` (smoothed - none) over
    ``n_paired`` scenes; ``cv_*`` (m): the clean ADE of the setting and of constant velocity, their
    paired difference and its s.e.; ``failed``: the thresholds it misses of ``n_thresholds``;
    ``others``: the other settings compared."""
    if guarantee:
        clause = guarantee.rstrip(". ")
        clause = clause[:1].lower() + clause[1:]
    elif math.isfinite(bound):
        clause = (
            f"for every perturbation with {_radius(radius, radius_m)}, the certified ADE bound is <= "
            f"{num(bound, 'm')} on {pct(share)} of the {n_scenes} audited scenes (each with probability at "
            f"least {pct(1 - alpha)}, alpha = {num(alpha)})"
        )
    else:
        clause = f"the median scene has no finite certified ADE bound at {_radius(radius, radius_m)}"
    attack = {
        "worse": "it is worse than no smoothing",
        "better": "it is better than no smoothing",
        "not distinguishable": "it is not worse than no smoothing",
    }[compare_verdict(diff, se)]
    cv = {
        "worse": "it is worse than constant velocity",
        "better": "it beats constant velocity",
        "not distinguishable": "it is not distinguishable from constant velocity",
    }[compare_verdict(cv_diff, cv_se)]
    if passes:
        gate = f"It meets all {n_thresholds} thresholds of the deployment gate"
    else:
        gate = (
            f"No audited setting meets every threshold; this one misses {len(failed)} of {n_thresholds} "
            f"({'; '.join(failed)})"
        )
    compared = f" (compared: {', '.join(others)} and no smoothing)" if others else ""
    selection = (
        f" The choice was made on these audited scenes among {len(others) + 1} settings (the most "
        "thresholds met, then the smallest median certified ADE bound), so the chosen setting's numbers "
        "carry a selection over the settings and are somewhat optimistic."
        if others
        else ""
    )
    return (
        f"{RECOMMEND_PREFIX}{setting} ({description}){compared}: {clause}; under the worst attack at d_max = "
        f"{num(d_max, 'm')} {attack} (paired difference {_signed(diff, 'm')}, s.e. {num(se, 'm')}, "
        f"{n_paired} scenes); {cv} (clean ADE {num(cv_model, 'm')} against {num(cv_baseline, 'm')}, "
        f"paired difference {_signed(cv_diff, 'm')}, s.e. {num(cv_se, 'm')}). {gate}.{selection}"
    )


def not_recommended_finding(
    *, setting: str, bound: float, radius: float, failed: Sequence[str], n_thresholds: int, recommended: str
) -> str:
    """Why another setting is not recommended: the thresholds it misses, or its larger bound (m)."""
    if failed:
        why = f"it misses {len(failed)} of {n_thresholds} thresholds ({'; '.join(failed)})"
    else:
        why = f"it meets every threshold too, with a larger median certified ADE bound at rho = {num(radius)}"
    return (
        f"Not recommended: {setting} (median certified ADE bound {num(bound, 'm')} at rho = {num(radius)}): "
        f"{why}; {recommended} is recommended instead."
    )


def baseline_warning(*, model_ade: float, cv_ade: float, diff: float, se: float, n: int) -> str:
    """Said first where the learned model (unsmoothed, clean inputs) is worse than constant velocity."""
    return (
        f"Constant velocity beats the learned model on the audited data: its clean ADE is {num(cv_ade, 'm')} "
        f"against {num(model_ade, 'm')} for the model without smoothing (paired difference "
        f"{_signed(diff, 'm')}, s.e. {num(se, 'm')}, {n} scenes); whatever the certificates say, "
        f"the learned model is not worth deploying on data like this until it beats that baseline."
    )
