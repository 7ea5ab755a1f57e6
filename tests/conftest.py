"""Shared test fixtures. The read-only reference material lives in ../shared beside the repo."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = REPO_ROOT.parent / "shared"
FIXTURES = SHARED / "reference" / "fixtures"
REFERENCE_STATE_DICT = FIXTURES / "ref_b1_128x160_seed0_state_dict.npz"
REFERENCE_IO = FIXTURES / "ref_b1_128x160_seed0_io.npz"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.fail(f"{SHARED} is missing: the tests need the read-only shared/ folder beside the repo")
    return SHARED
