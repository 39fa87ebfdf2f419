"""The certified study: certified ADE curves of three certificates against real attacks.

``trajcert study --config lgap-certified`` (``trajcert/configs/study/lgap-certified.toml``). On the
held-out split of a trained checkpoint (its data, split and split seed), a seeded subset of
``data.scenes_per_subject`` scenes per held-out subject, with ``noise.kind`` noise of ``noise.sigma``:

1. per scene, three certificates from fresh draws (per-scene seeds,
   :func:`trajcert.studies.certify_run.scene_seed`): percentile (median) smoothing, bounded mean
   (output box ``p_0 +- v_max t dt``, ``v_max`` from the *training* split:
   :func:`certify.calibration.speed_limit_from_data`) and alpha-trimming (accepted box of
   half-widths ``eps_y[t]`` calibrated on *training* scenes: :func:`certify.calibration.box_from_summaries`);
2. attacks on the target's past: the control-action attack on the base model (*transfer*) and on
   ``SmoothedPredictor(model, noise, n)`` with EOT (*adaptive*) for each ``attack.d_max``, and the
   whitened-L2 PGD on the smoothed predictor at the radii ``attack.pgd_radii``;
3. for every attack and certificate, :func:`certify.empirical.compare_attack`: the attack's
   whitened norm, whether a certified box covers it, whether the re-estimated smoothed output at
   the attacked input lies inside, and its empirical ADE against the certified ADE bound.

Everything is written through the run store (:class:`trajcert.store.RunDir`) into ``--out``: the
fingerprint (the config's settings, the checkpoint's hash, the hashes of the certified and the
training scenes) is in ``manifest.jsonl``; ``--resume`` continues a run with the same fingerprint
and refuses another one naming the differing keys; nothing is overwritten without ``--force``.
Stages (resumable JSON lines): ``certificates_<method>.jsonl`` (one line per scene),
``attacks.jsonl`` (one line per attack: the perturbed pasts), ``checks.jsonl`` (one line per
attack: the checks of all three methods). Outputs: ``results.json`` (settings, certified ADE per
radius, summaries with Clopper-Pearson intervals), ``checks.csv`` (one row per scene, attack and
method), ``table.md`` (the tables of docs/results.md) and the figure (``report.figure``). Every
random stream is seeded with :func:`trajcert.seeds.derive_seed` from ``seed``.

Where things are: :mod:`~trajcert.studies.certified_config` (the config), this module (the data, the
stages and the driver), :mod:`~trajcert.studies.certified_records` (the stage records),
:mod:`~trajcert.studies.certified_outputs` (the tables, ``checks.csv`` and the figure).
"""

from __future__ import annotations

import functools
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from trajcert import config
from trajcert.seeds import derive_seed, generator
from trajcert.studies.certified_config import LABELS, METHODS, SCHEMA, fingerprint_settings, load_study_config
from trajcert.studies.certified_outputs import (
    checks_csv,
    median_with_abstentions,
    render_figure,
    render_tables,
)
from trajcert.studies.certified_records import AttackRecord, CheckRecord
from trajcert.studies.certified_threat import THREAT_OUTPUTS, render_threat_table, threat_stage
from trajcert.studies.certify_run import CertifyShared, draws_setting, make_certificate, scene_seed

__all__ = [
    "LABELS",
    "METHODS",
    "SCHEMA",
    "AttackRecord",
    "CheckRecord",
    "StudyOutcome",
    "held_out_subset",
    "load_study_config",
    "plain_certificate_task",
    "render_figure",
    "render_tables",
    "run_certified_study",
]


@dataclass
class StudyOutcome:
    """What the study produced: where, the results (as in ``results.json``) and what was reused."""

    out_dir: Path
    results: dict[str, Any]
    figure: Path
    computed: dict[str, int]
    resumed: dict[str, int]


