"""Certificates over a threat set: every certificate read at each scene's threat radius (DESIGN 6.8).

A certificate at whitened radius rho covers every perturbation with ``||delta||_w <= rho``, so it
covers the whole threat set T(x) at any grid radius ``rho >= rho_T(x)`` (the sound upper bound of
:func:`certify.threat_radius.threat_radius`). The threat-set certificate is therefore the ordinary
one read, per scene, at the smallest grid radius that is at least that scene's ``rho_T``:

1. before sampling, :func:`threat_grid` adds every threat's (finite) radius to the radius grid, so a
   grid split over alpha (the percentile certificate's binomial band) contains each threat radius
   exactly; a DKW band covers every radius at once anyway;
2. after certifying, :func:`threat_view` turns a :class:`~certify.certificate.Certificate` over a
   radius grid into one with a column per threat (R = J threats): the box, abstention and reason of
   each scene at its own grid radius. Everything that reads a Certificate (certified ADE / FDE
   bounds, :func:`certify.tubes.collision_status`, :func:`certify.tubes.box_sizes`, the JSON lines)
   then speaks about the whole threat set; :func:`threat_tube` does the same for a robust
   conformal tube (:class:`certify.conformal.RobustTube`).

The statement is the certificate's own (jointly over the grid, hence jointly over all threats),
prefixed with the threat sets and how their radii were bounded. A scene whose threat radius is
unbounded, or exceeds every grid radius, abstains for that threat.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from certify.certificate import Certificate
from certify.conformal import RobustTube
from certify.empirical import radius_indices
from certify.threat import RealisticThreat
from certify.threat_radius import ThreatRadius

__all__ = [
    "GRID_DIGITS",
    "record_threats",
    "recorded_threat_radii",
    "threat_grid",
    "threat_statement_prefix",
    "threat_tube",
    "threat_view",
]

#: Significant digits to which :func:`threat_grid` rounds the threat radii *up* (rounding up keeps
#: them sound and merges per-scene radii that differ in the last digits into few grid points).
GRID_DIGITS = 4


def _round_up(x: np.ndarray, digits: int) -> np.ndarray:
    """Each positive finite value rounded up to ``digits`` significant digits (a short decimal that is
    never below the value)."""
    out = np.array(x, dtype=np.float64)
    for i in np.flatnonzero(np.isfinite(out) & (out > 0)):
        v = float(out[i])
        scale = 10.0 ** (math.floor(math.log10(v)) - (digits - 1))
        up = float(f"{math.ceil(v / scale - 1e-9) * scale:.{digits}g}")
        while up < v:  # the decimal's float fell below the value: one more unit in the last digit
            up = float(f"{up + scale:.{digits}g}")
        out[i] = up
    return out


def threat_grid(
    radii: Sequence[float] | np.ndarray, threat_radii: Sequence[ThreatRadius], digits: int = GRID_DIGITS
) -> np.ndarray:
    """The radius grid [R'] (sorted, unique): ``radii`` plus every threat's finite per-scene upper
    bound rounded up to ``digits`` significant digits. Build it *before* sampling."""
    extra = [_round_up(r.upper[np.isfinite(r.upper)], digits) for r in threat_radii]
    values = np.concatenate([np.asarray(radii, dtype=np.float64).reshape(-1), *extra])
    return np.unique(values)


def _threats_text(threat_radii: Sequence[ThreatRadius]) -> str:
    parts = []
    for j, r in enumerate(threat_radii):
        th = RealisticThreat.from_config(r.threat)
        fin = r.upper[np.isfinite(r.upper)]
        rho = f"rho_T <= {fin.max():.4g}" if fin.size else "rho_T unbounded"
        if fin.size and fin.min() < fin.max():
            rho = f"rho_T <= {fin.min():.4g} to {fin.max():.4g} by scene"
        parts.append(f"T{j + 1} = {th.text()} ({rho}, {r.method} bound in the {r.norm} norm)")
    return "; ".join(parts)


def threat_statement_prefix(threat_radii: Sequence[ThreatRadius]) -> str:
    """The sentence that turns a grid statement into a threat-set statement."""
    return (
        f"Threat sets: {_threats_text(threat_radii)}. Each scene's box for a threat set is the certificate's "
        "box at the smallest grid radius rho >= that scene's sound upper bound rho_T on sup ||delta||_w over "
        "the set, so the statement below holds for every perturbation delta in the set: "
    )


def _check(certificate: Certificate, threat_radii: Sequence[ThreatRadius], where: str) -> None:
    if not threat_radii:
        raise ValueError(f"{where}: expected at least one ThreatRadius")
    for r in threat_radii:
        if r.upper.shape != (certificate.B,):
            raise ValueError(
                f"{where}: threat radius of {r.threat} has {r.upper.shape[0]} scenes, the certificate {certificate.B}"
            )
        if r.denoiser != certificate.denoiser:
            raise ValueError(
                f"{where}: the threat radius was computed for denoiser {r.denoiser!r}, the certificate's "
                f"draws went through {certificate.denoiser!r}"
            )
        if float(r.noise.get("sigma", math.nan)) != certificate.sigma:
            raise ValueError(
                f"{where}: the threat radius was computed for sigma={r.noise.get('sigma')}, the certificate "
                f"has sigma={certificate.sigma}"
            )


def record_threats(
    certificate: Certificate, threat_radii: Sequence[ThreatRadius], rows: Any = None
) -> Certificate:
    """``certificate`` with its threat sets recorded: ``params["threat_sets"]`` (per threat: the
    threat, the radius method, norm, note, noise and denoiser descriptions) and ``per_scene
    ["threat_radius"]`` / ``["threat_radius_lower"]`` [B, J] (the bounds on rho_T of each scene;
    ``rows`` picks the certificate's scenes among the radii's, default all). The per-scene file then
    carries everything :func:`threat_view` needs (``threat_view(certificate)``)."""
    idx = np.arange(certificate.B) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
    for r in threat_radii:
        if idx.size != certificate.B or idx.max(initial=-1) >= r.upper.size:
            raise ValueError(
                f"record_threats: rows {idx.tolist()} do not pick B={certificate.B} of the radii's scenes"
            )
    sets = [
        {
            "threat": r.threat,
            "method": r.method,
            "norm": r.norm,
            "note": r.note,
            "noise": r.noise,
            "denoiser": r.denoiser,
        }
        for r in threat_radii
    ]
    per_scene = dict(certificate.per_scene)
    per_scene["threat_radius"] = np.stack([r.upper[idx] for r in threat_radii], axis=1)
    per_scene["threat_radius_lower"] = np.stack([r.lower[idx] for r in threat_radii], axis=1)
    return dataclasses.replace(
        certificate, params={**certificate.params, "threat_sets": sets}, per_scene=per_scene
    )


def recorded_threat_radii(certificate: Certificate) -> list[ThreatRadius]:
    """The :class:`ThreatRadius` objects a certificate recorded with :func:`record_threats` (without
    their witnesses); ValueError where it recorded none."""
    sets = certificate.params.get("threat_sets")
    if not sets or "threat_radius" not in certificate.per_scene:
        raise ValueError("recorded_threat_radii: the certificate records no threat sets (record_threats)")
    up = np.asarray(certificate.per_scene["threat_radius"], dtype=np.float64).reshape(certificate.B, -1)
    lo = np.asarray(certificate.per_scene["threat_radius_lower"], dtype=np.float64).reshape(certificate.B, -1)
    out = []
    for j, s in enumerate(sets):
        out.append(
            ThreatRadius(
                upper=up[:, j],
                lower=lo[:, j],
                unbounded=~np.isfinite(up[:, j]),
                method=str(s["method"]),
                norm=str(s["norm"]),
                witness=np.zeros((certificate.B, 0, 2)),
                threat=dict(s["threat"]),
                noise=dict(s["noise"]),
                denoiser=None if s.get("denoiser") is None else dict(s["denoiser"]),
                note=str(s.get("note", "")),
            )
        )
    return out


def threat_view(certificate: Certificate, threat_radii: Sequence[ThreatRadius] | None = None) -> Certificate:
    """A :class:`Certificate` with one column per threat: ``lower/upper [B, J, T, 2]`` are each
    scene's boxes at its smallest grid radius ``>= threat_radii[j].upper[b]`` (abstention where that
    is unbounded or beyond the grid). ``radii [J]`` holds, per threat, the largest grid radius any
    scene used (its ``radii_m`` likewise); ``per_scene`` gains ``threat_radius`` and
    ``threat_radius_lower`` [B, J] (the bounds on rho_T) and ``grid_radius`` [B, J] (the radius read;
    inf where none); ``params["threats"]`` the threat descriptions. The certificate's per-scene
    arrays (alpha-trimming's certified radius) are kept. ``threat_radii`` None: the radii the
    certificate recorded (:func:`record_threats`, e.g. a ``trajcert certify --threat`` file).
    """
    where = "threat_view"
    if threat_radii is None:
        threat_radii = recorded_threat_radii(certificate)
    _check(certificate, threat_radii, where)
    B = certificate.B
    # exact comparison (rtol = 0): a grid radius a hair below rho_T does not cover the set
    idx = np.stack(
        [radius_indices(certificate.radii, r.upper, rtol=0.0) for r in threat_radii], axis=1
    )  # [B, J]
    rows = np.arange(B)[:, None]
    safe = np.where(idx >= 0, idx, 0)
    miss = idx < 0
    lower = np.where(miss[..., None, None], -np.inf, certificate.lower[rows, safe])
    upper = np.where(miss[..., None, None], np.inf, certificate.upper[rows, safe])
    abstain = miss | certificate.abstain[rows, safe]
    n_needed = np.where(miss, np.nan, certificate.n_needed[rows, safe])
    grid = np.where(miss, np.inf, certificate.radii[safe])
    reasons: list[list[str]] = []
    for b in range(B):
        row = []
        for j, r in enumerate(threat_radii):
            if not miss[b, j]:
                row.append(certificate.reasons[b][int(idx[b, j])])
            elif r.unbounded[b]:
                row.append(f"the threat set's whitened radius is unbounded ({r.note or r.method})")
            else:
                row.append(
                    f"the threat set's radius bound {r.upper[b]:.6g} exceeds the largest grid radius "
                    f"{certificate.radii.max():g} (add it to the grid before sampling: certify.threat_certificate.threat_grid)"
                )
        reasons.append(row)
    used = np.where(np.isfinite(grid), grid, -np.inf).max(axis=0)
    radii = np.where(np.isfinite(used), used, 0.0)
    per_scene = dict(certificate.per_scene)
    per_scene.update(
        {
            "threat_radius": np.stack([r.upper for r in threat_radii], axis=1),
            "threat_radius_lower": np.stack([r.lower for r in threat_radii], axis=1),
            "grid_radius": grid,
        }
    )
    radii_m = None if certificate.radii_m is None else radii * certificate.sigma
    params = {
        **certificate.params,
        "threats": [r.threat for r in threat_radii],
        "grid": certificate.radii.tolist(),
    }
    return dataclasses.replace(
        certificate,
        radii=radii,
        radii_m=radii_m,
        lower=lower,
        upper=upper,
        abstain=abstain,
        reasons=reasons,
        n_needed=n_needed,
        statement=threat_statement_prefix(threat_radii) + certificate.statement,
        params=params,
        per_scene=per_scene,
    )


def threat_tube(tube: RobustTube, threat_radii: Sequence[ThreatRadius]) -> RobustTube:
    """The robust conformal tube for every perturbation in each threat set: :func:`threat_view` of
    its certificate (one column per threat), the same dilation ``tau w_t`` and level.

    The tube is computed at the *observed* inputs x' = x + delta, while the threat set is defined
    around the unknown clean x: ``threat_radii`` must not depend on the scene (every method but the
    unicycle's "box" bound, which reads the clean track; ValueError for it)."""
    for r in threat_radii:
        if r.method == "box":
            raise ValueError(
                "threat_tube: the unicycle box bound depends on the clean track, which an attacked input "
                "does not reveal; use a noise whose threat radius is scene-independent"
            )
    view = threat_view(tube.certificate, threat_radii)
    return dataclasses.replace(
        tube, certificate=view, statement=threat_statement_prefix(threat_radii) + tube.statement
    )


def threat_column(view: Certificate, j: int) -> Certificate:
    """Column ``j`` of a :func:`threat_view` as a one-radius certificate whose radius covers every
    finite norm (the attacks it is checked against are admitted by threat-set membership instead)."""
    if not -view.R <= j < view.R or "threats" not in view.params:
        raise ValueError(f"threat_column: expected a threat_view and a threat index < {view.R}, got {j}")
    B = view.B
    return dataclasses.replace(
        view,
        radii=np.array([1e300]),  # covers every finite norm (times 1 + RADIUS_RTOL without overflow)
        radii_m=None,
        lower=view.lower[:, j : j + 1],
        upper=view.upper[:, j : j + 1],
        abstain=view.abstain[:, j : j + 1],
        reasons=[[view.reasons[b][j]] for b in range(B)],
        n_needed=view.n_needed[:, j : j + 1],
        per_scene={k: v for k, v in view.per_scene.items() if k not in _VIEW_KEYS},
        params={**view.params, "threats": [view.params["threats"][j]]},
    )


_VIEW_KEYS = ("threat_radius", "threat_radius_lower", "grid_radius")
