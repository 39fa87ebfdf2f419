"""``trajcert attack``: attack each scene's target past and write the perturbations as JSON lines.

Example (the realistic control-action attack on a user's model and track table, transferred to the
denoised smoothed model)::

    trajcert attack --model mymodels:make --data tracks.csv --columns x=px,y=py --future 12 \\
        --attack control-action --d-max 0.5 --smoothing pos --sigma 0.25 --n 100 \\
        --denoiser projection:1 --out attacks.jsonl

Attacks: ``control-action`` (:class:`attacks.ControlActionAttack`, ``--d-max`` metres per step),
``pgd`` (:class:`attacks.WhitenedL2PGD`, ``--radius`` in the whitened units of the smoothing noise)
and ``statistic-pgd`` (:class:`attacks.StatisticPGD`, aimed at the percentile certificate's box at
``--radius``; always adaptive). Without ``--smoothing`` the base model is attacked and evaluated;
with it the smoothed (optionally denoised) model is evaluated and, with ``--adaptive``, attacked
through EOT over its draws (else the attack on the base model is transferred to it).

Each line (:mod:`trajcert.studies.attack_run`) holds the scene's perturbed target past, the ADE before
and after, feasibility, the whitened norm ``||delta||_w`` and, for a linear denoiser, the projected
norm ``||P delta|| / sigma``. The header holds the run's fingerprint (attack settings, smoothing,
denoiser, seed, the model's hash, the data's identity); ``--resume`` continues only the same run,
``--force`` replaces an existing ``--out``; per-scene seeds make the file byte-identical under ``--seed``,
also with ``--backend ray [--address ADDR]`` (the scenes attacked in tasks of ``--scenes-per-task``
on a local Ray or a cluster; this process is the only writer; docs/scale-out.md).
``--model MODULE:FACTORY`` imports and runs your Python module (an explicit opt-in); a model whose
horizon differs from the data's future length is refused (exit status 2).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from trajcert.cli.argtypes import integer, number
from trajcert.cli.scene_run import add_run_arguments, add_worker_arguments, report_run, start_run

HELP = "attack each scene (control-action, PGD, statistic PGD) and write the perturbations as JSON lines"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from trajcert.cli.denoiser_args import add_denoiser_argument
    from trajcert.cli.inputs import add_input_arguments
    from trajcert.studies.attack_run import ATTACKS

    add_input_arguments(parser, what="attack")
    g = parser.add_argument_group("attack")
    g.add_argument(
        "--attack",
        choices=ATTACKS,
        required=True,
        help="control-action (realistic, --d-max), pgd (whitened L2 ball, --radius) or statistic-pgd "
        "(aimed at the percentile certificate's box at --radius; needs --smoothing)",
    )
    g.add_argument(
        "--d-max",
        type=number("--d-max"),
        default=None,
        help="control-action: the bound of every step's displacement, metres",
    )
    g.add_argument(
        "--radius",
        type=number("--radius"),
        default=None,
        help="pgd, statistic-pgd: whitened radius rho of the smoothing noise (metres / sigma for "
        "position noise)",
    )
    g.add_argument(
        "--iterations",
        type=integer(1, "--iterations"),
        default=None,
        help="optimisation steps (default: 100 for control-action, 40 for the PGDs)",
    )
    g.add_argument(
        "--k",
        type=integer(1, "--k"),
        default=20,
        help="prediction samples per attack step (default %(default)s)",
    )
    g.add_argument(
        "--eot-draws",
        type=integer(1, "--eot-draws"),
        default=None,
        help="smoothing draws per step of an adaptive attack (default: 8; statistic-pgd 64)",
    )
    g.add_argument(
        "--region",
        choices=("displacement", "polyline"),
        default="displacement",
        help="control-action: per-step bound (displacement) or the study's polyline region "
        "(default %(default)s)",
    )
    g.add_argument(
        "--a-max",
        type=number("--a-max"),
        default=None,
        help="control-action: acceleration limit m/s^2 (default: from the training split, "
        "attacks.a_max_from_data; recorded in the fingerprint)",
    )
    g.add_argument(
        "--eval-k",
        type=integer(1, "--eval-k"),
        default=20,
        help="samples of the ADE before and after (default %(default)s)",
    )
    g.add_argument(
        "--adaptive",
        action="store_true",
        help="attack the smoothed predictor itself (EOT over its draws) instead of transferring "
        "the attack on the base model",
    )
    g = parser.add_argument_group("smoothing (the evaluated model; optional for control-action)")
    g.add_argument(
        "--smoothing",
        choices=("none", "pos", "ctrl"),
        default="none",
        help="pos: PositionNoise(sigma); ctrl: ControlNoise(sigma, order=2) (default %(default)s)",
    )
    g.add_argument("--sigma", type=number("--sigma"), default=None, help="noise sigma in metres")
    g.add_argument(
        "--n", type=integer(1, "--n"), default=20, help="smoothing draws per prediction (default %(default)s)"
    )
    add_denoiser_argument(g, help_extra="needs --smoothing")
    g.add_argument(
        "--cert-n",
        type=integer(1, "--cert-n"),
        default=1000,
        help="statistic-pgd: draws of the percentile certificate attacked (default %(default)s)",
    )
    g.add_argument(
        "--alpha",
        type=number("--alpha", below_one=True),
        default=0.05,
        help="statistic-pgd: the certificate's failure probability (default %(default)s)",
    )
    g.add_argument(
        "--p",
        type=number("--p", below_one=True),
        default=0.5,
        help="statistic-pgd: the certified percentile (default %(default)s)",
    )
    g.add_argument(
        "--select-draws",
        type=integer(1, "--select-draws"),
        default=256,
        help="statistic-pgd: draws of the re-estimate selecting the kept iterate (default %(default)s)",
    )
    g = add_run_arguments(
        parser,
        out_default=None,
        out_help="output JSON-lines file (header with the run's fingerprint, one line per scene); "
        "'-' streams to standard output",
    )
    add_worker_arguments(g)


def _spec(args: argparse.Namespace, a_max: float | None):
    from trajcert.studies.attack_run import AttackSpec

    iterations = (
        args.iterations if args.iterations is not None else (100 if args.attack == "control-action" else 40)
    )
    eot = args.eot_draws if args.eot_draws is not None else (64 if args.attack == "statistic-pgd" else 8)
    extra = {}
    if args.attack == "statistic-pgd":
        extra = {"cert_n": args.cert_n, "alpha": args.alpha, "p": args.p, "select_draws": args.select_draws}
    return AttackSpec(
        args.attack,
        d_max=args.d_max,
        radius=args.radius,
        iterations=iterations,
        k=args.k,
        eot_draws=eot,
        region=args.region,
        a_max=a_max,
        eval_k=args.eval_k,
        **extra,
    )


def _refusals(args: argparse.Namespace) -> None:
    """Smoothing options that do not go together, and bad attack options (before any data is loaded)."""
    from trajcert.store import UsageError

    if args.smoothing == "none" and args.sigma is not None:
        raise UsageError("--sigma given without --smoothing pos|ctrl")
    if args.smoothing != "none" and args.sigma is None:
        raise UsageError(f"--smoothing {args.smoothing} needs --sigma > 0 (metres)")
    if args.smoothing == "none" and args.denoiser not in (None, "none"):
        raise UsageError(
            f"--denoiser {args.denoiser} needs --smoothing pos|ctrl --sigma S (the denoiser is part "
            "of the smoothed predictor)"
        )
    _spec(args, None)


def run(args: argparse.Namespace) -> int:
    from attacks import a_max_from_data
    from smoothing import noise_from_name
    from trajcert.backends.cli_args import per_task
    from trajcert.cli.denoiser_args import make_denoiser
    from trajcert.studies.attack_run import attack_to_jsonl

    backend, inputs = start_run(args, "attack", lambda: _refusals(args))
    a_max = None
    if args.attack == "control-action":
        a_max = args.a_max if args.a_max is not None else a_max_from_data(inputs.train)
        source = "--a-max" if args.a_max is not None else f"the training split's {inputs.train.B} windows"
        print(f"attack: a_max = {a_max:.4f} m/s^2 (from {source})", file=sys.stderr)
    spec = _spec(args, a_max)
    noise = None if args.smoothing == "none" else noise_from_name(args.smoothing, args.sigma)
    denoiser = make_denoiser(args.denoiser, noise) if noise is not None else None
    records = attack_to_jsonl(
        spec,
        inputs.model,
        inputs.scenes,
        Path(args.out),
        noise=noise,
        n=args.n if noise is not None else None,
        denoiser=denoiser,
        adaptive=args.adaptive,
        seed=args.seed,
        resume=args.resume,
        force=args.force,
        identity=inputs.identity,
        progress=not args.quiet,
        backend=backend,
        scenes_per_task=per_task(args),
    )
    count, before, after = 0, [], []
    with backend:  # a Ray started for the run is stopped after it
        for rec in records:  # bad input or a model returning NaN: ValueError, exit status 2
            count += 1
            before.append(rec["ade_before"])
            after.append(rec["ade_after"])
    mean = (lambda xs: sum(xs) / len(xs)) if count else (lambda xs: math.nan)
    ades = f"; mean ADE of the new scenes {mean(before):.4f} -> {mean(after):.4f} m" if count else ""
    report_run("attack", "attacked", count, inputs, args, ades)
    return 0
