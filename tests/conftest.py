"""Shared test setup.

The read-only reference material lives in ../shared beside the repo (CI lays it out the same).

The full model takes tens of seconds to compile on CPU, so all tests (and the subprocesses and
notebook kernels they start, which inherit the environment) share one persistent XLA compilation
cache: a program compiled once in the session is loaded from disk afterwards. Set before jax is
imported by any test module.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

from tofjax import cpu_flags

os.environ.setdefault("JAX_PLATFORMS", "cpu")
cpu_flags.apply()  # the XLA:CPU settings the `tofjax` command runs with
_CACHE = os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                               os.path.join(tempfile.gettempdir(), "tofjax-test-xla-cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = REPO_ROOT.parent / "shared"
FIXTURES = SHARED / "reference" / "fixtures"
REFERENCE_STATE_DICT = FIXTURES / "ref_b1_128x160_seed0_state_dict.npz"
REFERENCE_IO = FIXTURES / "ref_b1_128x160_seed0_io.npz"


def xla_flags_with_devices(devices: int, flags: str | None = None) -> str:
    """XLA_FLAGS for a subprocess on `devices` fake CPU devices: the session's own flags (an
    instruction-set cap such as --xla_cpu_max_isa=AVX2, the cpu_flags defaults) kept, any
    device count replaced."""
    flags = os.environ.get("XLA_FLAGS", "") if flags is None else flags
    kept = [f for f in flags.split() if not f.lstrip("-").startswith("xla_force_host_platform_device_count")]
    return " ".join(kept + [f"--xla_force_host_platform_device_count={devices}"])


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.fail(f"{SHARED} is missing: the tests need the read-only shared/ folder beside the repo")
    return SHARED


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> str:
    """4 sequences x 3 frames at 48x64 in the LASER-ToF layout, written by `tofjax make-data`."""
    from tofjax.commands import make_data

    out = tmp_path_factory.mktemp("ds") / "tiny"
    assert make_data.main(["--out", str(out), "--seed", "3", "--sequences", "4", "--frames", "3",
                           "--height", "48", "--width", "64", "--quiet"]) == 0
    return str(out)
