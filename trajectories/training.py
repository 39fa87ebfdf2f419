"""One training loop for every predictor, evaluation, and checkpoints.

* :func:`train`: Adam, gradient clipping, seeded shuffling (and seeded dropout / noise draws),
  a tqdm progress bar, validation metrics per epoch, and an optional ``noise`` callable applied to
  every training batch (one fresh draw per batch: the seed study's "train & eval" smoothing).
* :func:`evaluate`: ADE (mean over the k samples, the seed paper's metric), minADE_k and FDE
  (mean over samples), each averaged over scenes.
* :func:`save_checkpoint` / :func:`load_checkpoint`: ``model.pt`` (a state dict only, loaded with
  ``weights_only=True``) and ``config.json`` (``{"name", "config", "extra"}``), the model rebuilt
  through the predictor registry.
* :func:`build_model`: construct a registered predictor with seeded parameter initialisation.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from trajectories import metrics
from trajectories.predictors.base import Predictor, build
from trajectories.scene import Scenes

__all__ = ["Noise", "build_model", "evaluate", "load_checkpoint", "save_checkpoint", "train"]

#: ``noise(scenes, generator) -> Scenes``: same B, a noisy target past (e.g. ``smoothing.PositionNoise``)
Noise = Callable[[Scenes, torch.Generator], Scenes]

MODEL_FILE = "model.pt"
CONFIG_FILE = "config.json"


def build_model(name: str, seed: int = 0, **config: Any) -> Predictor:
    """``build(name, **config)`` with parameters initialised from ``torch.manual_seed(seed)``
    (the global RNG state of the caller is restored afterwards)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build(name, **config)


def _batches(n: int, batch_size: int, generator: torch.Generator | None) -> list[Tensor]:
    order = torch.randperm(n, generator=generator) if generator is not None else torch.arange(n)
    return list(order.split(batch_size))


@torch.no_grad()
def evaluate(
    model: Predictor,
    scenes: Scenes,
    k: int = 6,
    batch_size: int = 256,
    generator: torch.Generator | None = None,
) -> dict[str, float]:
    """Metrics of ``model.sample(scenes, k)`` against the targets' futures, means over scenes.

    Returns ``{"ade": ADE (mean over the k samples and the observed steps), "min_ade": minADE_k,
    "fde": FDE (mean over samples, at the last observed step), "min_fde": minFDE_k, "k": k,
    "n": number of scenes with an observed future}`` (metres).
    """
    if k < 1:
        raise ValueError(f"evaluate: expected k >= 1, got {k}")
    was_training = model.training
    model.eval()
    sums = {"ade": 0.0, "min_ade": 0.0, "fde": 0.0, "min_fde": 0.0}
    count = 0
    try:
        for idx in _batches(scenes.B, batch_size, None):
            batch = scenes[idx]
            T = model.horizon_for(batch)
            pred = model.sample(batch, k, generator=generator)[:, :, : min(T, batch.T)]
            truth = batch.target_future[:, : pred.shape[2]].to(pred.dtype)
            values = {
                "ade": metrics.ade(pred, truth),
                "min_ade": metrics.min_ade(pred, truth),
                "fde": metrics.fde(pred, truth),
                "min_fde": metrics.min_fde(pred, truth),
            }
            ok = torch.isfinite(values["ade"])
            count += int(ok.sum())
            for name, v in values.items():
                sums[name] += float(v[ok].sum())
    finally:
        model.train(was_training)
    out: dict[str, float] = {name: (s / count if count else math.nan) for name, s in sums.items()}
    out["k"] = k
    out["n"] = count
    return out


def _logger(log: Callable[[dict], Any] | str | Path | None) -> Callable[[dict], None]:
    if log is None:
        return lambda record: None
    if callable(log):
        return log
    path = Path(log)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("")

    def write(record: dict) -> None:
        with path.open("a") as f:
            f.write(json.dumps(record) + "\n")

    return write


