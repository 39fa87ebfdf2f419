"""Adversarial perturbations of the target agent's past (control-action attack, whitened-L2 PGD).

* :class:`ControlActionAttack`: the seed study's realistic attack on the target's unicycle
  controls (Schumann et al.), with a log barrier keeping the perturbed path within ``d_max``.
* :class:`WhitenedL2PGD`: PGD in the whitened L2 ball ``||delta||_w <= rho`` of a smoothing noise
  (the attack that matches a certificate's radius); functional core :func:`pgd`.
* Both attack a :class:`smoothing.SmoothedPredictor` adaptively (EOT over its noise draws,
  :mod:`attacks.eot`) and return an :class:`AttackResult` with a :class:`Feasibility` report.
"""

from attacks.control_action import ControlActionAttack, a_max_from_data, polyline_distance
from attacks.eot import EOT_MODES, expected_loss, is_smoothed, predict_draws
from attacks.losses import AdeToClean, AdeToTruth, AttackLoss, OutputCoordinate, make_loss
from attacks.pgd import WhitenedL2PGD, perturb_iterative, pgd, project_l2_ball, random_in_ball
from attacks.result import AttackResult, Feasibility

__all__ = [
    "EOT_MODES",
    "AdeToClean",
    "AdeToTruth",
    "AttackLoss",
    "AttackResult",
    "ControlActionAttack",
    "Feasibility",
    "OutputCoordinate",
    "WhitenedL2PGD",
    "a_max_from_data",
    "expected_loss",
    "is_smoothed",
    "make_loss",
    "perturb_iterative",
    "pgd",
    "polyline_distance",
    "predict_draws",
    "project_l2_ball",
    "random_in_ball",
]
