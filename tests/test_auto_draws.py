"""``n = "auto"`` in the studies' and the audit's configs: the config key, its translation into the
sequential plan, and each consumer (certified study options, denoised study certificate and table,
audit certificate options and re-estimate draws, the robust conformal calibration)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from helpers import straight_line_scenes

from certify.conformal import RobustConformal
from certify.sequential import SequentialPlan
from smoothing import PositionNoise
from trajcert import config
from trajcert.studies.certify_run import AUTO_N_MAX, draws_setting, make_certificate, sequential_plan
from trajectories.predictors import ConstantVelocity


def test_the_draws_key_takes_a_count_or_auto() -> None:
    key = config.Draws(500, lo=1)
    assert key.check("auto", "certificate.n") == "auto" and key.check(7, "certificate.n") == 7
    for bad in ("many", 2.5, 0, True):
        with pytest.raises(config.ConfigError, match=r"certificate\.n.*or \"auto\""):
            key.check(bad, "certificate.n")


def test_draws_setting_and_the_plan() -> None:
    assert draws_setting({"n": 300}) == (300, None)
    assert draws_setting({"n": "auto"}) == (AUTO_N_MAX, {})
    n, seq = draws_setting({"n": "auto", "n_max": 900, "tolerance": 0.1})
    assert (n, seq) == (900, {"tolerance": 0.1})
    plan = sequential_plan(seq, n)
    assert isinstance(plan, SequentialPlan) and plan.n_max == 900 and plan.tolerance == 0.1
    assert sequential_plan(None, 100) is None
    with pytest.raises(ValueError, match="unknown settings"):
        sequential_plan({"tolerence": 0.1}, 100)
    cert = make_certificate(
        "percentile",
        ConstantVelocity(),
        straight_line_scenes(2),
        PositionNoise(0.25),
        radii=[0.0, 0.5],
        n=400,
        alpha=0.1,
        seed=0,
        options={"band": "dkw", "summary": "sample", "sequential": seq},
    )
    assert (
        cert.n == 400 and np.all(cert.per_scene["n"] <= 400) and cert.params["band"] == "sequential-binomial"
    )


def test_certified_study_options_carry_the_plan(tmp_path: Path) -> None:
    from trajcert.studies.certified import _options
    from trajcert.studies.certified_config import load_study_config

    auto = load_study_config(
        {"certificate": {"n": "auto", "n_max": 800}, "bounded_mean": {"confidence": "betting"}}
    )
    opts = _options(auto, 20.0, [1.0])
    assert all(o["sequential"] == {} for o in opts.values())
    fixed = load_study_config({"bounded_mean": {"confidence": "betting"}})
    with pytest.raises(ValueError, match='needs certificate.n = "auto"'):
        _options(fixed, 20.0, [1.0])
    assert "sequential" not in _options(load_study_config({}), 20.0, [1.0])["percentile"]


def test_denoised_study_certificate_and_table_with_auto() -> None:
    from trajcert.studies.denoised import _certificate, _draws
    from trajcert.studies.denoised_config import load_denoised_config
    from trajcert.studies.denoised_outputs import tables

    cfg = load_denoised_config(
        {
            "model": [{"name": "cvae", "checkpoint": "unused"}],
            "certificate": {"n": "auto", "n_max": 400, "radii": [0.0, 0.5, 1.0], "summary": "sample", "k": 1},
            "setting": [{"model": "cvae", "denoiser": "none"}],
            "sweep": {"enabled": False},
        }
    )
    cc = cfg["certificate"]
    cert = _certificate(
        ConstantVelocity(), straight_line_scenes(3), PositionNoise(0.25), None, [0.0, 0.5], "auto", cc, 0
    )
    draws = _draws(cert)
    assert cert.n == 400 and 100 <= draws["draws_median"] <= 400
    row = {"model": "cvae", "noise": "pos", "sigma": 0.25, "denoiser": "none", "train_sigma": 0.0,
           "median_bound": [0.1, 0.5], "centre_ade": 0.2, "ratio": 1.5, **draws}  # fmt: skip
    text = tables(cfg, 3, [row], [], [], [])
    assert "n = auto (sequential" in text and "draws median (mean)" in text
    assert re.search(r"\| 1\.50 \| \d+ \(\d+\) \|", text)


def test_denoised_study_allocation_reaches_the_plan_and_is_checked() -> None:
    """``[certificate] allocation`` reaches the denoised study's plan; absent, the plan (and so the
    records) has no allocation key; it needs n = "auto", and "threshold" its bound."""
    from trajcert.studies.denoised import _certificate
    from trajcert.studies.denoised_config import load_denoised_config

    def load(**certificate: object) -> dict:
        return load_denoised_config(
            {
                "model": [{"name": "cvae", "checkpoint": "unused"}],
                "certificate": {"radii": [0.0, 0.5, 1.0], "summary": "sample", "k": 1, **certificate},
                "setting": [{"model": "cvae", "denoiser": "none"}],
                "sweep": {"enabled": False},
            }
        )

    args = (ConstantVelocity(), straight_line_scenes(3), PositionNoise(0.25), None, [0.0, 0.5], "auto")
    for extra, want in [({"allocation": "median"}, "median"), ({}, None)]:
        cc = load(n="auto", n_max=400, **extra)["certificate"]
        cert = _certificate(*args, cc, 0)
        assert cert.params["plan"].get("allocation") == want and cert.per_scene["n"].max() <= 400
    cc = load(n="auto", n_max=400, allocation="threshold", allocation_threshold=1.0)["certificate"]
    assert draws_setting(cc)[1] == {"allocation": "threshold", "threshold": 1.0}
    assert _certificate(*args, cc, 0).params["plan"]["threshold"] == 1.0
    with pytest.raises(config.ConfigError, match="certificate.allocation"):
        load(n=100, allocation="median")
    with pytest.raises(config.ConfigError, match="certificate.allocation_threshold"):
        load(n="auto", allocation="threshold")
    with pytest.raises(config.ConfigError, match="certificate.allocation_threshold"):
        load(n="auto", allocation="median", allocation_threshold=1.0)
    assert "allocation" not in load()["certificate"]


def test_audit_options_and_the_robust_calibration_with_auto() -> None:
    from trajcert.studies.audit_chunk import _certificate_options
    from trajcert.studies.audit_config import draws_used, load_audit_config, reestimate_draws, screen_draws

    cfg = load_audit_config(overrides={"certificate": {"n": "auto", "n_max": 600, "tolerance": 0.1}})
    opts = _certificate_options(cfg, "pos-0.25")
    assert opts["sequential"] == {"tolerance": 0.1}
    plain_cfg = load_audit_config()
    plain = _certificate_options(plain_cfg, "pos-0.25")
    assert "sequential" not in plain
    cert = make_certificate(
        "percentile", ConstantVelocity(), straight_line_scenes(2), PositionNoise(0.25),
        radii=[0.0], n=600, alpha=0.1, seed=1, options=opts,
    )  # fmt: skip
    used = draws_used(cert)
    assert used == int(cert.per_scene["n"].max()) <= 600
    # the re-estimate: 10 x the draws the chunk's certificates used (n_max before any certificate),
    # screened by n_max (the certificate's header n), or by its first look with sequential_check
    assert (reestimate_draws(cfg, used), reestimate_draws(cfg)) == (10 * used, 6000)
    assert screen_draws(cfg, used) == 600
    seq = load_audit_config(overrides={"certificate": {"n": "auto", "n_max": 600, "sequential_check": True}})
    assert screen_draws(seq, used) == 10 * used // 8
    first = load_audit_config(
        overrides={"certificate": {"n": "auto", "n_max": 600, "sequential_check": True, "check_first": 50}}
    )
    assert screen_draws(first, used) == 50
    assert (reestimate_draws(plain_cfg), screen_draws(plain_cfg)) == (5000, 500)
    rc = RobustConformal(PositionNoise(0.25), 600, 0.2, 0.05, plan=sequential_plan({}, 600), summary="sample")
    rc.fit(ConstantVelocity(), straight_line_scenes(8, T=3, future="cv+0.3"))
    assert rc.calibration_certificate is not None and "n" in rc.calibration_certificate.per_scene
    assert np.isfinite(rc.tau)


@pytest.mark.slow
def test_the_audit_runs_end_to_end_with_auto(tmp_path: Path) -> None:
    """The tests' smallest audit (tests/test_audit.py TINY) with n = "auto", and with the sequential
    re-estimate check too: the same gate verdict as with its fixed n, and every certificate line
    records its draws."""
    import json

    from test_audit import TINY

    from trajcert.cli import main

    codes = {}
    auto = TINY.replace("n = 120", 'n = "auto"\nn_max = 400')
    looks = auto.replace("[certificate]", "[certificate]\nsequential_check = true\nn_check = 800")
    for name, body in (("fixed", TINY), ("auto", auto), ("looks", looks)):
        path = tmp_path / f"{name}.toml"
        path.write_text(body)
        codes[name] = main(["audit", "--config", str(path), "--out", str(tmp_path / name), "--quiet"])
    assert codes["auto"] == codes["fixed"] == codes["looks"] and codes["auto"] in (0, 1)
    lines = (tmp_path / "auto" / "certificates.jsonl").read_text().splitlines()[1:]
    assert lines and all(1 <= json.loads(x)["per_scene"]["n"] <= 400 for x in lines)
