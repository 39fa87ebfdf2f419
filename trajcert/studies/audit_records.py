"""Typed records of the audit: what the per-chunk JSON lines hold, concatenated over the audited scenes.

The chunk lines on disk (``OUT/work/chunks.jsonl``) stay plain JSON, one per chunk of scenes;
:meth:`AuditData.from_chunks` reads them into these records, keyed by typed keys (a setting's
name, an attack's ``(kind, d_max)``) instead of strings built with f-strings. Arrays are float64
[B] over the audited scenes in scene order (NaN where a value could not be computed).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from certify.certificate import Certificate
from certify.jsonio import decode
from trajcert.studies.audit_threat import threat_from_chunks

__all__ = ["AttackKey", "AttackRecord", "AuditData", "CheckRecord", "GateRow", "SettingRecord"]

#: an attack of a setting: ``("transfer" | "adaptive", d_max)``, ``("pgd", None)`` or ``("statistic-pgd", None)``
AttackKey = tuple[str, float | None]


def _floats(parts: Sequence[Any]) -> np.ndarray:
    """Concatenate per-chunk JSON number lists (``"inf"``, ``"nan"`` or null as floats) [B, ...]."""
    return np.concatenate([np.asarray(decode(p) if p is not None else [], dtype=np.float64) for p in parts])


def _floats_or_nan(parts: Sequence[Any], sizes: Sequence[int]) -> np.ndarray:
    """Like :func:`_floats`, a chunk without values (null: e.g. no variance proxy) as NaN [b]."""
    return np.concatenate(
        [
            np.full(n, math.nan) if p is None else np.asarray(decode(p), dtype=np.float64)
            for p, n in zip(parts, sizes)
        ]
    )


@dataclass(frozen=True)
class CheckRecord:
    """An attack checked against the certificate (:func:`certify.empirical.compare_attack`), [B] each:
    the attack's whitened norm ``rho_adv``, the grid radius covering it (``radius_index``, -1 none),
    ``covered``, ``inside`` (the re-estimated output lies in the covering box), ``empirical_ade`` and
    ``certified_ade`` (NaN where not covered); ``beyond_grid`` (the attack lies beyond every radius
    the certificate states: counted, not checked), ``n_draws`` (the draws each scene was decided
    on), and the check's power: ``detectable_level`` (a box edge this far inside the attacked
    output's distribution, in probability, is flagged with probability >= 0.9; NaN for the bounded
    mean) and ``detectable_m`` [B] (the same in metres). Records written before these existed read
    as no scene beyond the grid and NaN power."""

    rho_adv: np.ndarray
    radius_index: np.ndarray
    covered: np.ndarray
    inside: np.ndarray
    empirical_ade: np.ndarray
    certified_ade: np.ndarray
    beyond_grid: np.ndarray | None = None
    n_draws: np.ndarray | None = None
    detectable_level: float = math.nan
    detectable_m: np.ndarray | None = None

    @classmethod
    def from_chunks(cls, parts: Sequence[Mapping[str, Any]]) -> CheckRecord:
        return cls(
            rho_adv=_floats([p["rho_adv"] for p in parts]),
            radius_index=np.concatenate([np.asarray(p["radius_index"], dtype=np.int64) for p in parts]),
            covered=np.concatenate([np.asarray(p["covered"], dtype=bool) for p in parts]),
            inside=np.concatenate([np.asarray(p["inside"], dtype=bool) for p in parts]),
            empirical_ade=_floats([p["empirical_ade"] for p in parts]),
            certified_ade=_floats([p["certified_ade"] for p in parts]),
            beyond_grid=np.concatenate(
                [np.asarray(p.get("beyond_grid", [False] * len(p["covered"])), dtype=bool) for p in parts]
            ),
            n_draws=np.concatenate(
                [np.asarray(p.get("n_draws", [0] * len(p["covered"])), dtype=np.int64) for p in parts]
            ),
            detectable_level=float(np.max(_floats([[p.get("detectable_level", math.nan)] for p in parts]))),
            detectable_m=_floats([p.get("detectable_m", [math.nan] * len(p["covered"])) for p in parts]),
        )

    @property
    def n_covered(self) -> int:
        return int(self.covered.sum())

    @property
    def n_beyond_grid(self) -> int:
        return 0 if self.beyond_grid is None else int(self.beyond_grid.sum())

    @property
    def detectable_m_median(self) -> float:
        """Median over the covered scenes of the violation (m) the check flags with probability >= 0.9."""
        m = np.zeros(0) if self.detectable_m is None else self.detectable_m[self.covered]
        return float(np.nanmedian(m)) if m.size and not np.isnan(m).all() else math.nan

    @property
    def violations(self) -> int:
        """Covered scenes whose re-estimated output left the certified box."""
        return int((self.covered & ~self.inside).sum())

    def inside_rate(self) -> float:
        """Share of the covered scenes that stayed inside (NaN when none is covered)."""
        n = self.n_covered
        return float((self.inside & self.covered).sum()) / n if n else math.nan


@dataclass(frozen=True)
class AttackRecord:
    """One attack on one setting: ``kind`` (transfer / adaptive / pgd / statistic-pgd), its budget
    ``d_max`` (m; None for the two PGDs), the smoothed ADE [B] and variance proxy ``u`` [B] at the attacked inputs, the
    check against the certificate, the attacked pasts [B, H, 2] (kept for adaptive attacks) and
    whether the attack ran at least one optimisation step."""

    kind: str
    d_max: float | None
    ade: np.ndarray
    u: np.ndarray
    check: CheckRecord
    past: np.ndarray | None = None
    ran: bool = True

    @property
    def key(self) -> AttackKey:
        return (self.kind, self.d_max)

    @property
    def label(self) -> str:
        """``"transfer:0.5"``, ``"adaptive:1"``, ``"pgd"`` or ``"statistic-pgd"`` (the report's label)."""
        return self.kind if self.d_max is None else f"{self.kind}:{self.d_max:g}"


@dataclass
class SettingRecord:
    """One smoothing setting (``name`` = ``"<noise>-<sigma>"``): clean smoothed ADE and variance proxy
    [B], the certificate of every scene, its certified ADE bound [B, R] and every attack."""

    name: str
    clean_ade: np.ndarray
    clean_u: np.ndarray
    certificate: Certificate
    certified_ade: np.ndarray
    attacks: dict[AttackKey, AttackRecord] = field(default_factory=dict)
    #: the threat sets' certificate and checks (:class:`trajcert.studies.audit_threat.ThreatRecord`), or None
    threat: Any = None

    def attack(self, kind: str, d_max: float | None = None) -> AttackRecord:
        """The attack ``(kind, d_max)``; KeyError naming the attacks there are."""
        key = (kind, None if d_max is None else float(d_max))
        if key not in self.attacks:
            raise KeyError(
                f"setting {self.name}: no attack {key}; it has {sorted(a.label for a in self.attacks.values())}"
            )
        return self.attacks[key]


def _attack_from_chunks(parts: Sequence[Mapping[str, Any]], sizes: Sequence[int]) -> AttackRecord:
    d = parts[0]["d_max"]
    past = None
    if parts[0].get("past") is not None:
        past = np.concatenate([np.asarray(decode(p["past"]), dtype=np.float64) for p in parts])
    return AttackRecord(
        kind=parts[0]["kind"],
        d_max=None if d is None else float(d),
        ade=_floats([p["ade"] for p in parts]),
        u=_floats_or_nan([p["u"] for p in parts], sizes),
        check=CheckRecord.from_chunks([p["check"] for p in parts]),
        past=past,
        ran=all(p.get("ran", True) for p in parts),
    )


@dataclass
class AuditData:
    """Everything the audit measured, over the audited scenes in order: the base model's clean ADE and
    its ADE under each transferred attack ``base_transfer[d_max]`` [B], the feasibility violations,
    the attacks that ran no step (labels) and one :class:`SettingRecord` per setting. ``groups`` [B]:
    the independent unit of each audited scene (its group or track; set by the audit from the
    scenes, :func:`trajcert.studies.audit_guarantees.independent_groups`), None: every scene its own.
    ``scale``: the audited scenes' length scales in metres that a gate threshold may be relative to
    (:func:`trajcert.studies.audit_baseline.data_scales`), None: not measured (relative thresholds
    are then not measurable and fail)."""

    scene_ids: list[int]
    base_clean: np.ndarray
    base_transfer: dict[float, np.ndarray]
    violations: int
    attacks_not_run: list[str]
    settings: dict[str, SettingRecord]
    groups: np.ndarray | None = None
    scale: dict[str, float] | None = None

    def n_groups(self, mask: np.ndarray | None = None) -> int:
        """Independent groups among the audited scenes (those of ``mask`` [B] if given)."""
        if self.groups is None:
            return int(len(self.scene_ids) if mask is None else np.count_nonzero(mask))
        g = self.groups if mask is None else self.groups[mask]
        return int(len(np.unique(g)))

    @classmethod
    def from_chunks(cls, chunks: Sequence[Mapping[str, Any]]) -> AuditData:
        """Concatenate the per-chunk JSON records (in chunk order)."""
        sizes = [len(c["scene_ids"]) for c in chunks]
        transfer_keys = list(chunks[0]["base"]["transfer"])
        base_transfer = {
            float(d): _floats([c["base"]["transfer"][d]["ade"] for c in chunks]) for d in transfer_keys
        }
        not_ran = {
            f"transfer:{float(d):g}"
            for c in chunks
            for d, t in c["base"]["transfer"].items()
            if not t.get("ran", True)
        }
        settings = {}
        for name in chunks[0]["settings"]:
            recs = [c["settings"][name] for c in chunks]
            attacks = {}
            for key in recs[0]["attacks"]:
                a = _attack_from_chunks([r["attacks"][key] for r in recs], sizes)
                attacks[a.key] = a
                if not a.ran:
                    not_ran.add(f"{name}/{a.label}")
            settings[name] = SettingRecord(
                name=name,
                clean_ade=_floats([r["clean"]["ade"] for r in recs]),
                clean_u=_floats_or_nan([r["clean"]["u"] for r in recs], sizes),
                certificate=Certificate.from_records([x for r in recs for x in r["certificate"]]),
                certified_ade=np.concatenate(
                    [np.asarray(decode(r["certified_ade"]), dtype=np.float64) for r in recs]
                ),
                attacks=attacks,
                threat=threat_from_chunks(recs),
            )
        return cls(
            scene_ids=[int(i) for c in chunks for i in c["scene_ids"]],
            base_clean=_floats([c["base"]["clean_ade"] for c in chunks]),
            base_transfer=base_transfer,
            violations=sum(
                int(c["base"]["transfer"][d]["feasible_violations"])
                for c in chunks
                for d in c["base"]["transfer"]
            ),
            attacks_not_run=sorted(not_ran),
            settings=settings,
        )


@dataclass(frozen=True)
class GateRow(Mapping[str, Any]):
    """One verdict of the deployment gate: the entry's ``name`` and ``metric``, the ``comparison``
    (``<=``, ``>=``), ``threshold``, measured ``value``, ``passed`` (NaN never passes) and a
    ``description``, the ``setting`` it was measured on and the ``unit`` of value and threshold
    (:data:`trajcert.studies.audit_config.METRIC_UNIT`). Reads like the dict it serialises to
    (``row["passed"]``, ``dict(row)``)."""

    name: str
    metric: str
    comparison: str
    threshold: float
    value: float
    passed: bool
    description: str
    setting: str = ""
    unit: str = ""

    def __getitem__(self, key: str) -> Any:
        if key not in self._names():
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(self._names())

    def __len__(self) -> int:
        return len(self._names())

    @classmethod
    def _names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))
