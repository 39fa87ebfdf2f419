"""Plain-words findings of the audit, each generated from explicitly passed numbers (issue 12, item 4).

Every public ``*_finding`` function takes the numbers it talks about as keyword arguments and
returns one sentence (or a short paragraph) that states them, so that a test can read the numbers
back out of the sentence and check the words (``worse``, ``no better than chance``, ``below the
stated level``) against them. Numbers are written with :func:`num` (3 significant digits, metres
where a unit is given) and shares with :func:`pct`; NaN reads "not measurable".

The judgements the sentences make, each stated in the sentence itself:

* :func:`compare_verdict` — a paired difference ``d`` with standard error ``se`` over scenes is
  "worse" when ``d - z se > 0``, "better" when ``d + z se < 0`` and "not distinguishable" otherwise
  (``z = 2`` by default, about a two-sided 95% normal interval);
* :func:`tightness_word` — the median ratio of the strongest attack's empirical ADE to the
  certified ADE bound: ``>= 0.8`` "tight", ``>= 0.5`` "moderately tight", else "loose";
* :func:`auroc_word` — "no better than chance" where the AUROC's confidence interval contains 0.5;
* :func:`coverage_word` — a measured coverage ``c`` (s.e. ``s``) against a stated level ``L``:
  "at or above" when ``c >= L``, "within 3 standard errors below" when ``c >= L - 3 s``, else
  "below" (the coverage the guarantee promises is then not observed).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Literal

__all__ = [
    "TIGHT",
    "MODERATELY_TIGHT",
    "auroc_word",
    "certified_finding",
    "check_finding",
    "collision_finding",
    "compare_verdict",
    "conformal_finding",
    "coverage_word",
    "gate_row_text",
    "value_text",
    "num",
    "pct",
    "proxy_finding",
    "robust_conformal_finding",
    "smoothing_vs_none_finding",
    "tightness_finding",
    "tightness_word",
    "verdict_finding",
]

#: median empirical / certified ratio from which the certificate counts as tight
TIGHT = 0.8
#: ... and as moderately tight
MODERATELY_TIGHT = 0.5


# ----------------------------------------------------------------------------------- numbers
def num(x: float | None, unit: str = "") -> str:
    """``x`` to 3 significant digits (no exponent between 1e-3 and 1e6), with `` unit`` appended;
    ``inf`` as "infinite", NaN / None as "not measurable"."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "not measurable"
    x = float(x)
    if math.isinf(x):
        return "infinite" if x > 0 else "minus infinite"
    if x == 0:
        text = "0"
    elif 1e-3 <= abs(x) < 1e6:
        digits = max(0, 2 - int(math.floor(math.log10(abs(x)))))
        text = f"{round(x, digits):.{digits}f}"
        if "." in text:
            text = text.rstrip("0").rstrip(".")
    else:
        text = f"{x:.3g}"
    return f"{text} {unit}" if unit else text


def pct(x: float | None) -> str:
    """A share in [0, 1] as a percentage with up to one decimal ("95%", "97.5%"); NaN "not measurable"."""
    if x is None or math.isnan(float(x)):
        return "not measurable"
    text = f"{100 * float(x):.1f}".rstrip("0").rstrip(".")
    return f"{text}%"


def _signed(x: float, unit: str) -> str:
    return ("+" if x > 0 else "") + num(x, unit) if math.isfinite(x) else num(x, unit)


def scenes_of(n: int, groups: int | None, unit: str = "track") -> str:
    """``"24 scenes"``, or ``"24 scenes from 4 tracks (the independent units)"`` where several
    windows come from one track (a verdict rests on the tracks, not on the overlapping windows);
    ``unit``: what the independent units are ("track", or "group" where a share is clustered by group)."""
    text = f"{n} scene{'s' if n != 1 else ''}"
    if groups is not None and groups != n:
        text += f" from {groups} {unit}{'s' if groups != 1 else ''} (the independent units)"
    return text


def se_units(n: int, groups: int | None) -> str:
    """What a standard error rests on: ``"over 24 independent scenes"``, or ``"over 7 tracks (the
    independent units) of 24 scenes"``."""
    if not groups or groups == n:
        return f"over {n} independent scene{'s' if n != 1 else ''}"
    return f"over {groups} track{'s' if groups != 1 else ''} (the independent units) of {n} scenes"


def _radius(radius: float, radius_m: float | None) -> str:
    """ "||delta||_w <= 0.5 (an L2 change of at most 0.125 m of the target's past)"."""
    text = f"||delta||_w <= {num(radius)}"
    if radius_m is not None and math.isfinite(radius_m):
        text += f" (an L2 change of at most {num(radius_m, 'm')} of the target's whole past)"
    else:
        text += " (a whitened control-space norm; it has no single value in metres)"
    return text


