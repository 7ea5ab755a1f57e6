"""The XLA:CPU settings tofjax runs with by default, each one measured.

- `xla_cpu_experimental_ynn_fusion_type=-individual_convolution`: convolutions go to XLA's own
  (Eigen) convolution instead of YNNPACK. Their forward pass and input gradient are as fast
  either way, but YNNPACK's kernel (weight) gradient of a 3x3 convolution is ~3.5x slower
  (2 x 240 x 320, 64 -> 64 channels: 465-568 ms against 142-164 ms; forward 62-68 ms both).
  Every convolution of the train step has one: the step at batch 2, 240x320 goes from 13.6 s to
  10.1 s on these CPUs (experiments/results/train_speed.md). Inference is unchanged.
- `xla_cpu_enable_concurrency_optimized_scheduler=false`: XLA:CPU's default schedule orders
  the program for two threads running independent thunks, and keeps far more activations
  alive for it: the train step's temporaries go from 6.85 GB to 5.09 GB (peak resident set
  10.2 -> 8.3 GB), and it is faster, not slower (11.2 -> 10.1 s; compile 52 -> 43 s).
- glibc's allocator (`tune_malloc()`, called by `apply()`): XLA:CPU allocates every step's
  temporaries afresh (0.4 GB at the sweep's size, 5 GB at 240x320); glibc serves blocks this
  large with a fresh mmap and returns them on free, so each step maps them in again. `mallopt` with
  M_MMAP_MAX=0 and a 2 GB trim threshold keeps freed memory in the process (what torch's
  reference measurement does with GLIBC_TUNABLES): the resident set stays at its peak, and
  compiling is faster (the compiler allocates heavily: 35.6 -> 31.8 s at the sweep's size).
XLA reads XLA_FLAGS once, when its first backend starts, so `apply()` must run before the
first jax computation of the process. The `tofjax` command calls it first thing; the tests'
conftest and the benchmarks do too. Library users who want the same speed call
`tofjax.cpu_flags.apply()` at the top of their script (or set XLA_FLAGS themselves).

`fast_compile_options()`: an opt-in for the train step alone (`config.fast_compile`), not a
default, because it changes the numbers: XLA:CPU's loop emitter instead of its MLIR fusion
emitters, and LLVM -O1. The sweep's train step (batch 4, 48x64) compiles in 19-23 s instead of
29-38 s and steps about as fast (0.91-1.08 s against 0.79-1.03 s); at 240x320 it compiles in
23.5 s instead of 34.9 s but steps 37 % slower (15.1 s against 11.0 s): an option for small
sizes, where the compile is a large part of a cell. The loop emitter sums less exactly: the
one- and four-device train steps' gradient norms differ by 1.6e-4 of the norm where the default
emitters give 4e-6 (tests/test_parallel_real_model.py's bound is 1e-5), so a run with it is
another run, in the 4th or 5th digit.

Never overridden: a flag already named in XLA_FLAGS keeps the user's value, and
TOFJAX_XLA_DEFAULTS=0 turns the defaults off. They are only added for jaxlib releases they were
measured on: XLA aborts the process on a flag it does not know, and these are experimental.
"""

from __future__ import annotations

import os
from importlib import metadata

DEFAULT_FLAGS = {"xla_cpu_experimental_ynn_fusion_type": "-individual_convolution",
                 "xla_cpu_enable_concurrency_optimized_scheduler": "false"}
# [first, last) jaxlib (major, minor) release the defaults were measured with (0.10.2).
MEASURED_JAXLIB = ((0, 10), (0, 11))
OFF_SWITCH = "TOFJAX_XLA_DEFAULTS"


def _jaxlib_version() -> tuple[int, int] | None:
    try:
        major, minor = metadata.version("jaxlib").split(".")[:2]
        return int(major), int(minor)
    except (metadata.PackageNotFoundError, ValueError):
        return None


