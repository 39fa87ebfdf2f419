"""The audit's findings in plain words: every sentence states the numbers it was given, and its words
follow from them (issue 12, item 4); the glossary explains every term the report uses."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from trajcert.report import findings as F
from trajcert.report.glossary import GLOSSARY, glossary, setting_description

NUMBER = re.compile(r"(?<![\w.])[+-]?\d+(?:\.\d+)?(?:e[+-]?\d+)?")


def numbers(text: str) -> list[float]:
    """Every number written in a sentence (percentages as shares are left as written)."""
    return [float(x) for x in NUMBER.findall(text)]


def has(text: str, value: float, rel: float = 5e-3) -> bool:
    """Whether ``value`` (to 3 significant digits) is one of the numbers in ``text``."""
    return any(math.isclose(x, value, rel_tol=rel, abs_tol=1e-12) for x in numbers(text))


def has_pct(text: str, share: float) -> bool:
    return any(
        math.isclose(float(x), 100 * share, abs_tol=0.051) for x in re.findall(r"(\d+(?:\.\d+)?)%", text)
    )


# ----------------------------------------------------------------------------------- formatting
@pytest.mark.parametrize(
    "x, text",
    [
        (3.2614, "3.26"),
        (0.125, "0.125"),
        (1.0, "1"),
        (0.05, "0.05"),
        (123.4, "123"),
        (0.0, "0"),
        (9.996, "10"),
        (-0.6512, "-0.651"),
        (2.5e-5, "2.5e-05"),
    ],
)
def test_num_three_significant_digits(x: float, text: str) -> None:
    assert F.num(x) == text
    assert F.num(x, "m") == f"{text} m"


def test_num_and_pct_special_values() -> None:
    assert F.num(math.nan) == "not measurable" and F.num(None) == "not measurable"
    assert F.num(math.inf, "m") == "infinite" and F.num(-math.inf) == "minus infinite"
    assert F.pct(0.95) == "95%" and F.pct(0.975) == "97.5%" and F.pct(1 / 3) == "33.3%"
    assert F.pct(math.nan) == "not measurable"


def test_gate_row_text_states_measured_required_and_verdict() -> None:
    assert F.gate_row_text(3.2614, "<=", 1.0, False) == "measured 3.26, allowed <= 1: FAIL"
    assert F.gate_row_text(0.97, ">=", 0.9, True) == "measured 0.97, required >= 0.9: PASS"
    # met and still failed (below gate_options.min_scenes): said, not a bare contradiction (issue 23.10)
    assert F.gate_row_text(1.0, "<=", 3.0, False, "s.e.") == (
        "measured 1 s.e., allowed <= 3 s.e. (met, but too few scenes for a PASS): FAIL"
    )
    assert F.gate_row_text(math.nan, ">=", 0.9, False) == "measured not measurable, required >= 0.9: FAIL"
    # issue 23 item 9: units on every value, the name of a shortfall matching its number
    assert F.gate_row_text(1.77, "<=", 3.0, True, "s.e.") == "measured 1.77 s.e., allowed <= 3 s.e.: PASS"
    assert F.gate_row_text(0.955, ">=", 0.9, True, "share") == "measured 95.5%, required >= 90%: PASS"
    assert F.gate_row_text(-0.29, "<=", 0.0, True, "m") == "measured -0.29 m, allowed <= 0 m: PASS"
    assert F.gate_row_text(2.78, "<=", 2.0, False, "x clean ADE") == (
        "measured 2.78x clean ADE, allowed <= 2x clean ADE: FAIL"
    )
    assert F.gate_row_text(math.nan, "<=", 3.0, False, "s.e.") == (
        "measured not measurable, allowed <= 3 s.e.: FAIL"
    )


# ----------------------------------------------------------------------------------- verdicts
def test_compare_verdict_against_an_independent_rule() -> None:
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(500):
        diff, se = float(rng.normal(0, 1)), float(rng.uniform(0.01, 1))
        v = F.compare_verdict(diff, se)
        expected = "worse" if diff > 2 * se else "better" if diff < -2 * se else "not distinguishable"
        assert v == expected, (diff, se)
        seen.add(v)
    assert seen == {"worse", "better", "not distinguishable"}
    assert F.compare_verdict(math.nan, 0.1) == "not distinguishable"


def test_auroc_and_coverage_words() -> None:
    assert F.auroc_word(0.3, 0.56) == "no better than chance"
    assert F.auroc_word(0.51, 0.8) == "better than chance"
    assert F.auroc_word(0.2, 0.45) == "worse than chance"
    assert F.auroc_word(math.nan, math.nan) == "no better than chance"
    assert F.coverage_word(0.91, 0.02, 0.9) == "at or above"
    assert F.coverage_word(0.86, 0.02, 0.9) == "within 3 standard errors below"
    assert F.coverage_word(0.80, 0.02, 0.9) == "below"
    assert F.tightness_word(0.85) == "tight" and F.tightness_word(0.6) == "moderately tight"
    assert F.tightness_word(0.2) == "loose" and F.tightness_word(math.nan) == "not measurable"


# ----------------------------------------------------------------------------------- sentences
def test_certified_finding_states_probability_radius_in_metres_and_bound() -> None:
    s = F.certified_finding(
        setting="pos-0.25",
        method="percentile",
        alpha=0.05,
        radius=0.5,
        radius_m=0.125,
        median_bound=3.1617,
        clean_ade=0.7204,
        abstain_rate=1 / 24,
        n_scenes=24,
    )
    assert "pos-0.25" in s and "percentile" in s
    assert has_pct(s, 0.95) and has(s, 0.05)  # probability and alpha
    assert "||delta||_w <= 0.5" in s and "0.125 m" in s  # radius whitened and in metres
    assert "3.16 m" in s and "0.72 m" in s and has(s, 3.1617 / 0.7204)  # bound, clean ADE, their ratio
    assert has_pct(s, 1 / 24) and has(s, 24)
    ctrl = F.certified_finding(
        setting="ctrl-0.5",
        method="percentile",
        alpha=0.01,
        radius=0.25,
        radius_m=None,
        median_bound=2.0,
        clean_ade=1.0,
        abstain_rate=0.0,
        n_scenes=10,
    )
    assert "no single value in metres" in ctrl and has_pct(ctrl, 0.99) and has(ctrl, 2.0)


@pytest.mark.parametrize("ratio, word", [(0.92, "tight"), (0.61, "moderately tight"), (0.231, "loose")])
def test_tightness_finding(ratio: float, word: str) -> None:
    s = F.tightness_finding(
        setting="pos-0.25",
        attack="pgd",
        median_ratio=ratio,
        median_empirical=ratio * 3.0,
        median_certified=3.0,
        n_covered=20,
        n_scenes=24,
    )
    assert f"the bound is {word}," in s and "pgd" in s
    assert has(s, ratio) and has(s, ratio * 3.0) and has(s, 3.0) and has(s, 1 / ratio)
    assert has(s, 20) and has(s, 24)
    none = F.tightness_finding(
        setting="pos-0.25",
        attack="pgd",
        median_ratio=math.nan,
        median_empirical=math.nan,
        median_certified=math.nan,
        n_covered=0,
        n_scenes=24,
    )
    assert "not measurable" in none


def test_smoothing_vs_none_finding_words_follow_the_paired_difference() -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        none = rng.uniform(0.1, 1.0, 30)
        smoothed = none + rng.normal(rng.uniform(-0.3, 0.3), 0.2, 30)
        d = smoothed - none
        diff, se = float(d.mean()), float(d.std(ddof=1) / math.sqrt(d.size))
        s = F.smoothing_vs_none_finding(
            setting="pos-0.25",
            d_max=1.0,
            attacks=["transfer:1", "adaptive:1"],
            mean_smoothed=float(smoothed.mean()),
            mean_none=float(none.mean()),
            diff=diff,
            se=se,
            n_scenes=30,
        )
        assert has(s, smoothed.mean()) and has(s, none.mean()) and has(s, diff) and has(s, se) and has(s, 30)
        verdict = "worse" if diff - 2 * se > 0 else "better" if diff + 2 * se < 0 else None
        if verdict is None:
            assert "not distinguishable from no smoothing" in s
        else:
            assert f"smoothing is {verdict} than no smoothing" in s
        assert ("+" in s) == (diff > 0) or diff == 0


def test_the_issue_case_smoothing_worse_reads_worse() -> None:
    # clean 0.72 vs 0.12 m and worse at every budget: the finding must say so
    s = F.smoothing_vs_none_finding(
        setting="pos-0.25",
        d_max=1.0,
        attacks=["transfer:1", "adaptive:1"],
        mean_smoothed=0.95,
        mean_none=0.30,
        diff=0.65,
        se=0.05,
        n_scenes=24,
    )
    assert "smoothing is worse than no smoothing" in s and "+0.65 m" in s and "0.05 m" in s


def test_collision_finding() -> None:
    s = F.collision_finding(
        setting="pos-0.25",
        radius=0.5,
        radius_m=0.125,
        free_rate=20 / 24,
        free_ci=(0.626, 0.953),
        colliding_rate=1 / 24,
        n_scenes=24,
        r_ego=1.0,
        r_tar=0.9,
        alpha=0.05,
    )
    assert has_pct(s, 20 / 24) and has_pct(s, 0.626) and has_pct(s, 0.953) and has_pct(s, 1 / 24)
    assert has_pct(s, 1 - 20 / 24 - 1 / 24) and has_pct(s, 0.95)
    assert "1 m" in s and "0.9 m" in s and "0.125 m" in s and "not about the real road user" in s
    assert "at every moment between steps" in s  # issue 23 item 5: the swept check's statement


def test_conformal_findings() -> None:
    s = F.conformal_finding(
        setting="pos-0.25",
        alpha=0.1,
        coverage=0.875,
        se=0.0675,
        n_test=24,
        n_calibration=40,
        mean_radius=1.234,
    )
    assert has_pct(s, 0.875) and has_pct(s, 0.9) and has(s, 24) and has(s, 40) and "1.23 m" in s
    assert "within 3 standard errors below" in s
    cov = {"transfer:1": (0.95, 0.04, 20), "adaptive:1": (0.70, 0.05, 20), "pgd": (0.9, 0.06, 24)}
    r = F.robust_conformal_finding(
        setting="pos-0.25", alpha=0.1, alpha_c=0.01, coverage=cov, mean_radius=2.5, clean_mean_radius=1.2
    )
    assert has_pct(r, 0.88) and has(r, 0.01) and "2.5 m" in r and "1.2 m" in r
    for label, (c, se, n) in cov.items():
        assert label in r and has_pct(r, c) and has_pct(r, se) and f"{n} scenes" in r
    assert "below the stated level by more than 3 standard errors under adaptive:1" in r  # 0.70 < 0.88 - 0.15
    assert "transfer:1 95% (s.e. 4%, 20 scenes; at or above)" in r
    ok = F.robust_conformal_finding(
        setting="pos-0.25",
        alpha=0.1,
        alpha_c=0.01,
        coverage={"pgd": (0.9, 0.06, 24)},
        mean_radius=2.5,
        clean_mean_radius=1.2,
    )
    assert "no attack pushes the coverage more than 3 standard errors below" in ok


@pytest.mark.parametrize(
    "auc, lo, hi, word",
    [
        (0.43, 0.27, 0.59, "no better than chance"),
        (0.81, 0.66, 0.93, "better than chance"),
        (0.2, 0.08, 0.35, "worse than chance"),
    ],
)
def test_proxy_finding(auc: float, lo: float, hi: float, word: str) -> None:
    s = F.proxy_finding(
        setting="pos-0.25", attack="adaptive:1", auroc=auc, ci_low=lo, ci_high=hi, n_scenes=24, n_draws=100
    )
    assert f": {word};" in s and has(s, auc) and has(s, lo) and has(s, hi) and has(s, 24) and has(s, 100)


def test_verdict_finding() -> None:
    assert F.verdict_finding(True, [], 5).startswith("Verdict: PASS") and has(
        F.verdict_finding(True, [], 5), 5
    )
    s = F.verdict_finding(False, ["a", "b"], 5)
    assert s.startswith("Verdict: FAIL") and "2 of 5" in s and s.endswith("a; b.")


# ----------------------------------------------------------------------------------- glossary
def test_glossary_has_every_term_the_report_uses() -> None:
    needed = [
        "rho",
        "||delta||_w",
        "whitened norm",
        "sigma",
        "d_max",
        "ADE",
        "minADE",
        "certified ADE bound",
        "covered",
        "inside rate",
        "tightness ratio",
        "ABD / FBD",
        "collision-free",
        "conformal coverage",
        "alpha",
        "alpha_c",
        "transfer attack",
        "adaptive attack",
        "PGD attack",
        "certificate-aimed attack",
        "s.e.",
        "paired difference",
        "AUROC",
        "variance proxy u",
        "verdict",
        "gate",
    ]
    assert not [t for t in needed if t not in GLOSSARY]
    assert all(len(v) > 20 for v in GLOSSARY.values())
    g = glossary(["pos-0.25", "ctrl-0.5"])
    assert list(g)[:2] == ["pos-0.25", "ctrl-0.5"] and "sigma = 0.25 m" in g["pos-0.25"]
    assert "control noise" in g["ctrl-0.5"] and "position noise" in setting_description("pos-1")
    for bad in ("gauss-0.2", "pos", "pos-x"):
        with pytest.raises(ValueError, match="setting"):
            setting_description(bad)


def test_check_finding_states_the_violations_the_beyond_grid_count_and_the_power() -> None:
    kw = {"setting": "pos-0.25", "n_attacks": 8, "n_covered": 150, "n_pairs": 192, "violations": 2}
    kw |= {"n_beyond": 42, "lowest": ("pgd", 0.96), "detectable_level": 0.0342, "detectable_m": 0.231}
    s = F.check_finding(**kw, n_reestimate=5000, screen_draws=500)
    for part in (
        "2 of 150 covered",
        "42 of 192",
        "96% under pgd",
        "5000 fresh draws",
        "the first 500",
        "0.0342",
        "0.231 m",
    ):
        assert part in s, part
    kw |= {"lowest": None, "detectable_level": math.nan, "detectable_m": 0.1}  # a bounded mean's check
    mean = F.check_finding(**kw, n_reestimate=100, screen_draws=100)
    assert "in probability" not in mean and "0.1 m past a box edge" in mean and "clearing" not in mean


def test_proxy_finding_reads_the_permutation_verdict() -> None:
    # issue 23 item 4: the verdict is the permutation test's; at 3 paired scenes it is "too few scenes"
    from certify.uncertainty import auroc_attacked_vs_clean

    a = auroc_attacked_vs_clean([1.0, 2.0, 3.0], [4.0, 5.0, 6.0], paired=True)
    assert a.ci_low == a.ci_high == 1.0  # the bootstrap's zero-width interval of a perfect 3-vs-3 split
    numbers = {"auroc": a.auroc, "ci_low": a.ci_low, "ci_high": a.ci_high, "n_scenes": 3, "n_draws": 100}
    test = {"word": a.word, "pvalue": a.chance_pvalue, "min_pvalue": a.chance_min_pvalue}
    s = F.proxy_finding(setting="pos-0.25", attack="adaptive:1", **numbers, **test)
    assert "too few scenes" in s and "better than chance" not in s and "smallest possible 0.25" in s
