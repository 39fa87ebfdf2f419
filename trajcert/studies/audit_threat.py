"""The audit's threat sets (config ``[threat]``; issue 18, docs/threat.md).

Per chunk and setting (:func:`threat_chunk_record`): each realistic threat set's whitened radius is
bounded for every scene (:func:`certify.threat_radius.threat_radius`, under the setting's noise and
denoiser), each scene is certified again on a grid of exactly these radii (the audit's method, n,
alpha, band; fresh draws seeded apart from the main certificate's), and the line records the threat
sets and the scene's radius bounds (:func:`certify.threat_certificate.record_threats`). The
control-action attacks (transfer and adaptive) at a threat's own budget are then checked against
that threat-set box (:func:`certify.threat_check.threat_check`): whether each attacked past lies in
the set at all (and if not, why: the polyline region lets points slide along the path), and whether
the re-estimated statistic stays inside.

From the chunk records (:func:`threat_from_chunks`), the report gets the threat-set statement of
every setting (:func:`certify.threat_statement.threat_statement`: "for every realistic perturbation
with d_max <= X m ..., the certified ADE bound is <= Y m on Z% of the scenes"; :func:`threat_summary`
for ``summary.json``, :func:`threat_statements` for the findings: the recommended setting's statement opens the headline) and a table (:func:`threat_rows`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from trajcert.seeds import derive_seed
from trajcert.store import encode

__all__ = [
    "ThreatRecord",
    "threat_chunk_record",
    "threat_from_chunks",
    "threat_list",
    "threat_rows",
    "threat_statements",
    "threat_summary",
]


def threat_list(cfg: Mapping[str, Any]) -> list[Any]:
    """The audit's threat sets: ``threat.d_max`` (empty: the attack's ``attack.d_max``), the first
    ``threat.fixed`` points unmoved; none where ``threat.enabled`` is false."""
    from certify.threat import parse_threats

    th = cfg.get("threat") or {}
    if not th.get("enabled", False):
        return []
    budgets = list(th.get("d_max") or cfg["attack"]["d_max"])
    return parse_threats(sorted(set(float(d) for d in budgets)), fixed=int(th.get("fixed", 2)))


def threat_chunk_record(
    model: Any,
    chunk: Any,
    noise: Any,
    denoiser: Any,
    cfg: Mapping[str, Any],
    name: str,
    attacks: Mapping[tuple[str, float], Any],
    options: Mapping[str, Any],
    n_reestimate: int,
) -> dict[str, Any] | None:
    """One chunk's threat record of setting ``name`` (module docstring), or None without threat sets.
    ``attacks``: ``(kind, d_max) -> AttackResult`` of the chunk's control-action attacks; ``options``
    the setting's certificate options (the denoiser among them)."""
    threats = threat_list(cfg)
    if not threats:
        return None
    from certify.certificate import Certificate
    from certify.threat_certificate import record_threats, threat_grid, threat_view
    from certify.threat_check import threat_check, threat_membership
    from certify.threat_radius import threat_radius
    from trajcert.studies.certify_run import draws_setting, make_certificate, scene_seed

    ce = cfg["certificate"]
    ids = chunk.scene_id.tolist()
    first = ids[0]
    radii = [threat_radius(t, noise, chunk, denoiser) for t in threats]
    grid = [float(r) for r in threat_grid([], radii)]
    certs = []
    for b in range(chunk.B):
        cert = make_certificate(
            ce["method"],
            model,
            chunk[b],
            noise,
            radii=grid,
            n=draws_setting(ce)[0],
            alpha=ce["alpha"],
            seed=scene_seed(derive_seed(cfg["seed"], "threat", name), ids[b]),
            options=dict(options),
        )
        cert = record_threats(cert, radii, rows=[b])
        cert.seed = cfg["seed"]
        certs.append(cert)
    cert = Certificate.cat(certs)
    view = threat_view(cert)
    checks = []
    for j, t in enumerate(threats):
        for kind in ("transfer", "adaptive"):
            res = attacks.get((kind, float(t.d_max)))
            if res is None:
                continue
            past = res.scenes.target_past
            if bool(np.asarray(view.abstain[:, j]).all()):
                # every scene abstains at this threat: threat_check would cover none (covered needs a
                # finite box), so the record is the membership alone and no re-estimate is drawn (its
                # draws decide nothing the record keeps; the other checks' seeds are their own)
                member = threat_membership(view, j, chunk, past)[1]
                in_set, kinds, steps = member.inside, member.kind, member.max_step
                covered = inside = np.zeros(chunk.B, dtype=bool)
            else:
                c = threat_check(
                    view,
                    j,
                    model,
                    noise,
                    chunk,
                    past,
                    label=f"{kind} d_max={t.d_max:g}",
                    n_reestimate=n_reestimate,
                    seed=derive_seed(cfg["seed"], "threat-reestimate", first, name, kind, t.d_max),
                )
                in_set, kinds, steps = c.extra["in_threat_set"], c.extra["kind"], c.extra["max_step"]
                covered, inside = c.covered, c.inside
            checks.append(
                {
                    "kind": kind,
                    "d_max": float(t.d_max),
                    "in_threat_set": encode(in_set.tolist()),
                    "outside_kind": list(kinds),
                    "max_step": encode(np.asarray(steps, dtype=np.float64)),
                    "covered": encode(covered.tolist()),
                    "inside": encode(inside.tolist()),
                }
            )
    return {"certificate": cert.records(), "checks": checks}


