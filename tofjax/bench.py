"""`tofjax bench [--sizes 240x320,480x640] [--points 2000] [--out bench.json]`

Parameter count, FLOPs from XLA's cost analysis, compile time, latency and peak memory of one
eval-mode forward pass (batch 1) per image size, printed as a table and written as JSON.

XLA counts 2 FLOPs per multiply-add in convolutions and matmuls and also counts element-wise
work (activations, norms, softmax, sampling). The paper's 507.49 GFLOPs is 2 x ~254 G MACs of
convolutions and linear layers counted the torch-profiler way, a stride-2 transposed convolution
as a dense one over its output (4x its true work); `tofjax.flops.count_macs` reports both
conventions: at 480x640, 230.2 G true MACs and 253.8 G (507.6 GFLOPs) in the paper's convention.
"""

from __future__ import annotations

import json
import os
import time

from tofjax.commands.common import UsageError, one_line_errors, parse

DEFAULT_CONFIG = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                              "experiments", "configs", "laser_tof.py")


def _define(fv):
    from absl import flags

    flags.DEFINE_string("sizes", "240x320,480x640", "comma list of HxW", flag_values=fv)
    flags.DEFINE_integer("points", 2000, "points N per sample", flag_values=fv)
    flags.DEFINE_integer("repeats", 5, "timed runs per size (median reported)", flag_values=fv)
    flags.DEFINE_string("out", "bench.json", "JSON output", flag_values=fv)


def _sizes(text: str) -> list[tuple[int, int]]:
    out = []
    for item in text.split(","):
        try:
            h, w = (int(v) for v in item.lower().split("x"))
        except ValueError:
            raise UsageError(f"--sizes {item!r}: use HxW, e.g. 480x640") from None
        out.append((h, w))
    return out


def bench_size(model, variables, h: int, w: int, n: int, repeats: int) -> dict:
    import jax
    import numpy as np

    from tofjax.models.toformer import example_batch

    batch = example_batch(1, h, w, n)
    fwd = jax.jit(lambda v, b: model.apply(v, b, train=False)["pred"])
    t0 = time.perf_counter()
    compiled = fwd.lower(variables, batch).compile()
    compile_s = time.perf_counter() - t0
    from tofjax.flops import count_macs

    macs = count_macs(lambda v, b: model.apply(v, b, train=False)["pred"], variables, batch)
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
            "gmacs": macs["macs"] / 1e9, "gflops_torch_convention": 2 * macs["macs_torch_convention"] / 1e9,
            "compile_s": compile_s, "latency_ms": 1000 * float(np.median(times)), "peak_memory_mb": (peak or 0) / 2**20,
            "memory_source": "device peak_bytes_in_use" if stats and "peak_bytes_in_use" in (stats or {}) else "XLA memory_analysis"}


@one_line_errors("tofjax bench")
def main(argv: list[str]) -> int:
    if not any(a == "--config" or a.startswith("--config=") for a in argv):
        argv = ["--config", DEFAULT_CONFIG] + list(argv)
    fv = parse("tofjax bench", argv, _define, with_config=True, doc=__doc__)
    sizes = _sizes(fv.sizes)
    import jax

    from tofjax import train

    config = fv.config
    model = train.build_model(config)
    # Parameter shapes do not depend on the image size: initialise once at the smallest size.
    h0, w0 = min(sizes, key=lambda s: s[0] * s[1])
    c0 = config.copy_and_resolve_references()
    c0.data.height, c0.data.width, c0.data.num_points = h0, w0, fv.points
    variables = jax.jit(lambda k: model.init({"params": k}, train.dummy_batch(c0, 1), train=False))(jax.random.PRNGKey(0))
    n_params = sum(x.size for x in jax.tree.leaves(variables["params"]))
    rows = [bench_size(model, variables, h, w, fv.points, fv.repeats) for h, w in sizes]
    result = {"parameters": int(n_params), "device": str(jax.devices()[0].device_kind),
              "backend": jax.default_backend(), "paper": {"parameters": 7610537, "gflops_480x640": 507.49},
              "sizes": rows}
    with open(fv.out, "w", encoding="utf-8") as f:
        json.dump(result, f, indent=2)
    print(f"parameters: {n_params:,} (paper 7,610,537); device {result['device']} ({result['backend']})")
    print("| size | points | GFLOPs (XLA) | GMACs | GFLOPs (paper convention) | compile [s] | latency [ms] "
          "| peak memory [MiB] |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['height']}x{r['width']} | {r['points']} | {r['gflops']:.2f} | {r['gmacs']:.2f} | "
              f"{r['gflops_torch_convention']:.2f} | {r['compile_s']:.1f} | {r['latency_ms']:.1f} | "
              f"{r['peak_memory_mb']:.0f} |")
    print(f"written: {fv.out}")
    return 0
