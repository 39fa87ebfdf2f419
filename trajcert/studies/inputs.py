"""The user's data, model and denoiser as configured studies name them (experiment grid, audit).

* :func:`is_builtin_data` / :func:`load_data_source`: a data set by built-in name (``synthetic``,
  ``lgap``, ``eth:<scene>``: :func:`trajectories.datasets.default_data`) or by path (a file or
  folder in any format of :func:`trajectories.datasets.load_path`, with its loading options),
  split by group into ``(train, test)``;
* :func:`checkpoint_split`: the ``(train, test)`` split a ``trajcert train`` checkpoint was trained
  on (its recorded data, loading options, split and seed), checked against the config's data;
* :func:`model_identity`: a model's part of a run fingerprint (a checkpoint's file hashes, a
  built-in's config, a ``MODULE:FACTORY`` model's spec, config and parameter hash);
* :func:`denoiser_tag`: a short, path-safe tag of a ``--denoiser`` spec for cache folders and
  setting names; :func:`check_denoiser_spec`: a spec's syntax, checked at config time.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from trajectories.predictors.base import Predictor

__all__ = [
    "LOADING_KEYS",
    "DenoisedBase",
    "check_denoiser_spec",
    "denoiser_spec_ok",
    "check_groups",
    "checkpoint_split",
    "data_name_ok",
    "denoiser_tag",
    "is_builtin_data",
    "load_data_source",
    "model_identity",
    "unknown_loading_key",
]


#: keys of a config's ``data.loading`` (the options of :func:`trajectories.datasets.load_path`)
LOADING_KEYS = (
    "format",
    "dt",
    "past",
    "future",
    "stride",
    "agents",
    "target_types",
    "min_speed",
    "group_by",
    "columns",
    "frame_rate",
    "recording",
    "targets",  # Argoverse 2: "focal" | "scored" | "all"
    "anchor",  # Argoverse 2: one window per target at the last observed step (true) or every window
    "ego",  # generic tables: the ego's track id
)


def unknown_loading_key(loading: Mapping[str, Any]) -> str | None:
    """The message for the first key of a config's ``data.loading`` that is not one of
    :data:`LOADING_KEYS` (sorted), None when every key is known."""
    unknown = sorted(set(loading) - set(LOADING_KEYS))
    if not unknown:
        return None
    return f"unknown config key 'data.loading.{unknown[0]}'; expected one of {list(LOADING_KEYS)}"


def is_builtin_data(name: str) -> bool:
    """True for ``synthetic``, ``lgap`` and ``eth:<scene>`` unless a file or folder of that name exists."""
    builtin = name in ("synthetic", "lgap") or (name.startswith("eth:") and len(name) > 4)
    return builtin and not Path(name).exists()


def load_data_source(
    name: str,
    *,
    seed: int = 0,
    split: str = "group",
    loading: Mapping[str, Any] | None = None,
    n_synthetic: int | None = None,
    n_test: int | None = None,
) -> tuple[Any, Any]:
    """``(train, test)`` Scenes of a built-in data set or of a path.

    A built-in name goes to :func:`trajectories.datasets.default_data` (``loading`` must then be
    empty); a path to :func:`trajectories.datasets.load_path` with ``loading`` (``format``, ``dt``,
    ``past``, ``future``, ``columns``, ...), then :func:`trajectories.datasets.split_by_group`
    (``n_test`` groups held out, default a quarter, drawn with ``seed``); ``split="none"`` gives the
    same scenes twice. ValueError / FileNotFoundError naming the data for anything else.
    """
    from trajectories.datasets import default_data, load_path, split_by_group

    opts = {k: v for k, v in dict(loading or {}).items() if v is not None}
    if is_builtin_data(name):
        if opts:
            raise ValueError(
                f"data {name!r}: loading options {sorted(opts)} apply to files, not to built-in data sets"
            )
        kwargs: dict[str, Any] = {} if n_synthetic is None else {"n_synthetic": n_synthetic}
        return default_data(name, seed=seed, split=split, **kwargs)  # type: ignore[arg-type]
    fmt = opts.pop("format", None)
    scenes = load_path(name, format=None if fmt in (None, "auto") else fmt, **opts)
    if split == "none":
        return scenes, scenes
    check_groups(scenes, f"data {name}")
    return split_by_group(scenes, n_test=n_test, seed=seed)


def check_groups(scenes: Any, where: str) -> None:
    """Refuse a held-out split of fewer than 2 groups, with advice that fits how the data was loaded
    (never "group by track" to data grouped by track; Argoverse 2: more windows per scenario)."""
    groups = scenes.group_id.unique() if scenes.group_id is not None else []
    if len(groups) >= 2:
        return
    meta = scenes.meta or {}
    by = meta.get("group_by", "?")
    advice = (
        ["more recordings"] if by == "track" else ["group by track (--group-by track)", "more recordings"]
    )
    if meta.get("source") == "av2" and (meta.get("targets") == "focal" or meta.get("anchor")):
        advice.insert(0, "--targets scored|all or --no-anchor (more windows per scenario)")
    raise ValueError(
        f"{where}: {len(groups)} group(s) (by {by}) in {scenes.B} window(s); a held-out split needs at least 2: "
        f"use {', or '.join(advice)}"
    )


def data_name_ok(name: str) -> bool:
    """A config's ``data.name``: a built-in name or an existing file or folder."""
    return is_builtin_data(name) or Path(name).exists()


