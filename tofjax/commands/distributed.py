"""The multi-process flags shared by `tofjax train` and `tofjax eval` (jax.distributed)."""

from __future__ import annotations


def define_flags(fv) -> None:
    from absl import flags

    flags.DEFINE_string("coordinator_address", None,
                        "HOST:PORT of process 0 for a multi-process run (with --num_processes, "
                        "--process_id); omit all three where JAX detects the cluster (TPU pods, SLURM)",
                        flag_values=fv)
    flags.DEFINE_integer("num_processes", None, "processes in the run", flag_values=fv)
    flags.DEFINE_integer("process_id", None, "this process's index, 0 .. num_processes - 1",
                         flag_values=fv)
    from tofjax.parallel import DEFAULT_PEER_TIMEOUT_S

    flags.DEFINE_integer("peer_timeout", DEFAULT_PEER_TIMEOUT_S,
                         "several processes: seconds without a heartbeat after which a process counts "
                         "as lost and the others end (jax.distributed's heartbeat timeout)", flag_values=fv)


def initialize(fv) -> None:
    """Join the run before any device is touched (a no-op for one process without a cluster)."""
    from tofjax import parallel

    parallel.initialize(fv.coordinator_address, fv.num_processes, fv.process_id,
                        peer_timeout_s=fv.peer_timeout)
