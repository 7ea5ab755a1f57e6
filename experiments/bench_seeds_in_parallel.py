"""Wall time of K seeds side by side (one vmapped step) against K sequential runs, via `tofjax sweep`.

    PYTHONPATH=. python3 experiments/bench_seeds_in_parallel.py --data DATA --out runs/bench_k \\
        [--row A --seeds 3 --steps 20] [--config.x=...-style overrides of the sweep config]

Runs the sweep config (experiments/configs/sweeps/ablation.py) for one row and K seeds four times,
each into a fresh folder: side by side, then sequentially (both compiling whatever the persistent
cache lacks), then both again with the cache warm. The warm pair is the comparison: training wall
time (init, steps, checkpoints; no compile) summed over the seeds, from each cell's
sweep_train_time.json. Prints a markdown table with the 1-minute load average before and after
each run, since on a shared machine the other processes' load changes the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
SWEEP = os.path.join(HERE, "configs", "sweeps", "ablation.py")


def run(out: str, k: int, args, extra: list[str]) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    seeds = ",".join(str(s) for s in range(args.seeds))
    cmd = [sys.executable, "-m", "tofjax", "sweep", "--config", SWEEP, "--workdir", out,
           f"--config.rows={args.row}", f"--config.seeds={seeds}", f"--config.seeds_in_parallel={k}",
           "--config.protocols=tof_visual", "--config.slam_rows=", "--config.eval_max_batches=1",
           f"--config.train.data.root={args.data}", f"--config.train.num_train_steps={args.steps}", *extra]
    load0 = os.getloadavg()[0]
    start = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=REPO, env={**os.environ, "PYTHONPATH": REPO})
    wall = time.perf_counter() - start
    train = 0.0
    for s in range(args.seeds):
        with open(os.path.join(out, args.row, f"seed_{s}", "sweep_train_time.json")) as f:
            t = json.load(f)
        # Side by side, each seed holds the group's time / K: the sum is the group's time.
        train += t["seconds"]
    return {"k": k, "train_seconds": train, "process_seconds": wall, "load_before": load0,
            "load_after": os.getloadavg()[0]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--row", default="A")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--steps", type=int, default=20)
    args, extra = p.parse_known_args()
    results = []
    for phase in ("cold", "warm"):
        for k in (args.seeds, 1):
            r = run(os.path.join(args.out, f"{phase}_k{k}"), k, args, extra)
            r["phase"] = phase
            results.append(r)
            print(json.dumps(r), flush=True)
    with open(os.path.join(args.out, "bench_seeds_in_parallel.json"), "w") as f:
        json.dump({"row": args.row, "seeds": args.seeds, "steps": args.steps, "extra": extra,
                   "runs": results}, f, indent=1)
    print(f"| phase | K | training s (all {args.seeds} seeds) | process s | load avg before / after |")
    print("|---|---:|---:|---:|---|")
    for r in results:
        print(f"| {r['phase']} | {r['k']} | {r['train_seconds']:.0f} | {r['process_seconds']:.0f} | "
              f"{r['load_before']:.1f} / {r['load_after']:.1f} |")


if __name__ == "__main__":
    main()
