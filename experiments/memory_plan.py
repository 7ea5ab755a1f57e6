"""The train step's memory at the paper's size, per device (issue 33): what a GPU or TPU run needs
before it starts.

    python experiments/memory_plan.py [--size 480x640] [--batches 1,2,4,12] [--remat none,blocks] \
        [--dtypes float32,bfloat16] [--out experiments/results/memory_plan]

For every setting, the data-parallel train step (training.train.make_train_step, one device:
the batch is the per-device batch) is compiled from abstract arguments (nothing allocated) and
XLA's memory analysis read (tofjax.export.platforms.compiled_memory). Parameters, BatchNorm
statistics and AdamW's two moments are counted from the state's shapes; the compiled program's
temporaries are the activations kept for the backward pass plus scratch. Written as
memory_plan.{json,md}; each setting is written as it finishes, and a rerun skips finished ones.

The figures are XLA:CPU's. A GPU or TPU backend fuses and schedules the same StableHLO
(docs/ACCELERATORS.md: op for op the same) differently, so its temporaries differ; the
parameter, optimiser and batch-statistics bytes do not.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
GB = 1e9
DEVICES_GB = (16, 80)


def setting_memory(height: int, width: int, batch: int, remat: str, dtype: str, points: int) -> dict:
    import jax

    from tofjax import parallel
    from tofjax.export.platforms import abstract_bytes, compiled_memory
    from tofjax.training import train

    model, cfg, state, inputs, sw, key = setting_inputs(height, width, batch, remat, dtype, points)
    mesh = parallel.make_mesh()
    bsh, rep = parallel.batch_sharding(mesh), parallel.replicated(mesh)
    inputs = {k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=bsh) for k, v in inputs.items()}
    args = (state, inputs, jax.ShapeDtypeStruct(sw.shape, sw.dtype, sharding=rep),
            jax.ShapeDtypeStruct(key.shape, key.dtype, sharding=rep))
    saved = saved_for_backward(model, cfg, state, inputs, args[2], args[3])
    t = time.perf_counter()
    compiled = train.make_train_step(model, cfg, 40, mesh).lower(*args).compile()
    seconds = time.perf_counter() - t
    mem = compiled_memory(compiled)
    return {"size": f"{height}x{width}", "batch": batch, "remat": remat, "dtype": dtype, "points": points,
            "params": abstract_bytes(state.params), "batch_stats": abstract_bytes(state.batch_stats),
            "optimizer": abstract_bytes(state.opt_state), "input_batch": abstract_bytes(inputs),
            "saved_for_backward": saved, "compiled": mem, "compile_s": round(seconds, 1),
            "backend": jax.default_backend()}


def saved_for_backward(model, cfg, state, inputs, scale_weights, dropout_key) -> int:
    """Bytes of the activations the train step's gradient keeps for its backward pass: the
    residuals of jax.vjp of the training loss (train.make_loss_fn), shapes only. This is the
    program's own figure, the same on every platform (remat "blocks" keeps only the blocks'
    inputs); the parameters it references are counted again, a few MB."""
    import jax

    from tofjax.export.platforms import abstract_bytes
    from tofjax.training import train

    def residuals(params, batch_stats, batch, sw, key):
        loss_fn = train.make_loss_fn(batch_stats, batch, sw, key, model=model, loss_cfg=train.loss_settings(cfg))
        return jax.vjp(loss_fn, params, has_aux=True)[1]

    return abstract_bytes(jax.eval_shape(residuals, state.params, state.batch_stats, inputs, scale_weights,
                                         dropout_key))


def setting_inputs(height: int, width: int, batch: int, remat: str, dtype: str, points: int):
    """(model, config, abstract state, abstract batch, scale weights, key) of one setting."""
    import jax
    import jax.numpy as jnp

    from tofjax import parallel
    from tofjax.configs import laser_tof
    from tofjax.models.toformer import build_model, dummy_batch
    from tofjax.training import train

    cfg = laser_tof.get_config()
    cfg.data.height, cfg.data.width, cfg.data.num_points = height, width, points
    cfg.batch_size = batch
    cfg.model.remat, cfg.model.compute_dtype = remat, dtype
    model = build_model(cfg)
    mesh = parallel.make_mesh()
    state = train.abstract_train_state(cfg, model, 40, mesh)
    inputs = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in dummy_batch(cfg, batch).items()}
    return model, cfg, state, inputs, jax.ShapeDtypeStruct((3,), jnp.float32), jax.ShapeDtypeStruct((2,), jnp.uint32)


def lower_bound(r: dict) -> float:
    """Bytes any schedule needs at the step's backward pass: parameters, their gradient, AdamW's
    moments, BatchNorm statistics, the input batch and the activations saved for the backward."""
    return (2 * r["params"] + r["optimizer"] + r["batch_stats"] + r["input_batch"]
            + r.get("saved_for_backward", 0))


def markdown(rows: list[dict]) -> str:
    """The table: XLA:CPU's compiled peak (what this CPU's schedule takes) and the program's own
    lower bound (lower_bound: what a memory-aware schedule, as XLA's GPU and TPU backends have,
    cannot go below), each against 16 GB and 80 GB with a 10 % margin."""
    out = ["| size | batch / device | remat | dtype | params MB | AdamW MB | saved for backward GB | "
           "XLA:CPU temporaries GB | XLA:CPU peak GB | lower bound GB | CPU peak fits 16 / 80 GB | "
           "lower bound fits 16 / 80 GB |",
           "|---|---:|---|---|---:|---:|---:|---:|---:|---:|---|---|"]
    for r in rows:
        peak = r["compiled"].get("peak_estimate", 0) / GB
        low = lower_bound(r) / GB
        out.append(f"| {r['size']} | {r['batch']} | {r['remat']} | {r['dtype']} | {r['params'] / 1e6:.1f} | "
                   f"{r['optimizer'] / 1e6:.1f} | {r.get('saved_for_backward', 0) / GB:.2f} | "
                   f"{r['compiled'].get('temp', 0) / GB:.2f} | {peak:.2f} | {low:.2f} | "
                   + " / ".join("yes" if peak < 0.9 * g else "no" for g in DEVICES_GB) + " | "
                   + " / ".join("yes" if low < 0.9 * g else "no" for g in DEVICES_GB) + " |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="480x640")
    p.add_argument("--points", type=int, default=2000)
    p.add_argument("--batches", default="1,2,4,12")
    p.add_argument("--remat", default="none,blocks")
    p.add_argument("--dtypes", default="float32,bfloat16")
    p.add_argument("--out", default=os.path.join(REPO, "experiments", "results", "memory_plan"))
    a = p.parse_args(argv)
    h, w = (int(v) for v in a.size.lower().split("x"))
    os.makedirs(a.out, exist_ok=True)
    path = os.path.join(a.out, "memory_plan.json")
    rows = json.load(open(path, encoding="utf-8"))["rows"] if os.path.exists(path) else []
    done = {(r["size"], r["batch"], r["remat"], r["dtype"]) for r in rows}
    for r in rows:  # (rows measured before the residuals were counted)
        if "saved_for_backward" not in r:
            h_, w_ = (int(v) for v in r["size"].split("x"))
            r["saved_for_backward"] = saved_for_backward(*setting_inputs(h_, w_, r["batch"], r["remat"], r["dtype"],
                                                                         r["points"]))
            print(f"{r['size']} batch {r['batch']} remat {r['remat']} {r['dtype']}: saved for backward "
                  f"{r['saved_for_backward'] / GB:.2f} GB", flush=True)
    for dtype in a.dtypes.split(","):
        for remat in a.remat.split(","):
            for batch in (int(b) for b in a.batches.split(",")):
                if (f"{h}x{w}", batch, remat, dtype) in done:
                    continue
                row = setting_memory(h, w, batch, remat, dtype, a.points)
                rows.append(row)
                print(f"{row['size']} batch {batch} remat {remat} {dtype}: peak "
                      f"{row['compiled'].get('peak_estimate', 0) / GB:.2f} GB (compiled in {row['compile_s']} s)",
                      flush=True)
                with open(path + ".tmp", "w", encoding="utf-8") as f:
                    json.dump({"rows": rows}, f, indent=1)
                os.replace(path + ".tmp", path)
                with open(os.path.join(a.out, "memory_plan.md"), "w", encoding="utf-8") as f:
                    f.write(markdown(rows))
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
