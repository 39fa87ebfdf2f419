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
* a percentile (or bounded-mean / alpha-trimming) certificate per scene over the radius grid, and
  for every attack whether the re-estimated smoothed output lies inside it (certify.empirical);
* the variance proxy u(x) (DESIGN 7) on clean and attacked inputs.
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
from trajcert.studies.audit_config import setting_name, to_toml
from trajcert.studies.audit_records import AttackRecord, AuditData, GateRow, SettingRecord
from trajcert.studies.certify_run import make_certificate, scene_seed
from trajectories.metrics import ade as ade_metric
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = ["AuditData", "AuditOutcome", "GateRow", "evaluate_gate", "make_noise", "prepare_model", "run_audit"]


# ------------------------------------------------------------------------------------ set-up
def make_noise(kind: str, sigma: float) -> Any:
    """``pos`` -> PositionNoise(sigma); ``ctrl`` -> ControlNoise(sigma, order=2), full rank."""
    from smoothing import noise_from_name

    return noise_from_name(kind, sigma)


def _data(cfg: dict[str, Any]) -> tuple[Scenes, Scenes]:
    from trajectories.datasets import default_data

    d = cfg["data"]
    return default_data(d["name"], seed=cfg["seed"], n_synthetic=d["n_synthetic"], split=d["split"])


