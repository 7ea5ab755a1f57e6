"""Where and with what a result was made: code version, libraries, XLA flags, devices, machine.

`provenance()` is recorded in every sweep cell (cell.json) and in results.json, so a table whose
cells came from several commits, machines or flag settings says so.
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import socket
import subprocess

LIBRARIES = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "grain", "numpy", "ml_collections")


def git_state(path: str | None = None) -> dict:
    """{"commit", "dirty"} of the git checkout holding `path` (this package by default);
    {"commit": None, "dirty": None} outside a checkout (an installed wheel)."""
    where = path or os.path.dirname(os.path.abspath(__file__))

    def git(*args):
        return subprocess.run(["git", "-C", where, *args], capture_output=True, text=True, timeout=20)

    try:
        head = git("rev-parse", "HEAD")
        if head.returncode != 0:
            return {"commit": None, "dirty": None}
        # Untracked files are not code that ran unless imported; tracked changes are.
        status = git("status", "--porcelain", "--untracked-files=no")
        return {"commit": head.stdout.strip(), "dirty": bool(status.stdout.strip())}
    except (OSError, subprocess.TimeoutExpired):
        return {"commit": None, "dirty": None}


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo on Linux, platform.processor() elsewhere)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def library_versions() -> dict[str, str | None]:
    out = {}
    for name in LIBRARIES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def provenance(hosts: list[str] | None = None) -> dict:
    """The record: tofjax version and git commit (dirty or not), library versions, XLA_FLAGS in
    force, JAX backend, device kind and count, process count, CPU model, cores, host, Python.
    hosts: every process's host, where several processes work together (this process's alone
    otherwise; a process cannot see the others' without asking them)."""
    import jax

    import tofjax
    from tofjax import cpu_flags

    devices = jax.devices()
    return {"tofjax": tofjax.__version__, "git": git_state(), "libraries": library_versions(),
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "backend": jax.default_backend(),
            "device_kind": devices[0].device_kind if devices else None, "device_count": len(devices),
            "process_count": jax.process_count(), "cpu": cpu_model(), "cpu_count": os.cpu_count(),
            # float32 results round by the vector ISA: a cell's numbers repeat only on its kind
            "cpu_isa": cpu_flags.host_report(),
            "host": socket.gethostname(), "hosts": list(hosts) if hosts else [socket.gethostname()],
            "python": platform.python_version()}
