"""`tofjax bench [--config C] [--sizes 240x320,480x640] [--points 2000] [--out bench.json]`

Parameter count, FLOPs, compile time, latency and peak memory of one eval-mode forward pass
(batch 1) per image size, printed as a table and written as JSON: `parameters` at the top level,
per size `gflops_paper_convention` (the paper's way of counting, `tofjax.models.flops`), its
`gflops_conv_linear` part (convolutions and linear layers only), `gmacs` (true multiply-adds of
the jaxpr's convolutions and matmuls), `gflops` (XLA's cost analysis, which counts 2 per
multiply-add plus element-wise work, after dead code is removed), compile time, latency, memory.
With an ablation row's config (`experiments/configs/ablation.py:ROW`) `paper` holds that row's
figures. At 480x640 the full model (F) counts 508.53 GFLOPs in the paper's convention (paper
507.49; the README's ablation table has every row).
"""

from __future__ import annotations

import json
import os
import time

from tofjax.errors import UsageError
from tofjax.commands.common import one_line_errors, parse
from tofjax.configs import CONFIG_DIR

DEFAULT_CONFIG = os.path.join(CONFIG_DIR, "laser_tof.py")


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
    from tofjax.models.flops import count_macs, paper_convention_counts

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


@one_line_errors("tofjax bench")
def main(argv: list[str]) -> int:
    if not any(a == "--config" or a.startswith("--config=") for a in argv):
        argv = ["--config", DEFAULT_CONFIG] + list(argv)
    fv = parse("tofjax bench", argv, _define, with_config=True, doc=__doc__)
    sizes = _sizes(fv.sizes)
    import jax

    from tofjax.models import toformer
    from tofjax.models.toformer import (
        PAPER_PARAMETERS,
        PAPER_GFLOPS_480x640,
        ablation_row_of,
    )

    config = fv.config
    model = toformer.build_model(config)
    # Parameter shapes do not depend on the image size: initialise once at the smallest size.
    h0, w0 = min(sizes, key=lambda s: s[0] * s[1])
    c0 = config.copy_and_resolve_references()
    c0.data.height, c0.data.width, c0.data.num_points = h0, w0, fv.points
    variables = jax.jit(lambda k: model.init({"params": k}, toformer.dummy_batch(c0, 1), train=False))(jax.random.PRNGKey(0))
    n_params = sum(x.size for x in jax.tree.leaves(variables["params"]))
    rows = [bench_size(model, variables, h, w, fv.points, fv.repeats) for h, w in sizes]
    row = ablation_row_of(toformer.model_config_from(config))
    paper = {"row": row, "gflops_480x640": PAPER_GFLOPS_480x640.get(row),
             "parameters": PAPER_PARAMETERS if row == "F" else None}
    result = {"parameters": int(n_params), "device": str(jax.devices()[0].device_kind),
              "backend": jax.default_backend(), "paper": paper, "sizes": rows}
    with open(fv.out, "w", encoding="utf-8") as f:
        json.dump(result, f, indent=2)
    against = []
    if paper["parameters"]:
        against.append(f"paper {paper['parameters']:,}")
    if paper["gflops_480x640"]:
        against.append(f"paper {paper['gflops_480x640']} GFLOPs at 480x640")
    print(f"parameters: {n_params:,}; ablation row {row or '(none)'}"
          f"{' (' + ', '.join(against) + ')' if against else ''}; "
          f"device {result['device']} ({result['backend']})")
    print("| size | points | GFLOPs (paper convention) | GFLOPs (XLA) | GMACs | compile [s] | latency [ms] "
          "| peak memory [MiB] |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['height']}x{r['width']} | {r['points']} | {r['gflops_paper_convention']:.2f} | "
              f"{r['gflops']:.2f} | {r['gmacs']:.2f} | {r['compile_s']:.1f} | {r['latency_ms']:.1f} | "
              f"{r['peak_memory_mb']:.0f} |")
    print(f"written: {fv.out}")
    return 0