@dataclass(frozen=True)
class ThreatRecord:
    """One setting's threat sets over the audited scenes: the threat-set certificate (one line per
    scene, recording the sets and the radius bounds) and the attacks' checks, concatenated over
    chunks (per check ``kind``, ``d_max`` and [B] arrays ``in_threat_set``, ``outside_kind``,
    ``max_step``, ``covered``, ``inside``)."""

    certificate: Any
    checks: list[dict[str, Any]]


def threat_from_chunks(recs: Sequence[Mapping[str, Any]]) -> ThreatRecord | None:
    """The :class:`ThreatRecord` of one setting from its per-chunk records (None without threat sets)."""
    if not recs or recs[0].get("threat") is None:
        return None
    from certify.certificate import Certificate

    cert = Certificate.from_records([x for r in recs for x in r["threat"]["certificate"]])
    checks = []
    for i, c in enumerate(recs[0]["threat"]["checks"]):
        parts = [r["threat"]["checks"][i] for r in recs]
        entry: dict[str, Any] = {"kind": c["kind"], "d_max": c["d_max"]}
        for key in ("in_threat_set", "covered", "inside"):
            entry[key] = np.concatenate([np.asarray(p[key], dtype=bool) for p in parts])
        entry["outside_kind"] = [k for p in parts for k in p["outside_kind"]]
        entry["max_step"] = np.concatenate([np.asarray(p["max_step"], dtype=np.float64) for p in parts])
        checks.append(entry)
    return ThreatRecord(cert, checks)


def _statement(record: ThreatRecord, future: np.ndarray, name: str) -> Any:
    from certify.threat_certificate import threat_view
    from certify.threat_statement import threat_statement

    return threat_statement(threat_view(record.certificate), future, what=f"setting {name}")


def _check_summary(c: Mapping[str, Any]) -> dict[str, Any]:
    kinds: dict[str, int] = {}
    for k in c["outside_kind"]:
        if k:
            kinds[k] = kinds.get(k, 0) + 1
    covered = np.asarray(c["covered"], dtype=bool)
    return {
        "attack": f"{c['kind']} d_max={c['d_max']:g}",
        "in_threat_set": int(np.sum(c["in_threat_set"])),
        "outside": kinds,
        "max_step_max": float(np.max(c["max_step"])) if np.size(c["max_step"]) else float("nan"),
        "checked": int(covered.sum()),
        "outside_the_box": int((covered & ~np.asarray(c["inside"], dtype=bool)).sum()),
        "scenes": int(covered.size),
    }


def threat_summary(threats: Mapping[str, ThreatRecord | None], future: np.ndarray) -> dict[str, Any]:
    """``summary.json``'s ``"threat"`` entry: per setting the statement's summary
    (:class:`certify.threat_statement.ThreatStatement`) and the found attacks' checks."""
    out = {}
    for name, rec in threats.items():
        if rec is None:
            continue
        st = _statement(rec, future, name)
        out[name] = {**st.summary, "attacks": [_check_summary(c) for c in rec.checks]}
    return out


_WHY = {"pinned": "moved a pinned point", "d_max": "moved a point by more than d_max"}


def threat_statements(
    threats: Mapping[str, ThreatRecord | None], future: np.ndarray
) -> dict[str, tuple[str, str]]:
    """Per setting with threat sets: ``(statement, notes)``: the threat-set statement's sentence and
    one sentence on the found attacks that left the set or the box ("" where none did)."""
    out = {}
    for name, rec in threats.items():
        if rec is None:
            continue
        text = _statement(rec, future, name).text
        notes = []
        for c in map(_check_summary, rec.checks):
            if c["outside"]:
                why = ", ".join(
                    f"{v} {_WHY.get(k, 'broke a kinematic limit')}" for k, v in sorted(c["outside"].items())
                )
                notes.append(f"{c['attack']}: {why} (largest step {c['max_step_max']:.3g} m)")
            if c["outside_the_box"]:
                notes.append(
                    f"{c['attack']}: {c['outside_the_box']} of {c['checked']} checked scenes outside the box"
                )
        note = (
            f"Threat sets ({name}): found attacks outside the set or the box: " + "; ".join(notes) + "."
            if notes
            else ""
        )
        out[name] = (text, note)
    return out


def threat_rows(threats: Mapping[str, ThreatRecord | None], future: np.ndarray) -> list[dict[str, Any]]:
    """Rows of the report's threat-set table: setting, d_max, the radius bounds, the share of scenes
    with a finite box, the median and 90th-percentile certified ADE bound."""
    rows = []
    for name, rec in threats.items():
        if rec is None:
            continue
        for e in _statement(rec, future, name).entries:
            rows.append(
                {
                    "setting": name,
                    "d_max (m)": e["threat"]["d_max"],
                    "rho_T upper": e["rho_T_upper_median"],
                    "rho_T lower": e["rho_T_lower_median"],
                    "finite share": e["finite_share"],
                    "median certified ADE (m)": e["certified_ade_median"],
                    "p90 certified ADE (m)": e["certified_ade_p90"],
                }
            )
    return rows
