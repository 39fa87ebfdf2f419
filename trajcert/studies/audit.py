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
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from certify.certificate import Certificate
from certify.empirical import compare_attack
from trajcert.seeds import derive_seed, generator
from trajcert.store import RunDir, dumps, encode, file_hash, fingerprint, scenes_hash
from trajcert.studies.audit_config import METRIC_TEXT, fingerprint_config, gate_entries, settings_of, to_toml
from trajcert.studies.audit_defaults import derive_audit_defaults
from trajcert.studies.audit_records import AttackRecord, AuditData, GateRow
from trajcert.studies.certify_run import make_certificate, scene_seed
from trajectories.metrics import ade as ade_metric
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = [
    "AuditData",
    "AuditOutcome",
    "GateRow",
    "evaluate_gate",
    "make_noise",
    "prepare_model",
    "run_audit",
]


# ------------------------------------------------------------------------------------ set-up
def make_noise(kind: str, sigma: float) -> Any:
    """``pos`` -> PositionNoise(sigma); ``ctrl`` -> ControlNoise(sigma, order=2), full rank."""
    from smoothing import noise_from_name

    return noise_from_name(kind, sigma)


def _data(cfg: dict[str, Any]) -> tuple[Scenes, Scenes]:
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


def setting_noise_and_model(cfg: dict[str, Any], name: str, model: Predictor) -> tuple[Any, Predictor]:
    """The noise of setting ``name`` and ``model`` behind its denoiser (``model`` itself without one):
    smoothing that model under the noise is the setting's denoised smoother ``S(f(D(x + eps)))``."""
    from trajcert.studies.inputs import DenoisedBase

    noise, denoiser = setting_noise_and_denoiser(cfg, name)
    return noise, (model if denoiser is None else DenoisedBase(model, denoiser))