def checkpoint_split(
    name: str, extra: Mapping[str, Any], where: str, n_synthetic: int | None = None
) -> tuple[Any, Any]:
    """``(train, test)`` of the data a ``trajcert train`` checkpoint was trained on, split as it was.

    ``name``: the config's ``data.name`` (a built-in name or a path); ``extra``: the checkpoint's
    ``config.json`` ``extra`` (``data``, ``data_path``, ``loading``, ``split``, ``seed``; written by
    ``trajcert train``); ``where``: the checkpoint, for the messages. A path must be the file or
    folder the checkpoint records (``data_path``), and is loaded with the recorded loading options,
    so that the held-out side is the one the model never saw. ValueError naming ``data.name``
    and what the checkpoint was trained on otherwise.
    """
    seed, split = int(extra.get("seed", 0)), str(extra.get("split", "group"))
    trained_on = extra.get("data")
    if is_builtin_data(name):
        if trained_on != name:
            raise ValueError(f"config key 'data.name': {name!r}, but {where} was trained on {trained_on!r}")
        return load_data_source(name, seed=seed, split=split, n_synthetic=n_synthetic)
    recorded = extra.get("data_path")
    if not (isinstance(recorded, str) and Path(name).exists() and Path(name).resolve() == Path(recorded)):
        raise ValueError(
            f"config key 'data.name': {name!r}, but {where} was trained on {trained_on!r}"
            + (f" ({recorded})" if isinstance(recorded, str) else "")
            + ": a study evaluates a checkpoint on the held-out side of its own data"
        )
    return load_data_source(name, seed=seed, split=split, loading=dict(extra.get("loading") or {}))


def model_identity(spec: str, model: Any, weights: str | Path | None = None) -> dict[str, Any]:
    """The model's part of a run fingerprint: a checkpoint's files' SHA-256 (``model_sha256``,
    ``config_sha256``), a built-in model's config, or a ``MODULE:FACTORY`` model's spec, class,
    config, the SHA-256 of its parameters (and of ``weights``) and of its source files
    (``source``: :func:`trajcert.cli.model_args.factory_source`, so that an edited constant in the
    user's module changes the fingerprint)."""
    from trajcert.cli.model_args import factory_source
    from trajcert.store import array_hash, encode, file_hash
    from trajectories.training import CONFIG_FILE, MODEL_FILE

    path = Path(spec)
    if path.is_dir():
        return {"model_sha256": file_hash(path / MODEL_FILE), "config_sha256": file_hash(path / CONFIG_FILE)}
    if ":" not in spec:
        return {"builtin": spec, "config": encode(model.config())}
    out: dict[str, Any] = {"factory": spec, "class": type(model).__name__}
    config = getattr(model, "config", None)
    if callable(config):
        try:
            out["config"] = encode(config())
        except TypeError:
            out["config"] = repr(sorted(config()))
    items = sorted(model.state_dict().items()) if hasattr(model, "state_dict") else []
    out["state_sha256"] = array_hash(*[v for _, v in items]) if items else None
    if weights is not None:
        out["weights_sha256"] = file_hash(weights)
    out["source"] = factory_source(spec, getattr(model, "fn", model))  # a wrapped callable: the user's own
    return out


def check_denoiser_spec(spec: str, where: str = "denoiser") -> str:
    """``spec`` if :func:`smoothing.denoiser_from_spec` accepts it, else ValueError naming ``where``."""
    from smoothing import denoiser_from_spec

    if not isinstance(spec, str):
        raise ValueError(f"{where}: expected a denoiser spec string such as 'projection:1', got {spec!r}")
    try:
        denoiser_from_spec(spec)
    except (ValueError, OSError) as err:
        raise ValueError(f"{where}: {str(err).replace('denoiser_from_spec: ', '')}") from None
    return spec.strip()


def denoiser_spec_ok(spec: str) -> bool:
    """Whether :func:`check_denoiser_spec` accepts ``spec`` (the ``test`` of a config key)."""
    try:
        check_denoiser_spec(spec)
    except ValueError:
        return False
    return True


def denoiser_tag(spec: str | None) -> str:
    """``"none"``, ``"projection1"``, ``"kalman-cv"``, ``"savgol-7-2"``; a learned denoiser's path:
    ``"learned-<8 hex digits of its path>"`` (folder- and table-safe)."""
    if spec is None or spec.strip().lower() == "none":
        return "none"
    text = spec.strip()
    head = text.split(":")[0].lower()
    if head in ("projection", "kalman", "savgol"):
        return "-".join(p for p in text.lower().split(":") if p).replace("projection-", "projection")
    return "learned-" + hashlib.sha256(text.encode()).hexdigest()[:8]


class DenoisedBase(Predictor):
    """``f(D(x))``: a base predictor behind a denoiser of the target's past (DESIGN 4.1).

    Smoothing it, ``S(g(x + eps))`` with ``g = f o D``, is exactly the denoised smoother
    ``S(f(D(x + eps)))``, so code that smooths a base model (conformal calibration, the variance
    proxy) smooths the denoised one when given this. ``sample(scenes, k, generator)`` replaces the
    target past ``[B, H, 2]`` by ``D(past, dt)`` and returns the base's ``[B, k, T, 2]``; horizon
    and config are the base's (the config adds the denoiser's description). Differentiable
    through both.
    """

    name = "denoised-base"

    def __init__(self, base: Any, denoiser: Any) -> None:
        super().__init__()
        self.base, self.denoiser = base, denoiser
        self.horizon = getattr(base, "horizon", None)

    def sample(self, scenes: Any, k: int, generator: Any = None) -> Any:
        past = self.denoiser(scenes.target_past, scenes.dt)
        return self.base.sample(scenes.with_target_past(past), k, generator=generator)

    def config(self) -> dict[str, Any]:
        from smoothing import describe_denoiser

        base = self.base.config() if callable(getattr(self.base, "config", None)) else {}
        return {"base": base, "denoiser": describe_denoiser(self.denoiser)}
