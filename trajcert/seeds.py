"""One seed-derivation scheme for the whole application.

Every random stream of a run is a ``torch.Generator`` seeded with ``derive_seed(base, *parts)``:
the run's seed ``base`` and the identity of the work (stage name, model, setting, scene id,
d_max, ...), never its position in the order of computation and never ``seed + 1``-style offsets
(which make the streams of runs with seeds s and s + 1 overlap). The seed is the first 63 bits of
the BLAKE2b digest of a canonical, typed text form of ``(base, *parts)``, so it is the same in
every process, on every platform and in every Python version (unlike ``hash()``), and distinct
parts give unrelated seeds (``1`` and ``1.0`` and ``"1"`` are different parts).

The library packages (trajectories, smoothing, attacks, certify) take generators or integer seeds
and never import this module.
"""

from __future__ import annotations

import hashlib
import json
import math
from typing import Any

import torch

__all__ = ["MAX_SEED", "derive_seed", "generator"]

#: seeds are in [0, MAX_SEED]
MAX_SEED = 2**63 - 1


def _canonical(part: Any, where: str) -> Any:
    if isinstance(part, bool):
        return ["b", int(part)]
    if isinstance(part, int):
        return ["i", str(part)]
    if isinstance(part, float):
        if not math.isfinite(part):
            raise ValueError(f"derive_seed: {where} is {part!r}; expected a finite number")
        return ["f", float(part).hex()]
    if isinstance(part, str):
        return ["s", part]
    if part is None:
        return ["n"]
    if isinstance(part, (tuple, list)):
        return ["t", [_canonical(p, f"{where}[{i}]") for i, p in enumerate(part)]]
    raise ValueError(
        f"derive_seed: {where} is a {type(part).__name__} ({part!r}); expected int, float, str, bool, None "
        "or a tuple of them"
    )


def derive_seed(base: int, *parts: Any) -> int:
    """A seed in ``[0, 2**63 - 1]`` for the work identified by ``parts`` in a run seeded ``base``.

    ``base``: the run's integer seed. ``parts``: ints, finite floats, strings, bools, None or
    (nested) tuples of them, e.g. ``derive_seed(0, "attack", "cvae", 0.5, 12)``. Deterministic in
    its arguments across processes and Python versions; ValueError for other types.
    """
    if not isinstance(base, int) or isinstance(base, bool):
        raise ValueError(f"derive_seed: base must be an integer seed, got {base!r} ({type(base).__name__})")
    key = json.dumps(
        [_canonical(base, "base"), *(_canonical(p, f"part {i}") for i, p in enumerate(parts))],
        separators=(",", ":"),
        ensure_ascii=True,
    )
    digest = hashlib.blake2b(key.encode("ascii"), digest_size=8).digest()
    return int.from_bytes(digest, "big") & MAX_SEED


def generator(seed: int, device: torch.device | str = "cpu") -> torch.Generator:
    """A ``torch.Generator`` on ``device`` seeded with ``seed`` (an integer in [0, 2**63 - 1])."""
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed <= MAX_SEED:
        raise ValueError(f"generator: expected an integer seed in [0, 2**63 - 1], got {seed!r}")
    g = torch.Generator(device=device)
    g.manual_seed(seed)
    return g