def prepare_model(cfg: dict[str, Any], train: Scenes, model_dir: str | Path | None,
                  progress: bool = True, log: Callable[[str], None] = print) -> tuple[Predictor, str]:
    """Load ``model_dir``, or train ``model.name`` on ``train`` and cache it; (model, description)."""
    from trajectories.training import build_model, load_checkpoint, save_checkpoint
    from trajectories.training import train as train_model

    if model_dir is not None:
        model, _ = load_checkpoint(model_dir)
        return model.eval(), f"loaded from {model_dir}"
    m = cfg["model"]
    if m["name"] == "cv":
        from trajectories.predictors import ConstantVelocity

        return ConstantVelocity().eval(), "constant velocity (no training)"
    key = json.dumps({"data": cfg["data"], "model": {k: v for k, v in m.items() if k != "cache_dir"},
                      "seed": cfg["seed"]}, sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    cache = Path(m["cache_dir"]) / "models" / f"{m['name']}-{digest}"
    if (cache / "model.pt").exists():
        model, _ = load_checkpoint(cache)
        return model.eval(), f"{m['name']} trained on the fly ({m['epochs']} epochs), cached at {cache}"
    log(f"training {m['name']} on {train.B} scenes for {m['epochs']} epochs (cached at {cache})")
    model = build_model(m["name"], seed=cfg["seed"])
    train_model(model, train, epochs=m["epochs"], batch_size=m["batch_size"], lr=m["lr"], seed=cfg["seed"],
                progress=progress)
    save_checkpoint(model, cache, extra={"audit_key": json.loads(key)})
    return model.eval(), f"{m['name']} trained on the fly ({m['epochs']} epochs), cached at {cache}"


# ------------------------------------------------------------------------------------ chunk work
def _smoothed(model: Predictor, noise: Any, n: int) -> Any:
    from smoothing import SmoothedPredictor

    return SmoothedPredictor(model, noise, n=n, aggregate="index_mean")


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


def _attack(predictor: Any, d_max: float, cfg: dict[str, Any], seed: int, chunk: Scenes,
            adaptive: bool = False) -> Any:
    """The control-action attack; adaptive attacks (on a smoothed model) use scaled step sizes."""
    from attacks import ControlActionAttack
    from attacks.control_action import STUDY_LR_A, STUDY_LR_KAPPA

    a = cfg["attack"]
    scale = a["adaptive_step_scale"] if adaptive else 1.0
    return ControlActionAttack(predictor, d_max, iterations=a["iterations"], k=a["k"], eot_draws=a["eot_draws"],
                               lr_a=STUDY_LR_A * scale, lr_kappa=STUDY_LR_KAPPA * scale, seed=seed).run(chunk)


def _check_record(check: Any) -> dict[str, Any]:
    return {"rho_adv": _f(check.rho_adv), "radius_index": check.radius_index.tolist(),
            "covered": check.covered.tolist(), "inside": check.inside.tolist(),
            "empirical_ade": _f(check.empirical_ade), "certified_ade": _f(check.certified_ade)}


def _ran(result: Any) -> bool:
    """Whether an attack ran at least one optimisation step (``AttackResult.ran``)."""
    ran = getattr(result, "ran", None)
    return bool(result.loss_history.shape[0] > 0) if ran is None else bool(ran)


def _certificate_options(ce: dict[str, Any]) -> dict[str, Any]:
    """Method options of the audit's certificates: ``k`` base samples per draw, summarised by their
    mean (alpha-trimming's default summary is one sample, which k > 1 contradicts)."""
    opts: dict[str, Any] = {"k": ce["k"]}
    if ce["method"] == "percentile":
        opts["band"] = ce["band"]
    if ce["method"] == "alpha-trim":
        opts["summary"] = "mean" if ce["k"] > 1 else "sample"
    return opts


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
            "ade": _f(err), "max_displacement": _f(res.max_displacement),
            "feasible_violations": int(res.feasibility.n_final_violations), "ran": _ran(res)}
    for noise_kind in sm["noises"]:
        for sigma in sm["sigmas"]:
            name = setting_name(noise_kind, sigma)
            noise = make_noise(noise_kind, sigma)
            smoothed = _smoothed(model, noise, sm["n_eval"])
            s_rec: dict[str, Any] = {}
            predict_seed = derive_seed(base, "predict", first, name)  # common random numbers per setting
            check_seed = derive_seed(base, "reestimate", first, name)
            clean_err, clean_u = _predict(smoothed, chunk, k, predict_seed)
            s_rec["clean"] = {"ade": _f(clean_err), "u": _f(clean_u)}
            certs = []
            for b in range(chunk.B):
                opts = _certificate_options(ce)
                cert = make_certificate(ce["method"], model, chunk[b], noise, radii=ce["radii"], n=ce["n"],
                                        alpha=ce["alpha"], seed=scene_seed(cfg["seed"], ids[b]), options=opts)
                cert.seed = cfg["seed"]
                certs.append(cert)
            cert = Certificate.cat(certs)
            s_rec["certificate"] = cert.records()
            s_rec["certified_ade"] = _f(cert.certified_ade(chunk.target_future.double().numpy()))
            attacks: dict[str, Any] = {}
            for d in at["d_max"]:
                for kind in ("transfer", "adaptive"):
                    res = transfer[d] if kind == "transfer" else _attack(
                        smoothed, d, cfg, derive_seed(base, "adaptive", first, name, d), chunk, adaptive=True)
                    err, u = _predict(smoothed, res.scenes, k, predict_seed)
                    check = compare_attack(cert, model, noise, chunk, res.scenes.target_past,
                                           label=f"{kind} d_max={d:g}", n_reestimate=ce["n_check"], seed=check_seed)
                    attacks[f"{kind}:{d:g}"] = {
                        "kind": kind, "d_max": d, "ade": _f(err), "u": _f(u), "check": _check_record(check),
                        "past": _f(res.scenes.target_past.detach()) if kind == "adaptive" else None, "ran": _ran(res)}
            pgd = WhitenedL2PGD(smoothed, noise, at["pgd_radius"], steps=at["pgd_steps"], eot_draws=at["eot_draws"],
                                seed=derive_seed(base, "pgd", first, name), k=k).run(chunk)
            err, u = _predict(smoothed, pgd.scenes, k, predict_seed)
            check = compare_attack(cert, model, noise, chunk, pgd.scenes.target_past,
                                   label=f"pgd rho={at['pgd_radius']:g}", n_reestimate=ce["n_check"], seed=check_seed)
            attacks["pgd"] = {"kind": "pgd", "d_max": None, "ade": _f(err), "u": _f(u),
                              "check": _check_record(check), "past": None, "ran": _ran(pgd)}
            s_rec["attacks"] = attacks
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
        rates = [a.check.inside_rate() for a in s.attacks.values()
                 if (which == "all" or a.kind == which) and a.check.n_covered > 0]
        return float(min(rates)) if rates else math.nan
    if metric == "auroc":
        from certify.uncertainty import auroc_attacked_vs_clean

        return float(auroc_attacked_vs_clean(s.clean_u, s.attack("adaptive", g["d_max"]).u).auroc)
    raise ValueError(f"gate: unknown metric {metric!r}")


