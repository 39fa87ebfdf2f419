"""``trajcert train``: train a base predictor, select its best epoch, evaluate it on the held-out split.

Example (the README's L-GAP table)::

    trajcert train --data lgap --model cvae --out runs/lgap-cvae

Your own data: ``--data PATH`` (a track table, an Argoverse 2 / inD / DUT / ETH file or folder;
:mod:`trajcert.cli.data_args`) with the loading options ``--dt``, ``--past``, ``--future``,
``--target-types``, ``--columns``, ... (``trajcert data inspect PATH`` shows what they load), e.g.::

    trajcert train --data ../shared/data/dut --target-types veh --model cvae --out runs/dut-cvae

The model's horizon is the data's ``--future``; the held-out split is by group (a quarter of the
groups, seeded with ``--seed``); the checkpoint records the data's identity (``extra["data"]`` as
given, ``extra["data_path"]`` resolved, ``extra["format"]`` and ``extra["loading"]``, the loading
options given) so that ``certify``, ``attack`` and ``audit`` can load the same split and check it.

carves a validation split from the training groups (``--val-fraction``, whole subjects), keeps
the epoch with the best validation ``--select`` metric (optionally stopping early after
``--patience`` epochs without improvement) and writes ``DIR/model.pt`` + ``DIR/config.json``
(a checkpoint for :func:`trajectories.training.load_checkpoint`; ``extra`` records data, split,
seed, training noise, selection and metrics), ``DIR/history.jsonl`` (one line per epoch with the training loss
and the validation metrics, written as training goes) and ``DIR/metrics.json``, and prints ADE
(mean over the k samples), minADE_k and FDE on the test split. The model's horizon is the
training data's number of future steps unless ``--horizon`` names it.

Denoised smoothing (``docs/denoising.md``): ``--smoothing pos --sigma 0.05 --denoiser projection:2``
trains the model *through* the denoiser (each noisy training batch is denoised before the model sees
it); ``--train-denoiser stability|reconstruction --base DIR --smoothing pos --sigma 0.25`` instead
trains a learned denoiser for the checkpoint ``DIR`` on the training split and writes it to
``--out`` (``denoiser.pt`` + ``denoiser.json``, loaded by ``--denoiser OUT`` in every command).

``--model MODULE:FACTORY`` trains (if it has parameters) and evaluates your own model; that
imports and runs your module (see :mod:`trajcert.cli.model_args`). Bad arguments exit with
code 2 and a one-line message.

``--out DIR`` is a run folder of the run store (:class:`trajcert.store.RunDir`): ``DIR/manifest.jsonl``
holds the run's fingerprint (:func:`train_fingerprint`: every setting that changes the model, the
data's hashes and a user model's source) and lists the files written. A folder that already holds
a run (or any of :data:`OUTPUTS`) is refused without ``--resume`` or ``--force`` (exit 2, nothing
changed); ``--resume`` continues only the same run (refused naming the settings that differ): a
finished run is left as it is, an interrupted one is trained again from its first epoch (training
is seeded, so it ends with the same model; epochs are not checkpointed); ``--force`` deletes the
files the earlier run wrote and trains afresh.
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from trajcert.cli.argtypes import integer, number, seed
from trajcert.cli.data_args import add_data_arguments, data_error, loading_options, scenes_from_args
from trajcert.cli.model_args import factory_source, load_factory, parse_factory
from trajcert.studies.inputs import is_builtin_data

HELP = "train a base predictor (optionally with smoothing noise) and evaluate it on the held-out split"

#: epochs used when --epochs is not given (tuned on L-GAP to train in well under 5 minutes on 2 cores)
DEFAULT_EPOCHS = {"cv": 0, "cvae": 100, "multimodal": 60}
MODELS = ("cv", "cvae", "multimodal")
#: epochs used for a MODULE:FACTORY model when --epochs is not given
DEFAULT_USER_EPOCHS = 30
SELECT = ("ade", "min_ade", "fde", "min_fde")
#: files a train run writes into --out (refused without --force where they exist outside a recorded run)
OUTPUTS = ("model.pt", "config.json", "metrics.json", "history.jsonl", "denoiser.pt", "denoiser.json")


def _model_name(value: str) -> str:
    if value in MODELS or parse_factory(value) is not None:
        return value
    raise argparse.ArgumentTypeError(f"expected one of {', '.join(MODELS)} or MODULE:FACTORY, got {value!r}")


def _json_object(value: str) -> dict:
    try:
        out = json.loads(value)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"not JSON ({err})") from None
    if not isinstance(out, dict):
        raise argparse.ArgumentTypeError("expected a JSON object")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--model",
        type=_model_name,
        default="cvae",
        metavar="MODEL",
        help=f"base predictor: {', '.join(MODELS)} (default cvae), or MODULE:FACTORY, which "
        "IMPORTS YOUR PYTHON MODULE and RUNS ITS CODE (an explicit opt-in: use only code you "
        "trust); FACTORY(**--model-config) returns a Predictor, a torch.nn.Module or a "
        "function of target pasts [B, H, 2] (see trajectories.predictors.from_callable)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        required=True,
        help="output folder (checkpoint, metrics, history, manifest); an existing run there is "
        "refused without --resume or --force",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out, only with the same settings, model and data (refused "
        "otherwise, naming them): a finished run is kept, an interrupted one retrained from epoch 1",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="replace the run in --out (deletes only the files it wrote; never done without it)",
    )
    parser.add_argument(
        "--epochs",
        type=integer(0),
        default=None,
        help=f"maximum training epochs (default per model: {DEFAULT_EPOCHS}; "
        f"MODULE:FACTORY: {DEFAULT_USER_EPOCHS})",
    )
    parser.add_argument("--batch-size", type=integer(1), default=64)
    parser.add_argument("--lr", type=number(strict=True), default=1e-3, help="learning rate (finite, > 0)")
    parser.add_argument("--weight-decay", type=number(strict=False), default=0.0)
    parser.add_argument(
        "--lr-schedule",
        choices=("constant", "cosine"),
        default="cosine",
        help="learning-rate schedule (default cosine: decays to lr/20 over the run)",
    )
    parser.add_argument(
        "--seed",
        type=seed(),
        default=0,
        help="seed of the splits, the initialisation and the training",
    )
    parser.add_argument(
        "--split",
        choices=("group", "none"),
        default="group",
        help="group: hold out test groups (L-GAP subjects, ETH/UCY scene); none: train and "
        "evaluate on all data (the seed paper's protocol)",
    )
    parser.add_argument(
        "--val-fraction",
        type=number(strict=False, below_one=True),
        default=0.15,
        help="share of the training scenes held out by group as a validation split that selects "
        "the best epoch (default 0.15; 0: no validation, keep the last epoch)",
    )
    parser.add_argument(
        "--select",
        choices=SELECT,
        default="min_ade",
        help="validation metric whose best epoch is kept (default min_ade, at --k samples)",
    )
    parser.add_argument(
        "--patience",
        type=integer(0),
        default=0,
        help="stop after this many epochs without a better validation metric (default 0: run "
        "every epoch and keep the best; early stopping also cuts the cosine schedule short: "
        "on L-GAP patience 20 stopped the CVAE at epoch 29 of 100 with a worse model)",
    )
    parser.add_argument(
        "--refit",
        action="store_true",
        help="after selecting the best epoch E on the validation split, train again from the same "
        "initialisation on every training scene (validation included) for E epochs",
    )
    parser.add_argument(
        "--horizon",
        type=integer(1),
        default=None,
        help="future steps the model predicts (default: the training data's; must match it)",
    )
    parser.add_argument(
        "--smoothing",
        choices=("none", "pos", "ctrl"),
        default="none",
        help="noise on each training batch: pos = PositionNoise(sigma), ctrl = ControlNoise(sigma, order=2)",
    )
    parser.add_argument(
        "--sigma",
        type=number(strict=True),
        default=None,
        help="smoothing noise level in metres (required with --smoothing)",
    )
    parser.add_argument(
        "--denoiser",
        default=None,
        metavar="SPEC",
        help="train the model through this denoiser (needs --smoothing): none, projection:D, "
        "kalman:cv|ca[:Q], savgol:W:O or a learned-denoiser folder",
    )
    parser.add_argument(
        "--train-denoiser",
        choices=("reconstruction", "stability"),
        default=None,
        help="train a learned denoiser (written to --out) instead of a model; needs --smoothing "
        "and, for the stability loss, --base",
    )
    parser.add_argument(
        "--base",
        type=Path,
        default=None,
        metavar="DIR",
        help="with --train-denoiser: the frozen base model's checkpoint",
    )
    parser.add_argument(
        "--k", type=integer(1), default=6, help="samples per scene for evaluation (default 6)"
    )
    parser.add_argument(
        "--model-config",
        type=_json_object,
        default={},
        help="JSON object of model constructor (or factory) arguments, e.g. '{\"hidden\": 32}'",
    )
    parser.add_argument(
        "--threads", type=integer(1), default=None, help="torch CPU threads (default: torch's)"
    )
    parser.add_argument(
        "--max-train",
        type=integer(1),
        default=None,
        help="use at most this many training scenes (a seeded random subset; for quick runs)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_data_arguments(
        parser, default="synthetic"
    )  # --data PATH|synthetic|lgap|eth:<scene> + loading options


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


def is_path_data(args: argparse.Namespace) -> bool:
    """Whether ``args.data`` names a file or folder (else a built-in data set)."""
    return not is_builtin_data(str(args.data))


def load_data(args: argparse.Namespace) -> tuple[Any, Any]:
    """(train, test) Scenes of ``args.data``: a built-in name through
    :func:`trajectories.datasets.default_data`, a path through :func:`trajcert.cli.data_args.scenes_from_args`
    (split by group, seeded with ``args.seed``); ``args.split == "none"``: the same scenes for both.
    Raises ValueError naming ``--data`` for a missing path or a bad table."""
    if is_path_data(args) and not Path(str(args.data)).exists():
        raise ValueError(
            f"--data {args.data}: no such file or folder (expected a path or one of synthetic, "
            "lgap, eth:<scene>)"
        )
    try:
        return scenes_from_args(args, seed=args.seed)
    except FileNotFoundError as err:
        raise ValueError(data_error(args.data, err)) from None


def data_identity(args: argparse.Namespace, scenes: Any) -> dict[str, Any]:
    """What a checkpoint records about the data beside ``data`` (the name or path as given): for a
    path, ``data_path`` (resolved), ``format`` (as loaded) and ``loading`` (the loading options
    given, sorted by name), ``dt``, ``past`` and ``future`` (as loaded); {} for a built-in data set."""
    if not is_path_data(args):
        return {}
    fmt = scenes.meta.get("format") if isinstance(scenes.meta, dict) else None
    loading = {k: v for k, v in sorted(loading_options(args).items())}
    if args.format != "auto":
        loading["format"] = args.format
    return {
        "data_path": str(Path(str(args.data)).resolve()),
        "format": fmt,
        "loading": loading,
        "dt": float(scenes.dt),
        "past": int(scenes.H),
        "future": int(scenes.T),
    }


def check_model_config(name: str, config: dict[str, Any]) -> None:
    """Refuse ``--model-config`` keys that the built-in model ``name`` does not take (ValueError)."""
    from trajectories.predictors import REGISTRY

    params = inspect.signature(REGISTRY[name].__init__).parameters.values()
    accepted = [
        p.name for p in params if p.name != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
    ]
    unknown = sorted(set(config) - set(accepted))
    if unknown:
        raise ValueError(
            f"--model-config: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} for "
            f"the {name!r} model; it takes {', '.join(accepted)}"
        )


def make_model(args: argparse.Namespace, train_scenes: Any) -> tuple[Any, dict[str, str] | None]:
    """``(model, source)``: the model to train, a built-in one (horizon from the data unless
    ``--horizon``) or the user's ``MODULE:FACTORY`` (imported and called here), its horizon checked
    against the data; ``source``: a user model's :func:`~trajcert.cli.model_args.factory_source`
    (None for a built-in model)."""
    import torch

    from trajectories.predictors import as_predictor, check_horizon
    from trajectories.training import build_model

    config = dict(args.model_config)
    where = f"trajcert train --model {args.model}"
    if args.model in MODELS:
        check_model_config(args.model, config)
        if args.horizon is not None:
            if config.get("horizon", args.horizon) != args.horizon:
                raise ValueError(
                    f"--horizon {args.horizon} and --model-config horizon {config['horizon']} differ"
                )
            config["horizon"] = args.horizon
        try:
            model = build_model(args.model, seed=args.seed, scenes=train_scenes, **config)
        except TypeError as err:
            raise ValueError(f"--model-config {json.dumps(args.model_config)}: {err}") from None
        source = None
    else:
        horizon = args.horizon if args.horizon is not None else train_scenes.T
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(args.seed)  # a seeded initialisation of the user's parameters
            made = load_factory(args.model, horizon=horizon, config=config)
        model = as_predictor(
            made, horizon=None if getattr(made, "horizon", None) else horizon, name=args.model
        )
        source = factory_source(args.model, made)
    check_horizon(model, train_scenes, where)
    return model, source


def _denoiser_identity(spec: str | None) -> dict[str, Any] | None:
    """``--denoiser``'s part of the fingerprint: the spec, and a learned denoiser folder's file hash."""
    from trajcert.store import file_hash

    if spec is None:
        return None
    return {"spec": spec, "sha256": file_hash(spec) if Path(spec).is_dir() else None}


def train_fingerprint(
    args: argparse.Namespace, train_scenes: Any, test_scenes: Any, **settings: Any
) -> dict[str, Any]:
    """The fingerprint of a train run (:func:`trajcert.store.fingerprint`): the command-line
    settings that change the trained model or its evaluation (model, its config, seed, the
    optimiser, schedule, validation and selection, noise, denoiser, k, max-train), ``settings``
    (e.g. the resolved epochs, a user model's source) and the data: its name, the identity a
    checkpoint records (:func:`data_identity`) and the hashes of the training and test splits as
    used. Progress, threads and --out are not in it."""
    from trajcert.store import fingerprint, scenes_hash

    keys = (
        "model", "model_config", "horizon", "batch_size", "lr", "weight_decay", "lr_schedule", "seed",
        "split", "val_fraction", "select", "patience", "refit", "smoothing", "sigma", "k", "max_train",
        "train_denoiser",
    )  # fmt: skip
    given = {key: getattr(args, key) for key in keys}
    given["denoiser"] = _denoiser_identity(args.denoiser)
    data = {
        "name": str(args.data),
        **data_identity(args, test_scenes),
        "train_sha256": scenes_hash(train_scenes),
        "test_sha256": scenes_hash(test_scenes),
    }
    return fingerprint({"command": "train", **given, **settings, "data": data})


def _open_run(args: argparse.Namespace, fp: dict[str, Any]) -> Any:
    """The run folder ``--out`` (:class:`trajcert.store.RunDir`, kind ``"train"``)."""
    from trajcert.store import RunDir

    return RunDir(args.out, fp, kind="train", resume=args.resume, force=args.force, outputs=OUTPUTS)


def _finished(run_dir: Any) -> bool:
    """Whether a resumed run folder holds a finished run (its metrics, written last, are there)."""
    return (
        bool(run_dir.resumed)
        and "metrics.json" in run_dir.files
        and (run_dir.path / "metrics.json").is_file()
    )


def _writing(write: Any, folder: Path) -> Any:
    """``write()``; where torch's file writer fails (a RuntimeError without the OS's reason), the
    OSError that writing as many bytes into ``folder`` raises (a full or read-only disk: exit 2),
    else the original error."""
    try:
        return write()
    except RuntimeError as err:
        size = sum(q.stat().st_size for q in folder.rglob("*") if q.is_file()) + (1 << 20)
        probe = folder / ".write-probe"
        try:
            with open(probe, "wb") as f:
                f.write(b"\0" * size)
                f.flush()
                os.fsync(f.fileno())
        except OSError as disk:
            raise disk from err
        finally:
            probe.unlink(missing_ok=True)
        raise


def _already_done(args: argparse.Namespace) -> int:
    print(
        f"trajcert train: {args.out} already holds this finished run (the same settings, model and data); "
        f"nothing to do (its results: {args.out / 'metrics.json'})"
    )
    return 0


def _train_denoiser(args: argparse.Namespace, noise: Any, train_scenes: Any, test_scenes: Any) -> int:
    """``--train-denoiser``: a LearnedDenoiser for the base checkpoint ``--base`` (frozen), on the
    training split; reports its reconstruction error on the test split against the noisy input's."""
    import torch

    from trajcert.store import file_hash
    from trajectories.training import load_checkpoint

    if args.base is None:
        if args.train_denoiser == "stability":
            raise ValueError("--train-denoiser stability needs --base DIR (the frozen base model)")
        base = None
    else:
        if not (args.base / "model.pt").is_file():
            raise ValueError(f"--base {args.base}: no model.pt there (a checkpoint folder of trajcert train)")
        base = load_checkpoint(args.base)[0].eval()
    epochs = 20 if args.epochs is None else args.epochs
    if args.max_train is not None and args.max_train < train_scenes.B:
        g = torch.Generator().manual_seed(args.seed)
        train_scenes = train_scenes[torch.randperm(train_scenes.B, generator=g)[: args.max_train]]
    base_id = (
        None if args.base is None else {n: file_hash(args.base / n) for n in ("model.pt", "config.json")}
    )
    fp = train_fingerprint(args, train_scenes, test_scenes, epochs=epochs, base=base_id)
    with _open_run(args, fp) as run_dir:
        if _finished(run_dir):
            return _already_done(args)
        return _fit_denoiser(args, run_dir, noise, base, train_scenes, test_scenes, epochs)


