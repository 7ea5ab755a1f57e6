"""The cost of one eval-mode forward pass (batch 1) per image size: parameters, FLOPs in the
paper's convention and XLA's, multiply-adds, compile time, latency and peak memory (what
`tofjax bench` prints and writes)."""

from __future__ import annotations

import time

import jax
import numpy as np

from tofjax.models import batched_init, toformer
from tofjax.models.flops import count_macs, paper_convention_counts


def bench_size(model, variables, h: int, w: int, n: int, repeats: int) -> dict:
    """One size: compile, count and time model.apply(variables, batch 1 of h x w, n points)."""
    batch = toformer.example_batch(1, h, w, n)
    forward = lambda v, b: model.apply(v, b, train=False)["pred"]  # noqa: E731
    t0 = time.perf_counter()
    compiled = jax.jit(forward).lower(variables, batch).compile()
    compile_s = time.perf_counter() - t0
    macs = count_macs(forward, variables, batch)
    paper = paper_convention_counts(forward, variables, batch)
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    mem = compiled.memory_analysis()
    jax.block_until_ready(compiled(variables, batch))  # warm-up
    times = []
    for _ in range(max(repeats, 1)):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(variables, batch))
        times.append(time.perf_counter() - t0)
    peak = None
    stats = jax.devices()[0].memory_stats() if hasattr(jax.devices()[0], "memory_stats") else None
    if stats and "peak_bytes_in_use" in stats:
        peak = int(stats["peak_bytes_in_use"])
    elif mem is not None:  # CPU: XLA's static estimate of the program's buffers
        peak = int(mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes)
    return {"height": h, "width": w, "points": n, "gflops": float(cost.get("flops", float("nan"))) / 1e9,
            "gmacs": macs["macs"] / 1e9, "gflops_paper_convention": paper["gflops"],
            "gflops_conv_linear": 2 * paper["conv_linear"] / 1e9,
            "compile_s": compile_s, "latency_ms": 1000 * float(np.median(times)), "peak_memory_mb": (peak or 0) / 2**20,
            "memory_source": "device peak_bytes_in_use" if stats and "peak_bytes_in_use" in (stats or {}) else "XLA memory_analysis"}


def benchmark_forward(config, sizes, points: int, repeats: int) -> dict:
    """bench_size for each (h, w) of `sizes` with the model of `config` (initialised once: the
    parameter shapes do not depend on the image size), and the paper's figures for its
    ablation row. Returns {"parameters", "device", "backend", "paper", "sizes": [...]}."""
    model = toformer.build_model(config)
    h0, w0 = min(sizes, key=lambda s: s[0] * s[1])
    c0 = config.copy_and_resolve_references()
    c0.data.height, c0.data.width, c0.data.num_points = h0, w0, points
    variables = batched_init.jitted_init(model, train=False)(jax.random.PRNGKey(0), toformer.dummy_batch(c0, 1))
    n_params = sum(x.size for x in jax.tree.leaves(variables["params"]))
    rows = [bench_size(model, variables, h, w, points, repeats) for h, w in sizes]
    row = toformer.ablation_row_of(toformer.model_config_from(config))
    paper = {"row": row, "gflops_480x640": toformer.PAPER_GFLOPS_480x640.get(row),
             "parameters": toformer.PAPER_PARAMETERS if row == "F" else None}
    return {"parameters": int(n_params), "device": str(jax.devices()[0].device_kind),
            "backend": jax.default_backend(), "paper": paper, "sizes": rows}
