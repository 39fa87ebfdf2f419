"""The glossary of the audit report: every term the report uses, in plain words (issue 12, item 4).

:data:`GLOSSARY` maps a term (as it appears in the report's tables, findings and gate rows) to its
definition; :func:`setting_description` explains a smoothing setting's name (``"pos-0.25"``);
:func:`glossary` returns the entries for a report: the fixed terms plus one entry per setting.
"""

from __future__ import annotations

from collections.abc import Iterable

__all__ = ["GLOSSARY", "NOISE_KINDS", "glossary", "setting_description"]

#: the noise kinds of a setting name ``<noise>-<sigma>``
NOISE_KINDS = {
    "pos": "position noise: independent Gaussian noise of standard deviation sigma (metres) added to every "
    "observed position of the target's past",
    "ctrl": "control noise: Gaussian noise of standard deviation sigma on the accelerations of a double "
    "integrator and on its initial state, rolled out into a smooth, dynamically consistent past "
    "(full rank, position-matched so that sigma is comparable with position noise)",
}

GLOSSARY: dict[str, str] = {
    "verdict": "PASS when every deployment gate threshold is met, FAIL otherwise; the audit's exit status is 0 "
    "for PASS and 1 for FAIL.",
    "gate": "the deployment gate: a list of thresholds, each comparing one measured number with a required "
    "maximum or minimum, with its unit. A row reads 'measured 1.77 s.e., allowed <= 3 s.e.: PASS' (a maximum) "
    "or 'measured 95%, required >= 90%: PASS' (a minimum). A value that could not be measured (NaN) never "
    "passes. Under the default gate every row is measured on the setting the audit recommends.",
    "finding": "a sentence generated from the audit's numbers; every number it states is in the tables below.",
    "setting": "a smoothing setting, named '<noise>-<sigma>' (for example 'pos-0.25': position noise with "
    "sigma = 0.25 m). 'base' or 'none' is the model without smoothing.",
    "smoothing": "randomised smoothing: the model is run on n noisy copies of the input and the outputs are "
    "aggregated (the mean or a percentile over the draws). Certificates are about this smoothed "
    "prediction.",
    "sigma": "the standard deviation of the smoothing noise, in metres for position noise.",
    "n, n_eval, n_check": "numbers of noisy draws: n for a certificate, n_eval for the smoothed prediction whose "
    "ADE is reported, n_check for re-estimating the smoothed output at an attacked input (default 10 n, the "
    "first n deciding the scenes whose interval already lies inside the box).",
    "||delta||_w": "the whitened norm of a perturbation delta of the target's past (DESIGN 5): its size "
    "measured in units of the smoothing noise. For position noise ||delta||_w = ||delta||_2 / "
    "sigma, the Euclidean norm over all past positions divided by sigma, so a whitened norm rho is "
    "an L2 change of rho * sigma metres of the whole past.",
    "whitened norm": "a perturbation's size in units of the smoothing noise (the same as ||delta||_w); "
    "certificates and the PGD attack measure radii in it.",
    "rho": "a whitened radius: the certificate holds for every perturbation with ||delta||_w <= rho. "
    "rho * sigma is the radius in metres for position noise; for control noise there is no single value "
    "in metres.",
    "radius grid": "the whitened radii rho at which certificates are computed (certificate.radii).",
    "d_max": "the budget of the control-action attack, in metres: every perturbed past point stays within d_max "
    "of the original path, and the last observed point within d_max of the original.",
    "ADE": "average displacement error: the mean over the future steps of the distance (m) between the "
    "prediction and the true future; for a model that outputs several samples, averaged over samples.",
    "minADE": "the smallest ADE over a model's K samples (the best of K guesses).",
    "certified ADE bound": "the largest ADE that any point of the certified boxes can have against the true "
    "future (DESIGN 6.4): whatever the perturbation within rho, the smoothed prediction's "
    "ADE is at most this bound, with the certificate's probability.",
    "certified deviation": "the largest average distance (m) between the certified boxes and the clean smoothed "
    "prediction: how far an attacker within rho can move the smoothed prediction.",
    "abstain / abstention": "the certificate gives no finite box at that radius (too few draws for alpha, or "
    "the radius is too large); an abstained scene has an infinite bound.",
    "alpha": "the failure probability of a guarantee: a certificate holds with probability >= 1 - alpha over its "
    "noise draws; a conformal region covers the true future with probability >= 1 - alpha.",
    "alpha_c": "the failure probability of the percentile certificates inside the robust conformal tube; the "
    "tube's stated level is 1 - alpha - 2 alpha_c.",
    "covered": "an attack is covered when its ||delta||_w is within the radius grid; it is then compared with "
    "the box of the smallest grid radius at least as large. Attacks beyond the grid are not covered "
    "and say nothing about the certificate.",
    "inside rate": "the share of covered attacks whose re-estimated smoothed output stays inside the certified "
    "box (violations are counted only where a confidence interval of the re-estimate leaves the "
    "box); it should be at least about 1 - alpha.",
    "tightness ratio": "the strongest attack's empirical ADE divided by the certified ADE bound at the radius "
    "covering it (median over scenes): near 1 the bound is what an attacker reaches; a small "
    "ratio means a loose bound or attacks too weak to find the worst case.",
    "ABD / FBD": "average / final box diagonal: the half diagonal of the certified box, averaged over the future "
    "steps (ABD) or at the last step (FBD), in metres: the size of the certified tube.",
    "tube": "the certified boxes of one scene at one radius, one box per future step.",
    "collision-free": "certified collision-free at rho: at every future step, and at every moment between two "
    "consecutive steps, the ego's footprint (a disc around the ego's recorded future position) keeps clear of "
    "the target's footprint placed anywhere in the certified box (between steps both move on straight lines: "
    "the ego between its recorded positions, the target between any points of the two boxes); a statement "
    "about the smoothed prediction the planner is told.",
    "certified colliding": "at some future step the target's footprint overlaps the ego's wherever it is in the "
    "certified box.",
    "undecided": "neither certified collision-free nor certified colliding.",
    "conformal coverage": "the share of test scenes whose true future lies inside the conformal region at every "
    "observed step; split conformal prediction promises at least 1 - alpha for scenes like "
    "the calibration scenes.",
    "split conformal region": "a disc of radius tau * w_t around the smoothed median at each future step t, with "
    "tau calibrated on held-out scenes (a random half of the held-out tracks, exchangeable with the test "
    "scenes, by default; of other groups than the test scenes with conformal.split = group).",
    "robust conformal tube": "each certified box at radius rho dilated by a disc of radius tau * w_t; it covers "
    "the true future with probability >= 1 - alpha - 2 alpha_c for each perturbation within rho that is chosen "
    "independently of the tube's noise draws (a statement about the real road user under attack; not uniform "
    "over all perturbations at once: an attacker who knows the seed, and so the draws, is not covered).",
    "s.e.": "standard error over scenes (the standard deviation of the per-scene values divided by the square "
    "root of the number of scenes).",
    "paired difference": "per scene the smoothed value minus the unsmoothed value on the same scene, averaged; "
    "pairing removes the scene-to-scene variation. 'worse' means the difference is more than "
    "2 standard errors above 0.",
    "worst attack": "per scene the largest ADE over the attacks considered (transfer and adaptive at one d_max): "
    "what an attacker who picks the better attack for each scene reaches.",
    "variance proxy u": "u(x): the mean over future steps of the trace of the covariance of the smoothing draws "
    "(m^2), proposed as a warning signal for attacked or uncertain inputs.",
    "AUROC": "the probability that u is larger on a randomly chosen attacked input than on a clean one (0.5 is "
    "chance). With a 95% confidence interval; 'no better than chance' where the interval contains 0.5.",
    "Spearman": "Spearman's rank correlation between u and the ADE over scenes.",
    "transfer attack": "the control-action attack computed on the unsmoothed base model and then fed to the "
    "smoothed model (the seed study's protocol).",
    "adaptive attack": "the control-action attack computed on the smoothed model itself, its gradient averaged "
    "over smoothing draws (EOT).",
    "control-action attack": "an attack that perturbs the target's accelerations and curvatures so that the "
    "perturbed past stays physically plausible and within d_max of the original.",
    "PGD attack": "projected gradient descent on the smoothed model's ADE in the whitened L2 ball of radius "
    "attack.pgd_radius: the attack that matches the certificate's notion of radius.",
    "certificate-aimed attack": "'statistic-pgd' in the tables: a PGD that pushes the re-estimated certified "
    "statistic (the smoothed percentile, or the bounded mean's clipped mean, of each coordinate) towards and "
    "past the box edge inside the radius (the smallest grid radius >= attack.pgd_radius); the attack "
    "that tests a bound.",
    "percentile certificate": "the certificate of the smoothed median (Chiang et al. 2020): boxes that contain "
    "the smoothed median at every input within rho.",
    "\u2014 and \u221e in a table": "\u2014: no value, because there is nothing to measure there (for example "
    "the inside-the-certificate rate of an attack with no scene inside the radius grid, or a coverage over 0 "
    "scenes); it is not zero. \u221e: infinite (for example a certified bound where the certificate abstains).",
}


def setting_description(name: str) -> str:
    """A setting name in words: ``"pos-0.25"`` -> "position noise ... with sigma = 0.25 m"; a denoised
    setting ``"pos-0.25+projection1"`` adds its denoiser."""
    plain, plus, denoiser = name.partition("+")
    if plus:
        return setting_description(plain)[:-1] + f", through the denoiser {denoiser} (denoised smoothing)."
    kind, _, sigma = name.partition("-")
    if kind not in NOISE_KINDS or not sigma:
        raise ValueError(
            f"setting_description: expected '<noise>-<sigma>' with noise in {sorted(NOISE_KINDS)}, "
            f"got {name!r}"
        )
    try:
        float(sigma)
    except ValueError:
        raise ValueError(f"setting_description: setting {name!r}: sigma {sigma!r} is not a number") from None
    return f"{NOISE_KINDS[kind]}, with sigma = {sigma} m."


def glossary(settings: Iterable[str] = ()) -> dict[str, str]:
    """The report's glossary: one entry per setting name (first), then :data:`GLOSSARY`."""
    out = {name: setting_description(name) for name in settings}
    out.update(GLOSSARY)
    return out
