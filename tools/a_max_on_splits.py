"""The control-action attack's acceleration limit (m/s^2) that the current code derives on the
training splits docs/results.md quotes: the seed study grid's (``paper-lgap``: the whole training
split), DUT's (all targets, as ``trajcert attack --data DUT``; vehicles only, as the DUT audit) and
L-GAP's (as the audit: ``load_data_source("lgap", seed=0)``), by both routes that must agree
(``attacks.a_max_from_data``, ``certify.calibration.data_defaults``).

    python tools/a_max_on_splits.py [--dut ../shared/data/dut]
"""

from __future__ import annotations

import argparse
import time


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dut", default="../shared/data/dut", help="the DUT folder (default ../shared/data/dut)")
    args = p.parse_args()
    from attacks import a_max_from_data
    from certify.calibration import data_defaults
    from trajcert.seeds import derive_seed
    from trajcert.studies.grid_compute import load_data
    from trajcert.studies.grid_config import load_config
    from trajcert.studies.inputs import load_data_source

    t0 = time.perf_counter()
    _, _, full = load_data(load_config("paper-lgap"))
    rows = [("grid paper-lgap, whole training split", full)]
    for label, loading in (
        ("DUT, all targets", None),
        ("DUT vehicles (target_types veh)", {"target_types": ["veh"]}),
    ):
        rows.append((label, load_data_source(args.dut, seed=0, split="group", loading=loading)[0]))
    rows.append(("L-GAP, load_data_source seed 0", load_data_source("lgap", seed=0, split="group")[0]))
    for label, train in rows:
        a = a_max_from_data(train)
        d = float(data_defaults(train, seed=derive_seed(0, "data-defaults")).a_max)
        print(f"{label}: {train.B} training windows, a_max {a:.4f} m/s^2 (data_defaults {d:.4f})", flush=True)
    print(f"{time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
