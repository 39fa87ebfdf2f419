"""Certify scenes one at a time into a JSON-lines file, resumably and reproducibly.

Shared by ``trajcert certify`` and ``trajcert audit``. Each scene is certified on its own with a
``torch.Generator`` seeded from ``(seed, scene_id)`` (:func:`scene_seed`), so a scene's line does
not depend on which other scenes were certified, in which order, or whether the run was
interrupted: rerunning with the same seed gives a byte-identical file, and ``resume=True`` skips
the scenes whose lines are already there (after checking that the file's fingerprint, in its
header line, is this run's). The file is a :class:`trajcert.store.JsonlRun`; each line is flushed
as soon as its scene is done.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from certify.certificate import Certificate, noise_description
from trajcert.backends import Backend, SerialBackend, TaskFailure, raise_failures, scene_tasks
from trajcert.backends.ray_backend import task_device
from trajcert.store import (
    JsonlRun,
    array_hash,
    encode,
    fingerprint,
    is_stream,
    read_run,
    resumed_scene_ids,
    scenes_hash,
)
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = [
    "AUTO_N_MAX",
    "METHODS",
    "CertifyShared",
    "SceneResult",
    "certificate_method",
    "certify_into",
    "certify_scene",
    "certify_task",
    "certify_to_jsonl",
    "denoiser_identity",
    "draws_setting",
    "done_scene_ids",
    "make_certificate",
    "run_fingerprint",
    "scene_seed",
    "sequential_plan",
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


#: ``n_max`` of ``n = "auto"`` where a config gives none
AUTO_N_MAX = 10_000


def draws_setting(table: Mapping[str, Any]) -> tuple[int, dict[str, Any] | None]:
    """``(n, sequential)`` of a config table whose ``n`` is a count or ``"auto"`` (keys ``n_max``,
    ``tolerance``, ``width``, ``allocation``, ``allocation_threshold``, all optional): the count
    and None, or ``n_max`` (default :data:`AUTO_N_MAX`) and the plan settings for
    ``options["sequential"]`` of :func:`make_certificate` (``allocation_threshold`` becomes the
    plan's ``threshold``; keys absent from the table stay absent, so that the plan and the
    records of a config without them do not change)."""
    if table["n"] != "auto":
        return int(table["n"]), None
    settings = {k: table[k] for k in ("tolerance", "width", "allocation") if k in table}
    if "allocation_threshold" in table:
        settings["threshold"] = table["allocation_threshold"]
    return int(table.get("n_max", AUTO_N_MAX)), settings


def sequential_plan(settings: Any, n_max: int) -> Any:
    """The :class:`certify.SequentialPlan` of an ``options["sequential"]`` entry (a plan, or a dict
    of its settings: ``tolerance``, ``width``, ``n_first``, ...) with ``n_max`` draws at most; None
    for None (fixed n)."""
    if settings is None:
        return None
    from certify.sequential import SequentialPlan

    if isinstance(settings, SequentialPlan):
        return dataclasses.replace(settings, n_max=int(n_max))
    keys = {f.name for f in dataclasses.fields(SequentialPlan)} - {"n_max", "rule"}
    unknown = sorted(set(settings) - keys)
    if unknown:
        raise ValueError(f"sequential: unknown settings {unknown}; expected some of {sorted(keys)}")
    return SequentialPlan(n_max=int(n_max), **dict(settings))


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
    ``alpha`` is beta. Every option may also be ``chunk_size`` and ``denoiser`` (denoised smoothing:
    a module, a spec such as ``"projection:1"``, or None).

    ``options["sequential"]`` (a :class:`certify.SequentialPlan` or a dict of its settings; ``n``
    is then its ``n_max``) selects the anytime-valid certificates of
    :mod:`certify.sequential_certificates` (``--n auto``): draws in looks, early stopping, the
    draws each scene used in ``per_scene["n"]``. The percentile then uses binomial order
    statistics at every look (``band`` does not apply), the bounded mean's ``confidence`` may be
    ``"betting"`` (the default there), and alpha-trimming's ``n0`` defaults to ``max(10, n_first)``.
    """
    opts = dict(options or {})
    plan = sequential_plan(opts.pop("sequential", None), n)
    kind = certificate_method(method)
    if kind == "percentile":
        if plan is not None:
            from certify.sequential_certificates import sequential_percentile_certificate

            opts.pop("band", None)
            return sequential_percentile_certificate(
                predictor, scenes, noise, radii, alpha, plan, seed=seed, **opts
            )
        from certify.percentile import percentile_certificate

        return percentile_certificate(predictor, scenes, noise, radii, n, alpha, seed=seed, **opts)
    if kind == "bounded-mean":
        if plan is not None:
            from certify.sequential_certificates import sequential_bounded_mean_certificate

            return sequential_bounded_mean_certificate(
                predictor, scenes, noise, radii, alpha, plan, seed=seed, **opts
            )
        from certify.bounded_mean import bounded_mean_certificate

        return bounded_mean_certificate(predictor, scenes, noise, radii, n, alpha, seed=seed, **opts)
    trimming = {
        "eps_y": opts.pop("eps_y", 1.0),
        "trim": float(opts.pop("trim", 0.1)),
        "n_deploy": int(opts.pop("n_deploy", 100)),
        "P": float(opts.pop("P", 0.9)),
    }
    if plan is not None:
        from certify.sequential_certificates import sequential_alpha_trimming_certificate

        n0 = int(opts.pop("n0", max(10, plan.n_first)))
        return sequential_alpha_trimming_certificate(
            predictor, scenes, noise, n0, alpha, plan=plan, radii=radii, seed=seed, **trimming, **opts
        )
    from certify.alpha_trimming import alpha_trimming_certificate

    n0 = int(opts.pop("n0", max(10, n // 10)))
    return alpha_trimming_certificate(
        predictor, scenes, noise, n0=n0, n_tr=n, beta=alpha, radii=radii, seed=seed, **trimming, **opts
    )


def done_scene_ids(path: str | Path) -> set[int]:
    """scene ids already in a run file of :func:`certify_to_jsonl` (a torn last line is not
    counted; a damaged middle line is a :class:`trajcert.store.CorruptRunError`)."""
    path = Path(path)
    if not path.exists():
        return set()
    _, records, _ = read_run(path)
    return {int(r["scene_id"]) for r in records}


def _identity(value: Any, depth: int = 0) -> Any:
    """A JSON-able, deterministic description of a setting's value for the fingerprint: plain values
    as they are; objects by their ``describe()`` (denoisers), their ``config()`` and parameter hash
    (models), or their class and public attributes (noise models), never by ``repr`` (addresses)."""
    try:
        return encode(value)
    except TypeError:
        pass
    out: dict[str, Any] = {"class": type(value).__name__}
    describe = getattr(value, "describe", None)
    if callable(describe):
        out["describe"] = _identity(describe(), depth + 1)
        return out
    if hasattr(value, "state_dict") or callable(getattr(value, "config", None)):
        return _model_identity(value)
    if depth < 3 and hasattr(value, "__dict__"):
        out["attributes"] = {
            k: _identity(v, depth + 1) for k, v in sorted(vars(value).items()) if not k.startswith("_")
        }
    return out


def _noise_identity(noise: object) -> dict[str, Any]:
    name, sigma, _ = noise_description(noise)
    ident = _identity(noise)  # a dataclass: its fields; another object: its public attributes
    params = ident.get("attributes", ident) if isinstance(ident, dict) else ident
    return {"name": name, "sigma": sigma, "params": params}


def _model_identity(predictor: Any) -> dict[str, Any]:
    """The predictor's class, config and a hash of its parameters and buffers (state dict)."""
    out: dict[str, Any] = {"class": type(predictor).__name__}
    config = getattr(predictor, "config", None)
    if callable(config):
        try:
            out["config"] = encode(config())
        except TypeError:
            out["config"] = {k: _identity(v, 3) for k, v in config().items()}
    state = getattr(predictor, "state_dict", None)
    if callable(state):
        items = sorted(state().items())
        out["state_sha256"] = array_hash(*[v for _, v in items]) if items else None
    return out


def run_fingerprint(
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
    identity: Mapping[str, Any] | None = None,
    device: str | None = None,
    threats: Sequence[Any] = (),
) -> dict[str, Any]:
    """The fingerprint of a certify run (:func:`trajcert.store.fingerprint`): method, noise (class,
    sigma, parameters), n, alpha, seed, radii, the method options (k, band, p, ..., chunk_size) and
    the identities of the model and the data. ``identity`` may give ``model`` (e.g. the checkpoint's
    :func:`~trajcert.store.file_hash`) and ``data`` (name, split, hash of the split); by default the
    model is identified by its class, config and state-dict hash and the data by
    :func:`~trajcert.store.scenes_hash` of ``scenes``. A denoiser in ``options`` is recorded under
    the top-level key ``denoiser`` (:func:`denoiser_identity`); without one the key is absent, so the
    fingerprints of runs without a denoiser are those of before denoisers existed. ``threats``
    (:class:`certify.threat.RealisticThreat`, ``--threat``) are recorded under ``threats`` where given
    (absent otherwise, for the same reason)."""
    ident = dict(identity or {})
    opts = dict(options or {})
    denoiser = opts.pop("denoiser", None)
    settings: dict[str, Any] = {
        "command": "certify",
        "method": certificate_method(method),
        "noise": _noise_identity(noise),
        "n": int(n),
        "alpha": float(alpha),
        "seed": int(seed),
        "seeding": "per-scene generator seed = scene_seed(seed, scene_id)",
        "radii": [float(r) for r in radii],
        "options": {k: _identity(v) for k, v in opts.items()},
        "model": ident.get("model") or _model_identity(predictor),
        "data": ident.get("data") or {"scenes_sha256": scenes_hash(scenes)},
    }
    if denoiser is not None:  # absent without one: the fingerprints of runs without a denoiser are unchanged
        settings["denoiser"] = denoiser_identity(denoiser, noise)
    if device is not None and device != "cpu":  # likewise: CPU runs keep their fingerprints
        settings["device"] = str(device)
    if threats:
        settings["threats"] = [t.describe() for t in threats]
    return fingerprint(settings)


def denoiser_identity(denoiser: Any, noise: object = None) -> dict[str, Any] | None:
    """A denoiser's part of a fingerprint (a module, a spec such as ``"projection:1"`` or a config
    dict, bound to ``noise``): :func:`smoothing.describe_denoiser` without a checkpoint's path (a
    learned denoiser is identified by its architecture and the SHA-256 of its weights)."""
    from smoothing import bind_denoiser, describe_denoiser

    description = describe_denoiser(bind_denoiser(denoiser, noise))
    if description is None:
        return None
    return {k: encode(v) for k, v in description.items() if k != "path"}


# ------------------------------------------------------------------------------------ tasks
# The task functions (module level, so that Ray workers import them by name) and their shared input.
# Each scene is certified alone with the generator seed ``scene_seed(seed, scene_id)``, so its
# certificate — and its line in the run file — does not depend on which task, worker or machine
# computed it, nor on how the scenes were grouped into tasks.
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
    device: str | None = None  # None: the task's device (cuda in a Ray task given a GPU, else cpu)
    #: :class:`certify.threat_radius.ThreatRadius` of each ``--threat`` over all B scenes (recorded
    #: in every scene's line, :func:`certify.threat_certificate.record_threats`)
    threat_radii: tuple[Any, ...] = ()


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
    if shared.threat_radii:
        from certify.threat_certificate import record_threats

        cert = record_threats(cert, shared.threat_radii, rows=[row])
    cert.scene_id = np.asarray([scene_id], dtype=np.int64)
    cert.seed = int(shared.seed)  # the run's seed; the scene's generator is scene_seed(seed, id)
    cert.params = {**cert.params, "seeding": "per-scene generator seed = scene_seed(seed, scene_id)"}
    return SceneResult(row, scene_id, cert, tuple((w.category, str(w.message)) for w in caught))


def certify_task(shared: CertifyShared, payload: Sequence[tuple[int, int]]) -> list[SceneResult]:
    """Certify the ``(row, scene_id)`` pairs of one task, in order (:func:`certify_scene`)."""
    device = shared.device or task_device()
    return [certify_scene(shared, int(row), int(sid), device) for row, sid in payload]


def certify_into(
    run: Any,
    backend: Backend,
    shared: CertifyShared,
    todo: Sequence[tuple[int, int]],
    *,
    scenes_per_task: int = 1,
    max_in_flight: int | None = None,
    retries: int = 3,
    failures: list[TaskFailure] | None = None,
    seen: set[str] | None = None,
    progress: bool = False,
    desc: str = "certify",
    done: int = 0,
) -> Iterator[Any]:
    """Certify the ``(row, scene_id)`` pairs ``todo`` on ``backend`` and append their lines to
    ``run`` (a :class:`trajcert.store.JsonlRun`); yields each scene's certificate once its lines
    are written. Failed tasks (after their retries) are added to ``failures`` (the other scenes'
    lines are kept). Certificate warnings are re-issued here, once per distinct message
    (``seen``). ``done``: scenes already in the run (the progress bar starts there, in tasks)."""
    tasks = scene_tasks(todo, scenes_per_task)
    failures = failures if failures is not None else []
    seen = seen if seen is not None else set()
    results = backend.map_tasks(
        certify_task,
        tasks,
        shared=shared,
        max_in_flight=max_in_flight,
        retries=retries,
        ordered=bool(getattr(run, "stream", False)),
        progress=progress,
        desc=desc,
        initial=math.ceil(done / scenes_per_task),
    )
    for _, result in results:
        if isinstance(result, TaskFailure):
            failures.append(result)
            continue
        for scene in result:
            for category, text in scene.warnings:
                if text not in seen:
                    seen.add(text)
                    warnings.warn(
                        f"scene_id {scene.scene_id} (and possibly later scenes): {text}",
                        category,
                        stacklevel=2,
                    )
            for rec in scene.certificate.records():
                run.append(rec)
            yield scene.certificate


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
    force: bool = False,
    identity: Mapping[str, Any] | None = None,
    progress: bool = True,
    on_scene: Callable[[int, Certificate], None] | None = None,
    backend: Backend | None = None,
    scenes_per_task: int = 1,
    max_in_flight: int | None = None,
    retries: int = 3,
    device: str | None = None,
    threats: Sequence[Any] = (),
) -> Iterator[Certificate]:
    """Certify each scene of ``scenes`` and append its line to the run file ``out``; yields certificates.

    ``threats`` (:class:`certify.threat.RealisticThreat`, ``--threat``): before any draw, each
    threat's radius bound is computed for every scene (:func:`certify.threat_radius.threat_radius`
    under ``noise`` and the denoiser in ``options``) and added to the radius grid
    (:func:`certify.threat_certificate.threat_grid`); every scene's line records the threats and its
    radius bounds, so :func:`certify.threat_certificate.threat_view` of the file's certificates gives
    the boxes for every perturbation in each set.

    ``out`` is a :class:`trajcert.store.JsonlRun` (kind ``"certify"``): a header line with
    :func:`run_fingerprint`, then one sealed line per scene (:meth:`Certificate.records`, plus a
    checksum; :func:`certify.read_jsonl` reads it). Scene b is certified alone (B = 1) with the
    generator seed ``scene_seed(seed, scene_id)``; its line is written, flushed and fsynced before
    the next scene starts. Scenes need unique ``scene_id`` (their row index is used when absent).

    ``resume``: skip the scenes already in ``out`` (a torn last line is cut off and redone); refused
    (:class:`trajcert.store.RunMismatchError` naming the differing settings) when ``out`` was
    written with another fingerprint or holds scenes that are not in ``scenes``; a missing ``out``
    starts fresh. Without ``resume`` an existing ``out`` is refused unless ``force`` (it is then
    replaced once the first scene is done). ``out`` may be ``-`` / ``/dev/stdout`` (streamed, no
    resume). A lock refuses a second concurrent run on ``out``. Once the iterator is exhausted the
    file is put in the order of ``scenes``, so an interrupted and resumed run writes the same bytes
    as an uninterrupted one.

    ``backend`` (:mod:`trajcert.backends`; default :class:`~trajcert.backends.SerialBackend`)
    computes the scenes in tasks of ``scenes_per_task`` scenes, at most ``max_in_flight`` at a
    time; this process is the only writer of ``out`` and appends each task's lines as it finishes,
    so every backend and task size gives the same bytes. A task that fails (after ``retries``
    resubmissions for a lost worker or node) is reported once the others are written: ValueError
    (bad input, e.g. non-finite predictions) or RuntimeError, naming the scene ids; ``--resume``
    then redoes only those.

    Warnings of the certificates (e.g. :class:`~certify.certificate.CertificateWarning` for an
    abstention, with the n that would be needed) are re-issued once per distinct message. A model
    returning non-finite predictions raises ValueError naming the scene's row and scene_id.

    ``device`` (e.g. ``"cuda"``): the model and each scene are moved there (:func:`certify_scene`);
    recorded in the fingerprint, since the draws are not bit-identical across devices. None: the
    task's device (a Ray task given a GPU runs on it), the CPU otherwise.
    """
    certificate_method(method)  # fail early on an unknown method
    ids = [int(i) for i in scenes.scene_id.tolist()] if scenes.scene_id is not None else list(range(scenes.B))
    if len(set(ids)) != len(ids):
        raise ValueError("certify_to_jsonl: scene_id must be unique within the batch")
    radii = [float(r) for r in radii]
    threat_radii: tuple[Any, ...] = ()
    if threats:
        from certify.threat_certificate import threat_grid
        from certify.threat_radius import threat_radius

        denoiser = (options or {}).get("denoiser")
        threat_radii = tuple(threat_radius(t, noise, scenes, denoiser) for t in threats)
        radii = [float(r) for r in threat_grid(radii, threat_radii)]
    fp = run_fingerprint(
        method,
        predictor,
        scenes,
        noise,
        radii=radii,
        n=n,
        alpha=alpha,
        seed=seed,
        options=options,
        identity=identity,
        device=device,
        threats=threats,
    )
    if not is_stream(out):
        Path(out).parent.mkdir(parents=True, exist_ok=True)
    with JsonlRun(out, fp, kind="certify", resume=resume, force=force) as run:
        done = resumed_scene_ids(run, ids, out)
        todo = [(b, sid) for b, sid in enumerate(ids) if sid not in done]
        shared = CertifyShared(
            method, predictor, scenes, noise, tuple(radii), n, alpha, seed, options, device, threat_radii
        )
        failures: list[TaskFailure] = []
        results = certify_into(
            run,
            backend if backend is not None else SerialBackend(),
            shared,
            todo,
            scenes_per_task=scenes_per_task,
            max_in_flight=max_in_flight,
            retries=retries,
            failures=failures,
            progress=progress,
            desc=f"certify ({method})",
            done=len(ids) - len(todo),
        )
        for cert in results:
            if on_scene is not None:
                on_scene(int(cert.scene_id[0]), cert)
            yield cert
        run.reorder(lambda r: int(r["scene_id"]), ids)
        raise_failures(failures, f"certify {out}")
