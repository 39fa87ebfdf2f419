"""`trajcert train --denoiser` (noisy training through a denoiser) and `--train-denoiser` (a learned denoiser)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from smoothing import LearnedDenoiser, PositionNoise, load_denoiser
from trajcert.cli import main
from trajectories.datasets import default_data


def test_training_through_a_denoiser_records_it(tmp_path: Path) -> None:
    out = tmp_path / "m"
    assert (
        main(
            [
                "train",
                "--data",
                "synthetic",
                "--epochs",
                "1",
                "--smoothing",
                "pos",
                "--sigma",
                "0.1",
                "--denoiser",
                "projection:2",
                "--out",
                str(out),
                "--no-progress",
                "--max-train",
                "200",
            ]
        )
        == 0
    )
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["denoiser"] == "projection:2" and metrics["smoothing"]["denoiser"]["degree"] == 2


def test_a_learned_denoiser_is_trained_saved_and_loads(tmp_path: Path) -> None:
    out = tmp_path / "den"
    assert (
        main(
            [
                "train",
                "--data",
                "synthetic",
                "--train-denoiser",
                "reconstruction",
                "--smoothing",
                "pos",
                "--sigma",
                "0.25",
                "--epochs",
                "15",
                "--out",
                str(out),
                "--max-train",
                "400",
            ]
        )
        == 0
    )
    den = load_denoiser(out)
    assert isinstance(den, LearnedDenoiser)
    metrics = json.loads((out / "metrics.json").read_text())
    # the reconstruction loss lowers the per-point error of the noisy pasts it was trained for
    assert metrics["test_mean_error_denoised"] < 0.9 * metrics["test_mean_error_noisy"]
    test = default_data("synthetic", seed=0)[1]
    noisy = PositionNoise(0.25)(test, torch.Generator().manual_seed(1)).target_past
    with torch.no_grad():
        assert den(noisy, test.dt).shape == noisy.shape


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--denoiser", "projection:2"], "need training noise"),
        (["--train-denoiser", "stability", "--smoothing", "pos", "--sigma", "0.25"], "needs --base"),
        (["--smoothing", "pos", "--sigma", "0.25", "--denoiser", "projection:x"], "projection"),
    ],
)
def test_bad_denoiser_options_exit_2(
    extra: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["train", "--data", "synthetic", "--epochs", "1", "--out", str(tmp_path / "x"), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
