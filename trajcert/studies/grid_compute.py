"""Computing the experiment grid's cells: the models, the attacks and the metrics of a cell.

:class:`GridComputation` trains (or loads) the models a row needs, computes the control-action
attack chunk by chunk and evaluates a cell (:meth:`~GridComputation.evaluate`), caching models and
attacks in memory; :class:`trajcert.studies.grid.Experiment` adds the run folder they are saved in
and the loop over the cells. Every random stream is seeded from the config's seed and the cell's or
chunk's identity (not from the order of computation).

The backend tasks (module level, so that Ray workers import them by name):
:func:`grid_attack_task` and :func:`grid_cell_task` compute attack chunks and cells on a worker's
view of the run (:class:`GridShared`: the config, the models, the test scenes, the attacks); the
driver alone writes the folder.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from trajcert.seeds import derive_seed, generator
from trajcert.store import encode
from trajcert.studies.grid_cells import Cell, Setting
from trajcert.studies.grid_config import ExperimentError
from trajcert.studies.grid_tables import CellResult
from trajcert.studies.study_units import mean_se

__all__ = [
    "GridComputation",
    "GridShared",
    "grid_attack_task",
    "grid_cell_task",
    "load_data",
]


class GridComputation:
    """The models, attacks and metrics of the grid's cells for a resolved ``config``, cached in memory.

    ``out`` / ``run_dir``: the run folder the models and attack chunks are saved in (set by
    :class:`trajcert.studies.grid.Experiment`); a worker's view (:func:`grid_cell_task`) has none
    and its caches filled from :class:`GridShared`, so it never trains or writes.
    """

    out: Path
    run_dir: Any

    def __init__(self, config: dict, *, progress: bool = False) -> None:
        self.config = config
        self.progress = progress
        self.device = torch.device(self.config["device"])
        self.stats = {
            "trained": 0,
            "models_loaded": 0,
            "attack_chunks_computed": 0,
            "attack_chunks_loaded": 0,
            "cells_computed": 0,
            "cells_skipped": 0,
        }
        self._models: dict[tuple[str, str], Any] = {}
        self._attacks: dict[tuple[str, str, float], dict[str, np.ndarray]] = {}
        self._data: tuple[Any, Any] | None = None
        self._a_max: float | None = None
        self._baseline: str | None = None  # the tables' constant-velocity sentence (grid_tables.cv_baseline)

    def log(self, message: str) -> None:
        self.run_dir.append_text("log.txt", f"{time.strftime('%Y-%m-%d %H:%M:%S')} {message}\n")

    def _bar(self, iterable: Iterable, **kwargs: Any) -> Iterable:
        from tqdm.auto import tqdm

        return tqdm(iterable, disable=not self.progress, leave=False, **kwargs)

    # ------------------------------------------------------------------ data
    @property
    def data(self) -> tuple[Any, Any]:
        """(train, test) Scenes: the test scenes are the (subset of) scenes every cell evaluates."""
        if self._data is None:  # loaded by _prepare (the data's hash is part of the fingerprint)
            train, test, self._full_train = load_data(self.config)
            self._data = (train, test)
        return self._data

    @property
    def a_max(self) -> float:
        """The attack's acceleration limit (m/s^2) unless ``attack.options.a_max`` sets one: from the
        whole training split before subsetting (:func:`attacks.control_action.a_max_from_data`), the
        number ``trajcert attack`` and the audit derive on the same split; it does not depend on the
        chunking or on the subset of evaluated scenes, and the evaluated scenes never set it."""
        if self._a_max is None:
            from attacks.control_action import a_max_from_data

            _ = self.data  # loads self._full_train (the training split before subsetting)
            self._a_max = a_max_from_data(self._full_train)
            self.log(f"attack a_max from the training split: {self._a_max:.4f} m/s^2")
        return self._a_max

    # ------------------------------------------------------------------ models
    def _noise(self, smoothing: str, sigma: float) -> Any:
        import smoothing as sm

        if smoothing == "pos":
            return sm.PositionNoise(sigma)
        if smoothing == "ctrl":
            return sm.ControlNoise(
                sigma,
                order=self.config["smoothing"]["ctrl_order"],
                noise_initial_state=self.config["smoothing"]["noise_initial_state"],
            )
        raise ValueError(f"no noise for smoothing {smoothing!r}")

    def _pretrained(self, name: str) -> Any:
        """A checkpoint folder or ``MODULE:FACTORY`` model as it is (horizon checked against the data)."""
        from trajcert.cli.model_args import load_model

        _, test = self.data
        try:
            model, _ = load_model(name, scenes=test)
        except ValueError as err:
            text = str(err)
            raise ExperimentError(
                text if text.startswith("--model") else f"models.names {name!r}: {text}"
            ) from None
        return model

    def model(self, name: str, train_tag: str) -> Any:
        """The trained base model ``name``: ``train_tag`` ``base`` or ``<pos|ctrl>-<sigma>`` (noisy),
        ``+<denoiser>`` when trained through a denoiser; a checkpoint or ``MODULE:FACTORY`` model is
        loaded as it is."""
        key = (name, train_tag)
        if key in self._models:
            return self._models[key]
        if name not in _registry():
            model = self._pretrained(name).to(self.device).eval()
            for p in model.parameters():
                p.requires_grad_(False)
            self._models[key] = model
            return model
        from trajectories import training

        directory = self.out / "models" / f"{name}-{train_tag}"
        if (directory / "DONE").exists():
            model, _ = training.load_checkpoint(directory)
            self.stats["models_loaded"] += 1
        else:
            tcfg = self.config["training"]
            noise = None
            train, _ = self.data
            if train_tag != "base":
                smoothing, sigma = train_tag.split("+", 1)[0].split("-", 1)
                noise = self._noise(smoothing, float(sigma))
                denoiser = self._denoiser_of_tag(train_tag, noise)
                if denoiser is not None:  # trained through the same noise and denoiser as it is evaluated
                    from smoothing import DenoisedNoise

                    noise = DenoisedNoise(noise, denoiser)
            seed = derive_seed(tcfg["seed"], "train", name)  # same init and batches for every noise
            model = training.build_model(name, seed=seed, scenes=train, **self.config["models"][name])
            start = time.perf_counter()
            epochs = tcfg["epochs_by_model"].get(name, tcfg["epochs"])
            history = training.train(
                model,
                train.to(self.device) if self.device.type != "cpu" else train,
                None,
                epochs=epochs,
                batch_size=tcfg["batch_size"],
                lr=tcfg["lr"],
                noise=noise,
                seed=seed,
                progress=self.progress,
            )
            seconds = time.perf_counter() - start
            rel = directory.relative_to(self.out)
            (directory / "DONE").unlink(missing_ok=True)
            for name_ in (training.MODEL_FILE, training.CONFIG_FILE):
                self.run_dir.register(rel / name_)
            training.save_checkpoint(
                model,
                directory,
                extra={"train_tag": train_tag, "seconds": seconds, "history": encode(history)},
            )
            self.run_dir.write_text(str(rel / "DONE"), f"{seconds:.3f}\n")
            self.stats["trained"] += 1
            self.log(f"trained {name}-{train_tag} in {seconds:.1f} s")
        model = model.to(self.device).eval()
        for p in model.parameters():
            p.requires_grad_(False)
        self._models[key] = model
        return model

    def _denoiser_of_tag(self, train_tag: str, noise: Any) -> Any:
        """The denoiser (bound to ``noise``) of a train tag ``<smoothing>-<sigma>+<denoiser tag>``, or None."""
        if "+" not in train_tag:
            return None
        from smoothing import denoiser_from_spec
        from trajcert.studies.inputs import denoiser_tag

        wanted = train_tag.split("+", 1)[1]
        spec = next(d for d in self.config["grid"]["denoiser"] if denoiser_tag(d) == wanted)
        return denoiser_from_spec(spec, noise)

    def predictor(self, name: str, setting: Setting, n: int | None = None) -> Any:
        """The evaluated predictor of a row: the base model, or it smoothed with ``n`` draws (through
        the row's denoiser, if any)."""
        model = self.model(name, setting.train_tag)
        if setting.smoothing == "none":
            return model
        from smoothing import SmoothedPredictor, denoiser_from_spec

        scfg = self.config["smoothing"]
        assert setting.sigma is not None  # every smoothed row has one (settings())
        noise = self._noise(setting.smoothing, setting.sigma)
        denoiser = denoiser_from_spec(setting.denoiser, noise) if setting.denoised else None
        return SmoothedPredictor(
            model,
            noise,
            n=n or scfg["n"],
            aggregate=scfg["aggregate"],
            trim=scfg["trim"],
            chunk_size=scfg["chunk_size"] or None,
            denoiser=denoiser,
        )

    # ------------------------------------------------------------------ attacks
    def attack(self, name: str, attacked: Setting, d_max: float) -> dict[str, np.ndarray]:
        """Perturbed target pasts [B, H, 2] and per-scene attack diagnostics, cached per chunk.

        ``attacked``: the row whose predictor is attacked (``Setting("none")`` = the base model).
        """
        key = (name, attacked.tag, float(d_max))
        if key in self._attacks:
            return self._attacks[key]
        _, test = self.data
        acfg = self.config["attack"]
        directory = (
            self.out
            / "attacks"
            / name
            / ("base" if attacked.smoothing == "none" else attacked.tag)
            / f"d{d_max:g}"
        )
        directory.mkdir(parents=True, exist_ok=True)
        bs = acfg["batch_size"]
        starts = list(range(0, test.B, bs))
        chunks: list[dict[str, np.ndarray]] = []
        computed = 0
        start_time = time.perf_counter()
        predictor = None
        for start in self._bar(starts, desc=f"attack {name} on {attacked.tag} d={d_max:g}", unit="chunk"):
            path = directory / f"{start:06d}.npz"
            stop = min(start + bs, test.B)
            if path.exists():
                with np.load(path, allow_pickle=False) as z:
                    chunk = {k: z[k] for k in z.files}
                if chunk["target_past"].shape[0] == stop - start:
                    chunks.append(chunk)
                    self.stats["attack_chunks_loaded"] += 1
                    continue
            if predictor is None:
                predictor = self.attacked_predictor(name, attacked)
            chunk = self.attack_chunk(name, attacked, d_max, start, predictor)
            with self.run_dir.staged(str(path.relative_to(self.out))) as tmp:
                np.savez(tmp, **chunk)  # type: ignore[arg-type]  # numpy's stub: savez(file, *args, allow_pickle=, **kwds)
            chunks.append(chunk)
            computed += 1
            self.stats["attack_chunks_computed"] += 1
        merged = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
        if computed:
            self.log(
                f"attack {name} on {attacked.tag} d_max={d_max:g}: {computed} chunk(s) of <= {bs} scenes "
                f"in {time.perf_counter() - start_time:.1f} s"
            )
        self._attacks[key] = merged
        return merged

    def attacked_predictor(self, name: str, attacked: Setting) -> Any:
        """What an attack on row ``attacked`` differentiates: the base model, or the smoothed one."""
        if attacked.smoothing == "none":
            return self.model(name, "base")
        return self.predictor(name, attacked, n=self.config["adaptive"]["n"])

    def attack_chunk(
        self, name: str, attacked: Setting, d_max: float, start: int, predictor: Any = None
    ) -> dict[str, np.ndarray]:
        """The attack's arrays for the chunk of test scenes starting at ``start`` (``attack.batch_size``
        scenes), seeded from the run's seed and (model, attacked row, d_max, start) only, so that it is
        the same whoever computes it (this process or a backend's worker)."""
        from attacks import ControlActionAttack
        from attacks.control_action import STUDY_LR_A, STUDY_LR_KAPPA

        _, test = self.data
        acfg = self.config["attack"]
        stop = min(start + acfg["batch_size"], test.B)
        if predictor is None:
            predictor = self.attacked_predictor(name, attacked)
        options = dict(acfg["options"])
        options.update(iterations=acfg["iterations"], k=acfg["k"])
        if attacked.smoothing != "none":
            adaptive = self.config["adaptive"]
            options.update(eot_draws=adaptive["eot_draws"], k=adaptive["k"])
            steps = {"lr_a": STUDY_LR_A, "lr_kappa": STUDY_LR_KAPPA}  # the attack's defaults
            for lr, default in steps.items():  # adaptive.step_scale: larger steps on a smoothed model
                options[lr] = options.get(lr, default) * adaptive["step_scale"]
        if "a_max" not in options:
            options["a_max"] = self.a_max
        seed = derive_seed(self.config["seed"], "attack", name, attacked.tag, float(d_max), start)
        attack = ControlActionAttack(predictor, d_max, seed=seed, **options)
        result = attack.run(test[start:stop].to(self.device))
        return {
            "target_past": result.scenes.target_past.detach().cpu().numpy(),
            "attack_ade": result.ade.detach().cpu().numpy(),
            "max_displacement": result.max_displacement.detach().cpu().numpy(),
            **_feasibility_flags(result.feasibility, stop - start),
        }

    # ------------------------------------------------------------------ one cell
    def attacked_scenes(self, cell: Cell) -> tuple[Any, dict[str, np.ndarray] | None]:
        """The evaluation scenes of a cell (attacked for d_max > 0) and the attack's cached arrays."""
        _, test = self.data
        if cell.d_max == 0:
            return test, None
        attacked = cell.setting if cell.attacked_tag != "base" else Setting("none")
        att = self.attack(cell.model, attacked, cell.d_max)
        return test.with_target_past(torch.as_tensor(att["target_past"], dtype=test.past.dtype)), att

    def scene_metrics(self, cell: Cell) -> dict[str, Tensor]:
        """Per-scene metrics of one cell, each [B]: ``ade`` (mean over the eval.k samples), ``min_ade_6``
        (best of the first 6 samples) and ``fde`` (mean over samples), against the clean future.

        Common random numbers: every cell of a row (both protocols, every d_max) uses the same
        evaluation seed, so each scene gets the same smoothing noise and base samples on the clean
        and on the attacked past; differences between cells reflect the attack, not Monte Carlo noise
        (and the clean cells of both tables coincide).
        """
        from trajectories import metrics

        scenes, _ = self.attacked_scenes(cell)
        ecfg = self.config["eval"]
        predictor = self.predictor(cell.model, cell.setting)
        # the denoised rows share the draws of their plain row (noise_tag): paired side by side
        gen = generator(derive_seed(ecfg["seed"], "eval", cell.model, cell.setting.noise_tag))
        out: dict[str, list[Tensor]] = {"ade": [], "min_ade_6": [], "fde": []}
        with torch.no_grad():
            for s in range(0, scenes.B, ecfg["batch_size"]):
                batch = scenes[s : s + ecfg["batch_size"]].to(self.device)
                pred = predictor.sample(batch, ecfg["k"], generator=gen)
                truth = batch.target_future
                out["ade"].append(metrics.ade(pred, truth).cpu())
                out["min_ade_6"].append(metrics.min_ade(pred[:, :6], truth).cpu())
                out["fde"].append(metrics.fde(pred, truth).cpu())
        return {k: torch.cat(v) for k, v in out.items()}

    def evaluate(self, cell: Cell) -> CellResult:
        """Compute one cell's :class:`CellResult`: means over scenes of :meth:`scene_metrics` plus the
        attack's diagnostics."""
        start = time.perf_counter()
        row: dict[str, Any] = {
            "protocol": cell.protocol,
            "model": cell.model,
            "smoothing": cell.setting.smoothing,
            "sigma": cell.setting.sigma,
            "applied": cell.setting.applied or "",
            "d_max": cell.d_max,
        }
        if cell.setting.denoised:
            row["denoiser"] = cell.setting.denoiser
        scenes, att = self.attacked_scenes(cell)
        if att is not None:
            row.update(
                attack_ade=float(np.nanmean(att["attack_ade"])),
                max_displacement_mean=float(np.mean(att["max_displacement"])),
                max_displacement_max=float(np.max(att["max_displacement"])),
                n_violated=int(np.sum(att["violated"])),
                n_reset=int(np.sum(att["reset"])),
                n_infeasible=int(np.sum(att["infeasible"])),
            )
        else:
            row.update(
                attack_ade=None,
                max_displacement_mean=0.0,
                max_displacement_max=0.0,
                n_violated=0,
                n_reset=0,
                n_infeasible=0,
            )
        m = self.scene_metrics(cell)
        se = mean_se(m["ade"].double().numpy(), scenes)  # CR1 over the scenes' tracks (else scenes)
        row.update(
            ade=_nanmean([m["ade"]]),
            ade_se=float(se.se) if np.isfinite(se.se) else None,
            n_groups=se.groups,
            min_ade_6=_nanmean([m["min_ade_6"]]),
            fde=_nanmean([m["fde"]]),
            n_scenes=scenes.B,
            eval_k=self.config["eval"]["k"],
            seconds=time.perf_counter() - start,
        )
        return CellResult.from_row(row)


def _nanmean(parts: list[Tensor]) -> float:
    x = torch.cat(parts).double()
    return float(x[torch.isfinite(x)].mean()) if torch.isfinite(x).any() else float("nan")


def _feasibility_flags(feasibility: Any, b: int) -> dict[str, np.ndarray]:
    """Per-scene flags [b] from an attack's :class:`attacks.result.Feasibility` report.

    ``violated``: the optimised perturbation broke a constraint and was repaired; ``reset``: it was
    reset to zero; ``infeasible``: the *returned* perturbation breaks a constraint.
    """
    out = {}
    for name, attr in (("violated", "violated"), ("reset", "resets"), ("infeasible", "final_violations")):
        flags = torch.as_tensor(getattr(feasibility, attr)).bool().cpu().numpy().reshape(-1)
        if flags.shape[0] != b:
            raise ValueError(f"attack feasibility.{attr}: expected {b} per-scene flags, got {flags.shape[0]}")
        out[name] = flags
    return out


def load_data(config: dict) -> tuple[Any, Any, Any]:
    """(train, test, full_train) Scenes per ``config['data']``.

    ``split = "group"``: :func:`trajectories.datasets.default_data`'s held-out groups (L-GAP:
    subjects); ``"none"``: train and evaluate on all scenes (the seed study's choice). Then the
    seeded subsets of ``max_train_scenes`` / ``max_test_scenes`` (0 = all). ``full_train``: the training
    split before subsetting (every scene with ``split = "none"``), for data-derived attack limits.
    """
    from trajcert.studies.inputs import load_data_source

    d = config["data"]
    try:
        train, test = load_data_source(
            d["name"],
            seed=d["split_seed"],
            split=d["split"],
            loading=d.get("loading"),
            n_synthetic=d["n_synthetic"],
        )
    except (ValueError, FileNotFoundError) as err:
        raise ExperimentError(f"config key 'data.name' {d['name']!r}: {err}") from None
    full_train = train
    train = _subset(train, d["max_train_scenes"], derive_seed(d["subset_seed"], "train"))
    test = _subset(test, d["max_test_scenes"], derive_seed(d["subset_seed"], "test"))
    return train, test, full_train


def _registry() -> dict[str, Any]:
    from trajectories.predictors import REGISTRY

    return REGISTRY


def _subset(scenes: Any, m: int, seed: int) -> Any:
    """A seeded random subset of ``m`` scenes in their original order (all if m = 0 or m >= B)."""
    if m == 0 or m >= scenes.B:
        return scenes
    idx = torch.randperm(scenes.B, generator=generator(seed))[:m].sort().values
    return scenes[idx]


@dataclass(frozen=True)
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
    """A :class:`GridComputation` without a run folder, its caches filled from ``shared`` (models,
    attacks, data, a_max): it computes attack chunks and cells, never writes."""
    key = id(shared)
    if key not in _GRID_VIEWS or _GRID_VIEWS[key][0] is not shared:
        view = GridComputation(shared.config)
        view.out = None  # type: ignore[assignment]
        view._models = dict(shared.models)
        # writable copies: arrays from Ray's object store are read-only views
        view._attacks = {k: {f: np.array(a) for f, a in v.items()} for k, v in shared.attacks.items()}
        view._data = (None, shared.test)
        view._a_max = shared.a_max
        view.run_dir = None
        _GRID_VIEWS.clear()  # one map at a time per worker
        _GRID_VIEWS[key] = (shared, view)
    return _GRID_VIEWS[key][1]


def grid_attack_task(
    shared: GridShared, payload: Sequence[tuple[str, Any, float, int]]
) -> list[dict[str, Any]]:
    """The attack arrays of the chunks ``(model, attacked setting, d_max, start)`` of ``payload``
    (:meth:`GridComputation.attack_chunk`: seeded from the run's seed and the chunk)."""
    view = _grid_view(shared)
    return [
        view.attack_chunk(name, attacked, float(d_max), int(start))
        for name, attacked, d_max, start in payload
    ]


def grid_cell_task(shared: GridShared, payload: Sequence[Any]) -> list[dict[str, Any]]:
    """The result rows of the grid cells ``payload`` (:meth:`GridComputation.evaluate`)."""
    view = _grid_view(shared)
    return [view.evaluate(cell).as_row() for cell in payload]
