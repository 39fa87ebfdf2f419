"""Adversarial perturbations of the target agent's past (control-action attack, whitened-L2 PGD).

* :class:`ControlActionAttack`: the seed study's realistic attack on the target's unicycle
  controls (Schumann et al.), with a log barrier keeping the perturbed path within ``d_max``.
* :class:`WhitenedL2PGD`: PGD in the whitened L2 ball ``||delta||_w <= rho`` of a smoothing noise
  (the attack that matches a certificate's radius); functional core :func:`pgd`.
* :class:`StatisticPGD`: PGD aimed at a certificate's statistic (the smoothed percentile or
  clipped mean), pushing it past the certified box inside the radius (DESIGN 9).
* :mod:`attacks.projection`: exact projection onto the whitened ball intersected with the
  per-step bound (the realistic PGD variants, ``realistic_d_max``), with a cvxpy reference.
* Both attack a :class:`smoothing.SmoothedPredictor` adaptively (EOT over its noise draws,
  :mod:`attacks.eot`) and return an :class:`AttackResult` with a :class:`Feasibility` report.
"""

from attacks.control_action import ControlActionAttack, a_max_from_data, polyline_distance
from attacks.eot import EOT_MODES, expected_loss, is_smoothed, predict_draws
from attacks.losses import AdeToClean, AdeToTruth, AlongTrack, AttackLoss, OutputCoordinate, make_loss
from attacks.pgd import (
    PGDOutput,
    WhitenedGeometry,
    WhitenedL2PGD,
    perturb_iterative,
    pgd,
    project_l2_ball,
    random_in_ball,
)
from attacks.projection import in_realistic_set, project_realistic, project_realistic_cvxpy
from attacks.result import AttackResult, Feasibility, attack_norms
from attacks.statistic_pgd import StatisticPGD, harrell_davis_weights, normalised_excursion, soft_quantile

__all__ = [
    "EOT_MODES",
    "AdeToClean",
    "AdeToTruth",
    "AlongTrack",
    "AttackLoss",
    "AttackResult",
    "ControlActionAttack",
    "Feasibility",
    "OutputCoordinate",
    "PGDOutput",
    "StatisticPGD",
    "WhitenedGeometry",
    "WhitenedL2PGD",
    "a_max_from_data",
    "attack_norms",
    "expected_loss",
    "harrell_davis_weights",
    "in_realistic_set",
    "is_smoothed",
    "make_loss",
    "normalised_excursion",
    "perturb_iterative",
    "pgd",
    "polyline_distance",
    "predict_draws",
    "project_l2_ball",
    "project_realistic",
    "project_realistic_cvxpy",
    "random_in_ball",
    "soft_quantile",
]
