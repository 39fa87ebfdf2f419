"""The audit's set-up: the data, the model (loaded, or trained once and cached) and the noise and
denoiser of each smoothing setting ``<noise>-<sigma>[+<denoiser>]`` (:func:`trajcert.studies.audit_config.settings_of`).

Shared by the chunk work (:mod:`trajcert.studies.audit_chunk`), the data-derived defaults
(:mod:`trajcert.studies.audit_defaults`), the report stage (:mod:`trajcert.studies.audit_derive`) and
the driver (:mod:`trajcert.studies.audit`).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from trajcert.studies.audit_config import RECOMMENDED, gate_entries, settings_of
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = [
    "load_audit_data",
    "conformal_settings",
    "make_noise",
    "prepare_model",
    "prepare_models",
    "train_missing",
    "train_task",
    "trains_through",
    "setting_noise_and_denoiser",
    "setting_noise_and_model",
]


def make_noise(kind: str, sigma: float) -> Any:
    """``pos`` -> PositionNoise(sigma); ``ctrl`` -> ControlNoise(sigma, order=2), full rank."""
    from smoothing import noise_from_name

    return noise_from_name(kind, sigma)


def load_audit_data(cfg: dict[str, Any]) -> tuple[Scenes, Scenes]:
    """``(train, held-out)``: a built-in data set, or a file or folder with ``data.loading`` split by group."""
    from trajcert.studies.inputs import load_data_source

    d = cfg["data"]
    try:
        return load_data_source(
            d["name"],
            seed=cfg["seed"],
            split=d["split"],
            loading=d.get("loading"),
            n_synthetic=d["n_synthetic"],
        )
    except (ValueError, FileNotFoundError) as err:
        raise ValueError(f"config key 'data.name' {d['name']!r}: {err}") from None


def setting_noise_and_denoiser(cfg: dict[str, Any], name: str) -> tuple[Any, Any]:
    """The noise and the denoiser (None without one) of the smoothing setting ``name`` of ``cfg``."""
    from smoothing import denoiser_from_spec

    kind, sigma, spec = settings_of(cfg)[name]
    noise = make_noise(kind, sigma)
    return noise, denoiser_from_spec(spec, noise)


def setting_noise_and_model(
    cfg: dict[str, Any], name: str, models: Mapping[str, Predictor]
) -> tuple[Any, Predictor]:
    """The noise of setting ``name`` and its model (``models[name]``, :func:`prepare_models`) behind its
    denoiser (the model itself without one): smoothing that under the noise is the setting's denoised
    smoother ``S(f(D(x + eps)))``."""
    from trajcert.studies.inputs import DenoisedBase

    noise, denoiser = setting_noise_and_denoiser(cfg, name)
    model = models[name]
    return noise, (model if denoiser is None else DenoisedBase(model, denoiser))


def prepare_model(
    cfg: dict[str, Any],
    train: Scenes,
    model_dir: str | Path | None,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> tuple[Predictor, str]:
    """Load ``model_dir``, or train ``model.name`` on ``train`` and cache it; (model, description)."""
    from trajectories.training import load_checkpoint

    if model_dir is not None and Path(model_dir).is_dir():
        model, _ = load_checkpoint(model_dir)
        return model.eval(), f"loaded from {model_dir}"
    if model_dir is not None:  # a built-in model or MODULE:FACTORY (imports and runs the user's module)
        from trajcert.cli.model_args import load_model

        model, _ = load_model(str(model_dir), scenes=train)
        return model.eval(), f"{model_dir} (used as it is)"
    if cfg["model"]["name"] == "cv":
        from trajectories.predictors import ConstantVelocity

        return ConstantVelocity().eval(), "constant velocity (no training)"
    return _trained(cfg, train, None, progress, log)


def trains_through(cfg: dict[str, Any], model_dir: str | Path | None) -> bool:
    """Whether the denoised settings get a model of their own, trained on the fly through their noise
    and denoiser at ``model.train_through`` (no --model, a trained model, ``train_through > 0``)."""
    return model_dir is None and cfg["model"]["name"] != "cv" and cfg["model"]["train_through"] > 0


def prepare_models(
    cfg: dict[str, Any],
    train: Scenes,
    model_dir: str | Path | None,
    base: tuple[Predictor, str],
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> tuple[dict[str, Predictor], dict[str, str]]:
    """The model behind every smoothing setting and its description, keyed by setting name, plus the
    unsmoothed model under ``"base"`` (``base`` = :func:`prepare_model`'s result). Settings without a
    denoiser smooth the base model; with :func:`trains_through`, each setting with a denoiser smooths
    a model trained through it (one per noise kind and denoiser, cached like the base model)."""
    models, descs = {"base": base[0]}, {"base": base[1]}
    through = trains_through(cfg, model_dir)
    own: dict[tuple[str, str], tuple[Predictor, str]] = {}
    for name, (kind, _sigma, spec) in settings_of(cfg).items():
        if not through or spec.strip().lower() == "none":
            models[name], descs[name] = base
            continue
        if (kind, spec) not in own:
            own[kind, spec] = _trained(cfg, train, (kind, spec), progress, log)
        models[name], descs[name] = own[kind, spec]
    return models, descs


def training_digest(train: Scenes) -> str:
    """A SHA-256 digest of what training reads from ``train``: the positions (past ``[B, A, H, 2]``
    and future ``[B, A, T, 2]``, NaN padding included), ``dt``, the target and ego indices ``[B]``
    and the agents' names. Two splits with the same digest train the same model (same seed)."""
    h = hashlib.sha256()
    ego = (
        train.ego
        if train.ego is None or not isinstance(train.ego, int)
        else train.target_index * 0 + train.ego
    )
    for tensor in (train.past, train.future, train.target_index, ego):
        if tensor is not None:
            t = tensor.detach().cpu().contiguous()
            h.update(f"{t.dtype}{tuple(t.shape)}".encode())
            h.update(t.numpy().tobytes())
    h.update(repr((float(train.dt), train.agent_names)).encode())
    return h.hexdigest()


#: torch threads every on-the-fly training computes with (in this process or a worker): the trained
#: weights depend on the thread count (float reductions), so it is fixed and part of the cache key
TRAIN_THREADS = 1


def _cache_entry(
    cfg: dict[str, Any], train: Scenes, through: tuple[str, str] | None
) -> tuple[Path, str, str, Any]:
    """``(cache folder, description, key JSON, training noise or None)`` of ``model.name`` trained on
    ``train`` (clean, or through ``(noise kind, denoiser spec)`` at ``model.train_through`` m)."""
    m = cfg["model"]
    spec = {k: v for k, v in m.items() if k not in ("cache_dir", "train_through")}
    # keyed by the training windows themselves, not by the [data] table: keys that only choose the
    # audited scenes (data.max_scenes, ...) reuse the model; anything that changes training retrains
    key_fields: dict[str, Any] = {
        "train": training_digest(train),
        "model": spec,
        "seed": cfg["seed"],
        "torch_threads": TRAIN_THREADS,
    }
    what = f"{m['name']} trained on the fly ({m['epochs']} epochs)"
    noise = None
    if through is not None:
        from smoothing import DenoisedNoise, denoiser_from_spec

        kind, denoiser = through
        key_fields["through"] = {"noise": kind, "sigma": m["train_through"], "denoiser": denoiser}
        plain = make_noise(kind, m["train_through"])
        noise = DenoisedNoise(plain, denoiser_from_spec(denoiser, plain))
        what = (
            f"{m['name']} trained on the fly through {denoiser} at {kind} noise sigma = "
            f"{m['train_through']:g} m ({m['epochs']} epochs)"
        )
    key = json.dumps(key_fields, sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    return Path(m["cache_dir"]) / "models" / f"{m['name']}-{digest}", what, key, noise


def _fit(cfg: dict[str, Any], train: Scenes, noise: Any, progress: bool) -> Predictor:
    """A fresh ``model.name`` (seeded) trained on ``train`` at :data:`TRAIN_THREADS` torch threads."""
    from trajcert.backends.processes import fixed_threads
    from trajectories.training import build_model
    from trajectories.training import train as train_model

    m = cfg["model"]
    with fixed_threads(TRAIN_THREADS):
        model = build_model(m["name"], seed=cfg["seed"], scenes=train)  # its horizon: the data's
        train_model(
            model,
            train,
            epochs=m["epochs"],
            batch_size=m["batch_size"],
            lr=m["lr"],
            seed=cfg["seed"],
            progress=progress,
            noise=noise,
        )
    return model.eval()


def _trained(
    cfg: dict[str, Any],
    train: Scenes,
    through: tuple[str, str] | None,
    progress: bool,
    log: Callable[[str], None],
) -> tuple[Predictor, str]:
    """``model.name`` trained on ``train`` (clean, or through ``(noise kind, denoiser spec)`` at
    ``model.train_through`` m, one fresh noise draw per batch) and cached under ``model.cache_dir``."""
    from trajectories.training import load_checkpoint, save_checkpoint

    cache, what, key, noise = _cache_entry(cfg, train, through)
    if (cache / "model.pt").exists():
        model, _ = load_checkpoint(cache)
        return model.eval(), f"{what}, cached at {cache}"
    log(f"training {what} on {train.B} scenes (cached at {cache})")
    model = _fit(cfg, train, noise, progress)
    save_checkpoint(model, cache, extra={"audit_key": json.loads(key)})
    return model, f"{what}, cached at {cache}"


def train_task(shared: tuple[dict[str, Any], Scenes], payload: tuple[str, str] | None) -> Predictor:
    """A backend task (module level): the model :func:`_trained` would train for ``payload`` (None:
    the base model; else (noise kind, denoiser spec)), trained and returned, not saved."""
    cfg, train = shared
    return _fit(cfg, train, _cache_entry(cfg, train, payload)[3], progress=False)


def train_missing(
    cfg: dict[str, Any],
    train: Scenes,
    model_dir: str | Path | None,
    backend: Any,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> int:
    """Train the on-the-fly models that are not cached yet (the base model without ``model_dir``, and
    one per noise kind and denoiser with :func:`trains_through`) side by side on ``backend``, and
    cache them: :func:`prepare_model` / :func:`prepare_models` then load them. Each is the model
    :func:`_trained` would train in this process (same seed, :data:`TRAIN_THREADS` threads). Fewer
    than two missing: nothing is done here (they train where they are needed). Returns how many
    were trained."""
    from trajcert.backends import Task, TaskFailure, raise_failures
    from trajectories.training import save_checkpoint

    if cfg["model"]["name"] == "cv" or (model_dir is not None and not trains_through(cfg, model_dir)):
        return 0
    wanted: list[tuple[str, str] | None] = [] if model_dir is not None else [None]
    if trains_through(cfg, model_dir):
        for kind, _sigma, spec in settings_of(cfg).values():
            if spec.strip().lower() != "none" and (kind, spec) not in wanted:
                wanted.append((kind, spec))
    missing = [w for w in wanted if not (_cache_entry(cfg, train, w)[0] / "model.pt").exists()]
    if len(missing) < 2 or backend is None:
        return 0
    tasks = [Task(task_id=i, items=(str(w or "base"),), payload=w) for i, w in enumerate(missing)]
    for w in missing:
        cache, what, _, _ = _cache_entry(cfg, train, w)
        log(f"training {what} on {train.B} scenes (cached at {cache})")
    failures = []
    results = backend.map_tasks(
        train_task, tasks, shared=(cfg, train), progress=progress, desc="audit: training"
    )
    for i, model in results:
        if isinstance(model, TaskFailure):
            failures.append(model)
            continue
        cache, _, key, _ = _cache_entry(cfg, train, missing[int(i)])
        save_checkpoint(model, cache, extra={"audit_key": json.loads(key)})
    raise_failures(failures, "audit: training")
    return len(missing) - len(failures)


def conformal_settings(cfg: dict[str, Any]) -> list[str]:
    """The settings that get conformal regions (robust-tube certificates at the attacked inputs and a
    calibration): those the gate can name — every setting when an entry names ``"recommended"``
    (the default gate: the recommendation is made from the results), else those the entries name,
    or the first setting when they name none."""
    names = settings_of(cfg)
    named = [g["setting"] for g in gate_entries(cfg)]
    if RECOMMENDED in named:
        return list(names)
    named = [n for n in named if n in names]
    return list(dict.fromkeys(named)) or [next(iter(names))]
