"""``trajcert certify``: per-scene certificates as JSON lines (resumable, byte-reproducible)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "compute per-scene certificates and write them as JSON lines"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True,
                        help="checkpoint directory (trajcert train --out DIR), or 'cv' for constant velocity")
    parser.add_argument("--data", default="synthetic", help="synthetic | lgap | eth:<scene> (default synthetic)")
    parser.add_argument("--split", default="test", choices=["test", "train"],
                        help="which side of the held-out split to certify (default test)")
    parser.add_argument("--noise", choices=["pos", "ctrl"], default="pos")
    parser.add_argument("--sigma", type=float, default=0.25, help="noise sigma in metres (position-matched)")
    parser.add_argument("--n", type=int, default=1000, help="noise draws per scene (default 1000)")
    parser.add_argument("--alpha", type=float, default=0.05, help="failure probability (default 0.05)")
    parser.add_argument("--method", choices=["percentile", "bounded-mean", "alpha-trim"], default="percentile")
    parser.add_argument("--radii", type=float, nargs="+", default=[0.0, 0.25, 0.5, 0.75, 1.0],
                        help="whitened radii rho (metres / sigma for position noise)")
    parser.add_argument("--band", choices=["binomial", "dkw"], default="dkw", help="percentile: joint band")
    parser.add_argument("--max-scenes", type=int, default=None, help="certify only the first N scenes")
    parser.add_argument("--seed", type=int, default=0, help="seed; same seed gives a byte-identical file")
    parser.add_argument("--out", default="certificates.jsonl")
    parser.add_argument("--resume", action="store_true", help="skip scenes already in --out")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import torch

    from certify.runner import certify_to_jsonl
    from smoothing import ControlNoise, PositionNoise
    from trajectories.datasets import default_data
    from trajectories.predictors import ConstantVelocity
    from trajectories.training import load_checkpoint

    torch.manual_seed(args.seed)
    if args.model == "cv":
        model = ConstantVelocity()
    else:
        model, _ = load_checkpoint(args.model)
    model.eval()
    train, test = default_data(args.data, seed=args.seed)
    scenes = test if args.split == "test" else train
    if args.max_scenes is not None:
        scenes = scenes[: args.max_scenes]
    noise = PositionNoise(args.sigma) if args.noise == "pos" else ControlNoise(args.sigma, order=2)
    options = {"band": args.band} if args.method == "percentile" else {}
    n_abstain = 0
    count = 0
    for cert in certify_to_jsonl(args.method, model, scenes, noise, Path(args.out), radii=list(args.radii),
                                 n=args.n, alpha=args.alpha, seed=args.seed, options=options,
                                 resume=args.resume, progress=not args.quiet):
        count += 1
        n_abstain += int(cert.abstain.all())
    print(f"certified {count} scene(s) into {args.out} ({n_abstain} abstained at every radius)", file=sys.stderr)
    return 0
