"""The deployment audit: attacks, certificates, the variance proxy and a gate, in one report.

:func:`run_audit` works through the audited scenes in chunks of ``report.chunk_scenes``; each
chunk's results (attacked pasts, ADEs, whitened norms, certificate records, inside-the-certificate
flags, variance proxies) are appended as one JSON line to ``OUT/work/chunks.jsonl`` as soon as
the chunk is done. Every chunk is seeded from ``(seed, its first scene id)`` alone, so an
interrupted audit rerun with ``resume=True`` computes only the missing chunks and writes the same
report, byte for byte, as an uninterrupted one.

Per chunk and per smoothing setting ``<noise>-<sigma>`` (``pos``: position noise; ``ctrl``:
double-integrator control noise with a noisy initial state, full rank):

* clean: ADE of the base model and of the smoothed model (``index_mean`` of ``n_eval`` draws);
* transfer: the control-action attack computed on the base model at each ``d_max``, evaluated
  on the smoothed model (the seed study's protocol);
* adaptive: the control-action attack on the smoothed model itself (EOT over its draws);
* PGD: the whitened-L2 PGD on the smoothed model at the certificate radius ``pgd_radius``;
* statistic-PGD (percentile and bounded-mean certificates): :class:`attacks.StatisticPGD`, aimed at
  the certificate itself, pushing the certified statistic out of its box at the smallest grid radius
  >= ``pgd_radius`` (``attack.statistic_pgd_steps = 0``: not run);
* a percentile (or bounded-mean / alpha-trimming) certificate per scene over the radius grid, and
  for every attack whether the re-estimated smoothed output lies inside it (certify.empirical);
* the variance proxy u(x) (DESIGN 7) on clean and attacked inputs;
* a percentile certificate at the inputs of the transfer and adaptive attacks at the largest d_max
  and of the PGD and statistic-PGD (the robust conformal tube R(x') of DESIGN 6.7 is built on them).

The report stage (:mod:`trajcert.studies.audit_derive`) adds, from these records: the paired
worst-of-attacks comparison with no smoothing, the certificate's tightness against the strongest
attack, the certified tubes and collision checks against the ego's recorded future, split-conformal
and robust-tube coverage of the true future (calibrated on held-out scenes of other groups than the
audited ones, :func:`trajcert.studies.audit_guarantees.conformal_split`), the variance proxy on
``proxy.n_draws`` >= 100 draws, and the findings in plain words that open the report.

Where things are: :mod:`~trajcert.studies.audit_config` (the config and the gate's schema),
:mod:`~trajcert.studies.audit_setup` (data, model, each setting's noise and denoiser),
:mod:`~trajcert.studies.audit_defaults` (the data-derived defaults), :mod:`~trajcert.studies.audit_chunk`
(one chunk's attacks and certificates; the backend task), :mod:`~trajcert.studies.audit_records`
(the chunk records read back), :mod:`~trajcert.studies.audit_derive` and
:mod:`~trajcert.studies.audit_guarantees` (the report stage), :mod:`~trajcert.studies.audit_gate` (the
gate), :mod:`~trajcert.studies.audit_tables` and :mod:`~trajcert.studies.audit_figures` (the report's
tables and figures); this module: the driver (:func:`run_audit`: the run folder, the chunks, the report).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from trajcert.seeds import derive_seed
from trajcert.store import RunDir, dumps, file_hash, fingerprint, scenes_hash
from trajcert.studies.audit_config import fingerprint_config, gate_entries, reestimate_draws, to_toml
from trajcert.studies.audit_defaults import derive_audit_defaults
from trajcert.studies.audit_figures import report_figures
from trajcert.studies.audit_gate import evaluate_gate
from trajcert.studies.audit_records import AuditData, GateRow
from trajcert.studies.audit_setup import load_audit_data, prepare_model, prepare_models, train_missing
from trajcert.studies.audit_tables import summaries
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = [
    "AUDIT_OUTPUTS",
    "AuditData",
    "AuditOutcome",
    "GateRow",
    "audit_fingerprint",
    "audit_split",
    "audited_and_calibration",
    "run_audit",
]


@dataclass
class AuditOutcome:
    """What an audit produced: the summary, the gate verdicts and where the report is."""

    summary: dict[str, Any]
    gate: list[GateRow]
    out_dir: Path
    computed_chunks: int
    resumed_chunks: int
    findings: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return all(g.passed for g in self.gate)

    @property
    def exit_code(self) -> int:
        return 0 if self.passed else 1


# ------------------------------------------------------------------------------------ driver
def run_audit(
    cfg: dict[str, Any],
    out_dir: str | Path = "audit-report",
    *,
    model_dir: str | Path | None = None,
    resume: bool = False,
    force: bool = False,
    progress: bool = True,
    log: Callable[[str], None] = print,
    stop_after: int | None = None,
    backend: Any = None,
    chunks_per_task: int = 1,
) -> AuditOutcome:
    """Run the audit described by a validated config (see :mod:`trajcert.studies.audit_config`).

    Writes ``OUT/report.html``, ``summary.json``, ``certificates.jsonl`` (one line per scene and
    setting), the figures as PNG, ``config.toml`` (the exact configuration) and
    ``work/chunks.jsonl`` (the resumable per-chunk results), each file atomically, through a
    :class:`trajcert.store.RunDir`: ``OUT/manifest.jsonl`` holds :func:`audit_fingerprint` and
    names every file written. ``resume`` continues only an audit with the same fingerprint (the
    config, the model file's hash, the data); a folder holding an audit is refused without
    ``resume`` or ``force``; ``force`` deletes only the files the earlier audit wrote.
    ``config.toml`` is written only after the fingerprint was checked. ``stop_after`` (tests):
    raise KeyboardInterrupt after that many newly computed chunks, as a Ctrl-C would.
    ``backend`` (:mod:`trajcert.backends`; default serial) computes the chunks in tasks of
    ``chunks_per_task`` chunks; this process alone writes the run folder, and ``work/chunks.jsonl``
    ends in chunk order, so every backend gives the same files.
    """
    out = Path(out_dir)
    config_text = to_toml(fingerprint_config(cfg))
    if hasattr(backend, "start"):  # local workers: started now, importing while the data loads
        backend.start(["trajcert.studies.audit_chunk", "trajcert.studies.audit_setup"])
    train, held_out = load_audit_data(cfg)
    if held_out.scene_id is None:
        import dataclasses

        held_out = dataclasses.replace(held_out, scene_id=torch.arange(held_out.B))
    test, calibration, selection = audit_split(held_out, cfg)
    loaded = None if model_dir is None else prepare_model(cfg, train, model_dir, progress=progress, log=log)
    if loaded is not None:  # refused before the run folder is touched: never truncated
        from trajectories.predictors import check_horizon

        check_horizon(loaded[0], test, f"--model {model_dir}")
    fp = audit_fingerprint(
        cfg, model_dir, train, test, calibration, None if loaded is None else loaded[0], selection
    )
    with RunDir(out, fp, kind="audit", resume=resume, force=force, outputs=AUDIT_OUTPUTS) as run:
        run.write_text("config.toml", config_text)  # only now: the run in OUT (if any) is this one
        if loaded is None:  # the on-the-fly models side by side (a no-op when cached)
            train_missing(cfg, train, model_dir, backend, progress=progress, log=log)
        base = loaded or prepare_model(cfg, train, model_dir, progress=progress, log=log)
        base[0].eval()
        models, descs = prepare_models(cfg, train, model_dir, base, progress=progress, log=log)
        cfg = {**cfg, "derived": derive_audit_defaults(cfg, train, models)}  # read by the chunks
        log(_loaded_line(cfg, train, held_out, test))
        sel_cfg = None
        if selection is not None:  # the recommendation's own scenes (audit_select)
            from trajcert.studies.audit_select import selection_config

            sel_cfg = selection_config(cfg)
        done, picked, calibrations, computed, resumed = _chunks(
            run,
            models,
            test,
            cfg,
            progress,
            stop_after,
            backend,
            chunks_per_task,
            selection=(selection, sel_cfg) if selection is not None and sel_cfg is not None else None,
            calibration=calibration,
        )
        choice = None
        if selection is not None and sel_cfg is not None and picked is not None:
            from trajcert.studies.audit_select import choose

            choice = choose([picked[i] for i in sorted(picked)], sel_cfg, models, selection)
            log(f"audit: recommended setting chosen on {selection.B} selection scenes: {choice.setting}")
        used = _configs_used(cfg, model_dir)
        return _report(
            run,
            done,
            models,
            descs,
            test,
            calibration,
            cfg,
            used,
            computed,
            resumed,
            progress,
            log,
            choice,
            calibrations,
        )


def audit_split(held_out: Scenes, cfg: dict[str, Any]) -> tuple[Scenes, Scenes | None, Scenes | None]:
    """``(audited, calibration, selection)``: :func:`audited_and_calibration`, and
    ``gate_options.selection_scenes`` of the remaining held-out scenes (neither audited nor
    calibrated on; spread over groups and tracks, windows of an audited track left out) that the
    recommended setting is chosen on (:mod:`trajcert.studies.audit_select`); selection is None with
    one setting, ``selection_scenes = 0``, or fewer than 2 such scenes (the choice is then made on
    the audited scenes, and the headline says so)."""
    import numpy as np

    from trajcert.studies.audit_config import settings_of
    from trajcert.studies.audit_guarantees import spread_selection, track_keys

    audited, calibration = audited_and_calibration(held_out, cfg)
    k = cfg["gate_options"].get("selection_scenes", 0)
    if k <= 0 or len(settings_of(cfg)) < 2 or held_out.scene_id is None or audited.scene_id is None:
        return audited, calibration, None
    used = [audited.scene_id.cpu().numpy()]
    if calibration is not None and calibration.scene_id is not None:
        used.append(calibration.scene_id.cpu().numpy())
    free = ~np.isin(held_out.scene_id.cpu().numpy(), np.concatenate(used))
    keys = track_keys(held_out)
    if keys is not None:  # a window next to an audited or calibration one is no independent choice
        parts = [p for p in (audited, calibration) if p is not None]
        taken = [k for k in (track_keys(p) for p in parts) if k is not None]
        if taken:
            free &= ~np.isin(keys, np.concatenate(taken))
    if int(free.sum()) < 2:
        return audited, calibration, None
    rest = held_out[torch.as_tensor(np.flatnonzero(free))]
    return audited, calibration, spread_selection(rest, k, derive_seed(cfg["seed"], "selection-scenes"))


def audited_and_calibration(held_out: Scenes, cfg: dict[str, Any]) -> tuple[Scenes, Scenes | None]:
    """``(audited, calibration)``: the held-out scenes split by group or by track (``conformal.split``,
    :func:`trajcert.studies.audit_guarantees.conformal_split`, seeded by the audit's seed);
    ``data.max_scenes`` of the one part are audited and ``conformal.calibration_scenes`` of the other
    calibrate the conformal regions (None when fewer than 2 scenes remain for it), each chosen
    spread over the groups and their tracks (:func:`~trajcert.studies.audit_guarantees.spread_selection`:
    not the first windows, which come from few tracks 0.1 s apart)."""
    from trajcert.studies.audit_guarantees import conformal_split, spread_selection

    k = cfg["data"]["max_scenes"]
    if held_out.B < 3:
        return spread_selection(held_out, k, derive_seed(cfg["seed"], "audited-scenes")), None
    calibration, rest = conformal_split(
        held_out, derive_seed(cfg["seed"], "calibration-split"), by=cfg["conformal"]["split"]
    )
    calibration = spread_selection(
        calibration, cfg["conformal"]["calibration_scenes"], derive_seed(cfg["seed"], "calibration-scenes")
    )
    audited = spread_selection(rest, k, derive_seed(cfg["seed"], "audited-scenes"))
    return audited, (calibration if calibration.B >= 2 else None)


def _loaded_line(cfg: dict[str, Any], train: Scenes, held_out: Scenes, audited: Scenes) -> str:
    """What the audit runs on, for stderr (every command says it): the windows, the share of
    stationary targets (< 0.5 m/s over the observed past: the loader's speed, else the past's net
    displacement over its duration, :func:`trajectories.datasets.summary.target_speed`) and the
    attack's a_max with its source, the number ``trajcert attack`` derives on the same split."""
    import numpy as np

    from trajectories.datasets.summary import target_speed

    text = f"audit: {train.B} training and {held_out.B} held-out windows, {audited.B} audited"
    v = np.concatenate([target_speed(train), target_speed(held_out)])
    if v.size:
        text += f"; stationary targets (< 0.5 m/s over the observed past): {int((v < 0.5).sum())} ({np.mean(v < 0.5):.0%})"
    d = cfg["derived"]
    source = "attack.a_max" if d["a_max_source"] == "config" else f"the training split's {train.B} windows"
    return text + f"; attack a_max = {d['a_max']:.4f} m/s^2 (from {source})"


def _footprints_summary(test: Scenes, cfg: dict[str, Any]) -> Any:
    """The collision checks' footprints for summary.json: per kind of road user the egos, targets,
    median length and width (m) and how many sizes came from the table (``tubes.footprint``), or
    the discs' radii."""
    from trajcert.studies.audit_guarantees import collision_footprints

    fp = (
        collision_footprints(test, cfg["tubes"]["footprint"], cfg["tubes"]["target_heading"])
        if test.ego is not None
        else None
    )
    if fp is None:
        return {"discs": {"r_ego": cfg["tubes"]["r_ego"], "r_tar": cfg["tubes"]["r_tar"]}}
    return fp["per_kind"]


def _configs_used(cfg: dict[str, Any], model_dir: str | Path | None) -> tuple[str, dict[str, str]]:
    """The configuration text shown in the report and further configurations actually used: with a
    loaded model, its own training configuration (``config.json``) instead of the ``[model]`` section."""
    from trajectories.training import CONFIG_FILE

    cfg = fingerprint_config(cfg)
    if model_dir is None:
        return to_toml(cfg), {}
    shown = to_toml({k: v for k, v in cfg.items() if k != "model"})
    if not Path(model_dir).is_dir():
        return shown, {}
    own = (Path(model_dir) / CONFIG_FILE).read_text(encoding="utf-8")
    return shown, {
        f"The loaded model's own training configuration ({Path(model_dir) / CONFIG_FILE}; the audit "
        "config's [model] section was not used)": own
    }


#: what an audit writes (besides the figures); a folder holding any of them without a manifest is
#: refused unless --force
AUDIT_OUTPUTS = (
    "report.html",
    "summary.json",
    "certificates.jsonl",
    "config.toml",
    "work/chunks.jsonl",
    "work/selection.jsonl",
    "work/config.toml",
)
#: the selection scenes' chunk records (the recommendation's own scenes, audit_select)
SELECTION_FILE = "work/selection.jsonl"


def audit_fingerprint(
    cfg: dict[str, Any],
    model_dir: str | Path | None,
    train: Scenes,
    test: Scenes,
    calibration: Scenes | None = None,
    model_obj: Any = None,
    selection: Scenes | None = None,
) -> dict[str, Any]:
    """The audit's run fingerprint: the whole validated config (but the model cache folder), the
    model (its checkpoint files' SHA-256, or "trained on the fly" from the config) and the data
    (name, split, hashes of the training, the audited, the conformal calibration and the
    recommendation's selection scenes)."""
    from trajectories.training import CONFIG_FILE, MODEL_FILE

    config = {**fingerprint_config(cfg), "model": {k: v for k, v in cfg["model"].items() if k != "cache_dir"}}
    if model_dir is None:
        model: dict[str, Any] = {"trained_on_the_fly": dict(config["model"])}
    elif not Path(model_dir).is_dir():  # a built-in model or MODULE:FACTORY: its config and parameters
        from trajcert.studies.inputs import model_identity

        model = model_identity(str(model_dir), model_obj)
    else:
        model = {
            "model_sha256": file_hash(Path(model_dir) / MODEL_FILE),
            "config_sha256": file_hash(Path(model_dir) / CONFIG_FILE),
        }
    data = {
        "name": cfg["data"]["name"],
        "split": cfg["data"]["split"],
        "train_sha256": scenes_hash(train),
        "audited_sha256": scenes_hash(test),
    }
    if calibration is not None:
        data["calibration_sha256"] = scenes_hash(calibration)
    if selection is not None:
        data["selection_sha256"] = scenes_hash(selection)
    check = {"n_reestimate": reestimate_draws(cfg), "screen_draws": cfg["certificate"]["n"]}
    return fingerprint({"command": "audit", "config": config, "check": check, "model": model, "data": data})


def _chunks(
    run: RunDir,
    models: dict[str, Predictor],
    test: Scenes,
    cfg: dict[str, Any],
    progress: bool,
    stop_after: int | None,
    backend: Any = None,
    chunks_per_task: int = 1,
    selection: tuple[Scenes, dict[str, Any]] | None = None,
    calibration: Scenes | None = None,
) -> tuple[dict[int, dict[str, Any]], dict[int, dict[str, Any]] | None, dict[str, Any], int, int]:
    """Compute, on ``backend`` (default serial) and in one map so that its workers share them out,
    the chunks missing from ``work/chunks.jsonl`` (tasks of ``chunks_per_task`` chunks), those of
    the selection scenes missing from :data:`SELECTION_FILE` (``selection``: the scenes and their
    config) and each conformal setting's calibration on ``calibration`` (kept in memory: the report
    reads it; recomputed on resume). Returns (chunk index -> record, the selection's (None without
    it), setting -> calibration, computed, resumed): computed and resumed count the audited chunks.
    Records are appended as tasks finish and each file is put in chunk order at the end; failed
    tasks are reported (naming their chunks) after the others are written."""
    import contextlib
    import dataclasses

    from trajcert.backends import SerialBackend, Task, TaskFailure, raise_failures, split_tasks
    from trajcert.studies.audit_chunk import CALIBRATION_TASK, SELECTION_TASK, AuditShared, audit_chunk_task
    from trajcert.studies.audit_setup import conformal_settings

    size = cfg["report"]["chunk_scenes"]
    starts = list(range(0, test.B, size))
    sel_starts = [] if selection is None else list(range(0, selection[0].B, size))
    computed = 0
    with contextlib.ExitStack() as stack:
        chunks = stack.enter_context(run.jsonl("work/chunks.jsonl", kind="audit-chunks"))
        sel = (
            None if selection is None else stack.enter_context(run.jsonl(SELECTION_FILE, kind="audit-chunks"))
        )
        done: dict[int, dict[str, Any]] = {int(r["chunk"]): r for r in chunks.records}
        sel_done: dict[int, dict[str, Any]] = {} if sel is None else {int(r["chunk"]): r for r in sel.records}
        resumed = len(done)
        tasks = split_tasks([i for i in range(len(starts)) if i not in done], chunks_per_task)
        what: dict[Any, str] = {t.task_id: "chunks" for t in tasks}
        for t in split_tasks([i for i in range(len(sel_starts)) if i not in sel_done], chunks_per_task):
            tasks.append(Task(("selection", t.task_id), t.items, (SELECTION_TASK, t.payload)))
            what[tasks[-1].task_id] = "selection"
        if calibration is not None and calibration.B >= 2:
            for name in conformal_settings(cfg):
                tasks.append(Task(("calibration", name), (name,), (CALIBRATION_TASK, name)))
                what[tasks[-1].task_id] = "calibration"
        failures: list[TaskFailure] = []
        calibrations: dict[str, Any] = {}
        shared = AuditShared(
            models,
            test,
            cfg,
            size,
            None if selection is None else selection[0],
            None if selection is None else selection[1],
            calibration,
        )
        results = (backend or SerialBackend()).map_tasks(
            audit_chunk_task,
            tasks,
            shared=shared,
            progress=progress,
            desc="audit: attacks + certificates",
            initial=-(-resumed // chunks_per_task),
        )
        try:
            for task_id, result in results:
                kind = what[task_id]
                if isinstance(result, TaskFailure):
                    if kind != "chunks":  # the selection's chunks, a setting's calibration
                        result = dataclasses.replace(result, items=tuple(f"{kind} {i}" for i in result.items))
                    failures.append(result)
                    continue
                if kind == "calibration":
                    calibrations[str(task_id[1])] = result  # type: ignore[index]
                    continue
                target, store = (chunks, done) if kind == "chunks" else (sel, sel_done)
                assert target is not None
                for record in result:
                    target.append(record)
                    store[int(record["chunk"])] = target.records[
                        -1
                    ]  # as read back on resume: one representation
                    computed += kind == "chunks"
                if stop_after is not None and computed >= stop_after:
                    raise KeyboardInterrupt(f"stop_after={stop_after} chunks (test hook)")
        finally:
            results.close()  # a Ctrl-C: the progress bar closes and unfinished tasks are cancelled
        chunks.reorder(lambda r: int(r["chunk"]), list(range(len(starts))))
        if sel is not None:
            sel.reorder(lambda r: int(r["chunk"]), list(range(len(sel_starts))))
        raise_failures(
            [
                f
                if not isinstance(f.task_id, int)
                else dataclasses.replace(
                    f, items=tuple(f"chunk {i} (scenes from row {starts[i]})" for i in f.items)
                )
                for f in failures
            ],
            f"audit {run.path}",
        )
    picked = None if selection is None else {i: sel_done[i] for i in range(len(sel_starts))}
    return {i: done[i] for i in range(len(starts))}, picked, calibrations, computed, resumed


def _report(
    run: RunDir,
    done: dict[int, dict[str, Any]],
    models: dict[str, Predictor],
    descs: dict[str, str],
    test: Scenes,
    calibration: Scenes | None,
    cfg: dict[str, Any],
    used: tuple[str, dict[str, str]],
    computed: int,
    resumed: int,
    progress: bool,
    log: Callable[[str], None] = print,
    choice: Any = None,
    calibrations: dict[str, Any] | None = None,
) -> AuditOutcome:
    """Derived results, gate, findings, summary, figures and report from the chunk records, each file
    written atomically; figures an earlier report of this run wrote and this one did not are removed
    (only files the run's manifest lists)."""
    import io

    from trajcert.report.glossary import glossary
    from trajcert.report.headline import RECOMMEND_PREFIX
    from trajcert.report.html import figure_to_png_bytes, write_report
    from trajcert.studies.audit_baseline import cv_comparisons, data_scales
    from trajcert.studies.audit_derive import derive, derived_tables
    from trajcert.studies.audit_findings import audit_findings, describe_setting
    from trajcert.studies.audit_planner import planner_report
    from trajcert.studies.audit_recommend import recommend
    from trajcert.studies.audit_threat import threat_rows, threat_statements, threat_summary
    from trajcert.studies.study_units import study_units

    out = run.path
    chunks = [done[i] for i in sorted(done)]
    data = AuditData.from_chunks(chunks)
    if len(data.scene_ids) == test.B:  # the chunks cover the audited scenes in order
        from trajcert.studies.audit_guarantees import independent_groups

        data.groups = independent_groups(test)
        data.scale = data_scales(test)
    with tqdm(total=4, desc="audit: report", disable=not progress) as bar:
        derived = derive(data, chunks, cfg, models, test, calibration, calibrations=calibrations)
        bar.update(1)
        rec = recommend(data, cfg, derived, None if choice is None else choice.setting)
        gate = evaluate_gate(data, cfg, derived, rec.setting)
        baseline = cv_comparisons(data, test, data.groups)
        words = {
            name: describe_setting(cfg, name, descs[name].split(", cached at")[0]) for name in data.settings
        }
        threats = {n: s.threat for n, s in data.settings.items()}
        future = test.target_future.detach().double().cpu().numpy()
        statements = threat_statements(threats, future)
        planner = planner_report(cfg, test, calibration, models[rec.setting], rec.setting, log)
        findings = audit_findings(
            data,
            derived,
            cfg,
            gate,
            gate_entries(cfg),
            rec,
            baseline,
            words,
            statements,
            planner=planner["text"],
            choice=choice,
        )
        summary, tables = summaries(data, cfg)
        tables.update(derived_tables(derived, cfg, {n: s.certificate for n, s in data.settings.items()}))
        if any(t is not None for t in threats.values()):
            tables["Threat sets: the certified ADE bound for every perturbation in the set"] = threat_rows(
                threats, future
            )
        if planner["rows"]:
            tables[f"A planner in the loop ({rec.setting}): closed-loop episodes per variant"] = planner[
                "rows"
            ]
        # the cache path is left out of the report so that reruns and resumed runs match byte for byte
        summary["model"] = descs["base"].split(", cached at")[0]
        for name, desc in descs.items():
            if desc != descs["base"]:
                summary[f"model of {name}"] = desc.split(", cached at")[0]
        summary["data"] = (
            f"{cfg['data']['name']} (split {cfg['data']['split']}, {test.B} held-out scenes from "
            f"{data.n_groups()} independent units (tracks, or scenes without tracks), spread over the "
            + (
                "groups not used for calibration)"
                if cfg["conformal"]["split"] == "group"
                else "tracks not used for calibration (conformal.split = scene))"
            )
        )
        summary["independent units of the audited scenes (tracks)"] = data.n_groups()
        units = study_units(test)  # issue 20 item 5: every command reports the stationary share
        summary["stationary targets of the audited scenes (< 0.5 m/s over the observed past)"] = (
            f"{units.stationary} of {units.scenes} ({units.stationary / max(units.scenes, 1):.0%})"
        )
        summary["collision footprints"] = _footprints_summary(test, cfg)
        summary["conformal calibration scenes"] = 0 if calibration is None else calibration.B
        summary["certificate"] = (
            f"{cfg['certificate']['method']}, n={cfg['certificate']['n']}, "
            f"alpha={cfg['certificate']['alpha']}, band={cfg['certificate']['band']}"
        )
        summary["recommended setting"] = rec.setting
        summary["gate verdict"] = "PASS" if all(g.passed for g in gate) else "FAIL"
        figs, caps, worst = report_figures(data, cfg, test, models, derived)
        bar.update(1)
        # each figure rendered once: the same PNG bytes go to its file and into the report (the
        # report's own rendering of a Figure is the same call at the same dpi)
        pngs = {name: figure_to_png_bytes(fig, dpi=110) for name, fig in figs.items()}
        by_figure = {id(figs[name]): png for name, png in pngs.items()}
        worst = [{**w, "figure": by_figure.get(id(w["figure"]), w["figure"])} for w in worst]
        written = set()
        for name, png in pngs.items():
            run.write_bytes(f"{name}.png", png)
            written.add(f"{name}.png")
        _remove_stale_figures(run, written)
        bar.update(1)
        certs = io.StringIO()
        for s in data.settings.values():
            s.certificate.to_jsonl(certs)
        run.write_text("certificates.jsonl", certs.getvalue())
        run.write_text(
            "summary.json",
            dumps(
                {
                    "findings": findings,
                    "headline": next((f for f in findings if f.startswith(RECOMMEND_PREFIX)), ""),
                    "recommendation": {
                        **rec.summary(),
                        "chosen_on": "the audited scenes" if choice is None else choice.summary(),
                    },
                    "baseline": {name: c.summary() for name, c in baseline.items()},
                    "summary": summary,
                    "gate": gate,
                    "tables": tables,
                    **({"threat": threat_summary(threats, future)} if any(threats.values()) else {}),
                    "planner": planner["summary"],
                },
                indent=2,
            )
            + "\n",
        )
        config_text, extra_configs = used
        with run.staged("report.html") as tmp:
            write_report(
                tmp,
                summary,
                {k: v for k, v in pngs.items() if not k.startswith("scene_")},
                title="trajcert audit report",
                config_text=config_text,
                gate_results=gate,
                tables=tables,
                worst_scenes=worst,
                captions=caps,
                seed=cfg["seed"],
                date="",
                findings=findings,
                glossary=glossary(data.settings),
                extra_configs=extra_configs,
            )
        bar.update(1)
    import matplotlib.pyplot as plt

    plt.close("all")
    return AuditOutcome(
        summary=summary,
        gate=gate,
        out_dir=out,
        computed_chunks=computed,
        resumed_chunks=resumed,
        findings=findings,
    )


def _remove_stale_figures(run: RunDir, written: set[str]) -> None:
    """Delete the PNG figures this run's manifest lists (an earlier report of the same run wrote them)
    that this report did not write; files the manifest does not list are never touched."""
    for name in sorted(run.files):
        if name.endswith(".png") and "/" not in name and name not in written:
            (run.path / name).unlink(missing_ok=True)