def evaluate_gate(data: AuditData, cfg: dict[str, Any]) -> list[GateRow]:
    """One :class:`GateRow` per gate entry (NaN never passes), plus a failing row when an attack ran
    no optimisation step (``attack.iterations`` or ``attack.pgd_steps`` 0): it measured nothing."""
    results = []
    for g in cfg.get("gate", []):
        value = _metric(data, cfg, g)
        if "max" in g:
            comparison, threshold, passed = "<=", float(g["max"]), value <= g["max"]
        else:
            comparison, threshold, passed = ">=", float(g["min"]), value >= g["min"]
        desc = ", ".join(f"{k}={g[k]}" for k in ("setting", "radius", "attack", "d_max") if k in g)
        results.append(GateRow(name=g["name"], metric=g["metric"], comparison=comparison, threshold=threshold,
                               value=value, passed=bool(passed and not math.isnan(value)),
                               description=f"{g['metric']} ({desc})"
                               + (" — not measurable" if math.isnan(value) else "")))
    if data.attacks_not_run:  # an attack that ran no step measured nothing: never read it as robustness
        results.append(GateRow(name="every attack ran at least one optimisation step", metric="attacks_ran",
                               comparison="==", threshold=0.0, value=float(len(data.attacks_not_run)), passed=False,
                               description=f"attacks that ran 0 iterations / steps: {', '.join(data.attacks_not_run)} "
                                           "(attack.iterations or attack.pgd_steps is 0)"))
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
    rows = [{"setting": "none", "d_max": 0.0, "transfer ADE": _mean(data.base_clean),
             "adaptive ADE": _mean(data.base_clean)}]
    for d, v in data.base_transfer.items():
        rows.append({"setting": "none", "d_max": d, "transfer ADE": _mean(v), "adaptive ADE": _mean(v)})
    for name, s in data.settings.items():
        rows.append({"setting": name, "d_max": 0.0, "transfer ADE": _mean(s.clean_ade),
                     "adaptive ADE": _mean(s.clean_ade)})
        for d in cfg["attack"]["d_max"]:
            rows.append({"setting": name, "d_max": float(d), "transfer ADE": _mean(s.attack("transfer", d).ade),
                         "adaptive ADE": _mean(s.attack("adaptive", d).ade)})
    return rows


def _check_row(name: str, a: AttackRecord) -> dict[str, Any]:
    c = a.check
    return {"setting": name, "attack": a.label, "median ||delta||_w": float(np.median(c.rho_adv)),
            "covered scenes": c.n_covered, "inside rate": c.inside_rate(), "violations": c.violations,
            "mean empirical ADE (m)": _mean(c.empirical_ade),
            "median certified ADE (m)": float(np.median(c.certified_ade[c.covered])) if c.n_covered else math.nan}


def _variance_row(s: SettingRecord, d_top: float) -> dict[str, Any]:
    from certify.uncertainty import auroc_attacked_vs_clean, spearman_with_error

    adv = s.attack("adaptive", d_top)
    finite = np.isfinite(s.clean_u) & np.isfinite(s.clean_ade)
    rho_s = float(spearman_with_error(s.clean_u, s.clean_ade).statistic) if finite.sum() >= 3 else math.nan
    return {"setting": s.name, "Spearman(u, ADE) clean": rho_s,
            f"AUROC adaptive d_max={d_top:g}": auroc_attacked_vs_clean(s.clean_u, adv.u).auroc,
            "mean u clean": _mean(s.clean_u), "mean u attacked": _mean(adv.u)}


