"""The audit's collision checks use each road user's footprint (issue 20 item 8): a car is about
4.7 x 2.1 m, not a 1 m disc; rectangles from the table's size columns, else the agent type's."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from certify.certificate import Certificate
from trajcert.studies.audit_config import load_audit_config
from trajcert.studies.audit_guarantees import collision_footprints, collision_summary, ego_future
from trajectories.datasets import load_tracks

DT = 0.1


def convoy(gap: float = 4.0) -> pd.DataFrame:
    """The ego at 10 m/s along x; a car ``gap`` metres ahead (centre to centre) at the same speed
    with its size in the table (4.5 x 1.8 m); a truck 40 m behind without a size; a car beside the ego in the next lane (3.5 m)."""
    t = np.arange(60) * DT
    rows = [
        ("ego", 0.0, 0.0, "car", 4.6, 1.9),
        ("car1", gap, 0.0, "car", 4.5, 1.8),
        ("truck", -40.0, 0.0, "truck", np.nan, np.nan),
        ("car2", 0.0, 3.5, "car", 4.9, 2.1),  # beside the ego in the next lane
    ]
    parts = [
        pd.DataFrame({"track": k, "time": t, "x": x0 + 10 * t, "y": y, "type": kind, "l": ln, "w": wd})
        for k, x0, y, kind, ln, wd in rows
    ]
    return pd.concat(parts, ignore_index=True)


def tight_certificate(scenes) -> Certificate:
    """Boxes 5 cm around the target's true future, one radius: what a perfect predictor certifies."""
    fut = scenes.target_future.double().numpy()[:, None]  # [B, 1, T, 2]
    B = fut.shape[0]
    return Certificate(
        method="test", noise="PositionNoise", sigma=0.1, n=1, alpha=0.05, seed=0, radii=np.array([0.5]),
        lower=fut - 0.05, upper=fut + 0.05, abstain=np.zeros((B, 1), bool), reasons=[[""]] * B,
        n_needed=np.full((B, 1), np.nan), center=fut[:, 0],
    )  # fmt: skip


def test_a_car_four_metres_ahead_is_not_certified_free_with_car_footprints() -> None:
    scenes = load_tracks(
        convoy(), columns={"length": "l", "width": "w"}, ego="ego", past=10, future=20, dt=DT
    )
    names = scenes.meta["track_names"]
    targets = [names[int(k)] for k in scenes.info["track"]]
    car, truck = np.array([n == "car1" for n in targets]), np.array([n == "truck" for n in targets])
    beside = np.array([n == "car2" for n in targets])
    assert car.any() and truck.any() and beside.any() and "ego" not in targets
    cert, ego = tight_certificate(scenes), ego_future(scenes)
    discs = collision_summary(cert, ego, 1.0, 1.0)  # main's only check: 1 m discs
    assert (discs["status"][car, 0] == "free").all()  # 4 m apart > 2 m: "free" while the cars touch
    fp = collision_footprints(scenes, load_audit_config(None)["tubes"]["footprint"])  # the default
    assert fp is not None
    np.testing.assert_allclose(fp["target"][car], [[4.5, 1.8]] * car.sum())  # the table's size
    np.testing.assert_allclose(fp["target"][truck], [[12.0, 2.55]] * truck.sum())  # a truck's type
    np.testing.assert_allclose(fp["ego"], [[4.6, 1.9]] * scenes.B)
    rects = collision_summary(cert, ego, 1.0, 1.0, fp, scenes.dt)
    assert not (rects["status"][car, 0] == "free").any()  # bumpers 0.45 m apart: never certified free
    assert (rects["status"][truck | beside, 0] == "free").all()  # the truck 40 m behind and car2 are
    assert fp["per_kind"]["heavy"]["targets"] == truck.sum() and fp["per_kind"]["heavy"]["from_table"] == 0
    assert "heading of its certified centre path: an assumption" in rects["footprints"]
    any_heading = collision_summary(
        cert, ego, 1.0, 1.0, collision_footprints(scenes, "auto", "any"), scenes.dt
    )
    assert (any_heading["status"][truck, 0] == "free").all()
    assert not (any_heading["status"][beside, 0] == "free").any()  # turned by 90 degrees it could touch
    assert "car 4.6 x 1.9 m" in rects["footprints"] or "car 4.5 x 1.8 m" in rects["footprints"]
    assert "heavy 12.0 x 2.5 m (median, from its type)" in rects["footprints"]
    far = load_tracks(convoy(gap=9.0), columns={"length": "l", "width": "w"}, ego="ego", past=10, future=20)
    fp9 = collision_footprints(far)
    car9 = np.array([far.meta["track_names"][int(k)] == "car1" for k in far.info["track"]])
    status = collision_summary(tight_certificate(far), ego_future(far), 1.0, 1.0, fp9, far.dt)["status"]
    assert (status[car9, 0] == "free").all()  # 4.45 m of clear road: free with rectangles too


def test_data_without_types_or_sizes_keeps_the_discs() -> None:
    df = convoy().drop(columns=["type", "l", "w"])
    scenes = load_tracks(df, ego="ego", past=10, future=20, dt=DT)
    assert collision_footprints(scenes) is None
    assert collision_footprints(scenes, "type") is not None  # 1 x 1 m squares of the unknown type
    with pytest.raises(ValueError, match="'auto', 'disc' or 'type'"):
        collision_footprints(scenes, "box")


def test_audit_and_study_configs_name_the_ego_and_the_argoverse_targets(tmp_path) -> None:
    """data.loading takes ego / targets / anchor (issue 20 items 7 and 8; main: "unknown config key")."""
    from trajcert.studies.grid_config import load_config
    from trajcert.studies.inputs import load_data_source

    for key, value in (("targets", "all"), ("anchor", False), ("ego", "ego")):
        assert load_audit_config(None, {"data": {"loading": {key: value}}})["data"]["loading"][key] == value
        assert load_config({"data": {"loading": {key: value}}})["data"]["loading"][key] == value
    convoy().to_csv(tmp_path / "c.csv", index=False)
    train, test = load_data_source(str(tmp_path / "c.csv"), split="group", loading={"ego": "ego", "past": 10})
    assert train.ego is not None and collision_footprints(test) is not None
