"""Certify scenes one at a time into a JSON-lines file, resumably and reproducibly.

Shared by ``trajcert certify`` and ``trajcert audit``. Each scene is certified on its own with a
``torch.Generator`` seeded from ``(seed, scene_id)`` (:func:`scene_seed`), so a scene's line does
not depend on which other scenes were certified, in which order, or whether the run was
interrupted: rerunning with the same seed gives a byte-identical file, and ``resume=True`` skips
the scenes whose lines are already there. Each line is flushed as soon as its scene is done.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator, Literal

import numpy as np
from tqdm.auto import tqdm

from certify.certificate import Certificate
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = ["METHODS", "make_certificate", "scene_seed", "certify_to_jsonl", "done_scene_ids"]

Method = Literal["percentile", "bounded-mean", "alpha-trim"]
METHODS: tuple[str, ...] = ("percentile", "bounded-mean", "alpha-trim")


def scene_seed(seed: int, scene_id: int) -> int:
    """A per-scene seed: deterministic in (seed, scene_id), different across scenes."""
    return (int(seed) * 1_000_003 + int(scene_id) * 7_919 + 12_345) % (2**63 - 1)


def make_certificate(
    method: str,
    predictor: Predictor,
    scenes: Scenes,
    noise: object,
    *,
    radii: list[float],
    n: int,
    alpha: float,
    seed: int,
    options: dict[str, Any] | None = None,
) -> Certificate:
    """Dispatch to the certificate of ``method`` with the common arguments.

    ``options`` are method-specific keyword arguments: percentile ``band``, ``p``, ``k``;
    bounded-mean ``confidence``, ``v_max``; alpha-trim ``n0`` (default n // 10), ``eps_y``
    (default 1.0 m), ``trim`` (0.1), ``n_deploy`` (100), ``P`` (0.9) — for alpha-trimming
    ``n`` is the estimation count n_tr and ``alpha`` is beta.
    """
    opts = dict(options or {})
    if method == "percentile":
        from certify.percentile import percentile_certificate

        return percentile_certificate(predictor, scenes, noise, radii, n, alpha, seed=seed, **opts)
    if method == "bounded-mean":
        from certify.bounded_mean import bounded_mean_certificate

        return bounded_mean_certificate(predictor, scenes, noise, radii, n, alpha, seed=seed, **opts)
    if method in ("alpha-trim", "alpha-trimming"):
        from certify.alpha_trimming import alpha_trimming_certificate

        return alpha_trimming_certificate(
            predictor, scenes, noise,
            n0=int(opts.pop("n0", max(10, n // 10))), n_tr=n, beta=alpha,
            eps_y=opts.pop("eps_y", 1.0), trim=float(opts.pop("trim", 0.1)),
            n_deploy=int(opts.pop("n_deploy", 100)), P=float(opts.pop("P", 0.9)),
            radii=radii, seed=seed, **opts,
        )
    raise ValueError(f"make_certificate: unknown method {method!r}; expected one of {', '.join(METHODS)}")


def done_scene_ids(path: Path) -> set[int]:
    """scene ids already in a JSON-lines file (a torn last line is dropped, never trusted)."""
    if not path.exists():
        return set()
    ids: set[int] = set()
    good_lines: list[str] = []
    torn = False
    for line in path.read_text(encoding="utf-8").splitlines(keepends=True):
        if not line.endswith("\n"):
            torn = True
            break
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            torn = True
            break
        ids.add(int(rec["scene_id"]))
        good_lines.append(line)
    if torn:  # an interrupted write: keep the complete lines only
        path.write_text("".join(good_lines), encoding="utf-8")
    return ids


def _ordered_lines(path: Path, order: list[int]) -> None:
    """Rewrite the file with its lines in ``order`` of scene ids (stable, byte-identical output)."""
    lines = {}
    for line in path.read_text(encoding="utf-8").splitlines(keepends=True):
        lines[int(json.loads(line)["scene_id"])] = line
    path.write_text("".join(lines[i] for i in order if i in lines), encoding="utf-8")


def certify_to_jsonl(
    method: str,
    predictor: Predictor,
    scenes: Scenes,
    noise: object,
    out: str | Path,
    *,
    radii: list[float],
    n: int,
    alpha: float,
    seed: int = 0,
    options: dict[str, Any] | None = None,
    resume: bool = False,
    progress: bool = True,
    on_scene: Callable[[int, Certificate], None] | None = None,
) -> Iterator[Certificate]:
    """Certify each scene of ``scenes`` and append its JSON line to ``out``; yields certificates.

    Scenes need ``scene_id`` (their row index is used when absent). With ``resume`` the scenes
    already in ``out`` are skipped (not yielded); otherwise ``out`` is overwritten. At the end the
    file is put in the order of ``scenes``, so an interrupted and resumed run writes the same bytes
    as an uninterrupted one.
    """
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    ids = scenes.scene_id.tolist() if scenes.scene_id is not None else list(range(scenes.B))
    if len(set(ids)) != len(ids):
        raise ValueError("certify_to_jsonl: scene_id must be unique within the batch")
    done = done_scene_ids(path) if resume else set()
    if not resume:
        path.write_text("", encoding="utf-8")
    todo = [b for b, sid in enumerate(ids) if sid not in done]
    with open(path, "a", encoding="utf-8") as f, warnings.catch_warnings():
        warnings.simplefilter("always")
        for b in tqdm(todo, desc=f"certify ({method})", disable=not progress, unit="scene"):
            one = scenes[b]
            cert = make_certificate(method, predictor, one, noise, radii=radii, n=n, alpha=alpha,
                                    seed=scene_seed(seed, ids[b]), options=options)
            cert.scene_id = np.asarray([ids[b]], dtype=np.int64)
            cert.seed = int(seed)  # the run's seed; the scene's generator is scene_seed(seed, id)
            cert.params = {**cert.params, "seeding": "per-scene generator seed = scene_seed(seed, scene_id)"}
            cert.to_jsonl(f)
            if on_scene is not None:
                on_scene(ids[b], cert)
            yield cert
    _ordered_lines(path, ids)
