"""The audit's chunk work: attacks, certificates and the variance proxy of one chunk of scenes.

:func:`process_chunk` computes one chunk's record (one JSON line of ``OUT/work/chunks.jsonl``; the
module docstring of :mod:`trajcert.studies.audit` lists what it holds); every random stream is
seeded from ``(seed, the chunk's first scene id)`` alone, so a chunk's record does not depend on
which other chunks were computed, in which order, on which worker. :func:`audit_chunk_task` is the
task a backend runs (module level, so that Ray workers import it by name) on :class:`AuditShared`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from certify.certificate import Certificate
from certify.empirical import compare_attack
from trajcert.seeds import derive_seed, generator
from trajcert.store import encode
from trajcert.studies.audit_config import draws_used, reestimate_draws, settings_of
from trajcert.studies.audit_derive import finding_radius_index
from trajcert.studies.audit_setup import (
    conformal_settings,
    setting_noise_and_denoiser,
    setting_noise_and_model,
)
from trajcert.studies.audit_threat import threat_chunk_record
from trajcert.studies.certify_run import draws_setting, make_certificate, scene_seed
from trajectories.metrics import ade as ade_metric
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = [
    "AIMED_METHODS",
    "STATISTIC_PGD",
    "AuditShared",
    "audit_chunk_task",
    "chunk_certificates",
    "process_chunk",
    "smoothed_predictor",
    "statistic_radius",
]


def smoothed_predictor(model: Predictor, noise: Any, n: int, denoiser: Any = None) -> Any:
    from smoothing import SmoothedPredictor

    return SmoothedPredictor(model, noise, n=n, aggregate="index_mean", denoiser=denoiser)


@torch.no_grad()
def _predict(predictor: Any, scenes: Scenes, k: int, seed: int) -> tuple[np.ndarray, np.ndarray | None]:
    """(ADE [B], variance proxy [B] or None) of a (smoothed) predictor on scenes."""
    from certify.uncertainty import variance_proxy
    from smoothing import SmoothedPredictor

    g = generator(seed)
    if isinstance(predictor, SmoothedPredictor):
        draws = predictor.draws(scenes, n=predictor.n, k=k, generator=g)  # [B, n, k, T, 2]
        pred = predictor.aggregate_draws(draws, k, generator=g)
        u = variance_proxy(draws)
    else:
        pred = predictor.sample(scenes, k, generator=g)
        u = None
    err = ade_metric(pred, scenes.target_future).double().numpy()
    return err, (None if u is None else np.asarray(u, dtype=np.float64))


def _evaluation(predictor: Any, k: int, seed: int) -> Callable[[Any], np.ndarray]:
    """The ADE [B] the chunk record reports for an attack result (:func:`_predict` at ``seed``: the
    same draws for every perturbation of a scene), the measure :func:`nested_best` keeps by."""
    return lambda res: _predict(predictor, res.scenes, k, seed)[0]


def _f(x: Any) -> Any:
    """JSON-ready nested list of floats (the run store's encoder: +-inf "inf"/"-inf", NaN "nan")."""
    return encode(np.asarray(x, dtype=np.float64))


def _attack(
    predictor: Any, d_max: float, cfg: dict[str, Any], seed: int, chunk: Scenes, adaptive: bool = False
) -> Any:
    """The control-action attack; adaptive attacks (on a smoothed model) use scaled step sizes."""
    from attacks import ControlActionAttack
    from attacks.control_action import STUDY_LR_A, STUDY_LR_KAPPA

    a = cfg["attack"]
    scale = a["adaptive_step_scale"] if adaptive else 1.0
    return ControlActionAttack(
        predictor,
        d_max,
        iterations=a["iterations"],
        k=a["k"],
        eot_draws=a["eot_draws"],
        lr_a=STUDY_LR_A * scale,
        lr_kappa=STUDY_LR_KAPPA * scale,
        a_max=cfg.get("derived", {}).get("a_max", a.get("a_max")),  # the training split's (audit_defaults)
        seed=seed,
    ).run(chunk)


def nested_best(
    results: Mapping[float, Any],
    measure: Callable[[Any], Any] | None = None,
    clean: Scenes | None = None,
) -> dict[float, Any]:
    """The attacks of one kind over the budgets, each budget keeping per scene the strongest
    perturbation found at any budget <= it (``results``: d_max -> :class:`attacks.AttackResult`
    on the same scenes). "Strongest" is ``measure(result)`` [B] (larger = stronger): the audit passes
    the very evaluation it reports (the audited predictor's ADE at the setting's prediction seed,
    common random numbers: scene b gets the same draws whatever its past), so that the reported
    attacked ADE of a budget is the maximum over nested sets of perturbations and cannot fall as the
    budget grows. Without ``measure``: ``AttackResult.ade``, the attack's own fresh evaluation.
    ``clean`` (the unperturbed scenes): the zero perturbation competes too, as the budget-0
    candidate (within every budget), so the reported attacked ADE is never below the clean one.
    A perturbation within a smaller budget is within every larger one (the per-step displacement
    bounds are nested), so this only undoes an optimisation (a barrier method of a few steps) that
    ended in a weaker point. The kept result's feasibility report and loss history stay its own."""
    import dataclasses

    def strength(res: Any) -> torch.Tensor:
        value = res.ade if measure is None else measure(res)
        return torch.nan_to_num(torch.as_tensor(value, dtype=torch.float64).detach(), nan=-math.inf)

    out: dict[float, Any] = {}
    best: Any = None
    best_strength: torch.Tensor | None = None
    if clean is not None and results:
        first = results[min(results)]
        zero = _zero_perturbation(first, clean)
        best, best_strength = zero, strength(zero)
    for d in sorted(results):
        res = results[d]
        mine = strength(res)
        if best is not None and best_strength is not None:
            take = best_strength > mine  # [B]: a smaller budget's perturbation is stronger
            if bool(take.any()):

                def pick(a: Any, b: Any, take: torch.Tensor = take) -> Any:
                    if a is None or b is None:
                        return a
                    t = take.reshape(-1, *([1] * (a.dim() - 1)))
                    return torch.where(t, b.to(a.dtype), a)

                past = pick(res.scenes.target_past, best.scenes.target_past)
                res = dataclasses.replace(
                    res,
                    scenes=res.scenes.with_target_past(past),
                    delta=pick(res.delta, best.delta),
                    ade=pick(res.ade, best.ade),
                    max_displacement=pick(res.max_displacement, best.max_displacement),
                    control_delta=pick(res.control_delta, best.control_delta),
                    score=pick(res.score, best.score),
                    whitened=pick(res.whitened, best.whitened),
                    projected=pick(res.projected, best.projected),
                    best_iteration=None,
                )
                mine = torch.where(take, best_strength, mine)
        out[d] = best = res
        best_strength = mine
    return out


def _zero_perturbation(like: Any, clean: Scenes) -> Any:
    """An :class:`attacks.AttackResult` shaped like ``like`` whose perturbation is zero: the clean
    scenes, zero displacements and norms, the clean ADE as its ADE (the budget-0 candidate of
    :func:`nested_best`)."""
    import dataclasses

    def zero(a: Any) -> Any:
        return None if a is None else torch.zeros_like(a)

    return dataclasses.replace(
        like,
        scenes=clean,
        delta=torch.zeros_like(like.delta),
        ade=like.clean_ade,
        max_displacement=torch.zeros_like(like.max_displacement),
        control_delta=zero(like.control_delta),
        score=None if like.score is None else torch.full_like(like.score, -math.inf),
        whitened=zero(like.whitened),
        projected=zero(like.projected),
        best_iteration=None,
    )


def _check_record(check: Any) -> dict[str, Any]:
    return {
        "rho_adv": _f(check.rho_adv),
        "radius_index": check.radius_index.tolist(),
        "covered": check.covered.tolist(),
        "inside": check.inside.tolist(),
        "empirical_ade": _f(check.empirical_ade),
        "certified_ade": _f(check.certified_ade),
        "beyond_grid": np.asarray(check.beyond_grid, dtype=bool).tolist(),
        "n_draws": np.asarray(check.n_draws, dtype=np.int64).tolist(),
        "detectable_level": _f(check.detectable_level),
        "detectable_m": _f(check.detectable_m),
    }


def _ran(result: Any) -> bool:
    """Whether an attack ran at least one optimisation step (``AttackResult.ran``)."""
    ran = getattr(result, "ran", None)
    return bool(result.loss_history.shape[0] > 0) if ran is None else bool(ran)


def _certificate_options(cfg: dict[str, Any], name: str) -> dict[str, Any]:
    """Method options of the audit's certificates of setting ``name``: ``k`` base samples per draw,
    summarised by their mean (alpha-trimming's default summary is one sample, which k > 1
    contradicts); the bounded mean's ``v_max`` and alpha-trimming's ``eps_y`` from the config, else
    derived from the training split (``cfg["derived"]``, :mod:`trajcert.studies.audit_defaults`)."""
    ce = cfg["certificate"]
    derived = cfg.get("derived", {}).get("settings", {}).get(name, {})
    opts: dict[str, Any] = {"k": ce["k"]}
    _, sequential = draws_setting(ce)
    if sequential is not None:  # n = "auto": the anytime-valid certificates (certify_run.make_certificate)
        opts["sequential"] = sequential
    if ce["method"] == "percentile":
        opts["band"] = ce["band"]
    if ce["method"] == "bounded-mean" and ("v_max" in ce or "v_max" in derived):
        opts["v_max"] = ce.get("v_max", derived.get("v_max"))
    if ce["method"] == "alpha-trim":
        opts["summary"] = "mean" if ce["k"] > 1 else "sample"
        if "eps_y" in ce or "eps_y" in derived:
            opts["eps_y"] = ce.get("eps_y", derived.get("eps_y"))
    return opts


def _robust_records(
    model: Predictor,
    chunk: Scenes,
    noise: Any,
    cfg: dict[str, Any],
    name: str,
    first: int,
    results: dict[str, Any],
    denoiser: Any = None,
    reuse: Mapping[str, tuple[int, torch.Tensor]] | None = None,
) -> dict[str, list[dict[str, Any]]]:
    """Percentile certificates (the audit's n, alpha, band, k; all scenes of the chunk at once) at the
    attacked inputs of ``results`` (label -> AttackResult), keyed ``transfer:<d>``, ``adaptive:<d>``,
    ``pgd`` and ``statistic-pgd``: the boxes B(x', rho) of the robust conformal tube. Their draws are seeded apart from
    the attacks' and the clean certificates'.

    ``reuse`` (label -> (seed, summaries [B, n, T, 2]); ``certificate.robust_from_check``): the
    re-estimate's first-stage draws at the same attacked input (:func:`_attack_entry`), which are
    exactly what the box's own draws would be with that seed (the same sampler, noise, denoiser, k
    and summary: :func:`certify.percentile.percentile_certificate` ``summaries``). The box keeps its
    guarantee: the seed was fixed apart from the attack, which chose x' before any of these draws.
    The check of the clean certificate at x' reads the same draws, so the two statements are no
    longer independent; neither speaks of the other, and the robust tube's coverage (1 - alpha -
    2 alpha_c) is a union bound over failure events, which needs each event's probability only."""
    ce = cfg["certificate"]
    d_top = max(cfg["attack"]["d_max"])
    out = {}
    for kind, res in results.items():
        label = kind if kind in ("pgd", STATISTIC_PGD) else f"{kind}:{d_top:g}"
        seed, given = (reuse or {}).get(label, (derive_seed(cfg["seed"], "robust", first, name, label), None))
        cert = make_certificate(
            "percentile",
            model,
            res.scenes.detach(),
            noise,
            radii=ce["radii"],
            n=draws_setting(ce)[0],
            alpha=ce["alpha"],
            seed=seed,
            options={
                "k": ce["k"],
                "band": ce["band"],
                **({"denoiser": denoiser} if denoiser is not None else {}),
                **({"sequential": draws_setting(ce)[1]} if ce["n"] == "auto" else {}),
                **({"summaries": given} if given is not None else {}),
            },
        )
        cert.seed = cfg["seed"]
        out[label] = cert.records()
    return out


def _reuse_check_draws(ce: Mapping[str, Any], ctx: _AttackCheck) -> bool:
    """Whether the robust boxes take the checks' first-stage draws (``certificate.robust_from_check``):
    only where those are n draws of the boxes' own kind (a fixed-n percentile certificate, the
    two-stage check screening on the certificate's n)."""
    return bool(
        ce.get("robust_from_check", False)
        and ce["method"] == "percentile"
        and ce["n"] != "auto"
        and not ctx.sequential
        and ctx.n_reestimate > int(ce["n"])
    )


#: the certificate-aimed attack's kind (:class:`attacks.StatisticPGD`) in the records and the report
STATISTIC_PGD = "statistic-pgd"
#: certificate methods whose certified statistic the aimed attack can push (alpha-trimming: not)
AIMED_METHODS = ("percentile", "bounded-mean")


def statistic_radius(cfg: dict[str, Any]) -> float:
    """The grid radius the certificate-aimed attack pushes at: the one the findings speak of, the
    smallest grid radius >= ``attack.pgd_radius`` (:func:`trajcert.studies.audit_derive.finding_radius_index`)."""
    return float(cfg["certificate"]["radii"][finding_radius_index(cfg)])


def _statistic_attack(smoothed: Any, cert: Certificate, cfg: dict[str, Any], seed: int, chunk: Scenes) -> Any:
    """:class:`attacks.StatisticPGD` on the chunk's certificates ``cert`` at the grid radius
    :func:`statistic_radius`: a whitened-L2 PGD through the smoothing draws that pushes the certified
    statistic (the percentile, or the bounded mean's clipped mean) out of its box. None where
    ``attack.statistic_pgd_steps`` is 0 or the method has no such statistic (alpha-trimming)."""
    from attacks import StatisticPGD

    at = cfg["attack"]
    if at["statistic_pgd_steps"] == 0 or cfg["certificate"]["method"] not in AIMED_METHODS:
        return None
    return StatisticPGD.from_certificate(
        smoothed,
        cert,
        finding_radius_index(cfg),
        steps=at["statistic_pgd_steps"],
        eot_draws=at["statistic_pgd_draws"],
        select_draws=at["statistic_pgd_select_draws"],
        select_every=at.get("statistic_pgd_select_every", 0),
        seed=seed % (2**31),
    ).run(chunk)


@dataclass(frozen=True)
class _AttackCheck:
    """What every attack of one setting and chunk is evaluated with: the smoothed predictor, the base
    model and noise, the chunk's certificates, the scenes, k, the re-estimation draws and the seeds
    (common random numbers for all attacks of the setting)."""

    smoothed: Any
    model: Predictor
    noise: Any
    cert: Certificate
    chunk: Scenes
    k: int
    n_reestimate: int
    predict_seed: int
    check_seed: int
    sequential: bool = False
    first_look: int = 0


def _attack_entry(
    ctx: _AttackCheck,
    res: Any,
    kind: str,
    d_max: float | None,
    label: str,
    keep_past: bool = False,
    keep_draws: dict[str, tuple[int, torch.Tensor]] | None = None,
    key: str = "",
) -> dict[str, Any]:
    """The chunk record of one attack result ``res``: the smoothed ADE and variance proxy at the
    attacked inputs, its check against the certificate (:func:`certify.empirical.compare_attack`),
    the attacked pasts [B, H, 2] when ``keep_past`` and whether it ran an optimisation step.
    ``keep_draws``: gains ``key -> (seed, the check's first-stage draws)`` (:func:`_robust_records`)."""
    err, u = _predict(ctx.smoothed, res.scenes, ctx.k, ctx.predict_seed)
    past = res.scenes.target_past

    def keep(z: torch.Tensor) -> None:
        if keep_draws is not None:
            keep_draws[key] = (ctx.check_seed, z)

    check = compare_attack(
        ctx.cert,
        ctx.model,
        ctx.noise,
        ctx.chunk,
        past,
        label=label,
        n_reestimate=ctx.n_reestimate,
        seed=ctx.check_seed,
        sequential=ctx.sequential,
        screen_draws=(ctx.first_look or max(1, ctx.n_reestimate // 8)) if ctx.sequential else None,
        on_first_draws=keep if keep_draws is not None else None,
    )
    return {
        "kind": kind,
        "d_max": d_max,
        "ade": _f(err),
        "u": _f(u),
        "check": _check_record(check),
        "past": _f(past.detach()) if keep_past else None,
        "ran": _ran(res),
    }


def chunk_certificates(
    cfg: dict[str, Any], name: str, model: Predictor, chunk: Scenes, noise: Any, denoiser: Any = None
) -> tuple[Certificate, dict[str, Any]]:
    """Setting ``name``'s certificates of the chunk's scenes (one per scene, seeded by its scene id:
    :func:`trajcert.studies.certify_run.scene_seed`) joined into one, and the method options used."""
    assert chunk.scene_id is not None
    ce = cfg["certificate"]
    certs = []
    opts: dict[str, Any] = {}
    for b, scene_id in enumerate(chunk.scene_id.tolist()):
        opts = _certificate_options(cfg, name)
        if denoiser is not None:
            opts["denoiser"] = denoiser
        cert = make_certificate(
            ce["method"],
            model,
            chunk[b],
            noise,
            radii=ce["radii"],
            n=draws_setting(ce)[0],
            alpha=ce["alpha"],
            seed=scene_seed(cfg["seed"], scene_id),
            options=opts,
        )
        cert.seed = cfg["seed"]
        certs.append(cert)
    return Certificate.cat(certs), opts


def process_chunk(
    models: Mapping[str, Predictor], chunk: Scenes, cfg: dict[str, Any], index: int
) -> dict[str, Any]:
    """One chunk's record. ``models``: the unsmoothed model under ``"base"`` and each setting's model
    under its name (:func:`trajcert.studies.audit_setup.prepare_models`); transfer attacks come from
    each setting's own unsmoothed model (computed once per distinct model)."""
    from attacks import WhitenedL2PGD

    assert chunk.scene_id is not None  # run_audit numbers the scenes
    ids = chunk.scene_id.tolist()
    base, first = cfg["seed"], ids[0]  # every stream: derive_seed(seed, stage, first scene id, ...)
    torch.manual_seed(derive_seed(base, "chunk", first))
    sm, at, ce = cfg["smoothing"], cfg["attack"], cfg["certificate"]
    k = sm["k"]
    rec: dict[str, Any] = {"chunk": index, "scene_ids": ids, "settings": {}}
    base_model = models["base"]
    base_clean, _ = _predict(base_model, chunk, k, derive_seed(base, "predict", first, "base"))
    rec["base"] = {"clean_ade": _f(base_clean), "transfer": {}}
    transfers: dict[str, dict[float, Any]] = {}  # surrogate -> d_max -> the transfer attack from it

    def transfer_of(name: str | None) -> dict[float, Any]:
        """The transfer attacks from the unsmoothed base model (``name`` None, or a setting that smooths
        it), or from a setting's own model behind its denoiser (trained through it)."""
        own = name is not None and models[name] is not base_model
        key = f"own:{name}" if own else "base"
        if key not in transfers:
            surrogate = setting_noise_and_model(cfg, name, models)[1] if own and name else base_model
            tag = ("own", name) if own else ()
            transfers[key] = {
                d: _attack(surrogate, d, cfg, derive_seed(base, "transfer", first, d, *tag), chunk)
                for d in at["d_max"]
            }
        return transfers[key]

    base_seed = derive_seed(base, "predict", first, "base")
    for d, res in nested_best(transfer_of(None), _evaluation(base_model, k, base_seed), chunk).items():
        err, _ = _predict(base_model, res.scenes, k, base_seed)
        rec["base"]["transfer"][str(d)] = {
            "ade": _f(err),
            "max_displacement": _f(res.max_displacement),
            "feasible_violations": int(res.feasibility.n_final_violations),
            "ran": _ran(res),
        }
    for name in settings_of(cfg):  # noise x sigma x denoiser
        model = models[name]
        noise, denoiser = setting_noise_and_denoiser(cfg, name)
        smoothed = smoothed_predictor(model, noise, sm["n_eval"], denoiser)
        s_rec: dict[str, Any] = {}
        predict_seed = derive_seed(base, "predict", first, name)  # common random numbers per setting
        reported = _evaluation(smoothed, k, predict_seed)  # what the record reports: nested by it
        transfer = nested_best(transfer_of(name), reported, chunk)
        check_seed = derive_seed(base, "reestimate", first, name)
        clean_err, clean_u = _predict(smoothed, chunk, k, predict_seed)
        s_rec["clean"] = {"ade": _f(clean_err), "u": _f(clean_u)}
        cert, opts = chunk_certificates(cfg, name, model, chunk, noise, denoiser)
        s_rec["certificate"] = cert.records()
        s_rec["certified_ade"] = _f(cert.certified_ade(chunk.target_future.double().numpy()))
        ctx = _AttackCheck(
            smoothed,
            model,
            noise,
            cert,
            chunk,
            k,
            reestimate_draws(cfg, draws_used(cert)),
            predict_seed,
            check_seed,
            bool(ce.get("sequential_check", False)),
            int(ce.get("check_first", 0)),
        )
        attacks: dict[str, Any] = {}
        control: dict[tuple[str, float], Any] = {}  # the control-action attacks, for the threat sets
        d_top = max(at["d_max"])
        # the robust tube's boxes: only for the settings the gate names (none on selection scenes)
        robust = name in conformal_settings(cfg) and not cfg.get("selection")
        reuse: dict[str, tuple[int, torch.Tensor]] | None = (
            {} if robust and _reuse_check_draws(ce, ctx) else None
        )
        adaptive_top: Any = None
        adaptive = nested_best(
            {
                d: _attack(
                    smoothed, d, cfg, derive_seed(base, "adaptive", first, name, d), chunk, adaptive=True
                )
                for d in at["d_max"]
            },
            reported,
            chunk,
        )
        for d in at["d_max"]:
            for kind in ("transfer", "adaptive"):
                res = transfer[d] if kind == "transfer" else adaptive[d]
                if kind == "adaptive" and d == d_top:
                    adaptive_top = res
                control[(kind, float(d))] = res
                attacks[f"{kind}:{d:g}"] = _attack_entry(
                    ctx,
                    res,
                    kind,
                    d,
                    f"{kind} d_max={d:g}",
                    keep_past=kind == "adaptive",
                    keep_draws=reuse if d == d_top else None,
                    key=f"{kind}:{d_top:g}",
                )
        pgd = WhitenedL2PGD(
            smoothed,
            noise,
            at["pgd_radius"],
            steps=at["pgd_steps"],
            eot_draws=at["eot_draws"],
            seed=derive_seed(base, "pgd", first, name),
            k=k,
        ).run(chunk)
        attacks["pgd"] = _attack_entry(
            ctx, pgd, "pgd", None, f"pgd rho={at['pgd_radius']:g}", keep_draws=reuse, key="pgd"
        )
        robust_inputs = {"transfer": transfer[d_top], "adaptive": adaptive_top, "pgd": pgd}
        aimed = _statistic_attack(smoothed, cert, cfg, derive_seed(base, "statistic-pgd", first, name), chunk)
        if aimed is not None:
            label = f"statistic-pgd rho={statistic_radius(cfg):g}"
            attacks[STATISTIC_PGD] = _attack_entry(
                ctx, aimed, STATISTIC_PGD, None, label, keep_draws=reuse, key=STATISTIC_PGD
            )
            robust_inputs[STATISTIC_PGD] = aimed
        s_rec["attacks"] = attacks
        threat = threat_chunk_record(
            model, chunk, noise, denoiser, cfg, name, control, opts, ce["n_check"] or draws_used(cert)
        )
        if threat is not None:
            s_rec["threat"] = threat
        if robust:  # the robust tube's boxes: only for the settings the gate names
            s_rec["robust"] = _robust_records(
                model, chunk, noise, cfg, name, first, robust_inputs, denoiser, reuse
            )
        rec["settings"][name] = s_rec
    return rec


@dataclass(frozen=True)
class AuditShared:
    """What every audit task reads: the models (``"base"`` and one per setting), the audited scenes,
    the validated config and the chunk size (scenes per chunk; ``report.chunk_scenes``); the
    recommendation's selection scenes and their config (:mod:`trajcert.studies.audit_select`) and
    the conformal calibration scenes, where the run has them."""

    models: Any
    scenes: Any
    config: dict[str, Any]
    chunk_scenes: int
    selection: Any = None
    selection_config: dict[str, Any] | None = None
    calibration: Any = None


#: task payload tags: the selection scenes' chunks, a setting's conformal calibration
SELECTION_TASK, CALIBRATION_TASK = "selection", "calibration"


def audit_chunk_task(shared: AuditShared, payload: Any) -> Any:
    """One audit task. ``payload`` a sequence of chunk indices: the chunk records of those audited
    chunks, in order: attacks and certificates of scenes ``[i * chunk_scenes, (i + 1) * chunk_scenes)``,
    every random stream seeded from the run's seed and the chunk's first scene id
    (:func:`process_chunk`). ``("selection", indices)``: the same on the selection scenes with their
    config. ``("calibration", setting)``: that setting's conformal calibration on the calibration
    scenes (:func:`trajcert.studies.audit_derive.conformal_calibration`; independent of the chunks)."""
    size = shared.chunk_scenes
    if isinstance(payload, tuple) and payload and payload[0] == CALIBRATION_TASK:
        from trajcert.studies.audit_derive import conformal_calibration

        return conformal_calibration(shared.config, shared.models, shared.calibration, payload[1])
    scenes, cfg = shared.scenes, shared.config
    if isinstance(payload, tuple) and payload and payload[0] == SELECTION_TASK:
        assert shared.selection_config is not None  # the driver sends selection tasks only with it
        scenes, cfg, payload = shared.selection, shared.selection_config, payload[1]
    return [process_chunk(shared.models, scenes[i * size : (i + 1) * size], cfg, int(i)) for i in payload]
