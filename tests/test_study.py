"""``trajcert study``: the certified study end to end on synthetic data, through the run store."""

from __future__ import annotations

import csv
import re
import time
from pathlib import Path

import pytest

from certify.jsonio import loads
from trajcert import cli, config
from trajcert.studies import certified
from trajcert.studies.certified import SCHEMA, load_study_config

TINY = """
study = "certified"
name = "tiny"
seed = 0
[model]
checkpoint = "{checkpoint}"
[data]
name = "synthetic"
n_synthetic = 96
scenes_per_subject = 1
[certificate]
n = 60
radii = [0.0, 0.5, 1.0]
[alpha_trim]
n_deploy = 20
n0 = 20
eps_quantile = 0.9
calibration_scenes = 4
calibration_draws = 20
[check]
n_reestimate = 60
[attack]
d_max = [0.5]
transfer_iterations = 2
transfer_k = 2
adaptive_iterations = 2
adaptive_k = 2
eot_draws = 2
smoothed_n = 2
pgd_radii = [0.5]
pgd_steps = 2
"""

LABELS = ["clean (no attack)", "transfer d_max=0.5", "adaptive d_max=0.5", "PGD rho=0.5"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny CVAE trained for one epoch on synthetic scenes, saved like ``trajcert train`` does."""
    from trajectories import training
    from trajectories.datasets import default_data

    train, _ = default_data("synthetic", seed=0, n_synthetic=96, split="group")
    model = training.build_model(
        "cvae", seed=0, scenes=train, hidden=16, neighbour_hidden=8, latents=4, latent_dim=4
    )
    training.train(model, train, epochs=1, batch_size=32, seed=0, progress=False)
    directory = tmp_path_factory.mktemp("ckpt") / "cvae"
    training.save_checkpoint(model, directory, extra={"data": "synthetic", "split": "group", "seed": 0})
    return directory


@pytest.fixture(scope="module")
def tiny(checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("study")
    path = root / "tiny.toml"
    path.write_text(TINY.format(checkpoint=checkpoint))
    out = root / "run"
    start = time.perf_counter()
    assert cli.main(["study", "--config", str(path), "--out", str(out), "--quiet"]) == 0
    return {"config": path, "out": out, "seconds": time.perf_counter() - start, "root": root}


def test_the_builtin_config_is_the_schema_default_and_round_trips(tmp_path: Path) -> None:
    cfg = load_study_config("lgap-certified")
    assert cfg == config.load(SCHEMA, None, command="study")
    assert (
        cfg["certificate"]["n"] == 2000
        and cfg["noise"]["sigma"] == 0.25
        and cfg["data"]["scenes_per_subject"] == 15
    )
    path = tmp_path / "c.toml"
    path.write_text(config.dump_toml(cfg))
    assert load_study_config(path) == cfg


@pytest.mark.parametrize(
    "text, key",
    [
        ("[attack]\npgd_radii = [0.5, inf]\n", "attack.pgd_radii[1]"),
        ("[noise]\nsigma = inf\n", "noise.sigma"),
        ("[certificate]\nradii = []\n", "certificate.radii"),
        ("[certificate]\nn = 20.5\n", "certificate.n"),
        ("[attack]\ntransfer_iterations = 0\n", "attack.transfer_iterations"),
        ("[attak]\nd_max = [1.0]\n", "'attak'"),
        ('study = "nope"\n', "config key 'study': expected one of"),
    ],
)
def test_bad_study_configs_are_refused_naming_the_key(
    text: str, key: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert cli.main(["study", "--config", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert key in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_study_writes_every_stage_and_table(tiny: dict) -> None:
    out = tiny["out"]
    for name in (
        "results.json",
        "checks.csv",
        "table.md",
        "attacks.jsonl",
        "checks.jsonl",
        "manifest.jsonl",
        "lgap_certified_ade.png",
        *(f"certificates_{m}.jsonl" for m in certified.METHODS),
    ):
        assert (out / name).is_file(), name
    results = loads((out / "results.json").read_text())
    assert (
        results["scenes"]["n"] == 4 and len(results["scenes"]["subjects"]) == 4
    )  # one scene per held-out subject
    assert results["fingerprint"]["model_sha256"] == results["model"]["sha256"]
    assert results["v_max"] >= 1 and float(results["v_max"]).is_integer()
    assert len(results["eps_y"]) == 12 and all(e > 0 for e in results["eps_y"])
    assert list(results["checks"]) == LABELS and list(results["attacks"]) == LABELS[1:]
    for label in LABELS:
        for m in certified.METHODS:
            s = results["checks"][label][m]
            assert s["n_scenes"] == 4 and 0 <= s["n_covered"] <= 4
    for m in certified.METHODS:
        curve = results["certified_ade_median"][m]  # +inf where the median scene abstains
        assert len(curve) == 3 and curve[0] > 0 and curve == sorted(curve)  # the bound grows with the radius
        assert m == "alpha-trim" or curve[0] < float("inf")
    with open(out / "checks.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(LABELS) * 3 * 4
    assert {r["label"] for r in rows} == set(LABELS) and {r["method"] for r in rows} == set(certified.METHODS)
    table = (out / "table.md").read_text()
    assert len(re.findall(r"^\| (0|0\.5|1) \| ", table, flags=re.M)) == 3
    for label in LABELS:
        assert sum(line.startswith(f"| {label} |") for line in table.splitlines()) == 3
    # the constant-velocity baseline on the same scenes (issue 20 item 8; main had none)
    cv = re.search(
        r"^Constant velocity \(no learning\) on the same scenes: clean ADE ([0-9.]+) m \(s\.e\. ", table, re.M
    )
    assert cv is not None and 0 < float(cv.group(1)) < 50
    # issue 20 items 2 and 5: the independent units, the stationary share, the medians' s.e.
    assert "evaluated scenes are independent units (no tracks named)" in table
    assert "stationary targets (< 0.5 m/s over the observed past): " in table
    assert "±: standard error of the median, a bootstrap over the scenes' independent units" in table
    assert results["units"]["scenes"] == 4 and results["units"]["independent_units"] == 4
    assert set(results["certified_ade_median_se"]) == set(certified.METHODS)


def test_rerun_refuses_resume_continues_and_force_replaces(
    tiny: dict, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg, out = str(tiny["config"]), str(tiny["out"])
    table = (tiny["out"] / "table.md").read_text()
    capsys.readouterr()
    assert cli.main(["study", "--config", cfg, "--out", out, "--quiet"]) == 2
    assert "--resume" in capsys.readouterr().err and (tiny["out"] / "table.md").read_text() == table
    # a different seed or model is refused on --resume, naming what differs
    assert cli.main(["study", "--config", cfg, "--out", out, "--quiet", "--resume", "--seed", "1"]) == 2
    assert "settings.seed" in capsys.readouterr().err
    # --resume of a complete run computes nothing and rewrites the same tables
    import attacks

    def forbidden(*args, **kwargs):
        raise AssertionError("a resumed complete run must not attack")

    monkeypatch.setattr(attacks.ControlActionAttack, "run", forbidden)
    monkeypatch.setattr(attacks.WhitenedL2PGD, "run", forbidden)
    assert cli.main(["study", "--config", cfg, "--out", out, "--quiet", "--resume"]) == 0
    assert (
        "computed: certificates_percentile 0, certificates_bounded-mean 0, certificates_alpha-trim 0, "
        "attacks 0, checks 0" in capsys.readouterr().out
    )
    assert (tiny["out"] / "table.md").read_text() == table


def test_an_interrupted_study_resumes_to_the_same_results(
    tiny: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "interrupted"
    original = certified._check_one
    calls = []

    def interrupt_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return original(*args, **kwargs)

    monkeypatch.setattr(certified, "_check_one", interrupt_second)
    assert cli.main(["study", "--config", str(tiny["config"]), "--out", str(out), "--quiet"]) == 130
    assert len((out / "checks.jsonl").read_text().splitlines()) == 2  # header + the clean check
    monkeypatch.setattr(certified, "_check_one", original)
    assert cli.main(["study", "--config", str(tiny["config"]), "--out", str(out), "--quiet", "--resume"]) == 0
    for name in (
        "table.md",
        "checks.csv",
        "attacks.jsonl",
        "checks.jsonl",
        *(f"certificates_{m}.jsonl" for m in certified.METHODS),
    ):
        assert (out / name).read_bytes() == (tiny["out"] / name).read_bytes(), name
    # --force starts over and (same seeds) writes the same results again
    assert cli.main(["study", "--config", str(tiny["config"]), "--out", str(out), "--quiet", "--force"]) == 0
    assert (out / "table.md").read_bytes() == (tiny["out"] / "table.md").read_bytes()


def test_a_figure_outside_the_run_is_replaced_only_with_force(
    tiny: dict, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    figure = tmp_path / "docs" / "fig.png"
    figure.parent.mkdir()
    figure.write_bytes(b"not ours")
    args = [
        "study",
        "--config",
        str(tiny["config"]),
        "--out",
        str(tmp_path / "o"),
        "--quiet",
        "--figure",
        str(figure),
    ]
    assert cli.main(args) == 2
    assert "--force" in capsys.readouterr().err and figure.read_bytes() == b"not ours"
    assert not (tmp_path / "o").exists()  # refused before any work
    assert cli.main([*args, "--resume", "--force"]) == 2
    assert cli.main([*args, "--force"]) == 0
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_study_runs_end_to_end_with_auto(checkpoint: Path, tmp_path: Path) -> None:
    """``[certificate] n = "auto"``: every method's certificates come from the sequential ones (each
    line records the draws its scene used, at most n_max), the table gains the draws row, and the
    re-estimate checks still run."""
    path = tmp_path / "auto.toml"
    body = TINY.format(checkpoint=checkpoint).replace("n = 60\n", 'n = "auto"\nn_max = 240\n', 1)
    path.write_text(body + '[bounded_mean]\nconfidence = "betting"\n')
    out = tmp_path / "run"
    assert cli.main(["study", "--config", str(path), "--out", str(out), "--quiet"]) == 0
    for m in certified.METHODS:
        lines = (out / f"certificates_{m}.jsonl").read_text().splitlines()[1:]
        used = [loads(x)["per_scene"]["n"] for x in lines]
        assert len(used) == 4 and all(1 <= n <= 240 for n in used), (m, used)
        assert "stopping time" in loads(lines[0])["statement"]
    table = (out / "table.md").read_text()
    assert re.search(
        r"^\| draws per scene, median \(mean\) \| \|( \d+(\.\d+)? \(\d+\) \|){3}$", table, flags=re.M
    )
    results = loads((out / "results.json").read_text())
    assert all(results["checks"][label]["percentile"]["n_scenes"] == 4 for label in LABELS)
