"""Data parallelism over all local devices with a 1-D jax.sharding Mesh named "data".

The batch is split along its first axis (NamedSharding(mesh, P("data"))), parameters and
optimiser state are replicated (P()). Under jax.jit the program is written for the global batch
and XLA inserts the collectives, so a batch-norm mean computed over axis 0 *is* the mean over all
devices' samples (what torch's SyncBatchNorm would give), and the loss/gradients are global.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P


def make_mesh() -> jax.sharding.Mesh:
    # Auto axis types: classic GSPMD propagation. (jax.make_mesh defaults to Explicit axes, under
    # which every reshape of a sharded array must name its output sharding.)
    return jax.make_mesh((jax.device_count(),), ("data",),
                         axis_types=(jax.sharding.AxisType.Auto,))


def replicated(mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def batch_sharding(mesh) -> NamedSharding:
    return NamedSharding(mesh, P("data"))


def replicate(tree, mesh):
    """Put every leaf of `tree` on all devices of `mesh`."""
    return jax.device_put(tree, replicated(mesh))


def shard_batch(batch: dict, mesh) -> dict:
    """Split a host batch (numpy dict, leading axis B) across the mesh; B must divide evenly."""
    n = mesh.devices.size
    b = len(next(iter(batch.values())))
    if b % n:
        raise ValueError(f"batch of {b} samples cannot be split over {n} devices")
    return jax.device_put({k: np.asarray(v) for k, v in batch.items()}, batch_sharding(mesh))


def fetch(tree):
    """Device values -> host numpy (a replicated array that spans other processes' devices is
    read from this process's copy)."""
    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(x.addressable_data(0))
        return np.asarray(x)
    return jax.tree.map(one, tree)


def pad_batch(batch: dict, multiple: int, size: int = 0) -> tuple[dict, np.ndarray]:
    """Pad a (possibly short, last) batch to at least `size` samples, rounded up to a multiple of
    `multiple`, by repeating sample 0 (a fixed size keeps a jitted step from recompiling).

    Returns (padded batch, (B_padded,) bool mask of the real samples) so metrics can skip padding.
    """
    b = len(next(iter(batch.values())))
    target = -(-max(b, size) // multiple) * multiple
    mask = np.arange(target) < b
    if target == b:
        return batch, mask
    idx = np.concatenate([np.arange(b), np.zeros(target - b, np.int64)])
    return {k: np.asarray(v)[idx] for k, v in batch.items()}, mask
