"""``trajcert train``: train a base predictor, evaluate it on the held-out split, save it.

Example (the README's L-GAP table)::

    trajcert train --data lgap --model cvae --out runs/lgap-cvae

writes ``DIR/model.pt`` + ``DIR/config.json`` (a checkpoint for
:func:`trajectories.training.load_checkpoint`; ``extra`` records data, split, seed, training noise
and metrics), ``DIR/history.jsonl`` (one line per epoch, written as training goes) and
``DIR/metrics.json``, and prints ADE (mean over the k samples), minADE_k and FDE on the test split.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

HELP = "train a base predictor (optionally with smoothing noise) and evaluate it on the held-out split"

#: epochs used when --epochs is not given (tuned on L-GAP to train in well under 5 minutes on 2 cores)
DEFAULT_EPOCHS = {"cv": 0, "cvae": 100, "multimodal": 60}
MODELS = ("cv", "cvae", "multimodal")


def _data_name(value: str) -> str:
    if value in ("synthetic", "lgap") or (value.startswith("eth:") and len(value) > 4):
        return value
    raise argparse.ArgumentTypeError(f"expected synthetic, lgap or eth:<scene>, got {value!r}")


def _json_object(value: str) -> dict:
    try:
        out = json.loads(value)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"--model-config: not JSON ({err})") from None
    if not isinstance(out, dict):
        raise argparse.ArgumentTypeError("--model-config: expected a JSON object")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=_data_name, default="synthetic",
                        help="synthetic (built-in gap-acceptance generator), lgap, or eth:<scene> (default synthetic)")
    parser.add_argument("--model", choices=MODELS, default="cvae", help="base predictor (default cvae)")
    parser.add_argument("--out", type=Path, required=True, help="output directory (checkpoint, metrics, history)")
    parser.add_argument("--epochs", type=int, default=None,
                        help=f"training epochs (default per model: {DEFAULT_EPOCHS})")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--weight-decay", type=float, default=0.0)
    parser.add_argument("--lr-schedule", choices=("constant", "cosine"), default="cosine",
                        help="learning-rate schedule (default cosine: decays to lr/20 over the run)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the split, the initialisation and the training")
    parser.add_argument("--split", choices=("group", "none"), default="group",
                        help="group: hold out test groups (L-GAP subjects, ETH/UCY scene); none: train and "
                             "evaluate on all data (the seed paper's protocol)")
    parser.add_argument("--smoothing", choices=("none", "pos", "ctrl"), default="none",
                        help="noise on each training batch: pos = PositionNoise(sigma), "
                             "ctrl = ControlNoise(sigma, order=2)")
    parser.add_argument("--sigma", type=float, default=None, help="smoothing noise level in metres (required with --smoothing)")
    parser.add_argument("--k", type=int, default=6, help="samples per scene for evaluation (default 6)")
    parser.add_argument("--model-config", type=_json_object, default={},
                        help='JSON object of model constructor arguments, e.g. \'{"hidden": 32}\'')
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--max-train", type=int, default=None,
                        help="use at most this many training scenes (a seeded random subset; for quick runs)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def make_noise(kind: str, sigma: float | None) -> Any:
    """The training noise for ``--smoothing`` (None for ``none``)."""
    if kind == "none":
        if sigma is not None:
            raise ValueError("--sigma given without --smoothing pos|ctrl")
        return None
    if sigma is None or not (sigma > 0) or not math.isfinite(sigma):
        raise ValueError(f"--smoothing {kind} needs --sigma > 0 (metres), got {sigma}")
    from smoothing import noise_from_name  # imported only when noise is asked for

    return noise_from_name(kind, sigma)


def load_data(name: str, split: str, seed: int) -> tuple[Any, Any]:
    """(train, test) Scenes from :func:`trajectories.datasets.default_data` (``split="none"``:
    the same scenes for both)."""
    from trajectories.datasets import default_data

    return default_data(name, seed=seed, split=split)


def run(args: argparse.Namespace) -> int:
    import torch

    from trajectories.training import build_model, evaluate, save_checkpoint, train

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    epochs = DEFAULT_EPOCHS[args.model] if args.epochs is None else args.epochs
    if epochs < 0 or args.batch_size < 1 or args.k < 1:
        raise SystemExit("trajcert train: expected --epochs >= 0, --batch-size >= 1, --k >= 1")
    try:
        noise = make_noise(args.smoothing, args.sigma)
    except ValueError as err:
        raise SystemExit(f"trajcert train: {err}") from None
    train_scenes, test_scenes = load_data(args.data, args.split, args.seed)
    if args.max_train is not None and args.max_train < train_scenes.B:
        g = torch.Generator().manual_seed(args.seed)
        train_scenes = train_scenes[torch.randperm(train_scenes.B, generator=g)[: args.max_train]]
    model = build_model(args.model, seed=args.seed, **args.model_config)
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    history = train(
        model,
        train_scenes,
        test_scenes,
        epochs=epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        weight_decay=args.weight_decay,
        lr_schedule=args.lr_schedule,
        noise=noise,
        seed=args.seed,
        progress=not args.no_progress,
        log=args.out / "history.jsonl",
    )
    train_time = time.perf_counter() - start
    result = evaluate(model, test_scenes, k=args.k, generator=torch.Generator().manual_seed(args.seed))
    metrics = {
        "data": args.data,
        "model": args.model,
        "split": args.split,
        "n_train": train_scenes.B,
        "n_test": test_scenes.B,
        "epochs": epochs if model.trainable else 0,
        "train_time_s": round(train_time, 2),
        "threads": torch.get_num_threads(),
        "seed": args.seed,
        "k": args.k,
        "ade": result["ade"],
        f"min_ade_{args.k}": result["min_ade"],
        "fde": result["fde"],
        f"min_fde_{args.k}": result["min_fde"],
        "smoothing": None if noise is None else noise.config(),
        "final_train_loss": history["train_loss"][-1] if history["train_loss"] else None,
    }
    save_checkpoint(
        model,
        args.out,
        extra={"data": args.data, "split": args.split, "seed": args.seed, "epochs": metrics["epochs"],
               "noise": metrics["smoothing"], "metrics": {k: metrics[k] for k in ("ade", f"min_ade_{args.k}", "fde")}},
    )
    (args.out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    print(
        f"{args.model} on {args.data} (test split, {metrics['n_test']} scenes, k={args.k}): "
        f"ADE {result['ade']:.4f} m  minADE_{args.k} {result['min_ade']:.4f} m  FDE {result['fde']:.4f} m  "
        f"(trained {metrics['epochs']} epochs in {train_time:.1f} s on {metrics['threads']} threads)"
    )
    print(f"wrote {args.out / 'metrics.json'} and the checkpoint {args.out / 'model.pt'}")
    return 0