# ----------------------------------------------------------------------------------- words
def compare_verdict(
    diff: float, se: float, z: float = 2.0
) -> Literal["worse", "better", "not distinguishable"]:
    """Verdict on a paired difference (smoothed minus unsmoothed, larger is worse): see the module."""
    if not (math.isfinite(diff) and math.isfinite(se)):
        return "not distinguishable"
    if diff - z * se > 0:
        return "worse"
    if diff + z * se < 0:
        return "better"
    return "not distinguishable"


def tightness_word(ratio: float) -> str:
    """ "tight" (>= :data:`TIGHT`), "moderately tight" (>= :data:`MODERATELY_TIGHT`), "loose", or
    "not measurable" (NaN)."""
    if not math.isfinite(ratio):
        return "not measurable"
    return "tight" if ratio >= TIGHT else "moderately tight" if ratio >= MODERATELY_TIGHT else "loose"


def auroc_word(ci_low: float, ci_high: float) -> str:
    """ "no better than chance" (the interval contains 0.5 or is undefined), "better than chance"
    (above 0.5) or "worse than chance" (below)."""
    if not (math.isfinite(ci_low) and math.isfinite(ci_high)) or ci_low <= 0.5 <= ci_high:
        return "no better than chance"
    return "better than chance" if ci_low > 0.5 else "worse than chance"


def coverage_word(coverage: float, se: float, level: float) -> str:
    """ "at or above", "within 3 standard errors below", "below" the stated level, or "not measurable"."""
    if not math.isfinite(coverage):
        return "not measurable"
    if coverage >= level:
        return "at or above"
    if math.isfinite(se) and coverage >= level - 3 * se:
        return "within 3 standard errors below"
    return "below"


# ----------------------------------------------------------------------------------- findings
def verdict_finding(
    passed: bool, failed: Sequence[str], n_thresholds: int, setting: str | None = None
) -> str:
    """The gate's verdict: "Verdict: PASS (all 5 thresholds ...)" or "Verdict: FAIL (2 of 5 ...: a; b)",
    naming the recommended ``setting`` the gate was applied to, where given."""
    on = f" for the recommended setting {setting}" if setting else ""
    if passed:
        return f"Verdict: PASS — all {n_thresholds} deployment gate thresholds are met{on}."
    names = "; ".join(failed)
    end = "" if names.endswith(".") else "."  # a name may end in an abbreviation ("s.e.")
    return f"Verdict: FAIL — {len(failed)} of {n_thresholds} deployment gate thresholds are not met{on}: {names}{end}"


def certified_finding(
    *,
    setting: str,
    method: str,
    alpha: float,
    radius: float,
    radius_m: float | None,
    median_bound: float,
    clean_ade: float,
    abstain_rate: float,
    n_scenes: int,
) -> str:
    """What was certified: per scene, with probability >= 1 - alpha, the smoothed prediction for every
    perturbation within ``radius`` (``radius_m`` metres for position noise, None otherwise); the
    median certified ADE bound (m) against the clean smoothed ADE (m); the abstention share."""
    ratio = median_bound / clean_ade if clean_ade > 0 and math.isfinite(median_bound) else math.nan
    times = (
        f", {num(ratio)} times the clean smoothed ADE of {num(clean_ade, 'm')}"
        if math.isfinite(ratio)
        else f" (clean smoothed ADE {num(clean_ade, 'm')})"
    )
    return (
        f"Certified ({setting}, {method} certificate): for each of the {n_scenes} audited scenes, with probability "
        f"at least {pct(1 - alpha)} (alpha = {num(alpha)}) over the certificate's noise draws, the smoothed "
        f"prediction stays inside the certified boxes for every perturbation with {_radius(radius, radius_m)}. "
        f"The median certified ADE bound there is {num(median_bound, 'm')}{times}; {pct(abstain_rate)} of the "
        f"scenes abstained (no finite bound)."
    )


