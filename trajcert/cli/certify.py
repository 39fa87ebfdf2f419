"""``trajcert certify``: per-scene certificates as JSON lines (resumable, byte-reproducible).

Example (L-GAP held-out subjects, the trained CVAE, position noise of 0.25 m)::

    trajcert certify --model runs/lgap-cvae --data lgap --noise pos --sigma 0.25 --n 1000 \\
        --alpha 0.05 --method percentile --radii 0 0.5 1 2 --out certificates.jsonl

The file starts with a header line holding the run's fingerprint (every setting, the model file's
SHA-256 and the data's identity); each scene's line (:meth:`certify.Certificate.records` plus a
checksum) is written and flushed as soon as the scene is done. ``--resume`` skips the scenes
already in ``--out`` (a torn last line is redone) and is refused for a file written with other
settings; an existing ``--out`` is replaced only with ``--force``; ``--out -`` streams to standard
output. ``--seed`` fixes every draw (the same seed gives a byte-identical file). The held-out split is the
one the model was trained with: by default the data set, split and seed recorded in the
checkpoint (``trajcert train``), overridable with ``--data``, ``--split-seed``.

Your own data and model: ``--data PATH`` reads a track table, an Argoverse 2 / inD / DUT / ETH file or
folder (format detected, or ``--format``; ``--dt``, ``--past``, ``--future``, ``--columns``, ...),
split by group; ``--model MODULE:FACTORY`` imports and runs your Python module (an explicit opt-in).
A model whose horizon differs from the data's future length is refused (exit status 2).
``--denoiser projection:1`` (``kalman:cv``, ``savgol:7:2``, a learned denoiser's directory)
certifies the denoised smoother ``S(f(D(x + eps)))``; the denoiser is part of the fingerprint.
``--threat 0.25,0.5`` certifies realistic threat sets (every observed point of the target moved by at
most 0.25 m, resp. 0.5 m, the first ``--threat-fixed`` = 2 unmoved; docs/threat.md): each set's
whitened radius (a sound upper bound, :func:`certify.threat_radius.threat_radius`) joins ``--radii``
before any draw, every scene's line records the sets and its radius bounds
(``certify.threat_certificate.threat_view(read_jsonl(out))`` gives the boxes for every perturbation
in each set), and the run ends with the threat-set statement on standard error.
``--backend ray [--address HOST:PORT] [--scenes-per-task K]`` computes the scenes as Ray tasks (a
local Ray, or an existing cluster; docs/scale-out.md); this process still writes ``--out``, and the
file is byte-identical to the serial run's.

``--n auto`` (with ``--n-max``, ``--tolerance``, ``--width``) certifies with the anytime-valid
certificates of ``certify.sequential_certificates``: draws in looks of 100, 200, 400, ... per scene,
bounds that hold at every look at once, and each scene stopped as soon as its boxes are decided
(docs/sequential.md); each line records the draws the scene used (``per_scene.n``).
``--device cuda`` certifies on a GPU.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from pathlib import Path
from typing import Any

from trajcert.cli.argtypes import draws, integer, number, probability
from trajcert.cli.scene_run import add_run_arguments, add_worker_arguments, report_run, start_run

HELP = "compute per-scene certificates and write them as JSON lines"


def _trim(value: str) -> float:
    try:
        v = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--trim: expected a number in [0, 0.5), got {value!r}") from None
    if not 0.0 <= v < 0.5:
        raise argparse.ArgumentTypeError(
            f"--trim: expected the share trimmed from each tail in [0, 0.5), got {value!r}"
        )
    return v


def _threats(value: str) -> list[float]:
    budgets = []
    for part in value.split(","):
        try:
            d = float(part)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"--threat: expected comma-separated budgets d_max in metres (e.g. 0.25,0.5), got {value!r}"
            ) from None
        if not (math.isfinite(d) and d >= 0):
            raise argparse.ArgumentTypeError(
                f"--threat: expected finite budgets d_max >= 0 metres, got {value!r}"
            )
        budgets.append(d)
    return budgets


def add_threat_arguments(group: Any) -> None:
    """``--threat D[,D...]`` and ``--threat-fixed K`` (trajcert certify and trajcert study)."""
    group.add_argument(
        "--threat",
        type=_threats,
        default=None,
        metavar="D[,D...]",
        help="realistic threat sets: every observed point of the target moved by at most D metres, the first "
        "--threat-fixed unmoved; each set's whitened radius joins the grid before sampling and the "
        "result is stated for every perturbation in the set (docs/threat.md)",
    )
    group.add_argument(
        "--threat-fixed",
        type=integer(0, "--threat-fixed"),
        default=2,
        help="observed points the threat sets leave unmoved (default %(default)s, as the control-action attack)",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from trajcert.cli.denoiser_args import add_denoiser_argument
    from trajcert.cli.inputs import add_input_arguments

    add_input_arguments(parser, what="certify")
    g = parser.add_argument_group("certificate")
    g.add_argument(
        "--method",
        choices=["percentile", "bounded-mean", "alpha-trim"],
        default="percentile",
        help="percentile (Chiang et al.), bounded-mean (Salman et al.) or alpha-trim (Rekavandi et al.) "
        "(default %(default)s)",
    )
    g.add_argument(
        "--noise",
        choices=["pos", "ctrl"],
        default="pos",
        help="pos: PositionNoise(sigma); ctrl: ControlNoise(sigma, order=2) (default %(default)s)",
    )
    add_denoiser_argument(g)
    g.add_argument(
        "--sigma",
        type=number("--sigma", strict=True),
        default=0.25,
        help="noise sigma in metres (position-matched) (default %(default)s)",
    )
    g.add_argument(
        "--n",
        type=draws("--n"),
        default=1000,
        help="noise draws per scene (alpha-trim: the estimation draws n_tr), or 'auto': anytime-valid "
        "certificates that draw in looks and stop each scene when its boxes are decided "
        "(docs/sequential.md) (default %(default)s)",
    )
    g.add_argument(
        "--n-max",
        type=integer(1, "--n-max"),
        default=10_000,
        help="--n auto: the most draws per scene (default %(default)s)",
    )
    g.add_argument(
        "--tolerance",
        type=number("--tolerance", strict=False, below_one=True),
        default=0.05,
        help="--n auto: stop a scene when the next doubling of n is predicted to shrink every box by less "
        "than this share of its largest box (default %(default)s)",
    )
    g.add_argument(
        "--width",
        type=number("--width"),
        default=None,
        help="--n auto: also stop a radius once its box size (mean half diagonal, metres) is at most this, "
        "or cannot get there by --n-max (default: not used)",
    )
    g.add_argument(
        "--alpha",
        type=probability("--alpha"),
        default=0.05,
        help="failure probability of the certificate (alpha-trim: beta) (default %(default)s)",
    )
    g.add_argument(
        "--radii",
        type=number("--radii", strict=False),
        nargs="+",
        default=[0.0, 0.25, 0.5, 0.75, 1.0],
        help="whitened radii rho (metres / sigma for position noise) (default %(default)s)",
    )
    g.add_argument(
        "--k",
        type=integer(1, "--k"),
        default=None,
        help="base samples per draw averaged into one summary (default: 20 for percentile and "
        "bounded-mean, 1 for alpha-trim)",
    )
    g.add_argument(
        "--band",
        choices=["binomial", "dkw"],
        default="dkw",
        help="percentile: joint band over radii (default %(default)s; --n auto uses binomial order "
        "statistics at every look)",
    )
    g.add_argument(
        "--p",
        type=probability("--p"),
        default=0.5,
        help="percentile: the percentile certified (default %(default)s); a level that --n draws cannot "
        "bound even at radius 0 is refused, naming the usable range",
    )
    g.add_argument(
        "--confidence",
        choices=["hoeffding", "bernstein", "betting"],
        default=None,
        help="bounded-mean: confidence bound (default hoeffding; with --n auto betting, the betting "
        "confidence sequence, which only --n auto has)",
    )
    g.add_argument(
        "--v-max",
        type=number("--v-max", strict=True),
        default=None,
        help="bounded-mean: speed (m/s) of the output range fixed before sampling (default: derived "
        "from the training split, certify.calibration.data_defaults: the fastest target speed or the "
        "speed the noisy predictions need, whichever is larger; printed and recorded in the header)",
    )
    g.add_argument(
        "--trim",
        type=_trim,
        default=0.1,
        help="alpha-trim: share trimmed from each tail (default %(default)s)",
    )
    g.add_argument(
        "--P",
        type=probability("--P"),
        default=0.9,
        help="alpha-trim: probability that the deployment smoother stays in the accepted box "
        "(default %(default)s)",
    )
    g.add_argument(
        "--eps-y",
        type=number("--eps-y", strict=True),
        default=None,
        help="alpha-trim: half-width (m) of the accepted box (default: calibrated per future step on the "
        "training split, certify.calibration.data_defaults; printed and recorded in the header)",
    )
    g.add_argument(
        "--n0",
        type=integer(1, "--n0"),
        default=None,
        help="alpha-trim: selection draws fixing the box centre (default max(10, n // 10))",
    )
    g.add_argument(
        "--n-deploy",
        type=integer(1, "--n-deploy"),
        default=100,
        help="alpha-trim: draws of the deployment smoother (default %(default)s)",
    )
    add_threat_arguments(g)
    g = add_run_arguments(
        parser,
        out_default="certificates.jsonl",
        out_help="output JSON-lines file: a header line with the run's settings, then one line per scene; "
        "'-' or /dev/stdout streams to standard output (default %(default)s)",
    )
    g.add_argument(
        "--chunk-size",
        type=integer(1, "--chunk-size"),
        default=None,
        help="noisy scenes per base-model call (default: the smoother's per-device default)",
    )
    g.add_argument(
        "--device",
        default=None,
        help="torch device to certify on, e.g. cuda (the model and each scene are moved there; the draws "
        "are then not bit-identical to a CPU run, so the device is part of the fingerprint) "
        "(default: the CPU, or a Ray task's GPU)",
    )
    add_worker_arguments(g)


def _options(args: argparse.Namespace) -> dict[str, Any]:
    auto = args.n == "auto"
    opts: dict[str, Any] = {"chunk_size": args.chunk_size}
    if args.k is not None:
        opts["k"] = args.k
    if args.method == "percentile":
        opts.update(p=args.p) if auto else opts.update(band=args.band, p=args.p)
    elif args.method == "bounded-mean":
        confidence = args.confidence or ("betting" if auto else "hoeffding")
        if confidence == "betting" and not auto:
            raise ValueError("trajcert certify: --confidence betting needs --n auto (a confidence sequence)")
        opts.update(confidence=confidence, v_max=args.v_max)
    else:
        opts.update(trim=args.trim, P=args.P, eps_y=args.eps_y, n_deploy=args.n_deploy)
        if args.n0 is not None:
            opts["n0"] = args.n0
    if auto:
        opts["sequential"] = {"tolerance": float(args.tolerance), "width": args.width}
    return opts


def _derived_defaults(
    args: argparse.Namespace, options: dict[str, Any], train: Any, model: Any, noise: Any, denoiser: Any
) -> None:
    """Fill the bounded mean's v_max and alpha-trimming's eps_y from the training split where they
    were not given (``certify.calibration.data_defaults``; DESIGN 10.1) and say so on stderr; the
    values go into the options and so into the run's fingerprint (the output's header)."""
    need_v = args.method == "bounded-mean" and options.get("v_max") is None
    need_eps = args.method == "alpha-trim" and options.get("eps_y") is None
    if not (need_v or need_eps):
        return
    from certify.calibration import data_defaults
    from trajcert.seeds import derive_seed
    from trajcert.studies.inputs import DenoisedBase

    # calibrate on the draws the certificate will see: the model behind the denoiser (if any)
    predictor = model if denoiser is None else DenoisedBase(model, denoiser)
    if train is None or getattr(train, "B", 0) == 0:
        raise ValueError(
            f"trajcert certify: --method {args.method} needs --v-max / --eps-y, or a training "
            "split to derive them from"
        )
    d = data_defaults(train, predictor=predictor, noise=noise, seed=derive_seed(args.seed, "data-defaults"))
    if need_v:
        options["v_max"] = float(d.v_max)
        print(
            f"trajcert certify: v_max = {d.v_max:.3g} m/s derived from the training split "
            f"({train.B} scenes; --v-max overrides)",
            file=sys.stderr,
        )
    if need_eps:
        if d.eps_y is None:
            raise ValueError(
                "trajcert certify: could not calibrate eps_y on the training split; give --eps-y"
            )
        options["eps_y"] = [float(e) for e in d.eps_y]
        print(
            f"trajcert certify: eps_y = {options['eps_y'][0]:.3g} ... {options['eps_y'][-1]:.3g} m per "
            f"future step calibrated on the training split (--eps-y overrides)",
            file=sys.stderr,
        )


def _check_level(args: argparse.Namespace, T: int) -> None:
    """Refuse a ``--p`` that alone makes every radius abstain at this ``--n`` (exit 2), naming the
    usable range (:func:`certify.percentile.check_level`), before anything is drawn. With ``--n auto``
    the check is made at ``--n-max`` (a fixed-n band at n_max is narrower than the sequential one, so
    a level refused there is unusable for the sequential certificate too)."""
    from certify.percentile import check_level
    from trajcert.store import UsageError

    try:
        n = args.n_max if args.n == "auto" else args.n
        check_level(args.p, n, args.alpha, T, len(args.radii), args.band)
    except ValueError as err:
        raise UsageError(f"--p {args.p}: {err}") from None


def _device(name: str | None) -> str | None:
    """``--device``: None, or a torch device this machine has (ValueError otherwise, exit status 2)."""
    if name is None:
        return None
    import torch

    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError):
        raise ValueError(
            f"trajcert certify: --device: not a torch device: {name!r} (e.g. cpu, cuda)"
        ) from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"trajcert certify: --device {name}: torch sees no CUDA device on this machine")
    return str(dev)


def run(args: argparse.Namespace) -> int:
    import warnings

    from certify.certificate import CertificateWarning
    from smoothing import noise_from_name
    from trajcert.backends.cli_args import per_task
    from trajcert.cli.denoiser_args import make_denoiser
    from trajcert.studies.certify_run import certify_to_jsonl

    options = _options(args)
    device = _device(args.device)
    backend, inputs = start_run(args, "certify")
    model, scenes, identity = inputs.model, inputs.scenes, inputs.identity
    if args.method == "percentile":
        _check_level(args, int(scenes.T))
    noise = noise_from_name(args.noise, args.sigma)
    denoiser = make_denoiser(args.denoiser, noise)
    if denoiser is not None:
        options["denoiser"] = denoiser
    _derived_defaults(args, options, inputs.train, model, noise, denoiser)
    from certify.threat import parse_threats

    threats = parse_threats(args.threat or [], fixed=args.threat_fixed)
    n_abstain_all = n_abstain_any = count = 0
    needed: list[float] = []
    runs = certify_to_jsonl(
        args.method,
        model,
        scenes,
        noise,
        Path(args.out),
        radii=list(args.radii),
        n=args.n_max if args.n == "auto" else args.n,
        alpha=args.alpha,
        seed=args.seed,
        options=options,
        resume=args.resume,
        force=args.force,
        identity=identity,
        progress=not args.quiet,
        backend=backend,
        scenes_per_task=per_task(args),
        device=device,
        threats=threats,
    )
    used: list[int] = []
    with backend, warnings.catch_warnings():
        warnings.simplefilter("always", CertificateWarning)
        for cert in runs:  # bad input or a model returning NaN: ValueError, exit status 2
            count += 1
            n_abstain_all += int(cert.abstain.all())
            n_abstain_any += int(cert.abstain.any())
            wanted = cert.n_needed[cert.abstain]
            needed.extend(float(v) for v in wanted if math.isfinite(v))
            used.extend(int(v) for v in cert.per_scene.get("n", []))
    abstained = f"; {n_abstain_any} abstained at some radius, {n_abstain_all} at every radius"
    if used:
        abstained += (
            f"; draws per scene (--n auto, n_max {args.n_max}): median {statistics.median(used):g}, "
            f"mean {statistics.fmean(used):.0f}, total {sum(used)}"
        )
    report_run("certify", "certified", count, inputs, args, abstained)
    if needed:
        print(
            f"trajcert certify: warning: n={args.n_max if args.n == 'auto' else args.n} is too small for some "
            f"radii at alpha={args.alpha}; "
            f"up to n={max(needed):g} draws would be needed (see n_needed in the lines)",
            file=sys.stderr,
        )
    if threats:
        _threat_statement(args, scenes)
    return 0


def _threat_statement(args: argparse.Namespace, scenes: Any) -> None:
    """Print the threat-set statement of the run's file (all its scenes, resumed ones included)."""
    from trajcert.store import is_stream

    if is_stream(args.out):
        return
    import numpy as np

    from certify import read_jsonl
    from certify.threat_certificate import threat_view
    from certify.threat_statement import threat_statement

    cert = read_jsonl(args.out)
    ids = scenes.scene_id.tolist() if scenes.scene_id is not None else list(range(scenes.B))
    row = {int(i): b for b, i in enumerate(ids)}
    order = [row[int(i)] for i in (cert.scene_id if cert.scene_id is not None else np.arange(cert.B))]
    future = scenes.target_future.detach().cpu().double().numpy()[order]
    statement = threat_statement(threat_view(cert), future)
    print(f"trajcert certify: {statement.text}", file=sys.stderr)
    for e in statement.entries:
        print(
            f"trajcert certify: threat d_max = {e['threat']['d_max']:g} m: rho_T <= {e['rho_T_upper_median']:.4g} "
            f"(median over scenes; a feasible perturbation reaches {e['rho_T_lower_median']:.4g}), a finite box on "
            f"{100 * e['finite_share']:.0f}% of the scenes, median certified ADE bound {e['certified_ade_median']:.3g} m",
            file=sys.stderr,
        )
