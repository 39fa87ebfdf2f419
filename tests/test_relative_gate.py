"""Gate thresholds relative to the audited data's scale (issue 20 item 8): ``[[gate]] relative_to``.

An absolute threshold fitted to pedestrians (L-GAP's "median certified ADE bound <= 0.75 m") judges
highway cars by a pedestrian's scale: the same model quality (a certified bound 0.8 x what constant
velocity achieves) passes on pedestrians and fails on cars 15 x larger and faster, and a model worse
than constant velocity on pedestrians passes. Relative to the audited data's constant-velocity ADE
(or the targets' future displacement) the verdict follows the model, not the units.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from test_audit_guarantees import audit_data

from trajcert.config import ConfigError
from trajcert.studies.audit_baseline import cv_ade, data_scales
from trajcert.studies.audit_config import load_audit_config
from trajcert.studies.audit_gate import evaluate_gate
from trajectories.scene import Scenes


def _scenes(scale: float, B: int = 24, seed: int = 0) -> Scenes:
    """B single-agent scenes at 0.4 s: targets at 1.3 m/s braking or turning (pedestrian scale), all
    lengths x ``scale`` (15: 19.5 m/s cars)."""
    rng = np.random.default_rng(seed)
    t = np.arange(-7, 13) * 0.4  # 8 past steps (index 7 is time 0), 12 future
    v = rng.uniform(1.0, 1.6, B)[:, None]
    a = rng.uniform(-0.25, 0.25, B)[:, None]  # lateral acceleration: CV misses the curve
    x = v * t
    y = 0.5 * a * np.clip(t, 0, None) ** 2
    p = scale * np.stack([x, y], axis=-1)[:, None]  # [B, 1, 20, 2]
    p = torch.as_tensor(p, dtype=torch.float32)
    return Scenes(past=p[:, :, :8], future=p[:, :, 8:], dt=0.4)


def _cfg(entry: dict) -> dict:
    return load_audit_config(
        overrides={
            "attack": {"d_max": [1.0]},
            "certificate": {"radii": [0.0, 0.5]},
            "smoothing": {"noises": ["pos"], "sigmas": [0.25], "denoisers": ["none"]},
            "gate_options": {"replace": True},
            "gate": [{"setting": "pos-0.25", "radius": 0.5, "metric": "certified_ade_median", **entry}],
        }
    )


def _audit(scenes: Scenes, bound_over_cv: float):
    """Constructed audit records whose certified ADE bound at rho = 0.5 is ``bound_over_cv`` x
    constant velocity's ADE per scene, with the data's scales measured on ``scenes``."""
    cv = cv_ade(scenes)
    data = audit_data(cv, cv, cv)
    s = data.settings["pos-0.25"]
    certified = np.stack([cv, bound_over_cv * cv], axis=1)
    data.settings["pos-0.25"] = dataclasses.replace(s, certified_ade=certified)
    data.scale = data_scales(scenes)
    return data


def _passed(data, entry: dict) -> bool:
    (row,) = evaluate_gate(data, _cfg(entry))
    return row.passed


def test_data_scales_are_in_metres_and_scale_with_the_data() -> None:
    ped, car = data_scales(_scenes(1.0)), data_scales(_scenes(15.0))
    for key in ("cv_ade", "displacement"):
        assert car[key] == pytest.approx(15 * ped[key], rel=1e-4)
    # displacement: straight-line distance over the 4.8 s future at about 1.3 m/s
    assert 1.0 * 4.8 < ped["displacement"] < 1.6 * 4.8 + 0.5
    assert 0.05 < ped["cv_ade"] < 1.0


def test_an_absolute_pedestrian_threshold_misjudges_cars_a_relative_one_does_not() -> None:
    ped, car = _scenes(1.0), _scenes(15.0)
    absolute = {"max": 0.75}  # lgap-planner's median certified ADE bound <= 0.75 m
    relative = {"max": 1.0, "relative_to": "cv_ade"}  # certified bound at most constant velocity's ADE
    good_ped, good_car = _audit(ped, 0.8), _audit(car, 0.8)  # the same quality on both scales
    assert _passed(good_ped, absolute) and not _passed(good_car, absolute)
    assert _passed(good_ped, relative) and _passed(good_car, relative)
    # worse than constant velocity everywhere: the relative threshold fails both scales; the absolute
    # one passes the pedestrians (their bound is still below 0.75 m)
    bad_ped, bad_car = _audit(ped, 1.5), _audit(car, 1.5)
    assert float(np.median(bad_ped.settings["pos-0.25"].certified_ade[:, 1])) < 0.75
    assert _passed(bad_ped, absolute)
    assert not _passed(bad_ped, relative) and not _passed(bad_car, relative)
    # by displacement: a bound of at most 20% of the distance travelled
    share = {"max": 0.2, "relative_to": "displacement"}
    assert _passed(good_ped, share) == _passed(good_car, share)


def test_the_relative_row_states_its_scale_and_never_passes_unmeasured() -> None:
    data = _audit(_scenes(15.0), 0.8)
    (row,) = evaluate_gate(data, _cfg({"max": 1.0, "relative_to": "cv_ade"}))
    cv = data.scale["cv_ade"]
    assert row.threshold == pytest.approx(cv) and row.unit == "m"
    assert "constant-velocity mean clean ADE" in row.description and f"{cv:.3g} m" in row.description
    data.scale = None  # scales not measured: the threshold is NaN and never passes
    (row,) = evaluate_gate(data, _cfg({"max": 1e9, "relative_to": "cv_ade"}))
    assert math.isnan(row.threshold) and not row.passed and "not measurable" in row.description


def test_relative_to_is_refused_on_a_metric_that_is_not_in_metres() -> None:
    with pytest.raises(ConfigError, match=r"gate\[0\]\.relative_to.*not metres"):
        load_audit_config(
            overrides={
                "certificate": {"radii": [0.0, 0.5]},
                "gate": [
                    {
                        "metric": "abstention_rate",
                        "setting": "pos-0.25",
                        "radius": 0.5,
                        "max": 0.1,
                        "relative_to": "cv_ade",
                    }
                ],
            }
        )
    with pytest.raises(ConfigError, match="relative_to"):
        _cfg({"max": 1.0, "relative_to": "speed"})
