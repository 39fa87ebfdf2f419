"""Is the certificate-aimed attack weaker when its kept iterate is chosen among its final iterates
only (``[attack] statistic_pgd_select_every = 0``) instead of among every iterate (``= 1``)?

Run from the repository root (trains or loads the audit's cached models)::

    python tools/statistic_pgd_selection.py [--config FILE.toml] [--data lgap] [--max-scenes N]

On the audit's own audited scenes, per chunk and setting, exactly as the audit does
(:mod:`trajcert.studies.audit_chunk`: the chunk's certificates, the attack's seed), it runs
:class:`attacks.StatisticPGD` once with each selection period (the same seed: the same random start,
the same EOT draws), then re-estimates the smoothed statistic at both attacked inputs with the same
fresh draws (the audit's check, :func:`certify.empirical.compare_attack`: the check's seed, 10 n
draws; common random numbers) and prints, per setting, over the scenes:

* the normalised excursion ``max_j e_j`` of the re-estimated statistic from the certificate's box at
  the attack's radius (-1 at the box centre, 0 on its edge, > 0 outside;
  :func:`attacks.statistic_pgd.normalised_excursion`), its mean with each period and the paired
  difference (every - final) with its standard error over scenes;
* the share of scenes the re-estimate puts outside the box (point rule) and the check's violations;
* the smoothed model's ADE at the attacked input (the audit's evaluation) and the re-estimate's ADE;
* the attack's CPU time with each period.

A positive paired difference of the excursion beyond ~2 s.e. means selecting among every iterate
finds a stronger attack.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from attacks.statistic_pgd import normalised_excursion
from certify.empirical import compare_attack
from trajcert.seeds import derive_seed
from trajcert.studies.audit import audit_split
from trajcert.studies.audit_chunk import _predict, _statistic_attack, chunk_certificates, smoothed_predictor
from trajcert.studies.audit_config import draws_used, load_audit_config, reestimate_draws, settings_of
from trajcert.studies.audit_defaults import derive_audit_defaults
from trajcert.studies.audit_derive import finding_radius_index
from trajcert.studies.audit_setup import (
    load_audit_data,
    prepare_model,
    prepare_models,
    setting_noise_and_denoiser,
)


def _mean_se(x: np.ndarray) -> tuple[float, float]:
    x = x[np.isfinite(x)]
    return float(x.mean()), float(x.std(ddof=1) / np.sqrt(x.size)) if x.size > 1 else float("nan")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=None)
    p.add_argument("--data", default=None, help="override data.name (e.g. lgap)")
    p.add_argument("--max-scenes", type=int, default=None)
    args = p.parse_args(argv)
    over: dict = {}
    if args.data:
        over["data"] = {"name": args.data}
    if args.max_scenes:
        over.setdefault("data", {})["max_scenes"] = args.max_scenes
    cfg = load_audit_config(args.config, over)
    torch.set_num_threads(1)
    train, held = load_audit_data(cfg)
    held = dataclasses.replace(held, scene_id=torch.arange(held.B))
    test, _, _ = audit_split(held, cfg)
    base = prepare_model(cfg, train, None, progress=False)
    models, _ = prepare_models(cfg, train, None, base, progress=False)
    cfg = {**cfg, "derived": derive_audit_defaults(cfg, train, models)}
    ce, sm, size = cfg["certificate"], cfg["smoothing"], cfg["report"]["chunk_scenes"]
    r_index = finding_radius_index(cfg)
    print(
        f"data {cfg['data']['name']}: {test.B} audited scenes; statistic-PGD {cfg['attack']['statistic_pgd_steps']} "
        f"steps, {cfg['attack']['statistic_pgd_draws']} EOT draws, select_draws "
        f"{cfg['attack']['statistic_pgd_select_draws']}, at rho = {ce['radii'][r_index]:g}"
    )
    for name in settings_of(cfg):
        model = models[name]
        noise, denoiser = setting_noise_and_denoiser(cfg, name)
        smoothed = smoothed_predictor(model, noise, sm["n_eval"], denoiser)
        rows: dict[int, dict[str, list]] = {1: {}, 0: {}}
        seconds = {1: 0.0, 0: 0.0}
        for start in range(0, test.B, size):
            chunk = test[start : start + size]
            ids = chunk.scene_id.tolist()
            first = ids[0]
            cert, _ = chunk_certificates(cfg, name, model, chunk, noise, denoiser)
            lower, upper = (torch.as_tensor(a) for a in cert.box(r_index))
            for every in (1, 0):
                c2 = {**cfg, "attack": {**cfg["attack"], "statistic_pgd_select_every": every}}
                t0 = time.process_time()
                res = _statistic_attack(
                    smoothed, cert, c2, derive_seed(cfg["seed"], "statistic-pgd", first, name), chunk
                )
                seconds[every] += time.process_time() - t0
                check = compare_attack(
                    cert,
                    model,
                    noise,
                    chunk,
                    res.scenes.target_past,
                    label="statistic-pgd",
                    n_reestimate=reestimate_draws(cfg, draws_used(cert)),
                    seed=derive_seed(cfg["seed"], "reestimate", first, name),
                )
                stat = torch.as_tensor(check.statistic)
                exc = normalised_excursion(stat, lower, upper).flatten(1).max(dim=1).values.numpy()
                err, _ = _predict(
                    smoothed, res.scenes, sm["k"], derive_seed(cfg["seed"], "predict", first, name)
                )
                got = rows[every]
                for key, value in (
                    ("excursion", exc),
                    ("outside", ~np.asarray(check.point_inside, dtype=bool)),
                    ("violation", np.asarray(check.violations, dtype=bool)),
                    ("ade", err),
                    ("empirical_ade", np.asarray(check.empirical_ade, dtype=float)),
                ):
                    got.setdefault(key, []).extend(np.asarray(value, dtype=float).tolist())
            print(f"  {name}: chunk from scene {first} done", flush=True)
        a = {k: np.asarray(v) for k, v in rows[1].items()}
        b = {k: np.asarray(v) for k, v in rows[0].items()}
        print(f"{name} ({len(a['excursion'])} scenes): select_every = 1 / 0")
        for key in ("excursion", "ade", "empirical_ade"):
            m1, s1 = _mean_se(a[key])
            m0, s0 = _mean_se(b[key])
            d, sd = _mean_se(a[key] - b[key])
            print(
                f"  {key}: mean {m1:.4f} (s.e. {s1:.4f}) / {m0:.4f} (s.e. {s0:.4f}); paired 1 - 0: {d:+.4f} (s.e. {sd:.4f})"
            )
        for key in ("outside", "violation"):
            print(f"  {key}: {int(a[key].sum())} / {int(b[key].sum())} of {a[key].size} scenes")
        print(
            f"  attack CPU time: {seconds[1]:.1f} s / {seconds[0]:.1f} s ({seconds[1] / max(seconds[0], 1e-9):.2f}x)"
        )


if __name__ == "__main__":
    main()