def _summaries(data: AuditData, cfg: dict[str, Any]) -> tuple[dict[str, Any], dict[str, list]]:
    radii = cfg["certificate"]["radii"]
    summary: dict[str, Any] = {"audited scenes": len(data.scene_ids), "base clean ADE (m)": _mean(data.base_clean),
                               "attack feasibility violations": data.violations}
    cert_rows, check_rows, var_rows = [], [], []
    d_top = max(cfg["attack"]["d_max"])
    for name, s in data.settings.items():
        row: dict[str, Any] = {"setting": name}
        for j, r in enumerate(radii):
            row[f"rho={r:g}: median bound (m)"] = float(np.median(s.certified_ade[:, j]))
            row[f"rho={r:g}: abstain"] = float(s.certificate.abstain[:, j].mean())
        cert_rows.append(row)
        check_rows += [_check_row(name, a) for a in s.attacks.values()]
        var_rows.append(_variance_row(s, d_top))
    tables = {"ADE (mean over samples) versus d_max": _study_rows(data, cfg),
              "Certified ADE bound over the radius grid": cert_rows,
              "Certified versus empirical (inside-the-certificate rate)": check_rows,
              "Variance proxy": var_rows}
    return summary, tables


def _ade_rows(data: AuditData, cfg: dict[str, Any]) -> list[dict[str, Any]]:
    """Rows of :func:`trajcert.report.figures.plot_ade_vs_dmax`: ADE per setting, protocol and d_max."""
    rows = []
    for d, v in [(0.0, data.base_clean), *data.base_transfer.items()]:
        for protocol in ("transfer", "adaptive"):
            rows.append({"model": "base", "protocol": protocol, "smoothing": "none", "sigma": None, "applied": "eval",
                         "d_max": float(d), "ade": _mean(v)})
    for name, st in data.settings.items():
        kind, sigma = name.split("-")
        for protocol in ("transfer", "adaptive"):
            rows.append({"model": "base", "protocol": protocol, "smoothing": kind, "sigma": float(sigma),
                         "applied": "eval", "d_max": 0.0, "ade": _mean(st.clean_ade)})
            for d in cfg["attack"]["d_max"]:
                rows.append({"model": "base", "protocol": protocol, "smoothing": kind, "sigma": float(sigma),
                             "applied": "eval", "d_max": float(d), "ade": _mean(st.attack(protocol, d).ade)})
    return rows


def _worst_scenes(data: AuditData, cfg: dict[str, Any], test: Scenes, model: Predictor,
                  figs: dict[str, Any]) -> list[dict[str, Any]]:
    """The scenes with the highest adaptive attacked ADE at the largest budget, drawn one by one."""
    from trajcert.report import figures as plots

    radii = np.asarray(cfg["certificate"]["radii"], dtype=np.float64)
    first = next(iter(data.settings))
    s = data.settings[first]
    adv = s.attack("adaptive", max(cfg["attack"]["d_max"]))
    order = np.argsort(-np.nan_to_num(adv.ade, nan=-np.inf), kind="stable")[: cfg["report"]["worst_scenes"]]
    pos = {int(i): j for j, i in enumerate(test.scene_id.tolist())}
    kind, sigma = first.split("-")
    smoothed = _smoothed(model, make_noise(kind, float(sigma)), cfg["smoothing"]["n_eval"])
    r_idx = min(int(np.searchsorted(radii, cfg["attack"]["pgd_radius"])), len(radii) - 1)
    records = s.certificate.records()
    worst = []
    for j in order:
        sid = int(data.scene_ids[j])
        one = test[pos[sid]]
        with torch.no_grad():
            g = generator(scene_seed(cfg["seed"], sid))
            base_pred = model.sample(one, cfg["smoothing"]["k"], generator=g)[0]
            sm_pred = smoothed.sample(one, cfg["smoothing"]["k"], generator=g)[0]
        assert adv.past is not None  # adaptive attacks keep their pasts
        fig = plots.plot_scene(one, 0, base_pred=base_pred, smoothed_pred=sm_pred,
                               attacked_past=torch.as_tensor(adv.past[j]),
                               certificate=Certificate.from_records([records[j]]), radius_index=r_idx,
                               title=f"scene {sid}")
        worst.append({"title": f"scene {sid}", "figure": fig, "details": {
            "adaptive attacked ADE (m)": float(adv.ade[j]), "clean smoothed ADE (m)": float(s.clean_ade[j]),
            "||delta||_w": float(adv.check.rho_adv[j]), f"certified ADE at rho={radii[r_idx]:g}":
            float(s.certified_ade[j, r_idx])}})
        figs[f"scene_{sid}"] = fig
    return worst


