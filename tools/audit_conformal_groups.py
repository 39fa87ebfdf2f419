"""Per held-out group, the clean split-conformal nonconformity scores of the default audit's settings
(issue 19: why calibrating on other groups missed its coverage on the built-in scenes).

Run from the repository root (trains or loads the default audit's cached models)::

    python tools/audit_conformal_groups.py

For every setting of the default audit it calibrates on ALL held-out scenes at once
(:func:`trajcert.studies.audit_guarantees.calibrate_conformal`, the audit's n, k, band) and prints,
per held-out group, the scenes, the median and the 90% quantile of the score, and the coverage on
the other groups of the split-conformal quantile fitted on that group alone.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from trajcert.studies.audit_config import default_audit_config
from trajcert.studies.audit_guarantees import calibrate_conformal
from trajcert.studies.audit_setup import (
    load_audit_data,
    prepare_model,
    prepare_models,
    setting_noise_and_model,
)


def main() -> None:
    cfg = default_audit_config()
    train, held = load_audit_data(cfg)
    held = dataclasses.replace(held, scene_id=torch.arange(held.B))
    base = prepare_model(cfg, train, None, progress=False)
    models, _ = prepare_models(cfg, train, None, base, progress=False)
    group = held.group_id.numpy()
    alpha, ce = cfg["conformal"]["alpha"], cfg["certificate"]
    for name in [n for n in models if n != "base"]:
        noise, model = setting_noise_and_model(cfg, name, models)
        cal = calibrate_conformal(
            model,
            noise,
            held,
            alpha=alpha,
            alpha_c=ce["alpha"],
            n=ce["n"],
            k=ce["k"],
            band=ce["band"],
            seed=1,
        )
        s = cal.scores
        print(f"{name}: {held.B} held-out scenes, pooled quantile {cal.tau:.3f}")
        for g in np.unique(group):
            mine = np.sort(s[group == g])
            tau = mine[min(mine.size, math.ceil((mine.size + 1) * (1 - alpha))) - 1]
            print(
                f"  group {g}: {mine.size} scenes, median score {np.median(mine):.3f}, 90% quantile "
                f"{np.quantile(mine, 0.9):.3f}; calibrated on it alone (tau {tau:.3f}) the region covers "
                f"{np.mean(s[group != g] <= tau):.0%} of the other groups' scenes"
            )


if __name__ == "__main__":
    main()
