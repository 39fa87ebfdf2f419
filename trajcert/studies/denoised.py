"""The denoised-smoothing study: how tight the certificates get with a denoiser, and at what cost.

``trajcert study --config lgap-denoised`` (``trajcert/configs/study/lgap-denoised.toml``). On the
held-out scenes of the certified study (the same checkpoint, split and seeded subset, see
:func:`trajcert.studies.certified.held_out_subset`), with percentile (median) smoothing:

1. **trade-off** (``[[setting]]``): per setting (base model, noise, sigma, denoiser and the noise
   level ``train_sigma`` of a model trained *through* the denoiser, 0 for the base checkpoint) the
   median over scenes of the certified ADE bound at each radius of ``certificate.radii`` against the
   clean ADE of the certified statistic (the certificate's ``center``, the sample median of the
   draws at the clean input), next to the base model's own ADE (mean over ``base_k`` samples);
2. **moving targets** (``[moving]``): on the held-out scenes whose target moves at >= ``min_speed``
   at the prediction time, the control-action attack transferred from the unsmoothed base model
   (the seed study's protocol) at each ``d_max``; per attack its whitened norm (and, for a linear
   denoiser, the projected norm), whether a finite certificate covers it (a grid radius >= its
   norm with a finite box), and the certified ADE bound at that radius;
3. **sigma sweep** (``[sweep]``): the median certified ADE bound and the certified accuracy (share
   of scenes whose certified ADE bound is <= ``tolerance`` metres) over the radius in metres
   (``rho * sigma``; for control noise the position-equivalent sigma), one curve per noise level
   and denoiser, with the envelope over sigma; one figure per noise model;
4. **tightness** (settings with ``tightness = true``): :class:`attacks.StatisticPGD`, a whitened-L2
   PGD on the smoothed median itself, at each radius of ``tightness.radii``; its violations under
   the corrected check (:func:`certify.empirical.compare_attack`, ``rule="ci"``) and the tightness
   ratio (:func:`certify.empirical.tightness`: empirical worst deviation / certified deviation).

Models trained through a denoiser are written to ``OUT/models/<tag>/`` (one fresh noise draw per
batch through :class:`smoothing.DenoisedNoise`, seeded). Everything goes through the run store
(:class:`trajcert.store.RunDir`): ``manifest.jsonl`` holds the fingerprint (the config, the base
checkpoints' hashes, the scenes' hash); the stages are resumable JSON lines (``tradeoff.jsonl``,
``moving.jsonl``, ``sweep.jsonl``, ``tightness.jsonl``); the outputs are ``results.json``,
``table.md`` and the sweep figures. Every random stream is seeded with
:func:`trajcert.seeds.derive_seed` from ``seed`` and the work's identity.

Where things are: :mod:`~trajcert.studies.denoised_config` (the config), this module (the data, the
models, the four stages and the driver), :mod:`~trajcert.studies.denoised_outputs` (the tables and
the sweep figure).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trajcert.seeds import derive_seed, generator
from trajcert.studies.denoised_config import SCHEMA, load_denoised_config
from trajcert.studies.denoised_outputs import sweep_figure, tables

__all__ = [
    "SCHEMA",
    "DenoisedOutcome",
    "load_denoised_config",
    "moving_mask",
    "run_denoised_study",
    "sweep_figure",
    "tables",
]


# ------------------------------------------------------------------------------------------ pieces
def moving_mask(scenes: Any, min_speed: float) -> torch.Tensor:
    """Scenes whose target moves at >= ``min_speed`` m/s at the prediction time (last observed
    step: ``||p_0 - p_{-1}|| / dt``), bool [B]."""
    p = scenes.target_past
    speed = (p[:, -1] - p[:, -2]).norm(dim=-1) / scenes.dt
    return speed >= float(min_speed)


@dataclass
class _Data:
    models: dict[str, Any]
    hashes: dict[str, str]
    train: Any
    test: Any
    scenes: Any


def _data(cfg: Mapping[str, Any]) -> _Data:
    from trajcert.store import file_hash
    from trajcert.studies.certified import held_out_subset
    from trajcert.studies.inputs import checkpoint_split
    from trajectories.training import load_checkpoint

    models, hashes, split = {}, {}, None
    for m in cfg["model"]:
        ckpt = Path(m["checkpoint"])
        if not (ckpt / "model.pt").is_file():
            raise ValueError(
                f"config key 'model' ({m['name']}): {ckpt} holds no model.pt; train one with "
                f"`trajcert train --data {cfg['data']['name']} --model {m['name']} --out {ckpt}`"
            )
        model, spec = load_checkpoint(ckpt)
        extra = spec.get("extra", {})
        this = (
            extra.get("data_path", extra.get("data")),
            int(extra.get("seed", 0)),
            extra.get("split", "group"),
            repr(extra.get("loading")),
        )
        if split is not None and this != split[0]:
            raise ValueError(
                f"config key 'model': {ckpt} was trained on other data or another split {this} than {split[0]}"
            )
        if split is None:  # the data are loaded once, for the first checkpoint; the others match it
            split = (
                this,
                checkpoint_split(cfg["data"]["name"], extra, str(ckpt), cfg["data"]["n_synthetic"]),
            )
        models[m["name"]] = model.eval()
        hashes[m["name"]] = file_hash(ckpt)
    assert split is not None
    train, test = split[1]
    if test.scene_id is None:
        test = dataclasses.replace(test, scene_id=torch.arange(test.B))
    scenes = held_out_subset(test, cfg["data"]["scenes_per_subject"], derive_seed(cfg["seed"], "subset"))
    return _Data(models, hashes, train, test, scenes)


def _tag(model: str, noise: str, sigma: float, denoiser: str) -> str:
    return f"{model}-{noise}{sigma:g}-{denoiser.replace(':', '')}"


def _model_for(
    cfg: Mapping[str, Any],
    d: _Data,
    run: Any,
    model: str,
    noise: str,
    train_sigma: float,
    denoiser: str,
    log: Callable[[str], None],
) -> Any:
    """The base checkpoint (``train_sigma == 0``), or the model trained through ``denoiser`` at
    ``train_sigma`` (cached in ``OUT/models/<tag>/``)."""
    if train_sigma == 0:
        return d.models[model]
    from smoothing import DenoisedNoise, denoiser_from_spec, noise_from_name
    from trajectories.training import build_model, load_checkpoint, save_checkpoint, train

    tag = _tag(model, noise, train_sigma, denoiser)
    folder = run.path / "models" / tag
    if (folder / "model.pt").is_file() and f"models/{tag}/model.pt" in run.files:
        return load_checkpoint(folder)[0].eval()
    epochs = next(m["epochs"] for m in cfg["model"] if m["name"] == model)
    kind = type(d.models[model]).__name__.lower()
    kind = {"cvae": "cvae", "multimodal": "multimodal"}.get(kind, model)
    net = build_model(kind, seed=derive_seed(cfg["seed"], "init", tag) % (2**31), scenes=d.train)
    noise_t = noise_from_name(noise, train_sigma)
    t0 = time.time()
    log(f"training {tag} ({epochs} epochs, {kind} through {denoiser} at sigma {train_sigma:g})")
    train(
        net,
        d.train,
        epochs=epochs,
        lr_schedule="cosine",
        progress=False,
        noise=DenoisedNoise(noise_t, denoiser_from_spec(denoiser, noise_t)),
        seed=derive_seed(cfg["seed"], "train", tag) % (2**31),
    )
    save_checkpoint(
        net,
        folder,
        extra={
            "data": cfg["data"]["name"],
            "trained_through": denoiser,
            "train_sigma": train_sigma,
            "noise": noise,
            "train_s": round(time.time() - t0, 1),
        },
    )
    for f in sorted(folder.iterdir()):
        run.register(f.relative_to(run.path))
    return net.eval()


def _certificate(
    model: Any,
    scenes: Any,
    noise: Any,
    denoiser: Any,
    radii: list[float],
    n: int | str,
    cc: Mapping[str, Any],
    seed: int,
) -> Any:
    from certify.percentile import percentile_certificate

    if n == "auto":  # the anytime-valid certificate (binomial order statistics at every look)
        from certify.sequential_certificates import sequential_percentile_certificate
        from trajcert.studies.certify_run import draws_setting, sequential_plan

        n_max, settings = draws_setting(cc)
        return sequential_percentile_certificate(
            model,
            scenes,
            noise,
            radii,
            cc["alpha"],
            sequential_plan(settings, n_max),
            summary=cc["summary"],
            k=cc["k"],
            seed=seed,
            denoiser=denoiser,
        )
    return percentile_certificate(
        model,
        scenes,
        noise,
        radii=radii,
        n=int(n),
        alpha=cc["alpha"],
        band=cc["band"],
        summary=cc["summary"],
        k=cc["k"],
        seed=seed,
        denoiser=denoiser,
    )


def _draws(cert: Any) -> dict[str, float]:
    """The draws per scene of a sequential certificate (median, mean; nothing for a fixed n)."""
    if "n" not in cert.per_scene:
        return {}
    used = np.asarray(cert.per_scene["n"], dtype=np.float64)
    return {"draws_median": float(np.median(used)), "draws_mean": float(used.mean())}


def _centre_ade(cert: Any, scenes: Any) -> np.ndarray:
    from trajectories.metrics import ade

    centre = torch.as_tensor(cert.center, dtype=scenes.target_future.dtype)[:, None]
    return ade(centre, scenes.target_future).numpy()


def _median(x: np.ndarray, axis: int = 0) -> list[float]:
    return [float(v) for v in np.median(x, axis=axis)]


def _base_ade(model: Any, scenes: Any, k: int, seed: int) -> float:
    from trajectories.metrics import ade

    with torch.no_grad():
        return float(ade(model.sample(scenes, k, generator=generator(seed)), scenes.target_future).mean())


# ------------------------------------------------------------------------------------------ stages
def _centre_se(centre: np.ndarray, scenes: Any) -> dict[str, Any]:
    """The clean ADE's CR1 standard error over the scenes' independent units (None with one unit)."""
    from trajcert.studies.study_units import mean_se

    c = mean_se(centre, scenes)
    return {"centre_ade_se": float(c.se) if np.isfinite(c.se) else None, "units": int(c.groups)}


def _tradeoff(cfg: Mapping[str, Any], d: _Data, run: Any, log: Callable[[str], None]) -> list[dict[str, Any]]:
    from smoothing import denoiser_from_spec, noise_from_name

    cc = cfg["certificate"]
    jl = run.jsonl("tradeoff.jsonl", kind="study-denoised-tradeoff")
    done = {r["index"]: r for r in jl.records}
    base_ade = {
        name: _base_ade(m, d.scenes, cc["base_k"], derive_seed(cfg["seed"], "base-ade", name))
        for name, m in d.models.items()
    }
    for i, s in enumerate(cfg["setting"]):
        if i in done:
            continue
        model = _model_for(cfg, d, run, s["model"], s["noise"], s["train_sigma"], s["denoiser"], log)
        noise = noise_from_name(s["noise"], s["sigma"])
        den = denoiser_from_spec(s["denoiser"], noise)
        t0 = time.time()
        cert = _certificate(
            model, d.scenes, noise, den, cc["radii"], cc["n"], cc, derive_seed(cfg["seed"], "tradeoff", i)
        )
        bound = cert.certified_ade(d.scenes.target_future)
        centre = _centre_ade(cert, d.scenes)
        rec = {
            "index": i,
            **s,
            "radii": cc["radii"],
            "median_bound": _median(bound),
            "abstain_rate": [float(v) for v in cert.abstain.mean(axis=0)],
            "centre_ade": float(centre.mean()),
            **_centre_se(centre, d.scenes),
            "base_ade": base_ade[s["model"]],
            "ratio": float(centre.mean() / base_ade[s["model"]]),
            **_draws(cert),
            "time_s": round(time.time() - t0, 2),
        }
        jl.append(rec)
        done[i] = rec
        log(
            f"setting {i} {_tag(s['model'], s['noise'], s['sigma'], s['denoiser'])} train_sigma "
            f"{s['train_sigma']:g}: median bound {np.round(rec['median_bound'], 3).tolist()} m, "
            f"centre ADE {rec['centre_ade']:.3f} m ({rec['ratio']:.2f} x base)"
        )
    return [done[i] for i in range(len(cfg["setting"]))]


def _moving(cfg: Mapping[str, Any], d: _Data, run: Any, log: Callable[[str], None]) -> list[dict[str, Any]]:
    from attacks import ControlActionAttack
    from smoothing import denoiser_from_spec, noise_from_name, projected_whitened_norm

    mv, cc = cfg["moving"], cfg["certificate"]
    s = mv
    scenes = d.test[moving_mask(d.test, mv["min_speed"])]
    jl = run.jsonl("moving.jsonl", kind="study-denoised-moving")
    done = {r["d_max"]: r for r in jl.records}
    if all(dm in done for dm in mv["d_max"]):
        return [done[dm] for dm in mv["d_max"]]
    model = _model_for(cfg, d, run, s["model"], s["noise"], mv["train_sigma"], s["denoiser"], log)
    noise = noise_from_name(s["noise"], mv["sigma"])
    den = denoiser_from_spec(s["denoiser"], noise)
    cert = _certificate(
        model, scenes, noise, den, mv["radii"], cc["n"], cc, derive_seed(cfg["seed"], "moving")
    )
    radii = np.asarray(cert.radii)
    finite = ~cert.abstain  # [B, R]
    base = d.models[s["model"]]
    for dm in mv["d_max"]:
        if dm in done:
            continue
        t0 = time.time()
        attack = ControlActionAttack(
            base,
            d_max=dm,
            iterations=mv["iterations"],
            k=mv["k"],
            seed=derive_seed(cfg["seed"], "moving-attack", dm) % (2**31),
        )
        result = attack.run(scenes)
        past = result.scenes.target_past.detach()
        plain = noise.whitened_norm(scenes, past).double().numpy()
        ade_seed = derive_seed(cfg["seed"], "moving-ade", dm)
        clean_ade = _base_ade(base, scenes, mv["k"], ade_seed)
        attacked_ade = _base_ade(base, result.scenes, mv["k"], ade_seed)
        proj = projected_whitened_norm(noise, scenes, past, den).double().numpy()
        idx = np.searchsorted(radii, plain - 1e-9, side="left")  # smallest grid radius >= the norm
        covered = np.zeros(scenes.B, dtype=bool)
        bound = np.full(scenes.B, np.inf)
        ade_cert = cert.certified_ade(scenes.target_future)  # [B, R]
        for b in range(scenes.B):
            if idx[b] < len(radii) and finite[b, idx[b]]:
                covered[b], bound[b] = True, ade_cert[b, idx[b]]
        rec = {
            "d_max": dm,
            "scenes": int(scenes.B),
            "model": mv["model"],
            "noise": mv["noise"],
            "sigma": mv["sigma"],
            "train_sigma": mv["train_sigma"],
            "denoiser": s["denoiser"],
            "covered_rate": float(covered.mean()),
            "covered": int(covered.sum()),
            "base_clean_ade": clean_ade,
            "base_attacked_ade": attacked_ade,
            "median_norm": float(np.median(plain)),
            "max_norm": float(plain.max()),
            "median_projected_norm": float(np.nanmedian(proj)) if np.isfinite(proj).any() else math.nan,
            "median_bound_at_norm": float(np.median(bound)) if covered.any() else math.inf,
            "median_bound_covered": float(np.median(bound[covered])) if covered.any() else math.inf,
            **_draws(cert),
            "time_s": round(time.time() - t0, 1),
        }
        jl.append(rec)
        done[dm] = rec
        log(
            f"moving d_max {dm:g}: {rec['covered']}/{rec['scenes']} covered, median bound at the attack's "
            f"radius {rec['median_bound_at_norm']:.2f} m"
        )
    return [done[dm] for dm in mv["d_max"]]


def _sweep(cfg: Mapping[str, Any], d: _Data, run: Any, log: Callable[[str], None]) -> list[dict[str, Any]]:
    from smoothing import denoiser_from_spec, noise_from_name

    sw, cc = cfg["sweep"], cfg["certificate"]
    jl = run.jsonl("sweep.jsonl", kind="study-denoised-sweep")
    key = lambda r: (r["noise"], r["sigma"], r["denoiser"])  # noqa: E731
    done = {key(r): r for r in jl.records}
    model = d.models[sw["model"]]
    out = []
    for kind in sw["noises"]:
        for sigma in sw["sigmas"]:
            for spec in sw["denoisers"]:
                k = (kind, sigma, spec)
                if k not in done:
                    noise = noise_from_name(kind, sigma)
                    cert = _certificate(
                        model,
                        d.scenes,
                        noise,
                        denoiser_from_spec(spec, noise),
                        sw["radii"],
                        sw["n"],
                        cc,
                        derive_seed(cfg["seed"], "sweep", *k),
                    )
                    bound = cert.certified_ade(d.scenes.target_future)
                    rec = {
                        "noise": kind,
                        "sigma": sigma,
                        "denoiser": spec,
                        "radii": sw["radii"],
                        "radii_m": [r * sigma for r in sw["radii"]],
                        "median_bound": _median(bound),
                        "certified_accuracy": [float(v) for v in (bound <= sw["tolerance"]).mean(axis=0)],
                        "centre_ade": float(_centre_ade(cert, d.scenes).mean()),
                    }
                    jl.append(rec)
                    done[k] = rec
                    log(
                        f"sweep {kind} sigma {sigma:g} {spec}: median bound "
                        f"{np.round(rec['median_bound'], 2).tolist()}"
                    )
                out.append(done[k])
    return out


def _tightness(
    cfg: Mapping[str, Any], d: _Data, run: Any, log: Callable[[str], None]
) -> list[dict[str, Any]]:
    from attacks import StatisticPGD
    from certify.empirical import compare_attack, tightness
    from smoothing import SmoothedPredictor, denoiser_from_spec, noise_from_name

    tg, cc = cfg["tightness"], cfg["certificate"]
    jl = run.jsonl("tightness.jsonl", kind="study-denoised-tightness")
    done = {(r["index"], r["rho"]): r for r in jl.records}
    out = []
    for i, s in enumerate(cfg["setting"]):
        if not s["tightness"]:
            continue
        if all((i, r) in done for r in tg["radii"]):
            out += [done[(i, r)] for r in tg["radii"]]
            continue
        model = _model_for(cfg, d, run, s["model"], s["noise"], s["train_sigma"], s["denoiser"], log)
        noise = noise_from_name(s["noise"], s["sigma"])
        den = denoiser_from_spec(s["denoiser"], noise)
        cert = _certificate(
            model, d.scenes, noise, den, cc["radii"], cc["n"], cc, derive_seed(cfg["seed"], "tradeoff", i)
        )  # the trade-off row's certificate
        smoothed = SmoothedPredictor(model, noise, n=tg["eot_draws"], denoiser=den)
        for rho in tg["radii"]:
            if (i, rho) in done:
                out.append(done[(i, rho)])
                continue
            t0 = time.time()
            r = list(cert.radii).index(rho)
            attack = StatisticPGD(
                smoothed,
                rho,
                cert.lower[:, r],
                cert.upper[:, r],
                center=cert.center,
                summary=cc["summary"],
                k=cc["k"],
                steps=tg["steps"],
                eot_draws=tg["eot_draws"],
                select_draws=tg["select_draws"],
                targets=tg["targets"],
                seed=derive_seed(cfg["seed"], "statistic-pgd", i, rho) % (2**31),
            )
            past = attack.run(d.scenes).scenes.target_past.detach()
            check = compare_attack(
                cert,
                model,
                noise,
                d.scenes,
                past,
                label=f"statistic-pgd rho={rho:g}",
                seed=derive_seed(cfg["seed"], "reestimate", i, rho) % (2**31),
                denoiser=den,
            )
            tight = tightness(
                cert,
                model,
                noise,
                d.scenes,
                {r: [past]},
                seed=derive_seed(cfg["seed"], "tightness", i, rho) % (2**31),
                denoiser=den,
            )
            ratio = tight.ratio[:, 0]
            ok = np.isfinite(ratio)
            covered = np.asarray(check.covered, dtype=bool)
            violations = int((covered & ~np.asarray(check.inside, dtype=bool)).sum())
            rec = {
                "index": i,
                "rho": rho,
                "rho_m": rho * s["sigma"],
                "scenes": int(d.scenes.B),
                "covered": int(covered.sum()),
                "violations": violations,
                "violation_rate": violations / max(int(covered.sum()), 1),
                "alpha": cc["alpha"],
                "ratio_median": float(np.median(ratio[ok])) if ok.any() else math.nan,
                "ratio_max": float(ratio[ok].max()) if ok.any() else math.nan,
                "n_reestimate": int(tight.n_reestimate),
                "time_s": round(time.time() - t0, 1),
            }
            jl.append(rec)
            done[(i, rho)] = rec
            out.append(rec)
            log(
                f"tightness setting {i} rho {rho:g}: ratio median {rec['ratio_median']:.2f} "
                f"max {rec['ratio_max']:.2f}, {violations}/{rec['covered']} violations"
            )
    return out


@dataclass
class DenoisedOutcome:
    """What :func:`run_denoised_study` wrote and computed."""

    out_dir: Path
    results: dict[str, Any]
    figure: Path | None


def run_denoised_study(
    cfg: Mapping[str, Any],
    out: str | Path,
    *,
    resume: bool = False,
    force: bool = False,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> DenoisedOutcome:
    """Run the denoised-smoothing study of ``cfg`` (:func:`load_denoised_config`) into folder ``out``
    (module docstring: stages, files, run store)."""
    from trajcert.store import RunDir, dumps, scenes_hash

    t0 = time.time()
    d = _data(cfg)
    fp = {
        "study": dict(cfg),
        "models": d.hashes,
        "scenes": scenes_hash(d.scenes),
        "train": scenes_hash(d.train),
    }
    from trajcert.studies.study_units import study_units

    units = study_units(d.scenes)
    log(units.sentence())
    with RunDir(
        out, fp, kind="study-denoised", resume=resume, force=force, outputs=["results.json", "table.md"]
    ) as run:
        rows = _tradeoff(cfg, d, run, log)
        moving = _moving(cfg, d, run, log) if cfg["moving"]["enabled"] else []
        tight = _tightness(cfg, d, run, log)
        sweep = _sweep(cfg, d, run, log) if cfg["sweep"]["enabled"] else []
        figure = None
        if sweep:
            fig = sweep_figure(sweep, cfg["sweep"]["tolerance"])
            with run.staged(cfg["report"]["figure"]) as tmp:
                fig.savefig(tmp, dpi=120, format="png")
            figure = run.path / cfg["report"]["figure"]
        results = {
            "config": dict(cfg),
            "scene_ids": [int(i) for i in d.scenes.scene_id],
            "tradeoff": rows,
            "moving": moving,
            "tightness": tight,
            "sweep": sweep,
            "units": units.summary(),
            "total_s": round(time.time() - t0, 1),
        }
        run.write_text(
            "results.json", json.dumps(json.loads(dumps(results)), indent=1, sort_keys=True) + "\n"
        )
        from trajcert.studies.grid_tables import cv_baseline

        baseline = f"{units.sentence()}\n\n{cv_baseline(d.scenes)}"  # units, stationary share, CV
        run.write_text("table.md", tables(cfg, int(d.scenes.B), rows, moving, sweep, tight, baseline))
    return DenoisedOutcome(Path(out), results, figure)
