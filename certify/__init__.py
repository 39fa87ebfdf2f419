"""The guarantees: the certificates (percentile, bounded mean, alpha-trimming), certified tubes and
conformal regions, the constants they are fixed with before sampling (calibration), their statistics
helpers, the uncertainty proxy, and the empirical checks of a certificate against attacks. Reports,
studies and the command line live in :mod:`trajcert`.

The public names below are imported lazily (PEP 562), so ``import trajcert.cli`` (and
``trajcert --help``) does not pull in scipy, torch or the smoothing package.
"""

from __future__ import annotations

import importlib
from typing import Any

#: public name -> defining module
_EXPORTS: dict[str, str] = {
    # statistics helpers (DESIGN 6.5)
    "ConfidenceInterval": "certify.bounds",
    "clopper_pearson": "certify.bounds",
    "hoeffding_halfwidth": "certify.bounds",
    "empirical_bernstein_halfwidth": "certify.bounds",
    "dkw_epsilon": "certify.bounds",
    "binomial_upper_index": "certify.bounds",
    "binomial_lower_index": "certify.bounds",
    # the certificate value object
    "Certificate": "certify.certificate",
    "CertificateWarning": "certify.certificate",
    "read_jsonl": "certify.certificate",
    "sample_summaries": "certify.certificate",
    # percentile smoothing (6.1)
    "order_statistic_indices": "certify.percentile",
    "minimum_draws": "certify.percentile",
    "percentile_certificate": "certify.percentile",
    # bounded mean (6.2)
    "DEFAULT_V_MAX": "certify.bounded_mean",
    "default_output_box": "certify.bounded_mean",
    "bounded_mean_certificate": "certify.bounded_mean",
    # alpha-trimming (6.3)
    "required_base_probability": "certify.alpha_trimming",
    "deployment_output": "certify.alpha_trimming",
    "alpha_trimming_certificate": "certify.alpha_trimming",
    # threat sets (6.8)
    "KinematicLimits": "certify.threat",
    "RealisticThreat": "certify.threat",
    "parse_threats": "certify.threat",
    "ThreatRadius": "certify.threat_radius",
    # (the function threat_radius is imported from certify.threat_radius: the package attribute of
    # that name is the submodule once it is imported)
    # anytime-valid (sequential) certificates (6.9)
    "LookSchedule": "certify.sequential_bounds",
    "SequentialPlan": "certify.sequential",
    "CrossSceneAllocation": "certify.sequential_allocation",
    "sequential_percentile_certificate": "certify.sequential_certificates",
    "sequential_bounded_mean_certificate": "certify.sequential_certificates",
    "sequential_alpha_trimming_certificate": "certify.sequential_certificates",
    # uncertainty proxy (7)
    "variance_proxy": "certify.uncertainty",
    "spearman_with_error": "certify.uncertainty",
    "auroc_attacked_vs_clean": "certify.uncertainty",
    "gaussian_interval_coverage": "certify.uncertainty",
}

__all__ = sorted(_EXPORTS)  # noqa: PLE0605 (lazy exports)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'certify' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
