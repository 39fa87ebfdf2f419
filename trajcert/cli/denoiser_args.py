"""``--denoiser NAME[:ARGS]``: one way for every command to name the denoiser of denoised smoothing.

The forms are those of :func:`smoothing.denoiser_from_spec` (DESIGN 4.1): ``none`` (no denoiser,
the default), ``projection:D`` (least-squares polynomial of degree D = 1, 2, 3), ``kalman:cv`` /
``kalman:ca`` (optionally ``kalman:cv:Q``; the measurement std is the noise's sigma),
``savgol:WINDOW:ORDER`` (Savitzky-Golay) or the directory of a learned denoiser saved by
``trajcert train --denoiser`` (``denoiser.pt`` + ``denoiser.json``, read with
``torch.load(weights_only=True)``: no code runs).

:func:`parse_denoiser_spec` checks the form when the command line is parsed (a bad spec is a usage
error, exit 2, before anything runs); :func:`make_denoiser` builds it for a noise;
:func:`denoiser_identity` is its part of a run's fingerprint: the description of
:func:`smoothing.describe_denoiser` (a learned denoiser's architecture and the SHA-256 of its
weights), without the checkpoint's path, so that moving the checkpoint keeps the run's identity.
"""

from __future__ import annotations

import argparse
from typing import Any

__all__ = [
    "DENOISER_HELP",
    "add_denoiser_argument",
    "denoiser_identity",
    "make_denoiser",
    "parse_denoiser_spec",
]

DENOISER_HELP = (
    "denoiser between the smoothing noise and the model (denoised smoothing): none (default), "
    "projection:D (polynomial degree D = 1, 2, 3), kalman:cv | kalman:ca[:Q], savgol:WINDOW:ORDER, or the "
    "directory of a learned denoiser (trajcert train --denoiser); recorded in the output's fingerprint"
)


def parse_denoiser_spec(value: str) -> str:
    """argparse ``type``: ``value`` if :func:`smoothing.denoiser_from_spec` accepts it (the spec, not the
    module, is returned: the denoiser is built for the run's noise by :func:`make_denoiser`)."""
    from smoothing import denoiser_from_spec

    try:
        denoiser_from_spec(value)
    except (ValueError, OSError) as err:
        raise argparse.ArgumentTypeError(str(err).replace("denoiser_from_spec: ", "")) from None
    return value.strip()


def add_denoiser_argument(parser: Any, *, help_extra: str = "") -> None:
    """Add ``--denoiser SPEC`` (default ``none``) to a parser or argument group."""
    parser.add_argument(
        "--denoiser",
        type=parse_denoiser_spec,
        default="none",
        metavar="NAME[:ARGS]",
        help=DENOISER_HELP + (f"; {help_extra}" if help_extra else ""),
    )


def make_denoiser(spec: str | None, noise: Any = None) -> Any:
    """The denoiser module of ``spec`` bound to ``noise`` (a Kalman smoother takes its sigma), or None
    for ``none``; ValueError naming ``--denoiser`` for a bad spec."""
    from smoothing import denoiser_from_spec

    if spec is None:
        return None
    try:
        return denoiser_from_spec(spec, noise)
    except ValueError as err:
        raise ValueError(f"--denoiser {spec}: {str(err).replace('denoiser_from_spec: ', '')}") from None


def denoiser_identity(denoiser: Any, noise: Any = None) -> dict[str, Any] | None:
    """The denoiser's part of a fingerprint (:func:`trajcert.studies.certify_run.denoiser_identity`:
    the description without a checkpoint's path); None for none."""
    from trajcert.studies.certify_run import denoiser_identity as identity

    return identity(denoiser, noise)