def _figures(data: AuditData, cfg: dict[str, Any], test: Scenes, model: Predictor) -> tuple[dict, dict, list]:
    from trajcert.report import figures as plots

    radii = np.asarray(cfg["certificate"]["radii"], dtype=np.float64)
    first = next(iter(data.settings))
    s = data.settings[first]
    cert: Certificate = s.certificate
    figs: dict[str, Any] = {}
    caps: dict[str, str] = {}
    d_top = max(cfg["attack"]["d_max"])
    shown = [a for a in s.attacks.values() if a.kind in ("adaptive", "pgd")] + [s.attack("transfer", d_top)]
    points = [{"whitened_norm": a.check.rho_adv, "ade": a.check.empirical_ade, "label": a.label} for a in shown]
    figs["certified_ade"] = plots.plot_certified_ade_curve(radii, s.certified_ade, attack_points=points,
                                                           radii_m=cert.radii_m, title=f"Certified ADE bound ({first})")
    caps["certified_ade"] = (f"Certified ADE bound over the whitened radius ({first}; median and interquartile band "
                             "over scenes) with the empirical ADE of each attack at its whitened norm. Points right "
                             "of the grid are beyond any certified radius.")
    figs["certified_accuracy"] = plots.plot_certified_accuracy(radii, s.certified_ade, abstain=cert.abstain,
                                                               radii_m=cert.radii_m)
    caps["certified_accuracy"] = "Share of scenes whose certified ADE bound is below each tolerance."
    figs["ade_vs_dmax"] = plots.plot_ade_vs_dmax(_ade_rows(data, cfg), split_by="protocol")
    caps["ade_vs_dmax"] = "ADE under the control-action attack, transferred from the base model and adaptive."
    adv = s.attack("adaptive", d_top)
    figs["variance_vs_error"] = plots.plot_variance_vs_error(s.clean_u, s.clean_ade, attacked_u=adv.u,
                                                             attacked_err=adv.ade)
    caps["variance_vs_error"] = f"Variance proxy u(x) against the smoothed ADE ({first}), clean and adaptive d_max={d_top:g}."
    figs["variance_roc"] = plots.plot_variance_roc(s.clean_u, adv.u)
    caps["variance_roc"] = "ROC of the variance proxy for telling attacked from clean inputs."
    worst = _worst_scenes(data, cfg, test, model, figs)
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
    """
    out = Path(out_dir)
    config_text = to_toml(cfg)
    train, test = _data(cfg)
    test = test[: cfg["data"]["max_scenes"]]
    if test.scene_id is None:
        import dataclasses

        test = dataclasses.replace(test, scene_id=torch.arange(test.B))
    loaded = None if model_dir is None else prepare_model(cfg, train, model_dir, progress=progress, log=log)
    fp = audit_fingerprint(cfg, model_dir, train, test)
    with RunDir(out, fp, kind="audit", resume=resume, force=force, outputs=AUDIT_OUTPUTS) as run:
        run.write_text("config.toml", config_text)  # only now: the run in OUT (if any) is this one
        model, model_desc = loaded or prepare_model(cfg, train, model_dir, progress=progress, log=log)
        model.eval()
        done, computed, resumed = _chunks(run, model, test, cfg, progress, stop_after)
        return _report(run, done, model, model_desc, test, cfg, config_text, computed, resumed, progress)


#: what an audit writes (besides the figures); a folder holding any of them without a manifest is
#: refused unless --force
AUDIT_OUTPUTS = ("report.html", "summary.json", "certificates.jsonl", "config.toml", "work/chunks.jsonl",
                 "work/config.toml")


def audit_fingerprint(cfg: dict[str, Any], model_dir: str | Path | None, train: Scenes,
                      test: Scenes) -> dict[str, Any]:
    """The audit's run fingerprint: the whole validated config (but the model cache folder), the
    model (its checkpoint files' SHA-256, or "trained on the fly" from the config) and the data
    (name, split, hashes of the training and the audited scenes)."""
    from trajectories.training import CONFIG_FILE, MODEL_FILE

    config = {**cfg, "model": {k: v for k, v in cfg["model"].items() if k != "cache_dir"}}
    if model_dir is None:
        model: dict[str, Any] = {"trained_on_the_fly": dict(config["model"])}
    else:
        model = {"model_sha256": file_hash(Path(model_dir) / MODEL_FILE),
                 "config_sha256": file_hash(Path(model_dir) / CONFIG_FILE)}
    data = {"name": cfg["data"]["name"], "split": cfg["data"]["split"], "train_sha256": scenes_hash(train),
            "audited_sha256": scenes_hash(test)}
    return fingerprint({"command": "audit", "config": config, "model": model, "data": data})


def _chunks(run: RunDir, model: Predictor, test: Scenes, cfg: dict[str, Any], progress: bool,
            stop_after: int | None) -> tuple[dict[int, dict[str, Any]], int, int]:
    """Compute the chunks missing from ``work/chunks.jsonl``; (chunk index -> record, computed, resumed)."""
    size = cfg["report"]["chunk_scenes"]
    starts = list(range(0, test.B, size))
    computed = 0
    with run.jsonl("work/chunks.jsonl", kind="audit-chunks") as chunks:
        done: dict[int, dict[str, Any]] = {int(r["chunk"]): r for r in chunks.records}
        resumed = len(done)
        bar = tqdm(total=len(starts), initial=resumed, desc="audit: attacks + certificates", unit="chunk",
                   disable=not progress)
        for index, start in enumerate(starts):
            if index in done:
                continue
            chunks.append(_process_chunk(model, test[start:start + size], cfg, index))
            done[index] = chunks.records[-1]  # as read back on resume: one representation
            computed += 1
            bar.update(1)
            if stop_after is not None and computed >= stop_after:
                bar.close()
                raise KeyboardInterrupt(f"stop_after={stop_after} chunks (test hook)")
        bar.close()
    return {i: done[i] for i in range(len(starts))}, computed, resumed


def _report(run: RunDir, done: dict[int, dict[str, Any]], model: Predictor, model_desc: str, test: Scenes,
            cfg: dict[str, Any], config_text: str, computed: int, resumed: int, progress: bool) -> AuditOutcome:
    """Gate, summary, figures and report from the chunk records, each file written atomically."""
    import io

    from trajcert.report.html import figure_to_png_bytes, write_report

    out = run.path
    chunks = [done[i] for i in sorted(done)]
    data = AuditData.from_chunks(chunks)
    gate = evaluate_gate(data, cfg)
    summary, tables = _summaries(data, cfg)
    # the cache path is left out of the report so that reruns and resumed runs match byte for byte
    summary["model"] = model_desc.split(", cached at")[0]
    summary["data"] = f"{cfg['data']['name']} (split {cfg['data']['split']}, first {test.B} held-out scenes)"
    summary["certificate"] = (f"{cfg['certificate']['method']}, n={cfg['certificate']['n']}, "
                              f"alpha={cfg['certificate']['alpha']}, band={cfg['certificate']['band']}")
    summary["gate verdict"] = "PASS" if all(g.passed for g in gate) else "FAIL"
    with tqdm(total=3, desc="audit: report", disable=not progress) as bar:
        figs, caps, worst = _figures(data, cfg, test, model)
        bar.update(1)
        for name, fig in figs.items():
            run.write_bytes(f"{name}.png", figure_to_png_bytes(fig, dpi=110))
        bar.update(1)
        certs = io.StringIO()
        for s in data.settings.values():
            s.certificate.to_jsonl(certs)
        run.write_text("certificates.jsonl", certs.getvalue())
        run.write_text("summary.json", dumps({"summary": summary, "gate": gate, "tables": tables}, indent=2) + "\n")
        with run.staged("report.html") as tmp:
            write_report(tmp, summary, {k: v for k, v in figs.items() if not k.startswith("scene_")},
                         title="trajcert audit report", config_text=config_text, gate_results=gate, tables=tables,
                         worst_scenes=worst, captions=caps, seed=cfg["seed"], date="not recorded (reproducible report)")
        bar.update(1)
    import matplotlib.pyplot as plt

    plt.close("all")
    return AuditOutcome(summary=summary, gate=gate, out_dir=out, computed_chunks=computed, resumed_chunks=resumed)
