"""The audit's model cache: keyed by the training windows, so keys that only choose the audited
scenes reuse the cached model and anything that changes training trains anew."""

from __future__ import annotations

from pathlib import Path

from trajcert.studies.audit_config import load_audit_config
from trajcert.studies.audit_setup import load_audit_data, prepare_model, training_digest


def _cfg(tmp_path: Path, **overrides: object) -> dict:
    base = {
        "data.n_synthetic": 60,
        "model.name": "cvae",
        "model.epochs": 1,
        "model.cache_dir": str(tmp_path / "cache"),
        "model.train_through": 0.0,
    }
    return load_audit_config(None, {**base, **overrides})


def _trainings(cfg: dict) -> list[str]:
    lines: list[str] = []
    train, _ = load_audit_data(cfg)
    prepare_model(cfg, train, None, progress=False, log=lines.append)
    return [line for line in lines if line.startswith("training ")]


def test_another_number_of_audited_scenes_reuses_the_cached_model(tmp_path: Path) -> None:
    assert len(_trainings(_cfg(tmp_path, **{"data.max_scenes": 6}))) == 1
    assert _trainings(_cfg(tmp_path, **{"data.max_scenes": 9})) == []  # was retrained: key held max_scenes


def test_other_training_windows_train_a_new_model(tmp_path: Path) -> None:
    assert len(_trainings(_cfg(tmp_path))) == 1
    assert len(_trainings(_cfg(tmp_path, **{"data.n_synthetic": 70}))) == 1  # other windows
    assert len(_trainings(_cfg(tmp_path, **{"model.epochs": 2}))) == 1  # other training


def test_the_digest_reads_the_positions_and_the_time_step(tmp_path: Path) -> None:
    import dataclasses

    train, _ = load_audit_data(_cfg(tmp_path))
    d = training_digest(train)
    assert training_digest(dataclasses.replace(train)) == d
    assert training_digest(dataclasses.replace(train, dt=train.dt * 2)) != d
    moved = train.past.clone()
    moved[0, 0, -1, 0] += 1e-3
    assert training_digest(dataclasses.replace(train, past=moved)) != d