def _fit_denoiser(
    args: argparse.Namespace,
    run_dir: Any,
    noise: Any,
    base: Any,
    train_scenes: Any,
    test_scenes: Any,
    epochs: int,
) -> int:
    import torch

    from smoothing import train_denoiser

    start = time.perf_counter()
    den = train_denoiser(
        base,
        train_scenes,
        noise,
        loss=args.train_denoiser,
        epochs=epochs,
        lr=args.lr,
        seed=args.seed,
        batch_size=args.batch_size,
        k=args.k if args.train_denoiser == "stability" else 1,
    )
    seconds = time.perf_counter() - start
    with torch.no_grad():
        g = torch.Generator().manual_seed(args.seed)
        noisy = noise(test_scenes, g).target_past
        clean = test_scenes.target_past
        err_noisy = float((noisy - clean).norm(dim=-1).mean())
        err_den = float((den(noisy, test_scenes.dt) - clean).norm(dim=-1).mean())
    with run_dir.staged_files() as tmp:
        weights = args.out / _writing(lambda: den.save(tmp), tmp).name
    metrics = {
        "denoiser": den.describe(),
        "loss": args.train_denoiser,
        "base": None if args.base is None else str(args.base),
        "noise": noise.config(),
        "epochs": epochs,
        "train_time_s": round(seconds, 2),
        "seed": args.seed,
        "test_mean_error_noisy": err_noisy,
        "test_mean_error_denoised": err_den,
    }
    run_dir.write_text("metrics.json", json.dumps(metrics, indent=2) + "\n")
    print(
        f"learned denoiser ({args.train_denoiser} loss, {epochs} epochs in {seconds:.1f} s): mean per-point error "
        f"on the test pasts {err_noisy:.3f} m noisy -> {err_den:.3f} m denoised"
    )
    print(f"wrote {weights} and {args.out / 'metrics.json'}")
    return 0