def check_finding(
    *,
    setting: str,
    n_attacks: int,
    n_covered: int,
    n_pairs: int,
    violations: int,
    n_beyond: int,
    lowest: tuple[str, float] | None,
    detectable_level: float,
    detectable_m: float,
    n_reestimate: int,
    screen_draws: int,
) -> str:
    """The inside-the-certificate check of every attack on one setting and what it can detect:
    ``violations`` of ``n_covered`` covered attack-scene pairs (of ``n_pairs``; ``n_beyond`` beyond
    the radius grid, counted, not checked), the attack with the lowest inside rate ``lowest = (label,
    rate)``, and the check's power: a violation of ``detectable_level`` in probability
    (``detectable_m`` metres, median) is flagged with probability >= 90% on ``n_reestimate`` draws
    (the first ``screen_draws`` clearing the scenes clearly inside)."""
    worst = f"; lowest inside rate {pct(lowest[1])} under {lowest[0]}" if lowest is not None else ""
    level = (
        f"a re-estimated statistic past a box edge by {num(detectable_level)} in probability (about "
        f"{num(detectable_m, 'm')} here)"
        if math.isfinite(detectable_level)
        else f"a re-estimated statistic about {num(detectable_m, 'm')} past a box edge"
    )
    screen = (
        f", the first {screen_draws} clearing the scenes whose interval is inside"
        if screen_draws < n_reestimate
        else ""
    )
    return (
        f"Inside-the-certificate check ({setting}, {n_attacks} attacks): the re-estimated output left its box on "
        f"{violations} of {n_covered} covered attacked scenes{worst}; {n_beyond} of {n_pairs} attacked scenes lie "
        f"beyond the radius grid and are not checked. Its power: with {n_reestimate} fresh draws per attacked "
        f"input{screen}, it flags {level} with probability at least 90%; smaller violations can go unnoticed."
    )


def tightness_finding(
    *,
    setting: str,
    attack: str,
    median_ratio: float,
    median_empirical: float,
    median_certified: float,
    n_covered: int,
    n_scenes: int,
) -> str:
    """How tight the certificate is against the strongest attack (the attack whose re-estimated ADE
    comes closest to the certified ADE bound at the radius covering it): the median ratio of
    empirical ADE to certified ADE bound over the ``n_covered`` scenes within the radius grid."""
    word = tightness_word(median_ratio)
    if n_covered == 0 or word == "not measurable":
        return (
            f"Tightness ({setting}): no attack stayed within the certified radii on any of the {n_scenes} "
            f"scenes, so the certificate's tightness is not measurable."
        )
    slack = 1 / median_ratio if median_ratio > 0 else math.inf
    reading = (
        "an attacker reaches about what is certified"
        if word == "tight"
        else "the attacks reach part of the bound"
        if word == "moderately tight"
        else "the bound is far above what the attacks reach (a loose bound, or attacks too weak to find the worst case)"
    )
    return (
        f"Tightness ({setting}): the strongest attack within the certified radii, {attack}, reaches a median "
        f"{num(median_ratio)} of the certified ADE bound (empirical ADE {num(median_empirical, 'm')} against a bound "
        f"of {num(median_certified, 'm')}, {n_covered} of {n_scenes} scenes within the radius grid): the bound is "
        f"{word}, {num(slack)} times what this attack achieves; {reading}."
    )


def smoothing_vs_none_finding(
    *,
    setting: str,
    d_max: float,
    attacks: Sequence[str],
    mean_smoothed: float,
    mean_none: float,
    diff: float,
    se: float,
    n_scenes: int,
    z: float = 2.0,
    n_groups: int | None = None,
    min_scenes: int = 0,
) -> str:
    """Whether smoothing beats no smoothing under the worst attack: per scene the worst ADE over
    ``attacks`` (smoothed) against the unsmoothed model under its own attack at ``d_max`` (m);
    ``diff`` = mean paired difference (smoothed - none, m) with standard error ``se`` (m). Where
    the difference is not distinguishable from 0, the sentence says how much worse smoothing may
    still be (``diff + z se``), and below ``min_scenes`` scenes that the verdict comes from the
    large uncertainty of few scenes (fewer scenes make "not worse" easier to reach)."""
    verdict = compare_verdict(diff, se, z)
    words = {
        "worse": "smoothing is worse than no smoothing",
        "better": "smoothing is better than no smoothing",
        "not distinguishable": "smoothing is not distinguishable from no smoothing at this number of scenes",
    }
    return (
        f"Smoothing against no smoothing ({setting}, worst of {', '.join(attacks)} per scene at d_max = "
        f"{num(d_max, 'm')}): mean worst-attack ADE {num(mean_smoothed, 'm')} with smoothing against "
        f"{num(mean_none, 'm')} without; paired difference {_signed(diff, 'm')} (s.e. {num(se, 'm')}, "
        f"{scenes_of(n_scenes, n_groups)}), so {words[verdict]} (difference {'beyond' if verdict != 'not distinguishable' else 'within'} "
        f"{num(z)} standard errors of 0)" + _undecided(verdict, diff, se, z, n_scenes, min_scenes) + "."
    )


