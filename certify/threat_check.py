"""Found attacks against a threat-set certificate: inside the set, inside the boxes (issue 18 item 3).

A threat-set certificate (:func:`certify.threat_certificate.threat_view`) speaks about every
perturbation in the set, so an attack tests it only if it lies in the set. :func:`threat_check`
first asks the threat whether each attacked past is a member (and why not: e.g. the control-action
attack's polyline region lets points slide along the path by more than d_max), then re-estimates the
certified statistic at the members' attacked inputs (:func:`certify.empirical.compare_attack`, with
its confidence-interval rule) and reports which lie outside the box.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from torch import Tensor

from certify.certificate import Certificate
from certify.empirical import EmpiricalCheck, compare_attack
from certify.threat import DEFAULT_ATOL, RealisticThreat
from certify.threat_certificate import threat_column
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = ["threat_check", "threat_membership"]


def threat_membership(
    view: Certificate, j: int, clean: Scenes, attacked_past: Tensor, *, atol: float = DEFAULT_ATOL
) -> tuple[RealisticThreat, Any]:
    """Threat ``j`` of ``view`` and its :class:`certify.threat.Membership` of the attacked pasts
    ``[B, H, 2]`` of ``clean`` (within ``atol``): the part of :func:`threat_check` that draws nothing."""
    threat = RealisticThreat.from_config(view.params["threats"][j])
    return threat, threat.membership(clean, attacked_past, atol=atol)


def threat_check(
    view: Certificate,
    j: int,
    predictor: Predictor,
    noise: Any,
    clean: Scenes,
    attacked_past: Tensor,
    *,
    label: str = "attack",
    atol: float = DEFAULT_ATOL,
    **compare_kwargs: Any,
) -> EmpiricalCheck:
    """Check one attack ([B, H, 2] attacked pasts of ``clean``) against threat ``j`` of ``view``.

    ``covered``: the attacked past lies in the threat set (:meth:`RealisticThreat.membership`
    within ``atol``) and the threat-set box is finite; ``inside``: the statistic re-estimated at the
    attacked input lies in that box (``compare_kwargs`` go to :func:`certify.empirical.compare_attack`:
    ``n_reestimate``, ``seed``, ``rule``, ``ci_alpha``, ``chunk_size``, ``denoiser``). ``extra``
    gains ``threat`` (its description), ``in_threat_set`` [B] (bool), ``outside_threat`` (scene
    index -> why the attack is not in the set), ``outside_kinds`` (constraint -> count, e.g.
    ``{"d_max": 12}``), ``kind`` [B] (each scene's violated constraint, "" inside) and ``max_step`` [B] (each attack's largest per-step displacement, metres).
    """
    threat, member = threat_membership(view, j, clean, attacked_past, atol=atol)
    check = compare_attack(
        threat_column(view, j), predictor, noise, clean, attacked_past, label=label, **compare_kwargs
    )
    covered = check.covered & member.inside & ~view.abstain[:, j]  # (alpha-trimming: its radius >= rho_T)
    outside = {int(b): member.reason[b] for b in np.flatnonzero(~member.inside)}
    why: dict[str, int] = {}
    for b in np.flatnonzero(~member.inside):
        why[member.kind[b]] = why.get(member.kind[b], 0) + 1
    extra = {
        **check.extra,
        "threat": threat.describe(),
        "in_threat_set": member.inside,
        "outside_threat": outside,
        "outside_kinds": why,
        "kind": list(member.kind),
        "max_step": member.max_step,
    }
    return dataclasses.replace(
        check,
        covered=covered,
        inside=check.inside & covered,
        certified_ade=np.where(covered, check.certified_ade, np.nan),
        radius_index=np.where(covered, 0, -1),
        extra=extra,
    )