def _evaluate_line(args: argparse.Namespace, result: dict[str, Any], n_test: int) -> str:
    return (
        f"{args.model} on {args.data} (test split, {n_test} scenes, k={args.k}): "
        f"ADE {result['ade']:.4f} m  minADE_{args.k} {result['min_ade']:.4f} m  FDE {result['fde']:.4f} m"
    )


def run(args: argparse.Namespace) -> int:
    import torch

    from trajectories.predictors import check_horizon

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    noise = make_noise(args.smoothing, args.sigma)
    if (args.denoiser is not None or args.train_denoiser is not None) and noise is None:
        raise ValueError("--denoiser / --train-denoiser need training noise: --smoothing pos|ctrl --sigma S")
    train_scenes, test_scenes = load_data(args)
    if args.train_denoiser is not None:
        return _train_denoiser(args, noise, train_scenes, test_scenes)
    if args.denoiser is not None:
        from smoothing import DenoisedNoise, denoiser_from_spec

        noise = DenoisedNoise(noise, denoiser_from_spec(args.denoiser, noise))
    if args.max_train is not None and args.max_train < train_scenes.B:
        g = torch.Generator().manual_seed(args.seed)
        train_scenes = train_scenes[torch.randperm(train_scenes.B, generator=g)[: args.max_train]]
    user = args.model not in MODELS
    model, source = make_model(args, train_scenes)
    check_horizon(model, test_scenes, "trajcert train (test split)")
    default_epochs = DEFAULT_USER_EPOCHS if user else DEFAULT_EPOCHS[args.model]
    epochs = default_epochs if args.epochs is None else args.epochs
    fp = train_fingerprint(args, train_scenes, test_scenes, epochs=epochs, source=source)
    with _open_run(args, fp) as run_dir:  # refuses an existing run before anything is written
        if _finished(run_dir):
            return _already_done(args)
        return _fit(args, run_dir, model, noise, train_scenes, test_scenes, epochs)