def train(
    model: Predictor,
    train_scenes: Scenes,
    val_scenes: Scenes | None = None,
    *,
    epochs: int,
    batch_size: int = 64,
    lr: float = 1e-3,
    weight_decay: float = 0.0,
    grad_clip: float | None = 1.0,
    noise: Noise | None = None,
    seed: int = 0,
    progress: bool = True,
    log: Callable[[dict], Any] | str | Path | None = None,
    val_k: int = 6,
    lr_schedule: str = "constant",
) -> dict[str, list]:
    """Train ``model`` in place by minimising ``model.loss(batch)`` with Adam.

    Every epoch shuffles ``train_scenes`` with a generator seeded by ``seed``; dropout and any
    other randomness inside the model use the global RNG seeded by ``seed`` for the duration of
    the call (the caller's RNG state is restored). If ``noise`` is given, each training batch is
    replaced by ``noise(batch, generator)`` (one fresh draw per batch, its own seeded generator).
    Gradients are clipped to the L2 norm ``grad_clip`` (None: no clipping). ``lr_schedule``:
    ``"constant"``, or ``"cosine"`` (cosine decay per batch from ``lr`` to ``lr / 20`` over the
    run, which steadies the final model). After every epoch the
    validation metrics of :func:`evaluate` (k = ``val_k``, a generator seeded by ``seed``) are recorded when
    ``val_scenes`` is given; they are reported, never used to pick a model.

    ``log``: a callable receiving each epoch's record, or a path of a JSON-lines file written
    incrementally. Models without trainable parameters (``ConstantVelocity``) return at once.

    Returns the history ``{"epoch", "train_loss", "val_ade", "val_min_ade", "val_fde",
    "time_s"}`` (lists, one entry per epoch; ``time_s`` is the cumulative wall time).
    """
    history: dict[str, list] = {"epoch": [], "train_loss": [], "val_ade": [], "val_min_ade": [], "val_fde": [],
                                "time_s": []}
    if not model.trainable:
        return history
    if epochs < 0 or batch_size < 1:
        raise ValueError(f"train: expected epochs >= 0 and batch_size >= 1, got {epochs}, {batch_size}")
    if lr_schedule not in ("constant", "cosine"):
        raise ValueError(f"train: lr_schedule must be 'constant' or 'cosine', got {lr_schedule!r}")
    write = _logger(log)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)
    shuffle = torch.Generator().manual_seed(seed)
    noise_gen = torch.Generator().manual_seed(seed + 1)
    n_batches = math.ceil(train_scenes.B / batch_size)
    scheduler = None
    if lr_schedule == "cosine":
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(epochs * n_batches, 1), eta_min=lr / 20)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=epochs * n_batches, desc=f"train {model.name}", unit="batch", leave=False)
    start = time.perf_counter()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        try:
            for epoch in range(1, epochs + 1):
                model.train()
                total, seen = 0.0, 0
                for idx in _batches(train_scenes.B, batch_size, shuffle):
                    batch = train_scenes[idx]
                    if noise is not None:
                        batch = noise(batch, noise_gen)
                    loss = model.loss(batch)
                    if not torch.isfinite(loss):
                        raise ValueError(f"train: non-finite loss {float(loss)} in epoch {epoch}")
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    if grad_clip is not None:
                        torch.nn.utils.clip_grad_norm_(params, grad_clip)
                    opt.step()
                    if scheduler is not None:
                        scheduler.step()
                    total += float(loss.detach()) * batch.B
                    seen += batch.B
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(epoch=epoch, loss=f"{total / seen:.4f}")
                record: dict[str, Any] = {"epoch": epoch, "train_loss": total / max(seen, 1)}
                if val_scenes is not None:
                    val = evaluate(model, val_scenes, k=val_k, generator=torch.Generator().manual_seed(seed))
                    record.update(val_ade=val["ade"], val_min_ade=val["min_ade"], val_fde=val["fde"])
                    if bar is not None:
                        bar.set_postfix(epoch=epoch, loss=f"{record['train_loss']:.4f}",
                                        val_min_ade=f"{val['min_ade']:.3f}")
                record["time_s"] = time.perf_counter() - start
                for key in history:
                    history[key].append(record.get(key, math.nan))
                write(record)
        finally:
            if bar is not None:
                bar.close()
            model.eval()
    return history


# ---------------------------------------------------------------------- checkpoints
def save_checkpoint(model: Predictor, directory: str | Path, extra: dict | None = None) -> Path:
    """Write ``directory/model.pt`` (state dict) and ``directory/config.json``; returns the directory.

    ``extra`` must be JSON-serialisable (e.g. the training noise spec, data set and metrics).
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    spec = {"name": model.name, "config": model.config(), "extra": extra or {}}
    text = json.dumps(spec, indent=2)  # fail before writing anything if extra is not JSON
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    torch.save(state, directory / MODEL_FILE)
    (directory / CONFIG_FILE).write_text(text + "\n")
    return directory


def load_checkpoint(directory: str | Path, map_location: str | torch.device = "cpu") -> tuple[Predictor, dict]:
    """Rebuild a model saved by :func:`save_checkpoint`: ``(model in eval mode, config.json dict)``.

    Raises ``ValueError`` naming the file when either file is missing or corrupt, when the
    config names an unknown predictor or invalid arguments, or when the state dict does not
    match the model that the config builds.
    """
    directory = Path(directory)
    config_path = directory / CONFIG_FILE
    model_path = directory / MODEL_FILE
    for path in (config_path, model_path):
        if not path.is_file():
            raise ValueError(f"load_checkpoint: missing checkpoint file {path}")
    try:
        spec = json.loads(config_path.read_text())
        name, config = spec["name"], spec["config"]
        if not isinstance(config, dict):
            raise TypeError("'config' is not an object")
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as err:
        raise ValueError(f"load_checkpoint: corrupt config file {config_path}: {err}") from None
    try:
        model = build(name, **config)
    except (TypeError, ValueError) as err:
        raise ValueError(f"load_checkpoint: config file {config_path} does not build a model: {err}") from None
    try:
        state = torch.load(model_path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises many types for a damaged file
        raise ValueError(f"load_checkpoint: corrupt model file {model_path}: {type(err).__name__}: {err}") from None
    if not isinstance(state, dict):
        raise ValueError(f"load_checkpoint: model file {model_path} holds {type(state).__name__}, not a state dict")
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise ValueError(
            f"load_checkpoint: model file {model_path} does not match the {name!r} model of {config_path}: {err}"
        ) from None
    model.eval()
    return model, spec
