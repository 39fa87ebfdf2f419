"""The certified study's threat-set stage (``[threat] d_max``, ``trajcert study --threat``; docs/threat.md).

For each realistic threat set (every observed point of the target moved by at most ``d_max``
metres, the first ``threat.fixed`` unmoved) the whitened radius is bounded per scene
(:func:`certify.threat_radius.threat_radius`), and each certificate method is computed again on a
grid of exactly these radii (fresh draws, their own seeds: the main grid's boxes stay as they are),
recorded in ``threat_certificates_<method>.jsonl`` (one line per scene, holding the threats and the
scene's radius bounds). Then:

* the threat-set statement of every method (:func:`certify.threat_statement.threat_statement`);
* every attack of the study checked against every threat-set box it could test
  (:func:`certify.threat_check.threat_check`): is its perturbed past in the set (and if not, why:
  the control-action attack's polyline region lets points slide along the path), and does the
  re-estimated statistic stay in the box (``threat_checks.jsonl``, one line per attack).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from trajcert.seeds import derive_seed, generator

__all__ = ["THREAT_OUTPUTS", "render_threat_table", "threat_stage"]

THREAT_OUTPUTS = ("threat.md",)


def _threats(cfg: Mapping[str, Any]) -> list[Any]:
    from certify.threat import parse_threats

    th = cfg.get("threat", {})
    return parse_threats(list(th.get("d_max", [])), fixed=int(th.get("fixed", 2)))


def _check_record(label: str, checks: Mapping[str, Sequence[Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {"label": label, "methods": {}}
    for method, per_threat in checks.items():
        rows = []
        for c in per_threat:
            inside_set = np.asarray(c.extra["in_threat_set"], dtype=bool)
            rows.append(
                {
                    "threat": c.extra["threat"],
                    "in_threat_set": int(inside_set.sum()),
                    "outside_threat": {str(k): v for k, v in sorted(c.extra["outside_threat"].items())},
                    "outside_kinds": dict(sorted(c.extra["outside_kinds"].items())),
                    "max_step_max": float(np.max(c.extra["max_step"])),
                    "covered": int(c.covered.sum()),
                    "violations": int(c.violations.sum()),
                    "scenes": int(c.covered.size),
                }
            )
        out["methods"][method] = rows
    return out


def threat_stage(
    run: Any,
    cfg: Mapping[str, Any],
    s: Any,
    certificates: Any,
    attacks: Sequence[Any],
    methods: Sequence[str],
    counts: dict[str, dict[str, int]],
) -> dict[str, Any] | None:
    """Run the stage (module docstring); None without threat sets. ``certificates(stage, radii, seed,
    threat_radii)`` computes (or resumes) the per-method certificates of the study on a given grid
    (the study's own certificate stage, with a file prefix), ``attacks`` the study's attack records.
    Returns ``results.json``'s ``"threat"`` entry."""
    threats = _threats(cfg)
    if not threats:
        return None
    from certify.certificate import sample_summaries
    from certify.threat_certificate import threat_grid, threat_view
    from certify.threat_check import threat_check
    from certify.threat_radius import threat_radius
    from certify.threat_statement import threat_statement

    radii = [threat_radius(t, s.noise, s.scenes) for t in threats]
    grid = [float(r) for r in threat_grid([], radii)]
    certs = certificates("threat_certificates", grid, derive_seed(cfg["seed"], "threat"), radii)
    views = {m: threat_view(certs[m]) for m in methods}
    truth = s.scenes.target_future.double().numpy()
    statements = {m: threat_statement(views[m], truth).summary for m in methods}

    jl = run.jsonl("threat_checks.jsonl", kind="study-threat-checks")
    done = {r["label"]: r for r in jl.records}
    computed = 0
    n_re = int(cfg["check"]["n_reestimate"])
    for a in attacks:
        if a.label in done:
            continue
        attacked = s.scenes.with_target_past(a.past.to(s.scenes.past.dtype))
        pc = certs[methods[0]]
        z = sample_summaries(
            s.model,
            attacked,
            s.noise,
            n_re,
            k=int(pc.params["k"]),
            summary=pc.params["summary"],
            generator=generator(derive_seed(cfg["seed"], "threat-reestimate", a.label)),
        )
        checks: dict[str, list[Any]] = {}
        for m in methods:
            kw: dict[str, Any] = {"seed": derive_seed(cfg["seed"], "threat-deploy", a.label)}
            if views[m].method != "alpha-trimming":
                kw["summaries"] = z
            checks[m] = [
                threat_check(views[m], j, s.model, s.noise, s.scenes, a.past, label=a.label, **kw)
                for j in range(views[m].R)
            ]
        jl.append(_check_record(a.label, checks))
        done[a.label] = jl.records[-1]
        computed += 1
    order = [a.label for a in attacks]
    jl.reorder(lambda r: r["label"], order)
    jl.close()
    counts["computed"]["threat_checks"], counts["resumed"]["threat_checks"] = computed, len(order) - computed
    return {
        "threats": [t.describe() for t in threats],
        "radius": [r.describe() for r in radii],
        "grid": grid,
        "statements": statements,
        "checks": [done[label] for label in order],
    }


_WHY = {"d_max": "a point moved more than d_max", "pinned": "a pinned point moved"}


def render_threat_table(result: Mapping[str, Any], labels: Mapping[str, str]) -> str:
    """``threat.md``: the statement per method, the radius and bound per threat set, and the found
    attacks against the sets (in the set, checked, outside the box)."""
    lines = ["# Threat sets", ""]
    for method, st in result["statements"].items():
        lines += [f"**{labels.get(method, method)}.** {st['threat_statement']}", ""]
    lines += [
        "| method | d_max (m) | rho_T upper (lower) | finite share | median certified ADE (m) | p90 (m) | median certified FDE (m) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for method, st in result["statements"].items():
        for e in st["threats"]:
            lines.append(
                f"| {labels.get(method, method)} | {e['threat']['d_max']:g} | {e['rho_T_upper_median']:.4g} "
                f"({e['rho_T_lower_median']:.4g}) | {100 * e['finite_share']:.0f}% | {e['certified_ade_median']:.3g} | "
                f"{e['certified_ade_p90']:.3g} | {e['certified_fde_median']:.3g} |"
            )
    lines += [
        "",
        "Found attacks against the threat-set boxes (scenes in the set / checked with a finite box / outside the box):",
        "",
    ]
    methods = list(result["statements"])
    lines += [
        "| attack | d_max (m) | " + " | ".join(labels.get(m, m) for m in methods) + " | why outside the set |"
    ]
    lines += ["|---|---:|" + "---|" * len(methods) + "---|"]
    for rec in result["checks"]:
        first = rec["methods"][methods[0]]
        for j, row in enumerate(first):
            cells = [
                f"{rec['methods'][m][j]['in_threat_set']}/{rec['methods'][m][j]['covered']}/{rec['methods'][m][j]['violations']}"
                for m in methods
            ]
            why = ", ".join(f"{_WHY.get(k, k)}: {v}" for k, v in row["outside_kinds"].items())
            if why:
                why += f" (largest step {row['max_step_max']:.3g} m)"
            lines.append(
                f"| {rec['label']} | {row['threat']['d_max']:g} | " + " | ".join(cells) + f" | {why or '-'} |"
            )
    return "\n".join(lines) + "\n"