def _fit(
    args: argparse.Namespace,
    run_dir: Any,
    model: Any,
    noise: Any,
    train_scenes: Any,
    test_scenes: Any,
    epochs: int,
) -> int:
    """Train, select, evaluate and write the checkpoint, history and metrics into ``run_dir``."""
    import torch

    from trajectories.training import HISTORY_FILE, evaluate, save_checkpoint, train

    user = args.model not in MODELS
    validate = model.trainable and args.val_fraction > 0
    if model.trainable:
        run_dir.register(HISTORY_FILE)  # written by train() as it goes
    start = time.perf_counter()
    history = train(
        model,
        train_scenes,
        None,
        epochs=epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        weight_decay=args.weight_decay,
        lr_schedule=args.lr_schedule,
        noise=noise,
        seed=args.seed,
        progress=not args.no_progress,
        out_dir=args.out,
        val_k=args.k,
        val_fraction=args.val_fraction if validate else 0.0,
        select=args.select if validate else None,
        patience=args.patience if validate and args.patience > 0 else None,
        refit=args.refit and validate,
    )
    train_time = time.perf_counter() - start
    result = evaluate(model, test_scenes, k=args.k, generator=torch.Generator().manual_seed(args.seed))
    trained = len(history["epoch"])
    metrics = {
        "data": args.data,
        "model": args.model,
        "split": args.split,
        "horizon": test_scenes.T,
        "n_train": history["n_train"],
        "n_val": history["n_val"],
        "val_fraction": args.val_fraction if validate else 0.0,
        "val_groups": history["val_groups"],
        "n_test": test_scenes.B,
        "epochs": trained,
        "max_epochs": epochs if model.trainable else 0,
        "best_epoch": history["best_epoch"],
        "select": history["select"],
        "stopped_early": history["stopped_early"],
        "refit": history.get("refit", {}).get("epochs"),
        "train_time_s": round(train_time, 2),
        "threads": torch.get_num_threads(),
        "seed": args.seed,
        "k": args.k,
        "ade": result["ade"],
        f"min_ade_{args.k}": result["min_ade"],
        "fde": result["fde"],
        f"min_fde_{args.k}": result["min_fde"],
        "n_nonfinite": result["n_nonfinite"],
        "nonfinite_scenes": result["nonfinite_scenes"],
        "smoothing": None if noise is None else noise.config(),
        "denoiser": args.denoiser,
        "final_train_loss": history["train_loss"][-1] if history["train_loss"] else None,
    }
    if is_path_data(args):
        metrics["data_identity"] = data_identity(args, test_scenes)
    wrote = [args.out / "metrics.json"]
    if not user or model.trainable:
        extra = {
            "data": args.data,
            **data_identity(args, test_scenes),
            "split": args.split,
            "seed": args.seed,
            "epochs": trained,
            "best_epoch": history["best_epoch"],
            "select": history["select"],
            "noise": metrics["smoothing"],
            "metrics": {k: metrics[k] for k in ("ade", f"min_ade_{args.k}", "fde")},
        }
        if user:
            extra["factory"] = args.model
        with run_dir.staged_files() as tmp:  # model.pt and config.json, each renamed into place
            _writing(lambda: save_checkpoint(model, tmp, extra=extra), tmp)
        wrote.append(args.out / "model.pt")
    run_dir.write_text("metrics.json", json.dumps(metrics, indent=2) + "\n")  # last: the run is finished
    selection = (
        f", best epoch {history['best_epoch']} by validation {history['select']} on {history['n_val']} scenes"
        if history["select"]
        else ""
    )
    if "refit" in history:
        selection += f", refitted on {history['refit']['n_train']} scenes"
    print(
        f"{_evaluate_line(args, result, test_scenes.B)}  (trained {trained} epochs{selection} in "
        f"{train_time:.1f} s on {metrics['threads']} threads)"
    )
    if result["n_nonfinite"]:
        shown = ", ".join(str(i) for i in result["nonfinite_scenes"][:10])
        print(
            f"warning: {result['n_nonfinite']} of {test_scenes.B} test scenes have non-finite predictions "
            f"(scene ids {shown}{', ...' if result['n_nonfinite'] > 10 else ''}); the metrics are NaN",
            file=sys.stderr,
        )
    print(f"wrote {' and '.join(str(p) for p in wrote)}")
    return 0
