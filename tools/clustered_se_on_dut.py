"""Why the studies cluster their standard errors: constant velocity's clean ADE on DUT's held-out
windows (``load_data_source(DUT, seed=0)``, all targets and vehicles only), its standard error as
if the windows were independent, cluster-robust over their tracks (CR1,
:func:`trajcert.studies.study_units.mean_se`) and by a track bootstrap, and the windows' units and
stationary share (:func:`trajcert.studies.study_units.study_units`).

    python tools/clustered_se_on_dut.py [--dut ../shared/data/dut]
"""

from __future__ import annotations

import argparse
import math


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dut", default="../shared/data/dut", help="the DUT folder (default ../shared/data/dut)")
    args = p.parse_args()
    from certify.clustered import cluster_bootstrap_se
    from trajcert.studies.audit_guarantees import independent_groups
    from trajcert.studies.inputs import load_data_source
    from trajcert.studies.study_units import mean_se, study_units
    from trajectories.metrics import ade
    from trajectories.predictors import ConstantVelocity

    for label, loading in (("all targets", None), ("vehicles", {"target_types": ["veh"]})):
        _, test = load_data_source(args.dut, seed=0, split="group", loading=loading)
        cv = ade(ConstantVelocity(horizon=test.T).sample(test, 1), test.target_future).double().numpy()
        c = mean_se(cv, test)
        naive = cv.std(ddof=1) / math.sqrt(cv.size)
        boot = cluster_bootstrap_se(cv, independent_groups(test), draws=2000, seed=0)
        print(
            f"DUT {label}: CV clean ADE {c.mean:.4f} m; s.e. as independent windows {naive:.4f} m, "
            f"CR1 over tracks {c.se:.4f} m ({c.se / naive:.1f}x), track bootstrap {boot:.4f} m. "
            f"{study_units(test).sentence()}",
            flush=True,
        )


if __name__ == "__main__":
    main()
