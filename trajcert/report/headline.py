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

from trajcert.report.findings import _radius, _signed, compare_verdict, num, pct, se_units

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
    cv_n: int = 0,
    cv_groups: int = 0,
    selection: str | None = None,
) -> str:
    """The headline (see the module docstring). ``guarantee``: the threat-set statement's sentence,
    used as it is where given; else the clause is built from ``bound`` (m), the certified ADE bound
    that ``share`` of the ``n_scenes`` scenes stay within at whitened ``radius`` (``radius_m`` m).
    ``diff``/``se`` (m): the worst-attack paired difference at ``d_max`` (smoothed - none) over
    ``n_paired`` scenes; ``cv_*`` (m): the clean ADE of the setting and of constant velocity, their
    paired difference and its s.e. over ``cv_n`` scenes of ``cv_groups`` independent units (tracks;
    0: the scenes are); ``failed``: the thresholds it misses of ``n_thresholds``; ``others``: the
    other settings compared; ``selection``: how the choice was made, where not on the audited scenes
    (a sentence; None: on the audited scenes, said with its caveat)."""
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
    if not others:
        chosen = ""
    elif selection:
        chosen = f" {selection}"
    else:
        chosen = (
            f" The choice was made on these audited scenes among {len(others) + 1} settings (the most "
            "thresholds met, then the smallest median certified ADE bound), so the chosen setting's numbers "
            "carry a selection over the settings and are somewhat optimistic."
        )
    cv_units = f" {se_units(cv_n, cv_groups)}" if cv_n else ""
    return (
        f"{RECOMMEND_PREFIX}{setting} ({description}){compared}: {clause}; under the worst attack at d_max = "
        f"{num(d_max, 'm')} {attack} (paired difference {_signed(diff, 'm')}, s.e. {num(se, 'm')}, "
        f"{n_paired} scenes); {cv} (clean ADE {num(cv_model, 'm')} against {num(cv_baseline, 'm')}, "
        f"paired difference {_signed(cv_diff, 'm')}, s.e. {num(cv_se, 'm')}{cv_units}). {gate}.{chosen}"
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


def baseline_warning(
    *,
    model_ade: float,
    cv_ade: float,
    diff: float,
    se: float,
    n: int,
    groups: int = 0,
    base_worse: bool = True,
    recommended: tuple[str, float, float, float, int, int] | None = None,
) -> str:
    """Said first where the learned model is worse than constant velocity on clean inputs: unsmoothed
    (``model_ade``, ``diff``, ``se`` over ``n`` scenes of ``groups`` independent units, where
    ``base_worse``) and/or as the recommended setting smooths it (``recommended = (setting, its clean
    ADE, paired difference, s.e., n, groups)``, where that one is worse)."""
    parts = []
    if base_worse:
        parts.append(
            f"{num(model_ade, 'm')} for the model without smoothing (paired difference {_signed(diff, 'm')}, "
            f"s.e. {num(se, 'm')} {se_units(n, groups)})"
        )
    if recommended is not None:
        name, ade_r, diff_r, se_r, n_r, g_r = recommended
        parts.append(
            f"{num(ade_r, 'm')} for the recommended setting {name} (the smoothed model; paired difference "
            f"{_signed(diff_r, 'm')}, s.e. {num(se_r, 'm')} {se_units(n_r, g_r)})"
        )
    who = "the learned model" if base_worse else "the recommended setting"
    return (
        f"Constant velocity beats the learned model on the audited data: its clean ADE is {num(cv_ade, 'm')} "
        f"against {' and '.join(parts)}; whatever the certificates say, {who} is not worth deploying on data "
        "like this until it beats that baseline."
    )
