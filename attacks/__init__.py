"""Adversarial perturbations of the target agent's past (control-action attack, whitened-L2 PGD)."""