def prepare_model(
    cfg: dict[str, Any],
    train: Scenes,
    model_dir: str | Path | None,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> tuple[Predictor, str]:
    """Load ``model_dir``, or train ``model.name`` on ``train`` and cache it; (model, description)."""
    from trajectories.training import build_model, load_checkpoint, save_checkpoint
    from trajectories.training import train as train_model

    if model_dir is not None and Path(model_dir).is_dir():
        model, _ = load_checkpoint(model_dir)
        return model.eval(), f"loaded from {model_dir}"
    if model_dir is not None:  # a built-in model or MODULE:FACTORY (imports and runs the user's module)
        from trajcert.cli.model_args import load_model

        model, _ = load_model(str(model_dir), scenes=train)
        return model.eval(), f"{model_dir} (used as it is)"
    m = cfg["model"]
    if m["name"] == "cv":
        from trajectories.predictors import ConstantVelocity

        return ConstantVelocity().eval(), "constant velocity (no training)"
    key = json.dumps(
        {"data": cfg["data"], "model": {k: v for k, v in m.items() if k != "cache_dir"}, "seed": cfg["seed"]},
        sort_keys=True,
    )
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    cache = Path(m["cache_dir"]) / "models" / f"{m['name']}-{digest}"
    if (cache / "model.pt").exists():
        model, _ = load_checkpoint(cache)
        return model.eval(), f"{m['name']} trained on the fly ({m['epochs']} epochs), cached at {cache}"
    log(f"training {m['name']} on {train.B} scenes for {m['epochs']} epochs (cached at {cache})")
    model = build_model(m["name"], seed=cfg["seed"], scenes=train)  # its horizon: the data's
    train_model(
        model,
        train,
        epochs=m["epochs"],
        batch_size=m["batch_size"],
        lr=m["lr"],
        seed=cfg["seed"],
        progress=progress,
    )
    save_checkpoint(model, cache, extra={"audit_key": json.loads(key)})
    return model.eval(), f"{m['name']} trained on the fly ({m['epochs']} epochs), cached at {cache}"


# ------------------------------------------------------------------------------------ chunk work
def _smoothed(model: Predictor, noise: Any, n: int, denoiser: Any = None) -> Any:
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


def _check_record(check: Any) -> dict[str, Any]:
    return {
        "rho_adv": _f(check.rho_adv),
        "radius_index": check.radius_index.tolist(),
        "covered": check.covered.tolist(),
        "inside": check.inside.tolist(),
        "empirical_ade": _f(check.empirical_ade),
        "certified_ade": _f(check.certified_ade),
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
    if ce["method"] == "percentile":
        opts["band"] = ce["band"]
    if ce["method"] == "bounded-mean" and ("v_max" in ce or "v_max" in derived):
        opts["v_max"] = ce.get("v_max", derived.get("v_max"))
    if ce["method"] == "alpha-trim":
        opts["summary"] = "mean" if ce["k"] > 1 else "sample"
        if "eps_y" in ce or "eps_y" in derived:
            opts["eps_y"] = ce.get("eps_y", derived.get("eps_y"))
    return opts


def conformal_settings(cfg: dict[str, Any]) -> list[str]:
    """The settings that get conformal regions (robust-tube certificates at the attacked inputs and a
    calibration): those the gate names, or the first setting when it names none (the others are
    compared with no smoothing, certified and attacked, but not calibrated, to keep the run short)."""
    from trajcert.studies.audit_config import settings_of

    names = settings_of(cfg)
    named = [g["setting"] for g in gate_entries(cfg) if g.get("setting") in names]
    return list(dict.fromkeys(named)) or [next(iter(names))]


def _robust_records(
    model: Predictor,
    chunk: Scenes,
    noise: Any,
    cfg: dict[str, Any],
    name: str,
    first: int,
    results: dict[str, Any],
    denoiser: Any = None,
) -> dict[str, list[dict[str, Any]]]:
    """Percentile certificates (the audit's n, alpha, band, k; all scenes of the chunk at once) at the
    attacked inputs of ``results`` (label -> AttackResult), keyed ``transfer:<d>``, ``adaptive:<d>``,
    ``pgd`` and ``statistic-pgd``: the boxes B(x', rho) of the robust conformal tube. Their draws are seeded apart from
    the attacks' and the clean certificates'."""
    ce = cfg["certificate"]
    d_top = max(cfg["attack"]["d_max"])
    out = {}
    for kind, res in results.items():
        label = kind if kind in ("pgd", STATISTIC_PGD) else f"{kind}:{d_top:g}"
        cert = make_certificate(
            "percentile",
            model,
            res.scenes.detach(),
            noise,
            radii=ce["radii"],
            n=ce["n"],
            alpha=ce["alpha"],
            seed=derive_seed(cfg["seed"], "robust", first, name, label),
            options={
                "k": ce["k"],
                "band": ce["band"],
                **({"denoiser": denoiser} if denoiser is not None else {}),
            },
        )
        cert.seed = cfg["seed"]
        out[label] = cert.records()
    return out


#: the certificate-aimed attack's kind (:class:`attacks.StatisticPGD`) in the records and the report
STATISTIC_PGD = "statistic-pgd"
#: certificate methods whose certified statistic the aimed attack can push (alpha-trimming: not)
AIMED_METHODS = ("percentile", "bounded-mean")


def statistic_radius(cfg: dict[str, Any]) -> float:
    """The grid radius the certificate-aimed attack pushes at: the one the findings speak of, the
    smallest grid radius >= ``attack.pgd_radius`` (:func:`trajcert.studies.audit_derive.finding_radius_index`)."""
    from trajcert.studies.audit_derive import finding_radius_index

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
    from trajcert.studies.audit_derive import finding_radius_index

    return StatisticPGD.from_certificate(
        smoothed,
        cert,
        finding_radius_index(cfg),
        steps=at["statistic_pgd_steps"],
        eot_draws=at["statistic_pgd_draws"],
        select_draws=at["statistic_pgd_select_draws"],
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


def _attack_entry(
    ctx: _AttackCheck, res: Any, kind: str, d_max: float | None, label: str, keep_past: bool = False
) -> dict[str, Any]:
    """The chunk record of one attack result ``res``: the smoothed ADE and variance proxy at the
    attacked inputs, its check against the certificate (:func:`certify.empirical.compare_attack`),
    the attacked pasts [B, H, 2] when ``keep_past`` and whether it ran an optimisation step."""
    err, u = _predict(ctx.smoothed, res.scenes, ctx.k, ctx.predict_seed)
    past = res.scenes.target_past
    check = compare_attack(
        ctx.cert,
        ctx.model,
        ctx.noise,
        ctx.chunk,
        past,
        label=label,
        n_reestimate=ctx.n_reestimate,
        seed=ctx.check_seed,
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


def _process_chunk(model: Predictor, chunk: Scenes, cfg: dict[str, Any], index: int) -> dict[str, Any]:
    from attacks import WhitenedL2PGD

    ids = chunk.scene_id.tolist()
    base, first = cfg["seed"], ids[0]  # every stream: derive_seed(seed, stage, first scene id, ...)
    torch.manual_seed(derive_seed(base, "chunk", first))
    sm, at, ce = cfg["smoothing"], cfg["attack"], cfg["certificate"]
    k = sm["k"]
    rec: dict[str, Any] = {"chunk": index, "scene_ids": ids, "settings": {}}
    base_clean, _ = _predict(model, chunk, k, derive_seed(base, "predict", first, "base"))
    rec["base"] = {"clean_ade": _f(base_clean), "transfer": {}}
    transfer: dict[float, Any] = {}
    for d in at["d_max"]:
        res = _attack(model, d, cfg, derive_seed(base, "transfer", first, d), chunk)
        transfer[d] = res
        err, _ = _predict(model, res.scenes, k, derive_seed(base, "predict", first, "base"))
        rec["base"]["transfer"][str(d)] = {
            "ade": _f(err),
            "max_displacement": _f(res.max_displacement),
            "feasible_violations": int(res.feasibility.n_final_violations),
            "ran": _ran(res),
        }
    for name in settings_of(cfg):  # noise x sigma x denoiser
        noise, denoiser = setting_noise_and_denoiser(cfg, name)
        smoothed = _smoothed(model, noise, sm["n_eval"], denoiser)
        s_rec: dict[str, Any] = {}
        predict_seed = derive_seed(base, "predict", first, name)  # common random numbers per setting
        check_seed = derive_seed(base, "reestimate", first, name)
        clean_err, clean_u = _predict(smoothed, chunk, k, predict_seed)
        s_rec["clean"] = {"ade": _f(clean_err), "u": _f(clean_u)}
        certs = []
        for b in range(chunk.B):
            opts = _certificate_options(cfg, name)
            if denoiser is not None:
                opts["denoiser"] = denoiser
            cert = make_certificate(
                ce["method"],
                model,
                chunk[b],
                noise,
                radii=ce["radii"],
                n=ce["n"],
                alpha=ce["alpha"],
                seed=scene_seed(cfg["seed"], ids[b]),
                options=opts,
            )
            cert.seed = cfg["seed"]
            certs.append(cert)
        cert = Certificate.cat(certs)
        s_rec["certificate"] = cert.records()
        s_rec["certified_ade"] = _f(cert.certified_ade(chunk.target_future.double().numpy()))
        ctx = _AttackCheck(
            smoothed, model, noise, cert, chunk, k, ce["n_check"] or ce["n"], predict_seed, check_seed
        )
        attacks: dict[str, Any] = {}
        d_top = max(at["d_max"])
        adaptive_top: Any = None
        for d in at["d_max"]:
            for kind in ("transfer", "adaptive"):
                res = (
                    transfer[d]
                    if kind == "transfer"
                    else _attack(
                        smoothed, d, cfg, derive_seed(base, "adaptive", first, name, d), chunk, adaptive=True
                    )
                )
                if kind == "adaptive" and d == d_top:
                    adaptive_top = res
                attacks[f"{kind}:{d:g}"] = _attack_entry(
                    ctx, res, kind, d, f"{kind} d_max={d:g}", keep_past=kind == "adaptive"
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
        attacks["pgd"] = _attack_entry(ctx, pgd, "pgd", None, f"pgd rho={at['pgd_radius']:g}")
        robust_inputs = {"transfer": transfer[d_top], "adaptive": adaptive_top, "pgd": pgd}
        aimed = _statistic_attack(smoothed, cert, cfg, derive_seed(base, "statistic-pgd", first, name), chunk)
        if aimed is not None:
            label = f"statistic-pgd rho={statistic_radius(cfg):g}"
            attacks[STATISTIC_PGD] = _attack_entry(ctx, aimed, STATISTIC_PGD, None, label)
            robust_inputs[STATISTIC_PGD] = aimed
        s_rec["attacks"] = attacks
        if name in conformal_settings(cfg):  # the robust tube's boxes: only for the settings the gate names
            s_rec["robust"] = _robust_records(model, chunk, noise, cfg, name, first, robust_inputs, denoiser)
        rec["settings"][name] = s_rec
    return rec


# ------------------------------------------------------------------------------------ aggregation
def _values(values: np.ndarray, metric: str) -> float:
    return float(np.nanmax(values) if metric == "attacked_ade_max" else np.nanmean(values))


def _metric(data: AuditData, cfg: dict[str, Any], g: dict[str, Any]) -> float:
    metric = g["metric"]
    radii = cfg["certificate"]["radii"]
    if g["setting"] == "base":
        return _values(data.base_transfer[float(g["d_max"])], metric)
    s = data.settings[g["setting"]]
    if metric == "certified_ade_median":
        return float(np.median(s.certified_ade[:, radii.index(g["radius"])]))
    if metric == "abstention_rate":
        return float(s.certificate.abstain[:, radii.index(g["radius"])].mean())
    if metric in ("attacked_ade_max", "attacked_ade_mean"):
        return _values(s.attack(g["attack"], g["d_max"]).ade, metric)
    if metric == "inside_rate":
        which = g.get("attack", "all")
        rates = [
            a.check.inside_rate()
            for a in s.attacks.values()
            if (which == "all" or a.kind == which) and a.check.n_covered > 0
        ]
        return float(min(rates)) if rates else math.nan
    if metric == "auroc":
        from certify.uncertainty import auroc_attacked_vs_clean

        return float(auroc_attacked_vs_clean(s.clean_u, s.attack("adaptive", g["d_max"]).u).auroc)
    raise ValueError(f"gate: unknown metric {metric!r}")


def evaluate_gate(
    data: AuditData, cfg: dict[str, Any], derived: dict[str, Any] | None = None
) -> list[GateRow]:
    """One :class:`GateRow` per entry of the gate (:func:`trajcert.studies.audit_config.gate_entries`:
    the default gate and the user's entries; NaN never passes), plus a failing row when an attack ran
    no optimisation step (``attack.iterations`` or ``attack.pgd_steps`` 0): it measured nothing.
    ``derived`` (:func:`trajcert.studies.audit_derive.derive`) holds what the conformal, collision and
    variance-proxy metrics rest on; without it those metrics are NaN (and fail)."""
    from trajcert.studies.audit_derive import DERIVED_METRICS, gate_metric

    results = []
    for g in gate_entries(cfg):
        if g["metric"] in DERIVED_METRICS:
            value = gate_metric(data, derived, cfg, g)
        elif g["metric"] == "auroc" and derived is not None and derived[g["setting"]].proxy is not None:
            value = float(derived[g["setting"]].proxy.auroc.auroc)  # u from proxy.n_draws draws
        else:
            value = _metric(data, cfg, g)
        if "max" in g:
            comparison, threshold, passed = "<=", float(g["max"]), value <= g["max"]
        else:
            comparison, threshold, passed = ">=", float(g["min"]), value >= g["min"]
        desc = ", ".join(f"{k}={g[k]}" for k in ("setting", "radius", "attack", "d_max") if k in g)
        results.append(
            GateRow(
                name=g["name"],
                metric=g["metric"],
                comparison=comparison,
                threshold=threshold,
                value=value,
                passed=bool(passed and not math.isnan(value)),
                description=f"{METRIC_TEXT[g['metric']]} ({desc})"
                + (" — not measurable" if math.isnan(value) else ""),
            )
        )
    if data.attacks_not_run:  # an attack that ran no step measured nothing: never read it as robustness
        results.append(
            GateRow(
                name="every attack ran at least one optimisation step",
                metric="attacks_ran",
                comparison="==",
                threshold=0.0,
                value=float(len(data.attacks_not_run)),
                passed=False,
                description=f"attacks that ran 0 iterations / steps: {', '.join(data.attacks_not_run)} "
                "(attack.iterations or attack.pgd_steps is 0)",
            )
        )
    return results


# ------------------------------------------------------------------------------------ outcome
@dataclass
class AuditOutcome:
    """What an audit produced: the summary, the gate verdicts and where the report is."""

    summary: dict[str, Any]
    gate: list[GateRow]
    out_dir: Path
    computed_chunks: int
    resumed_chunks: int

    @property
    def passed(self) -> bool:
        return all(g.passed for g in self.gate)

    @property
    def exit_code(self) -> int:
        return 0 if self.passed else 1


def _mean(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else math.nan


def _study_rows(data: AuditData, cfg: dict[str, Any]) -> list[dict[str, Any]]:
    rows = [
        {
            "setting": "none",
            "d_max": 0.0,
            "transfer ADE": _mean(data.base_clean),
            "adaptive ADE": _mean(data.base_clean),
        }
    ]
    for d, v in data.base_transfer.items():
        rows.append({"setting": "none", "d_max": d, "transfer ADE": _mean(v), "adaptive ADE": _mean(v)})
    for name, s in data.settings.items():
        rows.append(
            {
                "setting": name,
                "d_max": 0.0,
                "transfer ADE": _mean(s.clean_ade),
                "adaptive ADE": _mean(s.clean_ade),
            }
        )
        for d in cfg["attack"]["d_max"]:
            rows.append(
                {
                    "setting": name,
                    "d_max": float(d),
                    "transfer ADE": _mean(s.attack("transfer", d).ade),
                    "adaptive ADE": _mean(s.attack("adaptive", d).ade),
                }
            )
    return rows


def _check_row(name: str, a: AttackRecord) -> dict[str, Any]:
    c = a.check
    return {
        "setting": name,
        "attack": a.label,
        "median ||delta||_w": float(np.median(c.rho_adv)),
        "covered scenes": c.n_covered,
        "inside rate": c.inside_rate(),
        "violations": c.violations,
        "mean empirical ADE (m)": _mean(c.empirical_ade),
        "median certified ADE (m)": float(np.median(c.certified_ade[c.covered])) if c.n_covered else math.nan,
    }


def _summaries(data: AuditData, cfg: dict[str, Any]) -> tuple[dict[str, Any], dict[str, list]]:
    radii = cfg["certificate"]["radii"]
    summary: dict[str, Any] = {
        "audited scenes": len(data.scene_ids),
        "base clean ADE (m)": _mean(data.base_clean),
        "attack feasibility violations": data.violations,
    }
    derived = cfg.get("derived")
    if derived is not None:  # the data-derived defaults (audit_defaults), with where they came from
        summary[f"attack a_max (m/s^2, {derived['a_max_source']})"] = derived["a_max"]
        for name, entry in derived["settings"].items():
            if "v_max" in entry:
                summary[f"bounded-mean v_max (m/s, training split), {name}"] = entry["v_max"]
            if "eps_y" in entry:
                eps = entry["eps_y"]
                summary[f"alpha-trimming eps_y (m, training split, first / last step), {name}"] = (
                    f"{eps[0]:.3g} / {eps[-1]:.3g}"
                )
    cert_rows, check_rows = [], []
    for name, s in data.settings.items():
        row: dict[str, Any] = {"setting": name}
        for j, r in enumerate(radii):
            row[f"rho={r:g}: median bound (m)"] = float(np.median(s.certified_ade[:, j]))
            row[f"rho={r:g}: abstain"] = float(s.certificate.abstain[:, j].mean())
        cert_rows.append(row)
        check_rows += [_check_row(name, a) for a in s.attacks.values()]
    tables = {
        "ADE (mean over samples) versus d_max": _study_rows(data, cfg),
        "Certified ADE bound over the radius grid": cert_rows,
        "Certified versus empirical (inside-the-certificate rate)": check_rows,
    }
    return summary, tables


def _ade_rows(data: AuditData, cfg: dict[str, Any]) -> list[dict[str, Any]]:
    """Rows of :func:`trajcert.report.figures.plot_ade_vs_dmax`: ADE per setting, protocol and d_max."""
    rows = []
    for d, v in [(0.0, data.base_clean), *data.base_transfer.items()]:
        for protocol in ("transfer", "adaptive"):
            rows.append(
                {
                    "model": "base",
                    "protocol": protocol,
                    "smoothing": "none",
                    "sigma": None,
                    "applied": "eval",
                    "d_max": float(d),
                    "ade": _mean(v),
                }
            )
    for name, st in data.settings.items():
        kind, sigma, spec = settings_of(cfg)[name]
        if spec.strip().lower() != "none":  # a denoised setting: its own line
            kind = f"{kind}{name[name.index('+') :]}"
        for protocol in ("transfer", "adaptive"):
            rows.append(
                {
                    "model": "base",
                    "protocol": protocol,
                    "smoothing": kind,
                    "sigma": float(sigma),
                    "applied": "eval",
                    "d_max": 0.0,
                    "ade": _mean(st.clean_ade),
                }
            )
            for d in cfg["attack"]["d_max"]:
                rows.append(
                    {
                        "model": "base",
                        "protocol": protocol,
                        "smoothing": kind,
                        "sigma": float(sigma),
                        "applied": "eval",
                        "d_max": float(d),
                        "ade": _mean(st.attack(protocol, d).ade),
                    }
                )
    return rows


def _worst_scenes(
    data: AuditData,
    cfg: dict[str, Any],
    test: Scenes,
    model: Predictor,
    derived: dict[str, Any],
    figs: dict[str, Any],
) -> list[dict[str, Any]]:
    """Per setting, the scenes with the highest adaptive attacked ADE at the largest budget, each drawn
    with its certified tube, the ego's future, the attacked past and the smoothed prediction at the
    clean and at the attacked input (:func:`trajcert.studies.audit_derive.worst_scene_figure`)."""
    from trajcert.studies.audit_derive import finding_radius_index, worst_scene_figure
    from trajcert.studies.audit_guarantees import ego_future

    radii = np.asarray(cfg["certificate"]["radii"], dtype=np.float64)
    d_top = max(cfg["attack"]["d_max"])
    r_idx = finding_radius_index(cfg)
    assert test.scene_id is not None  # run_audit numbers the scenes
    pos = {int(i): j for j, i in enumerate(test.scene_id.tolist())}
    ego = ego_future(test) if test.ego is not None else None
    worst = []
    for name, s in data.settings.items():
        adv = s.attack("adaptive", d_top)
        assert adv.past is not None  # adaptive attacks keep their pasts
        order = np.argsort(-np.nan_to_num(adv.ade, nan=-np.inf), kind="stable")[
            : cfg["report"]["worst_scenes"]
        ]
        noise, denoiser = setting_noise_and_denoiser(cfg, name)
        smoothed = _smoothed(model, noise, cfg["smoothing"]["n_eval"], denoiser)
        records = s.certificate.records()
        status = derived[name].collision.get("status")
        for j in order:
            sid = int(data.scene_ids[j])
            one = test[pos[sid]]
            attacked = one.with_target_past(torch.as_tensor(adv.past[j], dtype=one.past.dtype)[None])
            with torch.no_grad():
                g = generator(scene_seed(cfg["seed"], sid))
                clean_pred = smoothed.sample(one, cfg["smoothing"]["k"], generator=g)[0]
                attacked_pred = smoothed.sample(attacked, cfg["smoothing"]["k"], generator=g)[0]
            title = f"{name}: scene {sid}"
            fig = worst_scene_figure(
                one,
                Certificate.from_records([records[j]]),
                r_idx,
                attacked_past=adv.past[j],
                attacked_pred=attacked_pred,
                clean_pred=clean_pred,
                ego=None if ego is None else ego[j : j + 1],
                r_ego=cfg["tubes"]["r_ego"],
                status=None if status is None else status[j : j + 1],
                title=title,
            )
            worst.append(
                {
                    "title": title,
                    "figure": fig,
                    "details": {
                        "setting": name,
                        f"adaptive attacked ADE at d_max={d_top:g} (m)": float(adv.ade[j]),
                        "clean smoothed ADE (m)": float(s.clean_ade[j]),
                        "||delta||_w of the attack": float(adv.check.rho_adv[j]),
                        f"certified ADE bound at rho={radii[r_idx]:g} (m)": float(s.certified_ade[j, r_idx]),
                        f"collision status at rho={radii[r_idx]:g}": "not checked"
                        if status is None
                        else str(status[j, r_idx]),
                    },
                }
            )
            figs[f"scene_{name}_{sid}"] = fig
    return worst


def _figures(
    data: AuditData, cfg: dict[str, Any], test: Scenes, model: Predictor, derived: dict[str, Any]
) -> tuple[dict, dict, list]:
    """Every setting's figures (certified ADE curve, certified accuracy, variance proxy against the
    error and its ROC), the ADE-versus-d_max lines of all settings, and the worst scenes."""
    from trajcert.report import figures as plots

    radii = np.asarray(cfg["certificate"]["radii"], dtype=np.float64)
    figs: dict[str, Any] = {}
    caps: dict[str, str] = {}
    d_top = max(cfg["attack"]["d_max"])
    figs["ade_vs_dmax"] = plots.plot_ade_vs_dmax(_ade_rows(data, cfg), split_by="protocol")
    caps["ade_vs_dmax"] = (
        "ADE under the control-action attack, transferred from the base model and adaptive, for "
        "every setting and without smoothing ('none')."
    )
    for name, s in data.settings.items():
        cert: Certificate = s.certificate
        shown = [a for a in s.attacks.values() if a.kind in ("adaptive", "pgd", STATISTIC_PGD)] + [
            s.attack("transfer", d_top)
        ]
        points = [
            {"whitened_norm": a.check.rho_adv, "ade": a.check.empirical_ade, "label": a.label} for a in shown
        ]
        figs[f"certified_ade_{name}"] = plots.plot_certified_ade_curve(
            radii,
            s.certified_ade,
            attack_points=points,
            radii_m=cert.radii_m,
            title=f"Certified ADE bound ({name})",
        )
        caps[f"certified_ade_{name}"] = (
            f"Certified ADE bound over the whitened radius ({name}; median and interquartile band over scenes) with "
            "the empirical ADE of each attack at its whitened norm. Points right of the grid are beyond any "
            "certified radius."
        )
        figs[f"certified_accuracy_{name}"] = plots.plot_certified_accuracy(
            radii, s.certified_ade, abstain=cert.abstain, radii_m=cert.radii_m
        )
        caps[f"certified_accuracy_{name}"] = (
            f"Share of scenes whose certified ADE bound is below each tolerance ({name})."
        )
        adv = s.attack("adaptive", d_top)
        proxy = derived[name].proxy
        u_clean, u_adv = (s.clean_u, adv.u) if proxy is None else (proxy.u_clean, proxy.u_attacked)
        draws = cfg["smoothing"]["n_eval"] if proxy is None else proxy.n_draws
        figs[f"variance_vs_error_{name}"] = plots.plot_variance_vs_error(
            u_clean, s.clean_ade, attacked_u=u_adv, attacked_err=adv.ade
        )
        caps[f"variance_vs_error_{name}"] = (
            f"Variance proxy u(x) from {draws} draws against the smoothed ADE "
            f"({name}), clean and adaptive d_max={d_top:g}."
        )
        figs[f"variance_roc_{name}"] = plots.plot_variance_roc(u_clean, u_adv)
        caps[f"variance_roc_{name}"] = (
            f"ROC of the variance proxy for telling attacked from clean inputs ({name})."
        )
    worst = _worst_scenes(data, cfg, test, model, derived, figs)
    return figs, caps, worst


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
    train, held_out = _data(cfg)
    if held_out.scene_id is None:
        import dataclasses

        held_out = dataclasses.replace(held_out, scene_id=torch.arange(held_out.B))
    test, calibration = audited_and_calibration(held_out, cfg)
    loaded = None if model_dir is None else prepare_model(cfg, train, model_dir, progress=progress, log=log)
    if loaded is not None:  # refused before the run folder is touched: never truncated
        from trajectories.predictors import check_horizon

        check_horizon(loaded[0], test, f"--model {model_dir}")
    fp = audit_fingerprint(cfg, model_dir, train, test, calibration, None if loaded is None else loaded[0])
    with RunDir(out, fp, kind="audit", resume=resume, force=force, outputs=AUDIT_OUTPUTS) as run:
        run.write_text("config.toml", config_text)  # only now: the run in OUT (if any) is this one
        model, model_desc = loaded or prepare_model(cfg, train, model_dir, progress=progress, log=log)
        model.eval()
        cfg = {**cfg, "derived": derive_audit_defaults(cfg, train, model)}  # read by the chunks
        done, computed, resumed = _chunks(
            run, model, test, cfg, progress, stop_after, backend, chunks_per_task
        )
        used = _configs_used(cfg, model_dir)
        return _report(
            run, done, model, model_desc, test, calibration, cfg, used, computed, resumed, progress
        )


def audited_and_calibration(held_out: Scenes, cfg: dict[str, Any]) -> tuple[Scenes, Scenes | None]:
    """``(audited, calibration)``: the held-out scenes split by group or by scene (``conformal.split``,
    :func:`trajcert.studies.audit_guarantees.conformal_split`, seeded by the audit's seed); the first
    ``data.max_scenes`` of the one part are audited, the first ``conformal.calibration_scenes`` of the
    other calibrate the conformal regions (None when fewer than 2 scenes remain for it)."""
    from trajcert.studies.audit_guarantees import conformal_split

    if held_out.B < 3:
        return held_out[: cfg["data"]["max_scenes"]], None
    calibration, rest = conformal_split(
        held_out, derive_seed(cfg["seed"], "calibration-split"), by=cfg["conformal"]["split"]
    )
    calibration = calibration[: cfg["conformal"]["calibration_scenes"]]
    return rest[: cfg["data"]["max_scenes"]], (calibration if calibration.B >= 2 else None)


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
    "work/config.toml",
)


def audit_fingerprint(
    cfg: dict[str, Any],
    model_dir: str | Path | None,
    train: Scenes,
    test: Scenes,
    calibration: Scenes | None = None,
    model_obj: Any = None,
) -> dict[str, Any]:
    """The audit's run fingerprint: the whole validated config (but the model cache folder), the
    model (its checkpoint files' SHA-256, or "trained on the fly" from the config) and the data
    (name, split, hashes of the training, the audited and the conformal calibration scenes)."""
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
    return fingerprint({"command": "audit", "config": config, "model": model, "data": data})


def _chunks(
    run: RunDir,
    model: Predictor,
    test: Scenes,
    cfg: dict[str, Any],
    progress: bool,
    stop_after: int | None,
    backend: Any = None,
    chunks_per_task: int = 1,
) -> tuple[dict[int, dict[str, Any]], int, int]:
    """Compute the chunks missing from ``work/chunks.jsonl`` on ``backend`` (default serial), in tasks
    of ``chunks_per_task`` chunks; (chunk index -> record, computed, resumed). Records are appended
    as tasks finish and the file is put in chunk order at the end; failed tasks are reported (naming
    their chunks) after the others are written."""
    import dataclasses

    from trajcert.backends import SerialBackend, TaskFailure, raise_failures, split_tasks
    from trajcert.backends.tasks import AuditShared, audit_chunk_task

    size = cfg["report"]["chunk_scenes"]
    starts = list(range(0, test.B, size))
    computed = 0
    with run.jsonl("work/chunks.jsonl", kind="audit-chunks") as chunks:
        done: dict[int, dict[str, Any]] = {int(r["chunk"]): r for r in chunks.records}
        resumed = len(done)
        tasks = split_tasks([i for i in range(len(starts)) if i not in done], chunks_per_task)
        failures: list[TaskFailure] = []
        results = (backend or SerialBackend()).map_tasks(
            audit_chunk_task,
            tasks,
            shared=AuditShared(model, test, cfg, size),
            progress=progress,
            desc="audit: attacks + certificates",
            initial=-(-resumed // chunks_per_task),
        )
        try:
            for _, result in results:
                if isinstance(result, TaskFailure):
                    failures.append(result)
                    continue
                for record in result:
                    chunks.append(record)
                    done[int(record["chunk"])] = chunks.records[
                        -1
                    ]  # as read back on resume: one representation
                    computed += 1
                if stop_after is not None and computed >= stop_after:
                    raise KeyboardInterrupt(f"stop_after={stop_after} chunks (test hook)")
        finally:
            results.close()  # a Ctrl-C: the progress bar closes and unfinished tasks are cancelled
        chunks.reorder(lambda r: int(r["chunk"]), list(range(len(starts))))
        raise_failures(
            [
                dataclasses.replace(
                    f, items=tuple(f"chunk {i} (scenes from row {starts[i]})" for i in f.items)
                )
                for f in failures
            ],
            f"audit {run.path}",
        )
    return {i: done[i] for i in range(len(starts))}, computed, resumed


def _report(
    run: RunDir,
    done: dict[int, dict[str, Any]],
    model: Predictor,
    model_desc: str,
    test: Scenes,
    calibration: Scenes | None,
    cfg: dict[str, Any],
    used: tuple[str, dict[str, str]],
    computed: int,
    resumed: int,
    progress: bool,
) -> AuditOutcome:
    """Derived results, gate, findings, summary, figures and report from the chunk records, each file
    written atomically; figures an earlier report of this run wrote and this one did not are removed
    (only files the run's manifest lists)."""
    import io

    from trajcert.report.glossary import glossary
    from trajcert.report.html import figure_to_png_bytes, write_report
    from trajcert.studies.audit_derive import audit_findings, derive, derived_tables

    out = run.path
    chunks = [done[i] for i in sorted(done)]
    data = AuditData.from_chunks(chunks)
    with tqdm(total=4, desc="audit: report", disable=not progress) as bar:
        derived = derive(data, chunks, cfg, model, test, calibration)
        bar.update(1)
        gate = evaluate_gate(data, cfg, derived)
        findings = audit_findings(data, derived, cfg, gate, gate_entries(cfg))
        if cfg["data"]["split"] == "none":
            findings.append(
                "Caution: data.split = 'none' evaluates on the training data; the conformal calibration "
                "scenes were seen in training, so the coverage statements do not hold."
            )
        summary, tables = _summaries(data, cfg)
        tables.update(derived_tables(derived, cfg, {n: s.certificate for n, s in data.settings.items()}))
        # the cache path is left out of the report so that reruns and resumed runs match byte for byte
        summary["model"] = model_desc.split(", cached at")[0]
        summary["data"] = (
            f"{cfg['data']['name']} (split {cfg['data']['split']}, first {test.B} held-out scenes "
            + (
                "of groups not used for calibration)"
                if cfg["conformal"]["split"] == "group"
                else "not used for calibration (conformal.split = scene))"
            )
        )
        summary["conformal calibration scenes"] = 0 if calibration is None else calibration.B
        summary["certificate"] = (
            f"{cfg['certificate']['method']}, n={cfg['certificate']['n']}, "
            f"alpha={cfg['certificate']['alpha']}, band={cfg['certificate']['band']}"
        )
        summary["gate verdict"] = "PASS" if all(g.passed for g in gate) else "FAIL"
        figs, caps, worst = _figures(data, cfg, test, model, derived)
        bar.update(1)
        written = set()
        for name, fig in figs.items():
            run.write_bytes(f"{name}.png", figure_to_png_bytes(fig, dpi=110))
            written.add(f"{name}.png")
        _remove_stale_figures(run, written)
        bar.update(1)
        certs = io.StringIO()
        for s in data.settings.values():
            s.certificate.to_jsonl(certs)
        run.write_text("certificates.jsonl", certs.getvalue())
        run.write_text(
            "summary.json",
            dumps({"findings": findings, "summary": summary, "gate": gate, "tables": tables}, indent=2)
            + "\n",
        )
        config_text, extra_configs = used
        with run.staged("report.html") as tmp:
            write_report(
                tmp,
                summary,
                {k: v for k, v in figs.items() if not k.startswith("scene_")},
                title="trajcert audit report",
                config_text=config_text,
                gate_results=gate,
                tables=tables,
                worst_scenes=worst,
                captions=caps,
                seed=cfg["seed"],
                date="not recorded (reproducible report)",
                findings=findings,
                glossary=glossary(data.settings),
                extra_configs=extra_configs,
            )
        bar.update(1)
    import matplotlib.pyplot as plt

    plt.close("all")
    return AuditOutcome(
        summary=summary, gate=gate, out_dir=out, computed_chunks=computed, resumed_chunks=resumed
    )


def _remove_stale_figures(run: RunDir, written: set[str]) -> None:
    """Delete the PNG figures this run's manifest lists (an earlier report of the same run wrote them)
    that this report did not write; files the manifest does not list are never touched."""
    for name in sorted(run.files):
        if name.endswith(".png") and "/" not in name and name not in written:
            (run.path / name).unlink(missing_ok=True)
