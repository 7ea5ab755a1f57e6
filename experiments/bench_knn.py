"""Dense vs blocked kNN: time and XLA's temp-buffer estimate for N points (not a test).

    python experiments/bench_knn.py --points 2000 16384 --block 1024
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from tofjax.ops.knn import knn, knn_blocked


def measure(fn, features) -> tuple[float, float, float]:
    """-> (compile s, run s, temp bytes GiB) of jit(fn)(features)."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(features).compile()
    t1 = time.perf_counter()
    jax.block_until_ready(compiled(features))
    t2 = time.perf_counter()
    mem = compiled.memory_analysis()
    temp = getattr(mem, "temp_size_in_bytes", float("nan")) / 2**30 if mem is not None else float("nan")
    return t1 - t0, t2 - t1, temp


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--points", type=int, nargs="+", default=[2000, 16384])
    p.add_argument("--channels", type=int, default=32)
    p.add_argument("--k", type=int, default=20)
    p.add_argument("--block", type=int, default=1024)
    p.add_argument("--skip-dense-above", type=int, default=8192)
    args = p.parse_args()
    print(f"{'N':>7} {'variant':>8} {'compile s':>10} {'run s':>8} {'temp GiB':>9}")
    for n in args.points:
        f = jnp.asarray(np.random.default_rng(0).normal(size=(1, n, args.channels)), jnp.float32)
        variants = [("blocked", lambda x: knn_blocked(x, args.k, block_size=args.block))]
        if n <= args.skip_dense_above:
            variants.insert(0, ("dense", lambda x: knn(x, args.k)))
        for name, fn in variants:
            c, r, t = measure(fn, f)
            print(f"{n:>7} {name:>8} {c:>10.2f} {r:>8.2f} {t:>9.3f}")


if __name__ == "__main__":
    main()
