"""Argument checks shared by the attacks: counts are integers (never truncated), limits are finite."""

from __future__ import annotations

import math
import numbers
from typing import Any

__all__ = ["check_count", "check_finite_positive"]


def check_count(value: Any, name: str, owner: str, minimum: int = 0) -> int:
    """``value`` as an int ``>= minimum``; ValueError for bools, floats (2.5 and also 3.0) and anything else.

    A count such as ``iterations=2.5`` is refused rather than truncated to 2.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{owner}: expected {name} an integer >= {minimum}, got {value!r}")
    if int(value) < minimum:
        raise ValueError(f"{owner}: expected {name} an integer >= {minimum}, got {value!r}")
    return int(value)


def check_finite_positive(
    value: Any, name: str, owner: str, allow_zero: bool = False, unit: str = ""
) -> float:
    """``value`` as a finite float ``> 0`` (``>= 0`` with ``allow_zero``); ValueError for inf, NaN, bools."""
    bound = ">= 0" if allow_zero else "> 0"
    unit = f" {unit}" if unit else ""
    if isinstance(value, bool):
        raise ValueError(f"{owner}: expected {name} a finite number {bound}{unit}, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}: expected {name} a finite number {bound}{unit}, got {value!r}") from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f"{owner}: expected {name} a finite number {bound}{unit}, got {value!r}")
    return v
