"""Task functions (module level, so that Ray workers import them by name) and their shared inputs.

:func:`certify_task` certifies a few scenes of a certify run. Each scene is certified alone with
the generator seed ``scene_seed(seed, scene_id)`` (:mod:`trajcert.studies.certify_run`), so its
certificate — and its line in the run file — does not depend on which task, worker or machine
computed it, nor on how the scenes were grouped into tasks.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "AttackShared",
    "AuditShared",
    "CertifyShared",
    "SceneResult",
    "GridShared",
    "attack_task",
    "audit_chunk_task",
    "certify_scene",
    "certify_task",
    "grid_attack_task",
    "grid_cell_task",
    "plain_certificate_task",
    "probe_task",
    "scene_tasks",
]


@dataclasses.dataclass(frozen=True)
class CertifyShared:
    """What every certify task reads (put in the object store once): the method, the predictor,
    the scenes (B scenes; a task names rows of them), the noise and the settings."""

    method: str
    predictor: Any
    scenes: Any
    noise: Any
    radii: tuple[float, ...]
    n: int
    alpha: float
    seed: int
    options: dict[str, Any] | None


@dataclasses.dataclass(frozen=True)
class SceneResult:
    """One certified scene: its row in the run's scenes, its scene_id, its certificate (B = 1) and
    the warnings it raised as ``(category, message)`` (re-issued by the driver)."""

    row: int
    scene_id: int
    certificate: Any
    warnings: tuple[tuple[type[Warning], str], ...]


def certify_scene(shared: CertifyShared, row: int, scene_id: int, device: str = "cpu") -> SceneResult:
    """Certify row ``row`` (scene ``scene_id``) of ``shared.scenes`` alone with the generator seed
    ``scene_seed(shared.seed, scene_id)``; the certificate carries ``scene_id``, the run's seed and
    the seeding rule. A ValueError (e.g. non-finite predictions) is re-raised naming the row and
    scene_id. On ``device="cuda"`` the model and the scene are moved there first (results are then
    not byte-identical to a CPU run)."""
    from trajcert.studies.certify_run import make_certificate, scene_seed

    predictor, scene = shared.predictor, shared.scenes[row]
    if device != "cpu":
        if hasattr(predictor, "to"):
            predictor = predictor.to(device)
        scene = scene.to(device)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            cert = make_certificate(
                shared.method,
                predictor,
                scene,
                shared.noise,
                radii=list(shared.radii),
                n=shared.n,
                alpha=shared.alpha,
                seed=scene_seed(shared.seed, scene_id),
                options=shared.options,
            )
        except ValueError as err:
            raise ValueError(f"certify: scene {row} (scene_id {scene_id}): {err}") from err
    cert.scene_id = np.asarray([scene_id], dtype=np.int64)
    cert.seed = int(shared.seed)  # the run's seed; the scene's generator is scene_seed(seed, id)
    cert.params = {**cert.params, "seeding": "per-scene generator seed = scene_seed(seed, scene_id)"}
    return SceneResult(row, scene_id, cert, tuple((w.category, str(w.message)) for w in caught))


def certify_task(shared: CertifyShared, payload: Sequence[tuple[int, int]]) -> list[SceneResult]:
    """Certify the ``(row, scene_id)`` pairs of one task, in order (:func:`certify_scene`)."""
    from trajcert.backends.ray_backend import task_device

    device = task_device()
    return [certify_scene(shared, int(row), int(sid), device) for row, sid in payload]


def plain_certificate_task(
    shared: CertifyShared, payload: Sequence[tuple[int, int]]
) -> list[tuple[int, Any]]:
    """``(scene_id, certificate)`` of the ``(row, scene_id)`` pairs of one task: ``make_certificate``
    of row ``row`` alone with the seed ``scene_seed(seed, scene_id)``, certificate warnings (abstentions)
    silenced, nothing else added (the certified study's certificates)."""
    from certify.certificate import CertificateWarning
    from trajcert.studies.certify_run import make_certificate, scene_seed

    out = []
    for row, sid in payload:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", CertificateWarning)
            cert = make_certificate(
                shared.method,
                shared.predictor,
                shared.scenes[int(row)],
                shared.noise,
                radii=list(shared.radii),
                n=shared.n,
                alpha=shared.alpha,
                seed=scene_seed(shared.seed, int(sid)),
                options=shared.options,
            )
        out.append((int(sid), cert))
    return out


def scene_tasks(rows_and_ids: Sequence[tuple[int, int]], scenes_per_task: int) -> list[Any]:
    """Tasks of ``scenes_per_task`` consecutive ``(row, scene_id)`` pairs (items: the scene ids)."""
    from trajcert.backends.base import Task

    if isinstance(scenes_per_task, bool) or not isinstance(scenes_per_task, int) or scenes_per_task < 1:
        raise ValueError(f"--scenes-per-task: expected an integer >= 1, got {scenes_per_task!r}")
    pairs = [(int(r), int(s)) for r, s in rows_and_ids]
    return [
        Task(
            task_id=k,
            items=tuple(s for _, s in pairs[i : i + scenes_per_task]),
            payload=pairs[i : i + scenes_per_task],
        )
        for k, i in enumerate(range(0, len(pairs), scenes_per_task))
    ]


def probe_task(shared: Any, payload: Any) -> dict[str, Any]:
    """What a worker sees (a diagnostic task): torch's thread count, ``OMP_WAIT_POLICY``, the
    task's device, the process id, and ``payload`` echoed back."""
    import os

    import torch

    from trajcert.backends.ray_backend import task_device

    return {
        "threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "device": task_device(),
        "pid": os.getpid(),
        "payload": payload,
        "shared": shared,
    }


@dataclasses.dataclass(frozen=True)
class AttackShared:
    """What every attack task reads (put in the object store once): the attack's spec
    (:class:`trajcert.studies.attack_run.AttackSpec`), the model, the scenes (a task names rows of
    them) and the smoothing (noise None: the base model), with the run's seed."""

    spec: Any
    model: Any
    scenes: Any
    noise: Any
    n: int | None
    denoiser: Any
    adaptive: bool
    seed: int


def attack_task(shared: AttackShared, payload: Sequence[tuple[int, int]]) -> list[dict[str, Any]]:
    """The JSON-ready lines (:func:`trajcert.studies.attack_run.attack_record`, encoded) of the
    ``(row, scene_id)`` pairs of one task, in order; each scene is attacked alone with the seeds of
    ``attack_scene_seed(seed, scene_id)``, so a line does not depend on the task or the worker."""
    from trajcert.store import encode
    from trajcert.studies.attack_run import attack_record

    return [
        encode(
            attack_record(
                shared.spec,
                shared.model,
                shared.scenes[int(row)],
                int(sid),
                noise=shared.noise,
                n=shared.n,
                denoiser=shared.denoiser,
                adaptive=shared.adaptive,
                seed=shared.seed,
            )
        )
        for row, sid in payload
    ]


@dataclasses.dataclass(frozen=True)
class AuditShared:
    """What every audit task reads: the model, the audited scenes, the validated config and the
    chunk size (scenes per chunk; ``report.chunk_scenes``)."""

    model: Any
    scenes: Any
    config: dict[str, Any]
    chunk_scenes: int


def audit_chunk_task(shared: AuditShared, payload: Sequence[int]) -> list[dict[str, Any]]:
    """The chunk records of the audit chunks ``payload`` (chunk indices), in order: attacks and
    certificates of scenes ``[i * chunk_scenes, (i + 1) * chunk_scenes)``, every random stream
    seeded from the run's seed and the chunk's first scene id (:mod:`trajcert.studies.audit`)."""
    from trajcert.studies.audit import _process_chunk

    size = shared.chunk_scenes
    return [
        _process_chunk(shared.model, shared.scenes[i * size : (i + 1) * size], shared.config, int(i))
        for i in payload
    ]


@dataclasses.dataclass(frozen=True)
class GridShared:
    """What every experiment-grid task reads: the resolved config, the trained models by
    ``(name, train_tag)``, the evaluated test scenes, the attack's ``a_max`` (None where the config
    fixes it) and the merged attack arrays by ``(model, attacked tag, d_max)``."""

    config: dict[str, Any]
    models: dict[tuple[str, str], Any]
    test: Any
    a_max: float | None
    attacks: dict[tuple[str, str, float], Any]


_GRID_VIEWS: dict[int, Any] = {}


def _grid_view(shared: GridShared) -> Any:
    """An :class:`trajcert.studies.grid.Experiment` without a run folder, its caches filled from
    ``shared`` (models, attacks, data, a_max): it computes attack chunks and cells, never writes."""
    import torch

    from trajcert.studies.grid import Experiment

    key = id(shared)
    if key not in _GRID_VIEWS or _GRID_VIEWS[key][0] is not shared:
        view = Experiment.__new__(Experiment)
        view.config = shared.config
        view.out = None  # type: ignore[assignment]
        view.progress = False
        view.device = torch.device(shared.config["device"])
        view.stats = {}
        view._models = dict(shared.models)
        # writable copies: arrays from Ray's object store are read-only views
        view._attacks = {k: {f: np.array(a) for f, a in v.items()} for k, v in shared.attacks.items()}
        view._data = (None, shared.test)
        view._a_max = shared.a_max
        view.run_dir = None  # type: ignore[assignment]
        _GRID_VIEWS.clear()  # one map at a time per worker
        _GRID_VIEWS[key] = (shared, view)
    return _GRID_VIEWS[key][1]


def grid_attack_task(
    shared: GridShared, payload: Sequence[tuple[str, Any, float, int]]
) -> list[dict[str, Any]]:
    """The attack arrays of the chunks ``(model, attacked setting, d_max, start)`` of ``payload``
    (:meth:`trajcert.studies.grid.Experiment.attack_chunk`: seeded from the run's seed and the chunk)."""
    view = _grid_view(shared)
    return [
        view.attack_chunk(name, attacked, float(d_max), int(start))
        for name, attacked, d_max, start in payload
    ]


def grid_cell_task(shared: GridShared, payload: Sequence[Any]) -> list[dict[str, Any]]:
    """The result rows of the grid cells ``payload`` (:meth:`~trajcert.studies.grid.Experiment.evaluate`)."""
    view = _grid_view(shared)
    return [view.evaluate(cell).as_row() for cell in payload]
