"""Certify scenes one at a time into a JSON-lines file, resumably and reproducibly.

Shared by ``trajcert certify`` and ``trajcert audit``. Each scene is certified on its own with a
``torch.Generator`` seeded from ``(seed, scene_id)`` (:func:`scene_seed`), so a scene's line does
not depend on which other scenes were certified, in which order, or whether the run was
interrupted: rerunning with the same seed gives a byte-identical file, and ``resume=True`` skips
the scenes whose lines are already there (after checking that they were written with the same
settings). Each line is flushed as soon as its scene is done.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from certify.certificate import Certificate, noise_description
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = [
    "METHODS",
    "certificate_method",
    "certify_to_jsonl",
    "done_scene_ids",
    "make_certificate",
    "scene_seed",
]

#: ``--method`` names; "alpha-trim" is the Certificate's "alpha-trimming"
METHODS: tuple[str, ...] = ("percentile", "bounded-mean", "alpha-trim")


def certificate_method(method: str) -> str:
    """The :attr:`Certificate.method` a ``--method`` name produces (ValueError for unknown names)."""
    if method in ("alpha-trim", "alpha-trimming"):
        return "alpha-trimming"
    if method in ("percentile", "bounded-mean"):
        return method
    raise ValueError(f"unknown certificate method {method!r}; expected one of {', '.join(METHODS)}")


def scene_seed(seed: int, scene_id: int) -> int:
    """A per-scene seed: ``trajcert.seeds.derive_seed(seed, "scene", scene_id)``."""
    from trajcert.seeds import derive_seed

    return derive_seed(int(seed), "scene", int(scene_id))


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

    ``options`` are method-specific keyword arguments: percentile ``band``, ``p``, ``k``,
    ``summary``; bounded-mean ``confidence``, ``v_max``, ``k``, ``summary``; alpha-trim ``n0``
    (default ``max(10, n // 10)``), ``eps_y`` (default 1.0 m), ``trim`` (0.1), ``n_deploy`` (100),
    ``P`` (0.9), ``k``, ``summary`` — for alpha-trimming ``n`` is the estimation count n_tr and
    ``alpha`` is beta. Every option may also be ``chunk_size``.
    """
    opts = dict(options or {})
    kind = certificate_method(method)
    if kind == "percentile":
        from certify.percentile import percentile_certificate

        return percentile_certificate(predictor, scenes, noise, radii, n, alpha, seed=seed, **opts)
    if kind == "bounded-mean":
        from certify.bounded_mean import bounded_mean_certificate

        return bounded_mean_certificate(predictor, scenes, noise, radii, n, alpha, seed=seed, **opts)
    from certify.alpha_trimming import alpha_trimming_certificate

    return alpha_trimming_certificate(
        predictor,
        scenes,
        noise,
        n0=int(opts.pop("n0", max(10, n // 10))),
        n_tr=n,
        beta=alpha,
        eps_y=opts.pop("eps_y", 1.0),
        trim=float(opts.pop("trim", 0.1)),
        n_deploy=int(opts.pop("n_deploy", 100)),
        P=float(opts.pop("P", 0.9)),
        radii=radii,
        seed=seed,
        **opts,
    )


def _read_complete_lines(path: Path) -> tuple[list[str], bool]:
    """(complete JSON lines, whether a torn or unreadable tail was found)."""
    good: list[str] = []
    for line in path.read_text(encoding="utf-8").splitlines(keepends=True):
        if not line.endswith("\n"):
            return good, True
        try:
            rec = json.loads(line)
            int(rec["scene_id"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            return good, True
        good.append(line)
    return good, False


def done_scene_ids(path: Path) -> set[int]:
    """scene ids already in a JSON-lines file. A torn or unreadable line (an interrupted write) and
    everything after it is dropped from the file, never trusted."""
    path = Path(path)
    if not path.exists():
        return set()
    good, torn = _read_complete_lines(path)
    if torn:
        path.write_text("".join(good), encoding="utf-8")
    return {int(json.loads(line)["scene_id"]) for line in good}


def _check_resumable(
    path: Path,
    method: str,
    n: int,
    alpha: float,
    seed: int,
    radii: list[float],
    noise: object,
    ids: list[int],
) -> None:
    """ValueError unless every line of ``path`` was written by a run with the same settings and scenes."""
    name, sigma, _ = noise_description(noise)
    expected = {
        "method": certificate_method(method),
        "n": int(n),
        "alpha": float(alpha),
        "seed": int(seed),
        "noise": name,
        "sigma": float(sigma),
    }
    wanted = set(ids)
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        rec = json.loads(line)
        for key, value in expected.items():
            if rec.get(key) != value:
                raise ValueError(
                    f"resume: line {number} of {path} (scene_id {rec.get('scene_id')}) was written with "
                    f"{key}={rec.get(key)!r}, this run has {key}={value!r}; "
                    f"use a new output file or drop --resume"
                )
        got = [float(v) for v in rec.get("radii", [])]
        if len(got) != len(radii) or any(
            not math.isclose(a, float(b), rel_tol=0, abs_tol=0) for a, b in zip(got, radii)
        ):
            raise ValueError(
                f"resume: line {number} of {path} was written with radii={got}, "
                f"this run has radii={list(radii)}; "
                f"use a new output file or drop --resume"
            )
        if int(rec["scene_id"]) not in wanted:
            raise ValueError(
                f"resume: line {number} of {path} holds scene_id {rec['scene_id']}, "
                f"which is not among this run's "
                f"{len(ids)} scenes (different data, split or --max-scenes?)"
            )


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

    Scene b is certified alone (B = 1) with the generator seed ``scene_seed(seed, scene_id)``;
    its line is written and flushed before the next scene starts. Scenes need unique
    ``scene_id`` (their row index is used when absent). With ``resume`` the scenes already in
    ``out`` are skipped (not yielded; a torn last line is dropped and redone), after checking that
    the file was written with the same method, n, alpha, seed, noise, sigma and radii and holds
    only scenes of this run (ValueError otherwise); without it ``out`` is overwritten. Once the
    iterator is exhausted the file is put in the order of ``scenes``, so an interrupted and
    resumed run writes the same bytes as an uninterrupted one.

    Warnings of the certificates (e.g. :class:`~certify.certificate.CertificateWarning` for an
    abstention, with the n that would be needed) are re-issued once per distinct message. A model
    returning non-finite predictions raises ValueError naming the scene's row and scene_id.
    """
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    certificate_method(method)  # fail early on an unknown method
    ids = [int(i) for i in scenes.scene_id.tolist()] if scenes.scene_id is not None else list(range(scenes.B))
    if len(set(ids)) != len(ids):
        raise ValueError("certify_to_jsonl: scene_id must be unique within the batch")
    radii = [float(r) for r in radii]
    if resume:
        done = done_scene_ids(path)
        _check_resumable(path, method, n, alpha, seed, radii, noise, ids)
    else:
        done = set()
        path.write_text("", encoding="utf-8")
    todo = [b for b, sid in enumerate(ids) if sid not in done]
    seen: set[str] = set()
    bar = tqdm(
        total=len(ids),
        initial=len(ids) - len(todo),
        desc=f"certify ({method})",
        disable=not progress,
        unit="scene",
    )
    try:
        with open(path, "a", encoding="utf-8") as f:
            for b in todo:
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    try:
                        cert = make_certificate(
                            method,
                            predictor,
                            scenes[b],
                            noise,
                            radii=radii,
                            n=n,
                            alpha=alpha,
                            seed=scene_seed(seed, ids[b]),
                            options=options,
                        )
                    except ValueError as err:
                        raise ValueError(f"certify: scene {b} (scene_id {ids[b]}): {err}") from err
                for w in caught:
                    text = str(w.message)
                    if text not in seen:
                        seen.add(text)
                        warnings.warn(
                            f"scene_id {ids[b]} (and possibly later scenes): {text}", w.category, stacklevel=2
                        )
                cert.scene_id = np.asarray([ids[b]], dtype=np.int64)
                cert.seed = int(seed)  # the run's seed; the scene's generator is scene_seed(seed, id)
                cert.params = {
                    **cert.params,
                    "seeding": "per-scene generator seed = scene_seed(seed, scene_id)",
                }
                cert.to_jsonl(f)  # writes and flushes the scene's line
                bar.update(1)
                if on_scene is not None:
                    on_scene(ids[b], cert)
                yield cert
    finally:
        bar.close()
    _ordered_lines(path, ids)