def _undecided(verdict: str, diff: float, se: float, z: float, n: int, min_scenes: int) -> str:
    """What "not distinguishable" leaves open: how much worse it may be, and whether few scenes explain it."""
    if verdict != "not distinguishable" or not (math.isfinite(diff) and math.isfinite(se)):
        return ""
    text = f"; this does not show it harmless: smoothing may still be up to {num(diff + z * se, 'm')} worse"
    if n < min_scenes:
        text += (
            f", and with only {n} scenes (fewer than {min_scenes}) the verdict rests on a large standard "
            "error: fewer scenes make this comparison easier to pass, so audit more scenes"
        )
    return text


def collision_finding(
    *,
    setting: str,
    radius: float,
    radius_m: float | None,
    free_rate: float,
    free_ci: tuple[float, float],
    colliding_rate: float,
    n_scenes: int,
    r_ego: float,
    r_tar: float,
    alpha: float,
    n_groups: int | None = None,
    footprints: str | None = None,
) -> str:
    """The certified collision-free rate against the ego's recorded (or planned) future, with its
    Clopper-Pearson interval, and the certified colliding rate, at one radius; ``footprints``:
    the footprints' description where they are not discs of ``r_ego``, ``r_tar``."""
    undecided = max(0.0, 1.0 - free_rate - colliding_rate)
    if footprints is None or footprints.startswith("discs"):
        footprints = f"discs of radius {num(r_ego, 'm')} (ego) and {num(r_tar, 'm')} (target)"
    return (
        f"Certified collision checks ({setting}, {_radius(radius, radius_m)}, {footprints}): "
        f"{pct(free_rate)} of the {scenes_of(n_scenes, n_groups)} are certified "
        f"collision-free against the ego's future at every step and at every moment between steps (both moving "
        f"on straight lines between them; 95% CI {pct(free_ci[0])} to {pct(free_ci[1])}), "
        f"{pct(colliding_rate)} certified colliding and {pct(undecided)} undecided. Each holds with probability "
        f"at least {pct(1 - alpha)} for the smoothed prediction at every input within the radius; it is a "
        f"statement about what the planner is told, not about the real road user."
    )


def conformal_finding(
    *,
    setting: str,
    alpha: float,
    coverage: float,
    se: float,
    n_test: int,
    n_calibration: int,
    mean_radius: float,
    calibration_from: str = "of other groups",
    needed: int | None = None,
    n_groups: int | None = None,
    unit: str = "track",
) -> str:
    """Clean split-conformal coverage of the real road user's future (calibration scenes held out
    from training, ``calibration_from`` says how they relate to the test scenes): the measured share
    against the stated ``1 - alpha``, and the mean region radius (m). ``needed``: the region is
    infinite, and this many calibration scenes would make it finite (the sentence says so instead)."""
    if needed is not None:
        return (
            f"Conformal region for the real road user ({setting}, clean inputs): not measurable: with "
            f"{n_calibration} calibration scenes {calibration_from} the region is infinite (the whole plane), "
            f"because a finite region at alpha = {num(alpha)} needs at least {needed} calibration scenes; its "
            f"coverage of {pct(coverage)} holds by construction and says nothing, so the gate does not pass it."
        )
    word = coverage_word(coverage, se, 1 - alpha)
    return (
        f"Conformal region for the real road user ({setting}, clean inputs): calibrated on {n_calibration} held-out "
        f"scenes {calibration_from}, the region covers the true future on {pct(coverage)} of {scenes_of(n_test, n_groups, unit)} "
        f"(s.e. {pct(se)}), {word} the stated {pct(1 - alpha)} (alpha = {num(alpha)}); mean region radius "
        f"{num(mean_radius, 'm')}."
    )


