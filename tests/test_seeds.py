"""trajcert.seeds: one stable seed-derivation scheme (no hash(), no seed + k offsets)."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys

import pytest
import torch

from trajcert.seeds import MAX_SEED, derive_seed, generator


def test_derive_seed_follows_its_documented_canonical_form() -> None:
    # an independent re-implementation of the docstring's rule: BLAKE2b-64 of the typed JSON form
    key = json.dumps([["i", "7"], ["s", "attack"], ["f", (0.5).hex()], ["i", "12"]], separators=(",", ":"))
    want = int.from_bytes(hashlib.blake2b(key.encode(), digest_size=8).digest(), "big") & MAX_SEED
    assert derive_seed(7, "attack", 0.5, 12) == want


def test_derive_seed_is_the_same_in_other_processes_with_other_hash_seeds() -> None:
    parts = (3, "eval", "cvae", "pos-0.5-eval", 0.25, None, True, ("a", 1))
    here = derive_seed(*parts)
    code = (
        "from trajcert.seeds import derive_seed; "
        "print(derive_seed(3, 'eval', 'cvae', 'pos-0.5-eval', 0.25, None, True, ('a', 1)))"
    )
    for hash_seed in ("1", "12345"):
        env = {**os.environ, "PYTHONHASHSEED": hash_seed}
        out = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
        )
        assert int(out.stdout) == here


def test_distinct_work_gets_distinct_seeds_in_range() -> None:
    seeds = set()
    for base in range(5):
        for stage in ("attack", "eval", "train", "scene"):
            for i in range(200):
                s = derive_seed(base, stage, i)
                assert 0 <= s <= MAX_SEED
                seeds.add(s)
    assert len(seeds) == 5 * 4 * 200
    # types are part of the identity; order matters; the old offsets' overlap is gone
    assert len({derive_seed(0, 1), derive_seed(0, 1.0), derive_seed(0, "1"), derive_seed(0, True)}) == 4
    assert derive_seed(0, "a", "b") != derive_seed(0, "b", "a")
    assert derive_seed(1, "x") != derive_seed(0, "x") and derive_seed(0, ("a", "b")) != derive_seed(
        0, "a", "b"
    )


def test_derived_seeds_look_uniform() -> None:
    # the top bit of 4000 seeds: a fair coin within 4 standard errors
    top = sum(derive_seed(0, "u", i) >> 62 for i in range(4000))
    assert abs(top - 2000) < 4 * (4000 * 0.25) ** 0.5


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), object(), b"x", [1, {2: 3}]])
def test_derive_seed_refuses_parts_without_a_stable_form(bad: object) -> None:
    with pytest.raises(ValueError, match="derive_seed"):
        derive_seed(0, bad)
    with pytest.raises(ValueError, match="base"):
        derive_seed(1.5, "x")  # type: ignore[arg-type]


def test_generator_is_seeded_and_checks_its_seed() -> None:
    a = torch.randn(5, generator=generator(derive_seed(0, "g")))
    b = torch.randn(5, generator=generator(derive_seed(0, "g")))
    c = torch.randn(5, generator=generator(derive_seed(0, "h")))
    assert torch.equal(a, b) and not torch.equal(a, c)
    for bad in (-1, MAX_SEED + 1, 1.0, True):
        with pytest.raises(ValueError, match="seed"):
            generator(bad)  # type: ignore[arg-type]
