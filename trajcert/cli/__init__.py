"""The ``trajcert`` command line: one sub-command per module ``certify/cmd_<name>.py``.

Each command module defines ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> int`` (the exit code). Commands are imported only when used, so ``trajcert
--help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

__all__ = ["COMMANDS", "main"]

#: sub-command -> one-line help
COMMANDS: dict[str, str] = {
    "train": "train a base predictor (optionally with smoothing noise) and evaluate it on the held-out split",
    "experiment": "run the seed study's experiment grid (smoothing x sigma x applied x d_max)",
    "certify": "compute per-scene certificates and write them as JSON lines",
    "audit": "audit a model before deployment: attacks, certificates, gate verdicts, HTML report",
}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="trajcert",
        description="Certified robustness analysis of trajectory prediction models.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_text in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    # Idle OpenMP threads sleep instead of spinning: on a shared 2-core machine spinning threads
    # of several processes slowed training 4-10x. Only effective before torch is first imported.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _parser()
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        if argv and argv[0] not in ("-h", "--help"):
            parser.error(f"unknown command {argv[0]!r}; expected one of {', '.join(COMMANDS)}")
        parser.print_help()
        return 0 if argv else 2
    name = argv[0]
    module = importlib.import_module(f"trajcert.cli.{name}")
    sub = argparse.ArgumentParser(prog=f"trajcert {name}", description=COMMANDS[name])
    module.add_arguments(sub)
    args = sub.parse_args(argv[1:])
    return int(module.run(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