# ------------------------------------------------------------------------------------------ data
def held_out_subset(test: Any, per_subject: int, seed: int) -> Any:
    """``per_subject`` scenes of each held-out subject (``group_id``; a seeded random choice), in
    scene-id order; all scenes when ``per_subject`` is 0."""
    if per_subject <= 0:
        return test
    if test.group_id is None:
        raise ValueError(
            "held_out_subset: the test scenes have no group_id (subjects); set data.scenes_per_subject = 0"
        )
    g = generator(seed)
    keep = []
    for subject in torch.unique(test.group_id).tolist():
        rows = (test.group_id == subject).nonzero().flatten()
        keep.append(rows[torch.randperm(rows.numel(), generator=g)[:per_subject]])
    rows = torch.cat(keep)
    rows = rows[torch.argsort(test.scene_id[rows])]
    return test[rows]


@dataclass
class _Setup:
    model: Any
    spec: dict[str, Any]
    train: Any
    test: Any
    scenes: Any
    noise: Any
    model_hash: str


def _setup(cfg: Mapping[str, Any]) -> _Setup:
    import dataclasses

    from smoothing import noise_from_name
    from trajcert.store import file_hash
    from trajcert.studies.inputs import checkpoint_split
    from trajectories.training import load_checkpoint

    checkpoint = Path(cfg["model"]["checkpoint"])
    if not (checkpoint / "model.pt").is_file():
        raise ValueError(
            f"config key 'model.checkpoint': {checkpoint} holds no model.pt; train one with "
            f"`trajcert train --data {cfg['data']['name']} --out {checkpoint}`"
        )
    model, spec = load_checkpoint(checkpoint)
    model.eval()
    train, test = checkpoint_split(
        cfg["data"]["name"], spec.get("extra", {}), str(checkpoint), n_synthetic=cfg["data"]["n_synthetic"]
    )
    if test.scene_id is None:
        test = dataclasses.replace(test, scene_id=torch.arange(test.B))
    scenes = held_out_subset(test, cfg["data"]["scenes_per_subject"], derive_seed(cfg["seed"], "subset"))
    noise = noise_from_name(cfg["noise"]["kind"], cfg["noise"]["sigma"])
    return _Setup(model, spec, train, test, scenes, noise, file_hash(checkpoint))


# ------------------------------------------------------------------------------------------ stages
def _calibrate(cfg: Mapping[str, Any], s: _Setup) -> tuple[float, list[float], float]:
    """(v_max, eps_y [T], the share of calibration draws inside the eps_y box)."""
    from certify.calibration import box_from_summaries, speed_limit_from_data
    from certify.certificate import sample_summaries

    bm, at = cfg["bounded_mean"], cfg["alpha_trim"]
    v_max = bm["v_max"] or speed_limit_from_data(s.train, quantile=bm["speed_quantile"], step=1.0)
    g = generator(derive_seed(cfg["seed"], "calibration"))
    rows = torch.randperm(s.train.B, generator=g)[: at["calibration_scenes"]]
    z = sample_summaries(
        s.model, s.train[rows], s.noise, at["calibration_draws"], k=1, summary="sample", generator=g
    )
    eps, inside = box_from_summaries(z, at["eps_quantile"])
    return float(v_max), [float(e) for e in eps], inside


def _options(cfg: Mapping[str, Any], v_max: float, eps_y: list[float]) -> dict[str, dict[str, Any]]:
    ce, at = cfg["certificate"], cfg["alpha_trim"]
    summary = "sample" if ce["k"] == 1 else "mean"
    _, sequential = draws_setting(ce)
    if sequential is None and cfg["bounded_mean"]["confidence"] == "betting":
        raise ValueError(
            'config key \'bounded_mean.confidence\': "betting" needs certificate.n = "auto" (a confidence sequence)'
        )
    opts = {
        "percentile": {"band": ce["band"], "k": ce["k"], "summary": "mean"},
        "bounded-mean": {
            "confidence": cfg["bounded_mean"]["confidence"],
            "v_max": v_max,
            "k": ce["k"],
            "summary": "mean",
        },
        "alpha-trim": {
            "trim": at["trim"],
            "P": at["P"],
            "n_deploy": at["n_deploy"],
            "n0": at["n0"],
            "eps_y": [[e, e] for e in eps_y],
            "k": ce["k"],
            "summary": summary,
        },
    }
    if sequential is not None:  # n = "auto": the anytime-valid certificates
        for o in opts.values():
            o["sequential"] = sequential
    return opts


def _bar(total: int, initial: int, desc: str, progress: bool) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, disable=not progress, leave=False)