def with_defaults(xla_flags: str, jaxlib_version: tuple[int, int] | None) -> str:
    """`xla_flags` (an XLA_FLAGS string) with every DEFAULT_FLAGS entry it does not name added.

    Unchanged when `jaxlib_version` is outside MEASURED_JAXLIB (or unknown).
    """
    first, last = MEASURED_JAXLIB
    if jaxlib_version is None or not first <= jaxlib_version < last:
        return xla_flags
    named = {item.lstrip("-").split("=", 1)[0] for item in xla_flags.split()}
    added = [f"--{name}={value}" for name, value in DEFAULT_FLAGS.items() if name not in named]
    return " ".join([xla_flags.strip()] + added).strip() if added else xla_flags


def apply(environ=None) -> str:
    """Add the defaults to `environ["XLA_FLAGS"]` (os.environ by default); returns its value.

    Call before the first jax computation; later calls change nothing XLA sees.
    """
    environ = os.environ if environ is None else environ
    current = environ.get("XLA_FLAGS", "")
    if environ.get(OFF_SWITCH, "1") == "0":
        return current
    if environ is os.environ:
        tune_malloc()
    updated = with_defaults(current, _jaxlib_version())
    if updated != current:
        environ["XLA_FLAGS"] = updated
    return updated


FAST_COMPILE_OPTIONS = {"xla_cpu_use_fusion_emitters": False, "xla_backend_optimization_level": 1}


def fast_compile_options(enabled: bool, backend: str) -> dict | None:
    """jax.jit compiler_options of `config.fast_compile` (see the module docstring): None unless
    enabled on the CPU backend (the options are XLA:CPU's; elsewhere the setting does nothing)."""
    return dict(FAST_COMPILE_OPTIONS) if enabled and backend == "cpu" else None


M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4  # glibc <malloc.h>


def tune_malloc() -> bool:
    """glibc: keep freed memory in the process (no mmap per large block, trim above 2 GB only).
    True if applied; False where the C library is not glibc."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(M_MMAP_MAX, 0)) and bool(mallopt(M_TRIM_THRESHOLD, 2**31 - 1))


# XLA:CPU's --xla_cpu_max_isa levels, lowest first, and the cpuinfo flags each one adds.
ISA_LEVELS = (("SSE4_2", ("sse4_2",)), ("AVX", ("avx",)), ("AVX2", ("avx2", "fma")),
              ("AVX512", ("avx512f", "avx512bw", "avx512dq", "avx512vl")),
              ("AVX512_VNNI", ("avx512_vnni",)), ("AVX512_BF16", ("avx512_bf16",)),
              ("AMX", ("amx_tile", "amx_int8", "amx_bf16")))


def host_report(environ=None, cpuinfo_path: str = "/proc/cpuinfo") -> str:
    """One line naming the CPU, its vector ISA, and the part of it XLA:CPU may use: the
    host's features up to `--xla_cpu_max_isa` in XLA_FLAGS (all of them without a cap).
    Float32 reductions (convolution gradients, sums) round by the vector width and kernels
    XLA picks, so a numeric result is tied to this line (.ci/run prints it first)."""
    environ = os.environ if environ is None else environ
    first: dict[str, str] = {}
    try:
        with open(cpuinfo_path, encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                first.setdefault(key.strip(), " ".join(value.split()))
    except OSError:
        pass
    model = first.get("model name", "unknown CPU")
    if "vendor_id" in first:
        model += f" ({first['vendor_id']} family {first.get('cpu family', '?')} model {first.get('model', '?')})"
    flags = set(first.get("flags", "").split())
    cap = next((item.split("=", 1)[1] for item in environ.get("XLA_FLAGS", "").split()
                if item.lstrip("-").startswith("xla_cpu_max_isa=")), None)
    have, usable = [], []
    allowed = True
    for level, needed in ISA_LEVELS:
        present = [f for f in needed if f in flags]
        have += present
        if allowed and present:
            usable.append(level)
        if cap is not None and level.upper() == cap.upper():
            allowed = False
    return (f"{model}, {os.cpu_count()} cores; vector ISA: {' '.join(have) or 'none found'}; "
            f"XLA may use: {', '.join(usable) or 'baseline'} "
            f"({'--xla_cpu_max_isa=' + cap if cap else 'no --xla_cpu_max_isa cap'}); "
            f"jaxlib {_jaxlib_release()}")


def _jaxlib_release() -> str:
    try:
        return metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return "not installed"


if __name__ == "__main__":  # python -m tofjax.cpu_flags: the host line of .ci/run
    print(host_report())
