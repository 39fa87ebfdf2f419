"""The seed study's experiment grid as one reproducible, resumable run (issue 4, item 5).

Grid: smoothing {none, pos, ctrl} x sigma x applied {eval, train & eval} x denoiser x d_max, for
each base model (CVAE, MultiModal), under two attack protocols:

* ``transfer`` (the study's protocol): the control-action attack
  (:class:`attacks.ControlActionAttack`) is computed on the *unsmoothed* base model (trained
  without noise) and the perturbed pasts are fed to every smoothed model;
* ``adaptive``: the attack is computed on each smoothed model itself,
  ``ControlActionAttack(SmoothedPredictor(model, noise, n=...), d_max, eot_draws=...)``, with
  its step sizes ``lr_a`` and ``lr_kappa`` (``attack.options`` or the attack's defaults)
  multiplied by ``adaptive.step_scale`` (default 1: the study's steps, which barely move a
  smoothed model).

The ``grid.denoiser`` axis (default ``["none"]``) lists denoiser specs (``smoothing.denoiser_from_spec``:
``projection:1``, ``kalman:cv``, ``savgol:7:2``, a learned denoiser's folder) applied inside every smoothed
setting, ``SmoothedPredictor(model, noise, n, denoiser=...)`` (denoised smoothing, DESIGN 4.1; a
"train & eval" row trains through the same noise and denoiser), so denoised and non-denoised rows sit
side by side in the tables and share their evaluation draws (common random numbers). Without a
denoiser the rows, keys, files and the run's fingerprint are those of before the axis existed.

Own data and models: ``data.name`` may be a file or folder (:func:`trajectories.datasets.load_path`,
with ``data.loading``: ``format``, ``dt``, ``past``, ``future``, ``columns``, ...), split by group;
``models.names`` may hold, besides registered predictor names (trained here), a checkpoint folder or
``MODULE:FACTORY`` (imports and runs that module: an explicit opt-in), used as the base model as it
is (no training, so no "train & eval" rows). A model whose horizon differs from the data's future
length is refused.

``d_max = 0`` is the clean input (no attack is run). Each cell reports, on the (attacked) test
scenes, the ADE of the evaluated predictor (mean over the K = ``eval.k`` samples and the observed
future steps, then over scenes — the seed paper's metric), minADE_6 (best of the first 6 samples)
and FDE (mean over samples), plus the attack's own achieved ADE on the model it attacked, the
per-step displacement of the perturbation and the number of infeasible perturbations.

Protocol per base model: the base model is trained once ("eval" rows and the transfer attacks
use it), and one noisy-trained model per (smoothing, sigma) for the "train & eval" rows
(one fresh noise draw per batch). Everything expensive is cached under ``OUT``:

* ``OUT/models/<model>-<tag>/``: checkpoints (``save_checkpoint``/``load_checkpoint``);
* ``OUT/attacks/<model>/<attacked>/d<d_max>/<start>.npz``: perturbed target pasts per chunk of
  scenes (``allow_pickle=False``);
* ``OUT/results.jsonl``: one sealed JSON line per cell (:class:`trajcert.store.JsonlRun`),
  appended and fsynced as computed; a resumed run skips cells already there;
* ``OUT/results.csv`` and ``OUT/table_{transfer,adaptive}.{md,tex}``: the rows and the two
  tables, rewritten atomically after every cell;
* ``OUT/config.toml``: the exact resolved config (a resumed run must match it);
* ``OUT/log.txt``: one timestamped line per stage (training, attacks, cells);
* ``OUT/manifest.jsonl``: the run's fingerprint (the config and the data's hash) and every file
  the run wrote (:class:`trajcert.store.RunDir`); ``--resume`` continues only the same run, and
  ``--force`` deletes only the listed files.

Every random stream is a ``torch.Generator`` seeded with ``trajcert.seeds.derive_seed(config seed, cell identity)``
(not from the order of computation), so an interrupted and resumed run gives the same numbers as
an uninterrupted one. Evaluation uses common random numbers: all cells of one table row (one
model and setting; every d_max, both protocols) share one evaluation seed, so for each scene the
same smoothing noise and base-model samples are drawn on the clean and on the attacked past.

Where things are: :mod:`~trajcert.studies.grid_config` (the config's schema, reading and writing it),
:mod:`~trajcert.studies.grid_cells` (table rows and cells), :mod:`~trajcert.studies.grid_compute`
(the models, attacks and metrics of a cell, and the backend tasks), :mod:`~trajcert.studies.grid_tables`
(the results file and the tables); this module: the run folder and the loop over the cells
(:class:`Experiment`, :func:`run_experiment`). The grid's public names are importable from here.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from trajcert import config
from trajcert.store import RunDir, scenes_hash
from trajcert.studies.grid_cells import Cell, Setting, cells, settings
from trajcert.studies.grid_compute import (
    GridComputation,
    GridShared,
    grid_attack_task,
    grid_cell_task,
    load_data,
)
from trajcert.studies.grid_config import (
    SCHEMA,
    ExperimentError,
    dump_toml,
    fingerprint_config,
    load_config,
    resolve_config,
)
from trajcert.studies.grid_tables import (
    RESULT_FIELDS,
    CellResult,
    cv_baseline,
    read_results,
    render_table,
    results_csv,
    row_key,
)
from trajcert.studies.study_units import study_units

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

# the grid's public names, importable from here (they live in the grid_* modules)
__all__ = [
    "RESULT_FIELDS",
    "SCHEMA",
    "Cell",
    "CellResult",
    "Experiment",
    "ExperimentError",
    "Setting",
    "cells",
    "dump_toml",
    "load_config",
    "read_results",
    "render_table",
    "resolve_config",
    "results_csv",
    "row_key",
    "run_experiment",
    "settings",
]


#: files an experiment writes at the top of OUT; a folder holding any of them without a manifest is
#: refused unless --force
EXPERIMENT_OUTPUTS = (
    "results.jsonl",
    "results.csv",
    "config.toml",
    "log.txt",
    "table_transfer.md",
    "table_adaptive.md",
    "table_transfer.tex",
    "table_adaptive.tex",
)


class Experiment(GridComputation):
    """The grid runner. ``Experiment(config, out).run()`` computes every missing cell.

    ``config``: a resolved config (:func:`load_config`). ``out``: the output folder (created), a
    :class:`trajcert.store.RunDir` whose fingerprint is the config and the data's hash.
    ``resume`` (default): continue the run in ``out`` when it has the same fingerprint
    (:class:`trajcert.store.RunMismatchError` naming the keys otherwise; an empty ``out`` starts
    fresh); ``resume=False``: refuse a folder holding a run unless ``force``, which deletes the
    files that run wrote (and nothing else). ``progress``: tqdm bars per stage. The folder is
    locked until :meth:`close` (``with Experiment(...) as ex``).
    """

    def __init__(
        self,
        config: dict,
        out: str | os.PathLike,
        *,
        resume: bool = True,
        force: bool = False,
        progress: bool = True,
    ) -> None:
        super().__init__(resolve_config(config), progress=progress)
        self.out = Path(out)
        self._prepare(resume, force)

    # ------------------------------------------------------------------ output folder
    def _prepare(self, resume: bool, force: bool) -> None:
        cfg_path = self.out / "config.toml"
        if resume and not force and cfg_path.is_file():  # the clearest message: the config's own keys
            try:
                previous = resolve_config(tomllib.loads(cfg_path.read_text()))
            except (tomllib.TOMLDecodeError, ExperimentError) as exc:
                raise ExperimentError(
                    f"{cfg_path} is not a valid experiment config ({exc}); "
                    "use --force to replace the run, or another --out"
                ) from None
            diff = config.diff(previous, self.config)
            if diff:
                raise ExperimentError(
                    f"{self.out} holds a run with a different config (first differences: "
                    f"{'; '.join(diff[:5])}); use --force to replace it, or another --out"
                )
        train, test, self._full_train = load_data(self.config)
        self._data = (train, test)
        fp: dict[str, Any] = {
            "command": "experiment",
            "config": fingerprint_config(self.config),
            "data": {"train_sha256": scenes_hash(train), "test_sha256": scenes_hash(test)},
        }
        from trajectories.predictors import REGISTRY

        pretrained = {
            name: self.model(name, "base") for name in self.config["models"]["names"] if name not in REGISTRY
        }
        if pretrained:  # checkpoint folders and users' factories: identified by their files and parameters
            from trajcert.studies.inputs import model_identity

            fp["models"] = {name: model_identity(name, m) for name, m in pretrained.items()}
        self.run_dir = RunDir(
            self.out, fp, kind="experiment", resume=resume, force=force, outputs=EXPERIMENT_OUTPUTS
        )
        try:
            self.run_dir.write_text("config.toml", dump_toml(fingerprint_config(self.config)))
            self.results = self.run_dir.jsonl("results.jsonl", kind="experiment-results")
        except BaseException:
            self.run_dir.abort()
            raise
        self.results_path = self.out / "results.csv"
        self.rows = [dict(r) for r in self.results.records]
        self.log(
            f"data {self.config['data']['name']} split={self.config['data']['split']}: "
            f"{train.B} training scenes, {test.B} evaluation scenes. {study_units(test).sentence()}"
        )

    def close(self) -> None:
        """Close the results file and release the folder's lock."""
        if getattr(self, "run_dir", None) is not None:
            self.results.close()
            self.run_dir.close()
            self.run_dir = None

    def __enter__(self) -> Experiment:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ the loop
    def run(
        self, max_cells: int | None = None, backend: Any = None, cells_per_task: int = 1
    ) -> dict[str, int]:
        """Compute every cell not yet in ``results.jsonl``; returns counters of what was done.

        ``max_cells``: stop after computing that many new cells (a deliberate interruption,
        used by the tests; the run is resumable like a killed one). ``backend``
        (:mod:`trajcert.backends`; None or serial: this process) computes the missing attack chunks
        and then the cells as tasks (``cells_per_task`` cells each): :meth:`run_tasks`.
        """
        done = {row_key(r) for r in self.rows}
        todo = [c for c in cells(self.config) if c.key not in done]
        self.stats["cells_skipped"] = len(cells(self.config)) - len(todo)
        self.write_tables()
        if backend is not None and getattr(backend, "name", "serial") != "serial":
            return self.run_tasks(
                todo[:max_cells] if max_cells is not None else todo, backend, cells_per_task
            )
        bar = self._bar(todo, desc="cells", unit="cell")
        for cell in bar:
            if max_cells is not None and self.stats["cells_computed"] >= max_cells:
                break
            row = self.evaluate(cell)
            self.results.append(row.as_row())
            self.rows.append(dict(self.results.records[-1]))  # as read back on resume
            self.stats["cells_computed"] += 1
            self.log(
                f"cell {cell.protocol} {cell.model} {cell.setting.tag} d_max={cell.d_max:g}: "
                f"ADE {row.ade:.4f} ({row.seconds:.1f} s)"
            )
            self.write_tables()
        self.log("stats " + " ".join(f"{k}={v}" for k, v in self.stats.items()))
        return dict(self.stats)

    def run_tasks(self, todo: list[Cell], backend: Any, cells_per_task: int = 1) -> dict[str, int]:
        """Compute the cells ``todo`` on ``backend`` (this process stays the only writer of the folder).

        1. The models the cells need are trained (or loaded) here, as in the serial run.
        2. The missing attack chunks are tasks (one chunk each; the seeds of :meth:`attack_chunk`);
           each is saved here as it comes back.
        3. The cells are tasks of ``cells_per_task`` cells (the evaluation seeds of
           :meth:`scene_metrics`); each row is appended as it comes back, and ``results.jsonl`` is put
           in the grid's cell order at the end, so the rows are those of the serial run (but for the
           measured ``seconds``). The models and the attacks reach the workers through the backend's
           shared object (Ray: the object store), never through files.
        A failed task is reported (naming its cells or chunks) after the others are written.
        """
        from trajcert.backends import TaskFailure, raise_failures, split_tasks

        _, test = self.data
        bs = self.config["attack"]["batch_size"]
        attacks: dict[tuple[str, Setting, float], None] = {}
        for cell in todo:
            self.model(cell.model, cell.setting.train_tag)
            if cell.d_max > 0:
                attacked = cell.setting if cell.attacked_tag != "base" else Setting("none")
                self.model(cell.model, attacked.train_tag if attacked.smoothing != "none" else "base")
                attacks[(cell.model, attacked, float(cell.d_max))] = None
        a_max = self.a_max if attacks and "a_max" not in self.config["attack"]["options"] else None
        jobs = []
        for name, attacked, d_max in attacks:
            directory = (
                self.out
                / "attacks"
                / name
                / ("base" if attacked.smoothing == "none" else attacked.tag)
                / f"d{d_max:g}"
            )
            for start in range(0, test.B, bs):
                path = directory / f"{start:06d}.npz"
                if path.exists():
                    with np.load(path, allow_pickle=False) as z:
                        if z["target_past"].shape[0] == min(start + bs, test.B) - start:
                            continue
                jobs.append((name, attacked, d_max, start, path))
        failures: list[TaskFailure] = []
        shared = GridShared(self.config, dict(self._models), test, a_max, {})
        tasks = split_tasks([job[:4] for job in jobs], 1)
        for task_id, result in backend.map_tasks(
            grid_attack_task, tasks, shared=shared, progress=self.progress, desc="attack chunks"
        ):
            if isinstance(result, TaskFailure):
                failures.append(result)
                continue
            path = jobs[int(task_id)][4]  # type: ignore[call-overload]
            path.parent.mkdir(parents=True, exist_ok=True)
            with self.run_dir.staged(str(path.relative_to(self.out))) as tmp:
                np.savez(tmp, **result[0])
            self.stats["attack_chunks_computed"] += 1
        raise_failures(failures, f"experiment {self.out}: attack chunks")
        if jobs:
            self.log(
                f"attacks: {len(jobs)} chunk(s) of <= {bs} scenes on {getattr(backend, 'name', backend)}"
            )
        merged = {key: self.attack(*key) for key in attacks}  # loaded from the files just written
        shared = GridShared(
            self.config,
            dict(self._models),
            test,
            a_max,
            {(n, s.tag, d): v for (n, s, d), v in merged.items()},
        )
        order = [c.key for c in cells(self.config)]
        for _, result in backend.map_tasks(
            grid_cell_task,
            split_tasks(todo, cells_per_task),
            shared=shared,
            progress=self.progress,
            desc="cells",
        ):
            if isinstance(result, TaskFailure):
                failures.append(result)
                continue
            for row in result:
                self.results.append(row)
                self.rows.append(dict(self.results.records[-1]))  # as read back on resume
                self.stats["cells_computed"] += 1
                self.log(
                    f"cell {row['protocol']} {row['model']} d_max={row['d_max']:g}: ADE {row['ade']:.4f} "
                    f"({row['seconds']:.1f} s, on {getattr(backend, 'name', backend)})"
                )
                self.write_tables()  # kept up to date as in the serial loop
        self.results.reorder(row_key, order)
        self.rows = [dict(r) for r in self.results.records]
        self.write_tables()
        raise_failures(failures, f"experiment {self.out}: cells")
        self.log("stats " + " ".join(f"{k}={v}" for k, v in self.stats.items()))
        return dict(self.stats)

    def write_tables(self) -> None:
        """(Re)write ``results.csv`` and ``table_{protocol}.{md,tex}`` (atomically) from the rows so far."""
        n = self._data[1].B if self._data is not None else (self.rows[0]["n_scenes"] if self.rows else None)
        if self._baseline is None and self._data is not None:
            test = self._data[1]  # its independent units, stationary share and constant-velocity baseline
            self._baseline = f"{study_units(test).sentence()} {cv_baseline(test)}"
        self.run_dir.write_text("results.csv", results_csv(self.rows))
        for protocol in self.config["grid"]["protocols"]:
            for fmt in ("md", "tex"):
                table = render_table(
                    self.rows, self.config, protocol, fmt, n_scenes=n, baseline=self._baseline
                )
                self.run_dir.write_text(f"table_{protocol}.{fmt}", table)


def run_experiment(
    config: str | os.PathLike | dict,
    out: str | os.PathLike,
    *,
    resume: bool = True,
    force: bool = False,
    progress: bool = True,
    overrides: dict[str, Any] | None = None,
    max_cells: int | None = None,
    backend: Any = None,
    cells_per_task: int = 1,
) -> dict[str, int]:
    """Load ``config`` (name, file or dict; dotted ``overrides``) and run the grid into ``out`` (on
    ``backend``, :meth:`Experiment.run`)."""
    cfg = load_config(config, overrides)
    with Experiment(cfg, out, resume=resume, force=force, progress=progress) as experiment:
        return experiment.run(max_cells=max_cells, backend=backend, cells_per_task=cells_per_task)
