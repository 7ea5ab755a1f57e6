"""Shared test setup.

The full model takes tens of seconds to compile on CPU, so all tests (and the subprocesses and
notebook kernels they start, which inherit the environment) share one persistent XLA compilation
cache: a program compiled once in the session is loaded from disk afterwards. Set before jax is
imported by any test module.
"""

import os
import tempfile

_CACHE = os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                               os.path.join(tempfile.gettempdir(), "tofjax-test-xla-cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