def plain_certificate_task(
    shared: CertifyShared, payload: Sequence[tuple[int, int]]
) -> list[tuple[int, Any]]:
    """``(scene_id, certificate)`` of the ``(row, scene_id)`` pairs of one task: ``make_certificate``
    of row ``row`` alone with the seed ``scene_seed(seed, scene_id)``, certificate warnings (abstentions)
    silenced, nothing else added (the certified study's certificates)."""
    from certify.certificate import CertificateWarning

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


def _certificates(
    run: Any,
    cfg: Mapping[str, Any],
    s: _Setup,
    opts: Mapping[str, Any],
    progress: bool,
    counts: dict[str, dict[str, int]],
    backend: Any = None,
    scenes_per_task: int = 1,
    stage: str = "certificates",
    radii: Sequence[float] | None = None,
    seed: int | None = None,
    threat_radii: Sequence[Any] = (),
) -> dict[str, Any]:
    """Per method, the Certificate of every scene (``<stage>_<method>.jsonl``, one line per scene),
    computed on ``backend`` (default serial) in tasks of ``scenes_per_task`` scenes; lines are appended
    as tasks finish and put in scene order, so every backend writes the same file. ``radii`` and
    ``seed`` default to the config's; ``threat_radii`` are recorded in every line
    (:func:`certify.threat_certificate.record_threats`; the threat stage)."""
    from certify.certificate import Certificate
    from trajcert.backends import SerialBackend, TaskFailure, raise_failures, scene_tasks

    ce = cfg["certificate"]
    ids = [int(i) for i in s.scenes.scene_id.tolist()]
    row_of = {sid: b for b, sid in enumerate(ids)}
    certs = {}
    for method in METHODS:
        jl = run.jsonl(f"{stage}_{method}.jsonl", kind=f"study-{stage.replace('_', '-')}-{method}")
        done = {int(r["scene_id"]) for r in jl.records}
        todo = [b for b, sid in enumerate(ids) if sid not in done]
        shared = CertifyShared(
            method,
            s.model,
            s.scenes,
            s.noise,
            tuple(ce["radii"] if radii is None else radii),
            draws_setting(ce)[0],
            ce["alpha"],
            int(cfg["seed"] if seed is None else seed),
            dict(opts[method]),
        )
        failures: list[TaskFailure] = []
        results = (backend or SerialBackend()).map_tasks(
            plain_certificate_task,
            scene_tasks([(b, ids[b]) for b in todo], scenes_per_task),
            shared=shared,
            progress=progress,
            desc=f"certify ({method})",
            initial=-(-(len(ids) - len(todo)) // scenes_per_task),
        )
        for _, result in results:
            if isinstance(result, TaskFailure):
                failures.append(result)
                continue
            for sid, cert in result:
                if threat_radii:
                    from certify.threat_certificate import record_threats

                    cert = record_threats(cert, threat_radii, rows=[row_of[sid]])
                cert.scene_id = np.asarray([sid], dtype=np.int64)
                cert.seed = int(cfg["seed"] if seed is None else seed)
                jl.append(cert.records()[0])
        jl.reorder(lambda r: int(r["scene_id"]), ids)
        raise_failures(failures, f"study certificates ({method})")
        jl.close()
        certs[method] = Certificate.from_records(jl.records)
        counts["computed"][f"{stage}_{method}"] = len(todo)
        counts["resumed"][f"{stage}_{method}"] = len(ids) - len(todo)
    return certs


def _attack_plan(
    cfg: Mapping[str, Any], s: _Setup, progress: bool
) -> list[tuple[str, str, Callable[[], Any]]]:
    from attacks import ControlActionAttack, WhitenedL2PGD
    from smoothing import SmoothedPredictor

    at, seed = cfg["attack"], cfg["seed"]
    smoothed = SmoothedPredictor(s.model, s.noise, n=at["smoothed_n"])
    plan: list[tuple[str, str, Callable[[], Any]]] = []
    for d in at["d_max"]:
        transfer = ControlActionAttack(
            s.model,
            d,
            iterations=at["transfer_iterations"],
            k=at["transfer_k"],
            region=at["region"],
            seed=derive_seed(seed, "transfer", d),
            progress=progress,
        )
        adaptive = ControlActionAttack(
            smoothed,
            d,
            iterations=at["adaptive_iterations"],
            k=at["adaptive_k"],
            eot_draws=at["eot_draws"],
            region=at["region"],
            seed=derive_seed(seed, "adaptive", d),
            progress=progress,
        )
        plan.append((f"transfer d_max={d:g}", "transfer", functools.partial(transfer.run, s.scenes)))
        plan.append((f"adaptive d_max={d:g}", "adaptive", functools.partial(adaptive.run, s.scenes)))
    for r in at["pgd_radii"]:
        pgd = WhitenedL2PGD(
            smoothed,
            s.noise,
            r * (1 - 1e-4),
            steps=at["pgd_steps"],
            eot_draws=at["eot_draws"],
            k=at["adaptive_k"],
            seed=derive_seed(seed, "pgd", r),
        )
        plan.append((f"PGD rho={r:g}", "PGD", functools.partial(pgd.run, s.scenes)))
    return plan


def _attack_info(res: Any) -> dict[str, Any]:
    """Diagnostics of an attack (deterministic: no timings, so that a resumed run writes the same bytes)."""
    return {
        "iterations": getattr(res, "iterations", None),
        "max_displacement_median": float(res.max_displacement.median()),
        "max_displacement_max": float(res.max_displacement.max()),
        "l2_median": float(res.delta.flatten(1).norm(dim=1).median()),
        "l2_max": float(res.delta.flatten(1).norm(dim=1).max()),
        "attacked_model_ade_median": float(res.ade.median()),  # the attacked predictor's own ADE
        "feasibility_final_violations": int(res.feasibility.final_violations.sum()),
    }


def _attacks(
    run: Any, cfg: Mapping[str, Any], s: _Setup, progress: bool, counts: dict[str, dict[str, int]]
) -> list[AttackRecord]:
    """Every attack's perturbed pasts (``attacks.jsonl``, one line per attack)."""
    plan = _attack_plan(cfg, s, progress)
    jl = run.jsonl("attacks.jsonl", kind="study-attacks")
    done = {r["label"]: r for r in jl.records}
    dtype = s.scenes.past.dtype
    computed = 0
    for label, kind, attack in plan:
        if label in done:
            continue
        res = attack()
        if not getattr(res, "ran", True):
            raise ValueError(f"attack {label}: ran no optimisation step; its perturbation measures nothing")
        rec = AttackRecord(label, kind, res.scenes.target_past.detach().clone(), _attack_info(res))
        jl.append(rec.to_json())
        done[label] = jl.records[-1]
        computed += 1
    order = [label for label, _, _ in plan]
    jl.reorder(lambda r: r["label"], order)
    jl.close()
    counts["computed"]["attacks"], counts["resumed"]["attacks"] = computed, len(plan) - computed
    return [AttackRecord.from_json(done[label], dtype) for label in order]


def _check_one(
    cfg: Mapping[str, Any], s: _Setup, certs: Mapping[str, Any], label: str, past: Tensor
) -> CheckRecord:
    from certify.certificate import sample_summaries
    from certify.empirical import compare_attack

    attacked = s.scenes.with_target_past(past.to(s.scenes.past.dtype))
    pc = certs["percentile"]
    z = sample_summaries(
        s.model,
        attacked,
        s.noise,
        cfg["check"]["n_reestimate"],
        k=int(pc.params["k"]),
        summary=pc.params["summary"],
        generator=generator(derive_seed(cfg["seed"], "reestimate", label)),
    )
    checks = {}
    for method in METHODS:
        checks[method] = compare_attack(
            certs[method],
            s.model,
            s.noise,
            s.scenes,
            past,
            label=label,
            summaries=z if method != "alpha-trim" else None,
            seed=derive_seed(cfg["seed"], "deploy", label),
        )
    return CheckRecord(label, checks)


def _checks(
    run: Any,
    cfg: Mapping[str, Any],
    s: _Setup,
    certs: Mapping[str, Any],
    attacks: list[AttackRecord],
    progress: bool,
    counts: dict[str, dict[str, int]],
) -> list[CheckRecord]:
    """Per attack (and the clean inputs), the checks of every method (``checks.jsonl``); percentile and
    bounded mean share one set of fresh draws at each attacked input."""
    jl = run.jsonl("checks.jsonl", kind="study-checks")
    done = {r["label"]: r for r in jl.records}
    pasts = {"clean (no attack)": s.scenes.target_past, **{a.label: a.past for a in attacks}}
    ids = {m: certs[m].scene_id for m in METHODS}
    bar = _bar(len(pasts), sum(label in done for label in pasts), "re-estimating", progress)
    computed = 0
    for label, past in pasts.items():
        if label in done:
            continue
        jl.append(_check_one(cfg, s, certs, label, past).to_json())
        done[label] = jl.records[-1]
        computed += 1
        bar.update(1)
    bar.close()
    jl.reorder(lambda r: r["label"], list(pasts))
    jl.close()
    counts["computed"]["checks"], counts["resumed"]["checks"] = computed, len(pasts) - computed
    return [CheckRecord.from_json(done[label], ids) for label in pasts]


def _results(
    cfg: Mapping[str, Any],
    s: _Setup,
    calibration: tuple[float, list[float], float],
    certs: Mapping[str, Any],
    cert_ade: Mapping[str, np.ndarray],
    attacks: list[AttackRecord],
    checks: list[CheckRecord],
    fingerprint: Mapping[str, Any],
) -> dict[str, Any]:
    v_max, eps_y, inside = calibration
    R = len(cfg["certificate"]["radii"])
    return {
        "config": {k: v for k, v in cfg.items() if k != "threat" or cfg["threat"]["d_max"]},
        "fingerprint": dict(fingerprint),
        "model": {"checkpoint": cfg["model"]["checkpoint"], "sha256": s.model_hash, **s.spec},
        "scenes": {
            "n": s.scenes.B,
            "scene_ids": s.scenes.scene_id.tolist(),
            "subjects": sorted(set(s.scenes.group_id.tolist())) if s.scenes.group_id is not None else [],
            "test_split_scenes": s.test.B,
        },
        "v_max": v_max,
        "eps_y": eps_y,
        "eps_y_training_inside_share": inside,
        "certified_ade_median": {
            m: [median_with_abstentions(cert_ade[m][:, j]) for j in range(R)] for m in METHODS
        },
        "abstain": {m: certs[m].abstain.sum(axis=0).tolist() for m in METHODS},
        "alpha_trim_radius_median": float(np.median(certs["alpha-trim"].per_scene["radius"])),
        "checks": {c.label: {m: c.checks[m].summary() for m in METHODS} for c in checks},
        "attacks": {a.label: a.info for a in attacks},
    }


# ------------------------------------------------------------------------------------------ driver
def _figure_path(cfg: Mapping[str, Any], out_dir: str | Path, figure: str | Path | None, force: bool) -> Path:
    """Where the figure goes; a file outside ``out_dir`` (not in the run's manifest) is replaced only
    with ``force``."""
    target = Path(figure if figure is not None else cfg["report"]["figure"])
    if target.suffix != ".png":
        raise ValueError(f"figure {target}: expected a .png path")
    if not target.is_absolute():
        target = Path(out_dir) / target
    outside = Path(out_dir).resolve() not in target.resolve().parents
    if outside and target.exists() and not force:
        raise ValueError(
            f"figure {target} already exists (outside --out {out_dir}); use --force to replace it"
        )
    return target


def run_certified_study(
    cfg: Mapping[str, Any],
    out_dir: str | Path,
    *,
    resume: bool = False,
    force: bool = False,
    figure: str | Path | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
    backend: Any = None,
    scenes_per_task: int = 1,
) -> StudyOutcome:
    """Run the certified study described by a resolved config (:func:`load_study_config`) into
    ``out_dir`` through the run store (see the module docstring); ``figure`` overrides
    ``report.figure`` (relative paths: inside ``out_dir``). ``backend`` (:mod:`trajcert.backends`;
    default serial) computes the certificates in tasks of ``scenes_per_task`` scenes (the attacks
    and re-estimates run here)."""
    from trajcert.store import RunDir, dumps, fingerprint, scenes_hash, staged

    cfg = config.validate(SCHEMA, dict(cfg))
    if resume and force:
        raise ValueError("--resume and --force: give one (continue the run in --out, or replace it)")
    target = _figure_path(cfg, out_dir, figure, force)
    torch.manual_seed(derive_seed(cfg["seed"], "global"))  # streams without an explicit generator
    start = time.perf_counter()
    s = _setup(cfg)
    fp = fingerprint(
        {
            "settings": fingerprint_settings(cfg),
            "model_sha256": s.model_hash,
            "data": {
                "name": cfg["data"]["name"],
                "scenes": scenes_hash(s.scenes),
                "train": scenes_hash(s.train),
            },
        }
    )
    calibration = _calibrate(cfg, s)
    v_max, eps_y, inside = calibration
    from trajcert.studies.study_units import study_units

    log(study_units(s.scenes).sentence())
    log(
        f"{s.scenes.B} held-out scenes; v_max={v_max:g} m/s; eps_y={np.round(eps_y, 2).tolist()} "
        f"(calibration in-box share {inside:.4f})"
    )
    outputs = ["results.json", "checks.csv", "table.md"]
    if cfg["threat"]["d_max"]:
        outputs += list(THREAT_OUTPUTS)
    counts: dict[str, dict[str, int]] = {"computed": {}, "resumed": {}}
    with RunDir(out_dir, fp, kind="study-certified", resume=resume, force=force, outputs=outputs) as run:
        timings = {}
        t0 = time.perf_counter()
        opts = _options(cfg, v_max, eps_y)
        certs = _certificates(run, cfg, s, opts, progress, counts, backend, scenes_per_task)
        timings["certificates_s"] = round(time.perf_counter() - t0, 1)
        t0 = time.perf_counter()
        attacks = _attacks(run, cfg, s, progress, counts)
        timings["attacks_s"] = round(time.perf_counter() - t0, 1)
        t0 = time.perf_counter()
        checks = _checks(run, cfg, s, certs, attacks, progress, counts)
        timings["reestimates_s"] = round(time.perf_counter() - t0, 1)
        truth = s.scenes.target_future.double().numpy()
        cert_ade = {m: certs[m].certified_ade(truth) for m in METHODS}
        results = _results(cfg, s, calibration, certs, cert_ade, attacks, checks, fp)
        t0 = time.perf_counter()
        threat = threat_stage(
            run,
            cfg,
            s,
            functools.partial(_certificates, run, cfg, s, opts, progress, counts, backend, scenes_per_task),
            attacks,
            METHODS,
            counts,
        )
        if threat is not None:
            results["threat"] = threat
            timings["threat_s"] = round(time.perf_counter() - t0, 1)
            run.write_text("threat.md", render_threat_table(threat, LABELS))
        results["timings"] = {**timings, "total_s": round(time.perf_counter() - start, 1)}
        results["work"] = counts
        run.write_text("checks.csv", checks_csv(checks))
        from trajcert.studies.grid_tables import cv_baseline
        from trajcert.studies.study_units import finite_or_none, median_se, study_units

        units = study_units(s.scenes)  # the independent units, stationary share, CV baseline
        baseline = f"{units.sentence()}\n\n{cv_baseline(s.scenes)}"
        se = {
            m: [
                median_se(cert_ade[m][:, j], s.scenes, seed=derive_seed(cfg["seed"], "median-se", m, j))
                for j in range(len(cfg["certificate"]["radii"]))
            ]
            for m in METHODS
        }
        results["units"] = units.summary()
        results["certified_ade_median_se"] = {m: finite_or_none(v) for m, v in se.items()}
        run.write_text("table.md", render_tables(cfg, certs, cert_ade, checks, baseline, se))
        run.write_text("results.json", dumps(results, indent=2) + "\n")
        desc = f"{cfg['data']['name']} held-out subjects, {s.spec.get('name', 'model')}"
        if Path(out_dir).resolve() in target.resolve().parents:
            with run.staged(target.resolve().relative_to(Path(out_dir).resolve()).as_posix()) as tmp:
                render_figure(cfg, certs, cert_ade, checks, desc, tmp)
        else:
            with staged(target) as tmp:
                render_figure(cfg, certs, cert_ade, checks, desc, tmp)
    return StudyOutcome(
        out_dir=Path(out_dir),
        results=results,
        figure=target,
        computed=counts["computed"],
        resumed=counts["resumed"],
    )
