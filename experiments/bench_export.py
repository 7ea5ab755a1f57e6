"""Exported ToFormer on CPU: latency of jit, jax.export (StableHLO), onnxruntime and IREE on the
same inputs, artifact sizes, and how far each is from jit (not a test).

    python experiments/bench_export.py [--sizes 128x160,240x320,480x640] [--points 2000] [--repeats 7]
        [--state-dict ../shared/reference/fixtures/ref_b1_128x160_seed0_state_dict.npz]
        [--out experiments/results/export_cpu_2core]

Per size: every artifact is exported with `tofjax.export.build.export_model` and run through
`tofjax.export.load`, as a user would; inputs are `example_batch(1, H, W, N)` (random, seed 0).
The reference is jit of the same function, weights baked in as constants as in the artifacts.
At 128x160 the golden fixture's inputs are run too and compared with the torch reference's
pred. Latency: median of --repeats runs after one warm-up run, runtimes in turn, batch 1,
all cores. Writes
OUT.json and OUT.md. Needs the onnx and iree extras (README, "Export").
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time

import jax
import numpy as np

from tofjax.export import INPUT_NAMES, build, load
from tofjax.models.toformer import ToFormer, example_batch, model_config

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURES = os.path.join(os.path.dirname(REPO), "shared", "reference", "fixtures")
RUNTIMES = ("jit", "stablehlo", "onnx", "iree")


def differences(ours: np.ndarray, ref: np.ndarray) -> dict:
    """Max, median and 99th-percentile |ours - ref| (metres), the max over max(1, max|ref|)
    (the parity measure; pass <= 1e-3) and the share of pixels off by more than 1e-4 m."""
    d = np.abs(ours.astype(np.float64) - ref)
    return {"max_abs": float(d.max()), "scaled_max": float(d.max() / max(1.0, float(np.abs(ref).max()))),
            "median_abs": float(np.median(d)), "p99_abs": float(np.percentile(d, 99)),
            "share_over_1e-4": float((d > 1e-4).mean())}


def timed(run, args) -> float:
    """Seconds of one run, output fetched to the host."""
    t0 = time.perf_counter()
    np.asarray(run(*args))
    return time.perf_counter() - t0


def golden_inputs():
    from tofjax.interop.parity import io_to_batch, load_io

    io = load_io(os.path.join(FIXTURES, "ref_b1_128x160_seed0_io.npz"))
    batch = io_to_batch(io)
    return [batch[k] for k in INPUT_NAMES], io["pred"].transpose(0, 2, 3, 1)


def bench_size(cfg, variables, source, height, width, points, repeats, folder) -> dict:
    shapes = build.Shapes(1, height, width, points)
    batch = example_batch(1, height, width, points, seed=0)
    args = [batch[k] for k in INPUT_NAMES]
    golden = golden_inputs() if (height, width, points) == (128, 160, 2000) and source["kind"] == "state_dict" else None
    runners, rows = {"jit": jax.jit(build.serving_function(cfg, variables))}, {"jit": {}}
    for fmt in ("stablehlo", "onnx", "iree"):
        path = os.path.join(folder, f"toformer_{height}x{width}.{fmt}")
        t0 = time.perf_counter()
        build.export_model(cfg, variables, fmt, shapes, path, source)
        rows[fmt] = {"export_s": time.perf_counter() - t0, "artifact_mib": os.path.getsize(path) / 2**20}
        runners[fmt] = load(path)
    for name, run in runners.items():  # the first run compiles (jit, stablehlo) or allocates
        rows[name]["first_run_s"] = timed(run, args)
    # Round robin, so that the load of this shared machine weighs on every runtime alike.
    times = {name: [] for name in runners}
    for _ in range(repeats):
        for name, run in runners.items():
            times[name].append(timed(run, args) * 1e3)
    ref = np.asarray(runners["jit"](*args))
    golden_ref = np.asarray(runners["jit"](*golden[0])) if golden else None
    for name, run in runners.items():
        row = rows[name]
        row["latency_ms"], row["latency_ms_all"] = statistics.median(times[name]), times[name]
        if name != "jit":
            row["vs_jit"] = differences(np.asarray(run(*args)), ref)
        if golden:
            got = np.asarray(run(*golden[0]))
            if name != "jit":
                row["golden_vs_jit"] = differences(got, golden_ref)
            row["golden_vs_torch_reference"] = differences(got, golden[1])
        print(f"  {height}x{width} {name}: {row['latency_ms']:.0f} ms"
              + (f", max |d| vs jit {row['vs_jit']['max_abs']:.2e}" if "vs_jit" in row else ""), flush=True)
    # The machine is shared: its load while this size ran says how far to trust the latencies.
    return {"height": height, "width": width, "points": points, "load_average_1min": os.getloadavg()[0],
            "runtimes": rows}


def markdown(result: dict) -> str:
    lines = [f"# Exported ToFormer on CPU ({result['machine']})", "",
             f"`python experiments/bench_export.py` ({result['weights']}; batch 1, N = {result['points']} points, "
             f"random inputs `example_batch(seed=0)`; latency = median of {result['repeats']} runs after a warm-up, the runtimes taken in turn; "
             f"jax {result['versions']['jax']}, onnxruntime {result['versions']['onnxruntime']}, "
             f"IREE {result['versions']['iree']}, jax2onnx {result['versions']['jax2onnx']}).", "",
             "Load average (1 min) at the end of each size, on this shared machine: "
             + ", ".join(f"{s['height']}x{s['width']} {s['load_average_1min']:.1f}" for s in result["sizes"]) + ".", "",
             "| size | runtime | latency ms | speed-up vs jit | artifact MiB | export s | first run s | max abs diff vs jit | "
             "median abs diff | p99 abs diff |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for size in result["sizes"]:
        jit_ms = size["runtimes"]["jit"]["latency_ms"]
        for name in RUNTIMES:
            r = size["runtimes"][name]
            d = r.get("vs_jit")
            lines.append(f"| {size['height']}x{size['width']} | {name} | {r['latency_ms']:.0f} | "
                         f"{jit_ms / r['latency_ms']:.2f}x | "
                         + (f"{r['artifact_mib']:.1f} | {r['export_s']:.0f} | " if "artifact_mib" in r else "- | - | ")
                         + f"{r['first_run_s']:.1f} | "
                         + (f"{d['max_abs']:.1e} | {d['median_abs']:.1e} | {d['p99_abs']:.1e} |" if d else "- | - | - |"))
    golden = [s for s in result["sizes"] if "golden_vs_torch_reference" in s["runtimes"]["jit"]]
    if golden:
        lines += ["", "Golden fixture (converted reference weights, its own inputs, 128x160): pred against jit and "
                  "against the torch reference's pred. Scaled = max |diff| / max(1, max |ref|), pass <= 1e-3.", "",
                  "| runtime | vs jit: max abs | median abs | vs torch reference: max abs | scaled | median abs |",
                  "|---|---:|---:|---:|---:|---:|"]
        for name in RUNTIMES:
            r = golden[0]["runtimes"][name]
            t = r["golden_vs_torch_reference"]
            j = r.get("golden_vs_jit")
            lines.append(f"| {name} | " + (f"{j['max_abs']:.1e} | {j['median_abs']:.1e} | " if j else "- | - | ")
                         + f"{t['max_abs']:.1e} | {t['scaled_max']:.1e} | {t['median_abs']:.1e} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="128x160,240x320,480x640")
    p.add_argument("--points", type=int, default=2000)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--state-dict", default=os.path.join(FIXTURES, "ref_b1_128x160_seed0_state_dict.npz"),
                   help="converted reference weights; 'random' for a fresh init")
    p.add_argument("--out", default=os.path.join(REPO, "experiments", "results", "export_cpu_2core"))
    args = p.parse_args()
    from importlib import metadata

    cfg = model_config()
    if args.state_dict == "random":
        variables = jax.jit(ToFormer(cfg).init)(jax.random.key(0), example_batch(1, 32, 32, 32))
        source = {"kind": "random_init", "seed": 0}
    else:
        from tofjax.interop.torch_convert import load_reference_variables

        variables = load_reference_variables(args.state_dict, cfg)
        source = {"kind": "state_dict", "path": os.path.basename(args.state_dict)}
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    result = {"machine": f"{platform.machine()}, {os.cpu_count()} cores",
              "weights": f"weights {source.get('path', 'random init')}", "points": args.points,
              "repeats": args.repeats,
              "versions": {"jax": jax.__version__, "onnxruntime": metadata.version("onnxruntime"),
                           "iree": metadata.version("iree-base-runtime"), "jax2onnx": metadata.version("jax2onnx")},
              "sizes": []}
    with tempfile.TemporaryDirectory() as folder:
        for h, w in sizes:
            result["sizes"].append(bench_size(cfg, variables, source, h, w, args.points, args.repeats, folder))
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out + ".json", "w") as f:
        json.dump(result, f, indent=1)
    with open(args.out + ".md", "w") as f:
        f.write(markdown(result))
    print(markdown(result))


if __name__ == "__main__":
    main()