def robust_conformal_finding(
    *,
    setting: str,
    alpha: float,
    alpha_c: float,
    coverage: Mapping[str, tuple[float, float, int]],
    mean_radius: float,
    clean_mean_radius: float,
    needed: int | None = None,
    n_calibration: int = 0,
) -> str:
    """The robust tube's coverage of the true future under each attack, ``coverage[label] =
    (share, s.e., scenes within the radius grid)``, against the stated ``1 - alpha - 2 alpha_c``,
    and its mean radius (m) next to the clean region's. ``needed``: the tube's quantile is infinite
    with ``n_calibration`` scenes, and this many would make it finite (the sentence says so instead)."""
    level = 1 - alpha - 2 * alpha_c
    if needed is not None:
        return (
            f"Robust conformal tube ({setting}): not measurable: with {n_calibration} calibration scenes the tube "
            f"is infinite, because a finite one at alpha = {num(alpha)} needs at least {needed} calibration "
            f"scenes; its coverage holds by construction and says nothing, so the gate does not pass it."
        )
    parts, short = [], []
    for label, (c, s, n) in coverage.items():
        word = coverage_word(c, s, level)
        parts.append(f"{label} {pct(c)} (s.e. {pct(s)}, {n} scenes; {word})")
        if word == "below":
            short.append(label)
    tail = (
        f"below the stated level by more than 3 standard errors under {', '.join(short)}"
        if short
        else "no attack pushes the coverage more than 3 standard errors below the stated level"
    )
    return (
        f"Robust conformal tube ({setting}, level 1 - alpha - 2 alpha_c = {pct(level)}, alpha = {num(alpha)}, "
        f"alpha_c = {num(alpha_c)}; the guarantee covers attacks chosen without knowledge of the tube's noise draws, "
        f"as these are): covers the true future under attack, each at the smallest certified radius "
        f"covering the attack's ||delta||_w: {'; '.join(parts) if parts else 'no attack within the radius grid'}; "
        f"{tail}. Mean tube radius {num(mean_radius, 'm')} against {num(clean_mean_radius, 'm')} for the clean "
        f"region."
    )


def proxy_finding(
    *,
    setting: str,
    attack: str,
    auroc: float,
    ci_low: float,
    ci_high: float,
    n_scenes: int,
    n_draws: int,
    level: float = 0.95,
    word: str | None = None,
    pvalue: float = math.nan,
    min_pvalue: float = math.nan,
    n_groups: int | None = None,
) -> str:
    """Whether the variance proxy u detects attacks: the paired AUROC of u (attacked vs clean) with
    its confidence interval. The verdict ``word`` is the permutation test's
    (:attr:`certify.uncertainty.AurocResult.word`, with its ``pvalue`` and smallest possible
    ``min_pvalue``: "too few scenes" where no outcome could be significant); without it, "no better
    than chance" where the interval contains 0.5."""
    word = word or auroc_word(ci_low, ci_high)
    consequence = {
        "no better than chance": "do not rely on u to flag attacks",
        "worse than chance": "u is lower on attacked inputs, so flagging high u misses these attacks",
        "better than chance": "u carries a signal about these attacks",
        "too few scenes": f"even the most extreme outcome would not be significant at {pct(1 - level)}; "
        "audit more scenes to tell",
    }[word]
    test = (
        f"; permutation p = {num(pvalue)}, smallest possible {num(min_pvalue)}"
        if math.isfinite(pvalue)
        else ""
    )
    return (
        f"Variance proxy ({setting}, {attack}, u from {n_draws} smoothing draws per scene): AUROC {num(auroc)} "
        f"({pct(level)} CI {num(ci_low)} to {num(ci_high)}, {scenes_of(n_scenes, n_groups).replace(' scene', ' paired scene', 1)}{test}) for telling attacked "
        f"from clean inputs: {word}; {consequence}."
    )


def value_text(x: float, unit: str = "") -> str:
    """A gate value with its unit: shares as percentages, ``"s.e."`` and ``"m"`` after the number,
    ``"x clean ADE"`` as ``"1.4x clean ADE"``, ``"AUROC"`` before it."""
    if unit == "share":
        return pct(x)
    if unit == "AUROC":
        return f"AUROC {num(x)}"
    if unit.startswith("x "):
        return f"{num(x)}x {unit[2:]}" if math.isfinite(x) else num(x)
    return num(x, unit) if math.isfinite(x) or unit == "" else num(x)


def gate_row_text(value: float, comparison: str, threshold: float, passed: bool, unit: str = "") -> str:
    """A gate row in words: ``"measured 1.77 s.e., allowed <= 3 s.e.: PASS"`` (``>=``: "required").

    A row whose value meets its threshold and still fails (the gate does that to a standard-error
    threshold below ``gate_options.min_scenes`` audited scenes) says so before its FAIL, so that
    "measured 1 s.e., allowed <= 3 s.e." is not read as a contradiction."""
    word = "allowed" if comparison == "<=" else "required"
    met = (
        (value <= threshold) if comparison == "<=" else (value >= threshold) if comparison == ">=" else False
    )
    note = " (met, but too few scenes for a PASS)" if met and not passed else ""
    return (
        f"measured {value_text(value, unit)}, {word} {comparison} {value_text(threshold, unit)}{note}: "
        f"{'PASS' if passed else 'FAIL'}"
    )
