"""Shared fixtures: real data paths (skip where ../shared/data is absent) and torch settings."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch starts its OpenMP threads
import torch

torch.set_num_threads(int(os.environ.get("TRAJCERT_TEST_THREADS", "1")))

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("TRAJCERT_DATA", ROOT.parent / "shared" / "data"))
LGAP_FILE = SHARED_DATA / "lgap" / "lgap_left_turns.npz"
ETH_DIR = SHARED_DATA / "eth_ucy"


@pytest.fixture(scope="session")
def lgap_path() -> Path:
    if not LGAP_FILE.exists():
        pytest.skip(f"L-GAP data not found at {LGAP_FILE} (../shared/data is absent)")
    return LGAP_FILE


@pytest.fixture(scope="session")
def eth_dir() -> Path:
    if not ETH_DIR.exists():
        pytest.skip(f"ETH/UCY data not found at {ETH_DIR} (../shared/data is absent)")
    return ETH_DIR
