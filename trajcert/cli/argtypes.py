"""Value parsers for ``argparse`` ``type=``: integers and finite numbers with their ranges.

Each returns a function ``str -> value`` that raises ``argparse.ArgumentTypeError`` with the
expected range (argparse turns it into exit status 2 and names the option), so that ``--n 2.5``,
``--lr nan`` or ``--max-train -700`` are refused, never truncated or accepted.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

__all__ = ["draws", "integer", "number", "probability", "seed"]


def _prefix(name: str) -> str:
    return f"{name}: " if name else ""


def integer(low: int, name: str = "") -> Callable[[str], int]:
    """An integer >= ``low`` (``"2.5"`` and ``"2.0"`` are refused)."""

    def parse(value: str) -> int:
        try:
            v = int(value)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{_prefix(name)}expected an integer >= {low}, got {value!r}"
            ) from None
        if v < low:
            raise argparse.ArgumentTypeError(f"{_prefix(name)}expected an integer >= {low}, got {value}")
        return v

    parse.__name__ = f"integer >= {low}"
    return parse


def draws(name: str = "") -> Callable[[str], int | str]:
    """A number of draws (an integer >= 1) or ``"auto"`` (sequential: as many as each scene needs)."""
    count = integer(1, name)

    def parse(value: str) -> int | str:
        if value.strip().lower() == "auto":
            return "auto"
        try:
            return count(value)
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(
                f"{_prefix(name)}expected an integer >= 1 or 'auto', got {value!r}"
            ) from None

    return parse


def number(name: str = "", *, strict: bool = True, below_one: bool = False) -> Callable[[str], float]:
    """A finite number > 0 (``strict``) or >= 0, and < 1 with ``below_one``."""
    what = "a finite number " + (
        ("in (0, 1)" if strict else "in [0, 1)") if below_one else ("> 0" if strict else ">= 0")
    )

    def parse(value: str) -> float:
        try:
            v = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{_prefix(name)}expected {what}, got {value!r}") from None
        ok = math.isfinite(v) and (v > 0 if strict else v >= 0) and (v < 1 or not below_one)
        if not ok:
            raise argparse.ArgumentTypeError(f"{_prefix(name)}expected {what}, got {value}")
        return v

    parse.__name__ = what
    return parse


def probability(name: str = "") -> Callable[[str], float]:
    """A probability in the open interval (0, 1)."""

    def parse(value: str) -> float:
        try:
            v = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{_prefix(name)}expected a probability in (0, 1), got {value!r}"
            ) from None
        if not 0.0 < v < 1.0:
            raise argparse.ArgumentTypeError(
                f"{_prefix(name)}expected a probability in (0, 1), got {value!r}"
            )
        return v

    parse.__name__ = "probability in (0, 1)"
    return parse


def seed(name: str = "") -> Callable[[str], int]:
    """A seed: an integer in [0, 2**63 - 1] (:data:`trajcert.seeds.MAX_SEED`, what every random
    stream is seeded with); a larger, negative or non-integer value is refused (argparse names the
    option, exit status 2)."""

    def parse(value: str) -> int:
        from trajcert.seeds import MAX_SEED

        try:
            v = int(value)
        except ValueError:
            v = -1
        if not 0 <= v <= MAX_SEED:
            raise argparse.ArgumentTypeError(
                f"{_prefix(name)}expected an integer seed in [0, 2**63 - 1], got {value!r}"
            )
        return v

    parse.__name__ = "seed"
    return parse
