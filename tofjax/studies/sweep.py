"""Ablation sweeps: rows x seeds, each cell trained then evaluated in its own run folder, one table.

A sweep config (experiments/configs/sweeps/ablation.py) names the rows (tofjax.models.toformer.
ABLATION_ROWS), the seeds, the training config every cell shares (`train`, any field
overridable), the evaluation protocols, and `seeds_in_parallel`. `run_sweep(config, workdir)`:

    WORKDIR/<row>/seed_<s>/          an ordinary `tofjax train` run folder, plus cell.json when
                                     the cell is finished (its config and scores)
    WORKDIR/<row>/seeds_<a>_<b>_..   with seeds_in_parallel > 1: the group's stacked checkpoints
                                     while it trains (tofjax.training.multiseed)
    WORKDIR/results.{json,csv,md}    mean +- std over seeds per row and protocol, and the plot
    WORKDIR/results.png

A finished cell (cell.json written under the same config and protocols) is skipped; an
interrupted one resumes from its checkpoint (a group from its stacked checkpoint). A rerun of a
finished sweep runs no network at all, so compiles nothing; across cells the persistent
compilation cache (tofjax.commands.common.enable_compilation_cache) means a network compiles once.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
from typing import Callable

import ml_collections
import numpy as np

from tofjax.errors import ConfigError

# Metrics of the table: (key in the metric dicts, label, factor from internal units).
TABLE_METRICS = (("rmse", "RMSE (mm)", 1000.0), ("mae", "MAE (mm)", 1000.0), ("rel", "REL", 1.0))
CELL_FILE = "cell.json"
TRAIN_TIME_FILE = "sweep_train_time.json"
COSTS_FILE = "costs.json"
# The cost columns: the paper's size, so that the GFLOPs compare with its table.
COST_SIZE = (480, 640, 2000)


# -- the cells --

def parse_list(value, field: str, kind=str) -> list:
    """"A,B" / ("A", "B") -> ["A", "B"] (kind applied); one-line ValueError naming the field."""
    items = [v.strip() for v in value.split(",")] if isinstance(value, str) else list(value)
    items = [v for v in items if v != ""]
    try:
        return [kind(v) for v in items]
    except (TypeError, ValueError):
        raise ConfigError(f"config.{field}={value!r}: expected a comma list of {kind.__name__}") from None


def row_names(config) -> list[str]:
    from tofjax.models.toformer import ABLATION_ROWS

    by_upper = {name.upper(): name for name in ABLATION_ROWS}
    rows = []
    for r in parse_list(config.rows, "rows"):
        if r.upper() not in by_upper:
            raise ConfigError(f"config.rows: unknown row {r!r}; use {', '.join(ABLATION_ROWS)}")
        rows.append(by_upper[r.upper()])
    if not rows or len(set(rows)) != len(rows):
        raise ConfigError(f"config.rows={config.rows!r}: need distinct rows")
    return rows


def seed_list(config) -> list[int]:
    seeds = parse_list(config.seeds, "seeds", int)
    if not seeds or len(set(seeds)) != len(seeds):
        raise ConfigError(f"config.seeds={config.seeds!r}: need distinct integer seeds")
    return seeds


def validation_protocols(config) -> list[str]:
    """The protocols scored on the validation split: config.protocols (every row's)."""
    return parse_list(config.protocols, "protocols")


def protocols_of(config, row: str) -> list[str]:
    """The row's protocols: config.protocols, plus config.slam_protocols for the config.slam_rows."""
    from tofjax.data.loaders import PROTOCOLS

    protocols = parse_list(config.protocols, "protocols")
    if row in parse_list(config.slam_rows, "slam_rows"):
        protocols += [p for p in parse_list(config.slam_protocols, "slam_protocols") if p not in protocols]
    for p in protocols:
        if p not in PROTOCOLS:
            raise ConfigError(f"config.protocols / slam_protocols: unknown protocol {p!r}; use {', '.join(PROTOCOLS)}")
    return protocols


def cell_config(config, row: str, seed: int) -> ml_collections.ConfigDict:
    """The training config of one cell: config.train with the row's switches and the seed."""
    from tofjax.models.toformer import ABLATION_ROWS

    c = ml_collections.ConfigDict(config.train.to_dict())
    for key, value in ABLATION_ROWS[row].items():
        if key not in c.model:
            raise ConfigError(f"config.train.model: no field {key!r} for row {row}'s switch")
        c.model[key] = value
    c.name = f"{config.name}_{row}_seed{seed}"
    c.seed = int(seed)
    return c


def cell_workdir(workdir: str, row: str, seed: int) -> str:
    return os.path.join(workdir, row, f"seed_{seed}")


def group_workdir(workdir: str, row: str, seeds) -> str:
    return os.path.join(workdir, row, "seeds_" + "_".join(str(s) for s in seeds))


def total_steps(config) -> int:
    from tofjax.training import train

    if config.num_train_steps > 0:
        return int(config.num_train_steps)
    return int(config.num_epochs * train.resolve_steps_per_epoch(config))


def trained_step(workdir: str) -> int | None:
    """The newest checkpoint step of a run folder, None if it has none."""
    from tofjax.training import checkpointing

    if not os.path.isdir(checkpointing.checkpoint_dir(workdir)):
        return None
    manager = checkpointing.make_manager(workdir, read_only=True)
    try:
        return manager.latest_step()
    finally:
        manager.close()


def finished_cell(workdir: str, config, protocols) -> dict | None:
    """cell.json of a cell finished under this very config with these protocols (and scored on
    validation: cells of an older tofjax are re-evaluated, not retrained), else None."""
    from tofjax.training import checkpointing

    path = os.path.join(workdir, CELL_FILE)
    if not os.path.exists(path):
        return None
    with open(path, encoding="utf-8") as f:
        cell = json.load(f)
    if checkpointing.config_changes(cell.get("config", {}), config, ignore=frozenset()):
        return None
    if not set(protocols) <= set(cell.get("results", {})) or "validation" not in cell:
        return None
    return cell


def _write_json(path: str, obj) -> None:
    tmp = f"{path}.tmp{os.getpid()}"  # per process: workers may write the same file
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
    os.replace(tmp, path)


def _read_json(path: str, default=None):
    if not os.path.exists(path):
        return default
    with open(path, encoding="utf-8") as f:
        return json.load(f)


# -- one cell: train, evaluate --

def train_cell(config, workdir: str, progress: bool) -> float:
    """Train (or resume) one cell alone; returns this call's wall seconds, also accumulated in
    WORKDIR/sweep_train_time.json (an interrupted process loses the part it did not record)."""
    from tofjax.training import train

    start = time.perf_counter()
    try:
        train.train_and_evaluate(config, workdir, progress=progress)
    finally:  # a stopped cell (SIGTERM) keeps the time it trained
        seconds = time.perf_counter() - start
        _add_train_time(workdir, seconds, "alone")
    return seconds


def _add_train_time(workdir: str, seconds: float, how: str, group: list | None = None) -> None:
    """Accumulate a training call's wall time, and record where it ran (one provenance record per
    call: a cell resumed elsewhere lists both)."""
    from tofjax.studies.provenance import provenance

    path = os.path.join(workdir, TRAIN_TIME_FILE)
    old = _read_json(path, {"seconds": 0.0})
    _write_json(path, {"seconds": float(old["seconds"]) + float(seconds), "how": how, "group": group,
                       "provenance": list(old.get("provenance", [])) + [{**provenance(), "seconds": float(seconds)}]})


def evaluate_cell(workdir: str, config, protocols, sweep_config, split: str | None = None) -> dict:
    """Scores of the cell's final checkpoint on `split` (default sweep_config.eval_split):
    {protocol: {method: {metric: value}}} (internal units: metres, REL as a fraction)."""
    from tofjax.evaluation import evaluate

    methods = ("model",) + tuple(parse_list(sweep_config.baselines, "baselines"))
    summary = evaluate.evaluate_workdir(workdir, split=split or sweep_config.eval_split, protocols=protocols,
                                        checkpoint="latest", methods=methods,
                                        max_batches=sweep_config.eval_max_batches, num_panels=0,
                                        progress=False)
    return {p: {m: {k: float(v) for k, v in r["metrics"].items()} for m, r in item["results"].items()}
            for p, item in summary.items()}


# -- the sweep --

def check_inputs(config, rows) -> None:
    """Before any training: every protocol's inputs exist (one-line DataError otherwise)."""
    from tofjax.data import loaders
    from tofjax.errors import DataError

    train_cfg = config.train
    if not os.path.isdir(train_cfg.data.root):
        raise DataError(f"config.train.data.root={train_cfg.data.root!r}: no such folder "
                        "(write one with `tofjax make-data`)")
    needed = sorted({p for r in rows for p in protocols_of(config, r)})
    for p in needed:
        reason = loaders.missing_inputs(train_cfg, config.eval_split, p)
        if reason:
            raise DataError(f"protocol {p}: {reason}")


def run_sweep(config: ml_collections.ConfigDict, workdir: str, *, say: Callable[[str], None] | None = None,
              progress: bool = False, command: str = "",
              prepare_data: Callable[[ml_collections.ConfigDict], None] | None = None,
              collect_only: bool = False) -> dict:
    """Run every cell not finished yet (module doc) and write the results. Returns results.json's
    content, or {"missing": [...]} while other workers still hold cells. say: where the progress
    lines go (default: stdout); command: recorded in the results; prepare_data(config): called
    once the sweep config is known to be valid, before its inputs are checked (the CLI writes a
    missing dataset there). collect_only: train nothing, write the tables from the finished
    cells (a ConfigError naming the missing ones otherwise).

    Workers: each cell is claimed before it is worked on (tofjax.studies.claims), so any number
    of processes may run the same sweep over one workdir; config.launcher "local" / "slurm"
    starts config.workers of them through submitit and collects the tables when they are done.

    SIGTERM / SIGINT: a cell in training stops at its next step with a checkpoint (its run's
    preemption.Stopped ends the sweep); one that arrives between trainings stops the sweep
    after the cell at hand is evaluated and saved (preemption.Stopped as well). A rerun goes on.
    """
    from tofjax.training import preemption

    launcher = config.get("launcher", "none")
    if launcher not in LAUNCHERS:
        raise ConfigError(f"config.launcher={launcher!r}: use one of {', '.join(LAUNCHERS)}")
    if launcher != "none" and not collect_only:
        return launch_workers(config, workdir, say=say, command=command, prepare_data=prepare_data)
    with preemption.stop_signals():
        return _run_sweep(config, workdir, say=say, progress=progress, command=command,
                          prepare_data=prepare_data, collect_only=collect_only)


LAUNCHERS = ("none", "local", "slurm")
WORKERS_FOLDER = "_workers"


def launch_workers(config, workdir: str, *, say=None, command: str = "", prepare_data=None) -> dict:
    """config.workers jobs running this sweep (launcher "none") over `workdir`, through submitit:
    local processes ("local") or SLURM jobs ("slurm", config.slurm's fields); waits for them,
    then writes the tables from the cells. Job logs: WORKDIR/_workers/. A worker's error is
    raised here (one line)."""
    import submitit

    say = say or (lambda line: print(line, flush=True))
    n = int(config.get("workers", 1))
    if n < 1:
        raise ConfigError(f"config.workers={n}: must be >= 1")
    _check_and_prepare(config, workdir, prepare_data)  # once, before any worker starts
    worker_config = ml_collections.ConfigDict(config.to_dict())
    worker_config.launcher = "none"
    _share_compilation_cache()
    folder = os.path.join(workdir, WORKERS_FOLDER)
    executor = submitit.AutoExecutor(folder=folder, cluster="local" if config.launcher == "local" else "slurm")
    sl = config.get("slurm", ml_collections.ConfigDict())
    params = {"timeout_min": int(sl.get("timeout_min", 24 * 60)), "name": f"tofjax-sweep-{config.name}"}
    if config.launcher == "slurm":
        params.update(slurm_partition=sl.get("partition") or None, cpus_per_task=int(sl.get("cpus_per_task", 2)),
                      mem_gb=float(sl.get("mem_gb", 24)), gpus_per_node=int(sl.get("gpus_per_node", 0)),
                      nodes=int(sl.get("nodes", 1)), tasks_per_node=int(sl.get("tasks_per_node", 1)),
                      slurm_additional_parameters=dict(sl.get("additional_parameters", {}) or {}))
        params = {k: v for k, v in params.items() if v is not None}
    executor.update_parameters(**params)
    jobs = [executor.submit(_worker, worker_config.to_json_best_effort(), os.path.abspath(workdir))
            for _ in range(n)]
    say(f"tofjax sweep: {n} {config.launcher} worker(s) started ({', '.join(str(j.job_id) for j in jobs)}); "
        f"logs in {folder}")
    for job in jobs:
        try:
            job.result()
        except Exception as exc:  # submitit's FailedJobError carries the worker's traceback
            last = [ln for ln in str(exc).strip().splitlines() if ln.strip()][-1:] or [type(exc).__name__]
            raise ConfigError(f"sweep worker {job.job_id} failed: {last[0][:300]} (log: {folder})") from None
    return _run_sweep(config, workdir, say=say, progress=False, command=command, prepare_data=None,
                      collect_only=True)


def _worker(config_json: str, workdir: str) -> dict:
    """One worker of launch_workers: the sweep's cells it can claim, then the tables if it
    finished last. Returns {"missing": [...]} or {"done": n}."""
    from tofjax import cpu_flags

    from tofjax.training import preemption
    cpu_flags.apply()
    config = ml_collections.ConfigDict(json.loads(config_json))
    with preemption.stop_signals():
        out = _run_sweep(config, workdir, say=None, progress=False, command="(worker)", prepare_data=None,
                         collect_only=False)
    return {"missing": out["missing"]} if "missing" in out else {"done": len(out.get("cells", []))}


def _share_compilation_cache() -> None:
    """Workers inherit the environment: pass JAX's persistent cache on to them."""
    if "JAX_COMPILATION_CACHE_DIR" in os.environ:
        return
    import jax

    if jax.config.jax_compilation_cache_dir:
        os.environ["JAX_COMPILATION_CACHE_DIR"] = jax.config.jax_compilation_cache_dir


def _check_and_prepare(config, workdir: str, prepare_data, collect_only: bool = False) -> None:
    """Every config error before anything is written: rows, seeds, protocols, external result
    files; then prepare_data(config) (the CLI writes a missing dataset), and, unless only
    collecting (which reads cell.json files alone), the inputs and the workdir."""
    rows = row_names(config)
    seed_list(config)
    for r in rows:
        protocols_of(config, r)
    external_rows(config)
    if prepare_data is not None:
        prepare_data(config)
    if not collect_only:
        check_inputs(config, rows)
        os.makedirs(workdir, exist_ok=True)


def _collect_finished(config, workdir: str, rows, seeds, results: dict) -> None:
    """Add to `results` the cells finished so far (by this worker or any other)."""
    for row in rows:
        for s in seeds:
            if (row, s) not in results:
                done = finished_cell(cell_workdir(workdir, row, s), cell_config(config, row, s),
                                     protocols_of(config, row))
                if done is not None:
                    results[(row, s)] = done


def _run_sweep(config, workdir: str, *, say, progress: bool, command: str, prepare_data,
               collect_only: bool = False) -> dict:
    say = say or (lambda line: print(line, flush=True))
    k = int(config.seeds_in_parallel)
    if k < 1:
        raise ConfigError(f"config.seeds_in_parallel={k}: must be >= 1")
    _check_and_prepare(config, workdir, prepare_data, collect_only)
    rows, seeds = row_names(config), seed_list(config)
    cells = [(r, s) for r in rows for s in seeds]
    n = len(cells)
    t0 = time.perf_counter()
    ran = {"cells": 0, "seconds": 0.0}  # cells worked on in this process, for the ETA
    index = {c: i + 1 for i, c in enumerate(cells)}
    results = {}

    def line(cell, text):
        elapsed = time.perf_counter() - t0
        left = sum(1 for c in cells if c not in results)
        eta = (ran["seconds"] / ran["cells"] * left) if ran["cells"] else None
        say(f"tofjax sweep: [{index[cell]}/{n}] row {cell[0]} seed {cell[1]}: {text}; "
            f"elapsed {_hms(elapsed)}, ETA {_hms(eta) if eta is not None else '?'}")

    if collect_only:
        _collect_finished(config, workdir, rows, seeds, results)
        missing = [f"{r}/seed_{s}" for r, s in cells if (r, s) not in results]
        if missing:
            raise ConfigError(f"{workdir}: {len(missing)} of {n} cells are not finished ({', '.join(missing)}); "
                              "run the sweep (without --collect) to work on them")
        return _write_summary(config, workdir, rows, seeds, results, command, say, t0)
    with _Claims(config, workdir) as held:
        _work_on_cells(config, workdir, rows, seeds, k, results, held, line, ran, progress, index, n)
    # Cells other workers finished meanwhile count too: the worker that finishes last writes the tables.
    _collect_finished(config, workdir, rows, seeds, results)
    missing = [(r, s) for r, s in cells if (r, s) not in results]
    if missing:
        say(f"tofjax sweep: {len(missing)} of {n} cells are being worked on by other workers "
            f"({', '.join(f'{r}/seed_{s}' for r, s in missing)}); the last worker to finish writes the "
            "tables, or run this command again with --collect")
        return {"missing": [f"{r}/seed_{s}" for r, s in missing]}
    return _write_summary(config, workdir, rows, seeds, results, command, say, t0)


class _Claims:
    """The cell claims this process holds (tofjax.studies.claims); all released on exit."""

    def __init__(self, config, workdir: str):
        self.workdir = workdir
        self.stale = float(config.get("stale_lock_seconds", 120.0))
        self.beat = float(config.get("heartbeat_seconds", 10.0))
        self.held: dict = {}

    def take(self, cell) -> bool:
        from tofjax.studies import claims

        if cell in self.held:
            return True
        c = claims.claim(cell_workdir(self.workdir, *cell), stale_after_s=self.stale, heartbeat_s=self.beat)
        if c is not None:
            self.held[cell] = c
        return c is not None

    def give(self, cell) -> None:
        c = self.held.pop(cell, None)
        if c is not None:
            c.release()

    def holder(self, cell) -> str | None:
        from tofjax.studies import claims

        return claims.holder(cell_workdir(self.workdir, *cell), stale_after_s=self.stale)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for cell in list(self.held):
            self.give(cell)


def _work_on_cells(config, workdir, rows, seeds, k, results, held, line, ran, progress, index, n) -> None:
    """Train and score every cell of `rows` x `seeds` this worker can claim (`held`), in order."""
    from tofjax.data import loaders
    from tofjax.training import preemption
    from tofjax.studies.provenance import provenance

    for row in rows:
        protocols = protocols_of(config, row)
        todo = []
        for s in seeds:
            cfg, wd = cell_config(config, row, s), cell_workdir(workdir, row, s)
            done = finished_cell(wd, cfg, protocols)
            if done is not None:
                results[(row, s)] = done
                line((row, s), "finished before, skipped")
            else:
                todo.append(s)
        # Training: alone, or in groups of k seeds side by side. A group is trained only when
        # every cell of it could be claimed.
        total = total_steps(cell_config(config, row, seeds[0])) if todo else 0
        untrained = [s for s in todo if trained_step(cell_workdir(workdir, row, s)) != total]
        elsewhere = set()  # seeds of groups another worker holds a cell of
        if k > 1:
            for g in range(0, len(untrained), k):
                group = untrained[g:g + k]
                if all(held.take((row, s)) for s in group):
                    _train_group(config, workdir, row, group, progress)
                else:
                    for s in group:
                        held.give((row, s))
                    elsewhere.update(group)
        for s in todo:
            cell = (row, s)
            cfg, wd = cell_config(config, row, s), cell_workdir(workdir, row, s)
            if s in elsewhere or not held.take(cell):
                line(cell, f"in the hands of another worker ({held.holder(cell) or 'just released'}), skipped")
                continue
            done = finished_cell(wd, cfg, protocols)  # finished by another worker meanwhile
            if done is not None:
                results[cell] = done
                held.give(cell)
                line(cell, "finished by another worker")
                continue
            start = time.perf_counter()
            if k == 1 and s in untrained:
                train_cell(cfg, wd, progress)
            trained = time.perf_counter() - start
            # Validation first: whatever a study decides is decided on these; test is scored
            # once per cell and chooses nothing (the final checkpoint, no selection).
            t_val = time.perf_counter()
            validation = (evaluate_cell(wd, cfg, validation_protocols(config), config, split=cfg.data.val_split)
                          if loaders.num_split_samples(cfg, cfg.data.val_split) else {})  # a dataset without a val split
            validated = time.perf_counter() - t_val
            t_eval = time.perf_counter()
            scores = evaluate_cell(wd, cfg, protocols, config)
            evaluated = time.perf_counter() - t_eval
            timing = _read_json(os.path.join(wd, TRAIN_TIME_FILE), {})
            cell_result = {"row": row, "seed": s, "workdir": os.path.abspath(wd), "step": trained_step(wd),
                           "config": json.loads(cfg.to_json_best_effort()), "results": scores,
                           "train_seconds": timing.get("seconds"), "trained": timing.get("how"),
                           "group": timing.get("group"), "eval_seconds": evaluated,
                           "validation_split": cfg.data.val_split, "validation": validation,
                           "seconds": {"train": timing.get("seconds"), "validate": validated, "evaluate": evaluated},
                           "provenance": {"train": timing.get("provenance", []), "evaluate": provenance()}}
            _write_json(os.path.join(wd, CELL_FILE), cell_result)
            results[cell] = cell_result
            side = s in untrained and timing.get("how") == "side by side"
            ran["cells"] += 1
            ran["seconds"] += ((timing.get("seconds") or 0.0) if side or k > 1 and s in untrained else trained) + evaluated
            what = (f"trained side by side with seeds {timing.get('group')} ({timing.get('seconds', 0):.0f} s "
                    "per seed)" if side else
                    f"trained {timing.get('seconds', 0):.0f} s" if s in untrained else "already trained")
            held.give(cell)
            line(cell, f"{what}, evaluated {evaluated:.0f} s")
            if preemption.requested():
                raise preemption.Stopped(None, preemption.requested(),
                                         where=f"after cell [{index[cell]}/{n}] (row {row} seed {s})")


def _write_summary(config, workdir, rows, seeds, results, command, say, t0) -> dict:
    from tofjax.studies.provenance import provenance

    summary = summarize(config, workdir, rows, seeds, results)
    summary["command"] = command
    summary["provenance"] = provenance()
    write_results(workdir, summary)
    say(f"tofjax sweep: {len(rows) * len(seeds)} cells; results in {os.path.join(workdir, 'results.md')} "
        f"(+ .json, .csv, .png); {_hms(time.perf_counter() - t0)} this run")
    return summary


def _train_group(config, workdir: str, row: str, group: list[int], progress: bool) -> None:
    """Seeds `group` of `row` side by side; each seed's train time is the group's / len(group)."""
    from tofjax.training import multiseed

    start = time.perf_counter()
    if len(group) == 1:  # a group of one is an ordinary run
        s = group[0]
        train_cell(cell_config(config, row, s), cell_workdir(workdir, row, s), progress)
        return
    base = cell_config(config, row, group[0])
    multiseed.train_seeds_in_parallel(base, group, group_workdir(workdir, row, group),
                                      [cell_workdir(workdir, row, s) for s in group], progress=progress)
    seconds = time.perf_counter() - start
    for s in group:
        _add_train_time(cell_workdir(workdir, row, s), seconds / len(group), "side by side", group)


def _hms(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


# -- the table --

def _stats(values: list[float]) -> dict:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], np.float64)
    if len(v) == 0:
        return {"mean": None, "std": None, "n": 0, "values": []}
    # One seed has no spread: std None (shown as "(1 seed)"), not a misleading 0.
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else None, "n": int(len(v)),
            "values": [float(x) for x in v]}


def row_cost(row: str, workdir: str) -> dict:
    """Parameters and GFLOPs at 640x480 of a row (traced once, then kept in WORKDIR/costs.json)."""
    from tofjax.models.toformer import ABLATION_ROWS, model_config

    path = os.path.join(workdir, COSTS_FILE)
    costs = _read_json(path, {})
    key = f"{row}@{COST_SIZE[0]}x{COST_SIZE[1]}x{COST_SIZE[2]}"
    if key not in costs:
        from tofjax.models.flops import model_cost

        cfg = model_config()
        cfg.update(ABLATION_ROWS[row])
        costs[key] = model_cost(cfg, *COST_SIZE)
        _write_json(path, costs)
    return costs[key]


def summarize(config, workdir: str, rows: list[str], seeds: list[int], results: dict) -> dict:
    """results.json's content: per row and protocol mean/std over seeds, difference to the
    reference row (and whether it exceeds the seed spread), costs, train time, the paper's."""
    from tofjax.models.toformer import ABLATION_ROWS

    paper = paper_tables(config)
    ref = config.reference_row if config.reference_row in rows else rows[0]
    out_rows, baselines = [], {}
    order = list(ABLATION_ROWS)
    for row in sorted(rows, key=order.index):  # the table in the paper's order, whatever order ran
        cells = [results[(row, s)] for s in seeds]
        entry = {"row": row, "switches": ABLATION_ROWS[row], **row_cost(row, workdir),
                 "seeds": seeds, "train_seconds": _stats([c.get("train_seconds") for c in cells]),
                 "trained": sorted({c.get("trained") or "?" for c in cells}),
                 "paper": paper.get("ablation", {}).get(row, {}), "protocols": {}}
        for p in protocols_of(config, row):
            entry["protocols"][p] = {m: _stats([c["results"][p]["model"][m] for c in cells])
                                     for m, _, _ in TABLE_METRICS}
            for method, scores in cells[0]["results"][p].items():
                if method != "model":  # the same inputs for every cell: taken from the first seed
                    baselines.setdefault(p, {})[method] = {m: scores[m] for m, _, _ in TABLE_METRICS}
        entry["validation"] = {p: {m: _stats([c["validation"][p]["model"][m] for c in cells])
                                   for m, _, _ in TABLE_METRICS}
                               for p in validation_protocols(config) if all(p in c.get("validation", {}) for c in cells)}
        out_rows.append(entry)
    by_row = {e["row"]: e for e in out_rows}
    slam = {row: by_row[row]["protocols"] for row in parse_list(config.slam_rows, "slam_rows") if row in by_row}
    slam_paired = {row: paired_differences(stats, SLAM_REFERENCE, len(seeds)) for row, stats in slam.items()}
    summary = {"name": config.name, "reference_row": ref, "rows": out_rows, "baselines": baselines,
               "slam": slam, "slam_paired": slam_paired, "paper_slam": paper.get("slam", {}), "seeds": seeds,
               "sweep_config": json.loads(config.to_json_best_effort()),
               "cells": [results[(r, s)] for r in sorted(rows, key=order.index) for s in seeds],
               "external_rows": external_rows(config)}
    return rescore(summary)


# -- rows from elsewhere (e.g. the torch reference's own runs on the same batches) --

EXTERNAL_METRICS = tuple(m for m, _, _ in TABLE_METRICS)
EXTERNAL_FORMAT = """An external result file gives per-seed scores of a row trained elsewhere, to be paired by
seed with one of the sweep's rows (same seed = same batches). JSON:
  {"name": "torch reference, same batches", "paired_with": "F", "source": "where it comes from",
   "scores": {"<protocol>": {"<seed>": {"rmse": metres, "mae": metres, "rel": fraction}, ...}}}
or CSV with the header name,paired_with,protocol,seed,rmse,mae,rel (one line per protocol and
seed; name and paired_with the same on every line)."""


def resolve_external(path: str) -> str:
    """A config's external_rows entry: absolute, relative to the working directory, or the name
    of a file shipped beside the packaged sweep configs (tofjax/configs/sweeps/)."""
    if os.path.isabs(path) or os.path.exists(path):
        return path
    from tofjax.configs import CONFIG_DIR

    shipped = os.path.join(CONFIG_DIR, "sweeps", path)
    return shipped if os.path.exists(shipped) else path


def load_external_row(path: str) -> dict:
    """{"name", "paired_with", "source", "file", "scores": {protocol: {seed: {metric: value}}}}
    of an external result file (EXTERNAL_FORMAT); one-line ConfigError naming the file otherwise."""
    if not os.path.isfile(path):
        raise ConfigError(f"config.external_rows: {path}: no such file")
    try:
        if path.endswith(".csv"):
            with open(path, newline="", encoding="utf-8") as f:
                lines = list(csv.DictReader(f))
            if not lines:
                raise ValueError("no lines")
            names = {(r["name"], r["paired_with"]) for r in lines}
            if len(names) != 1:
                raise ValueError(f"name / paired_with differ between lines: {sorted(names)}")
            (name, paired_with), = names
            scores: dict = {}
            for r in lines:
                scores.setdefault(r["protocol"], {})[str(int(r["seed"]))] = {m: float(r[m]) for m in EXTERNAL_METRICS}
            raw = {"name": name, "paired_with": paired_with, "source": "", "scores": scores}
        else:
            with open(path, encoding="utf-8") as f:
                raw = json.load(f)
        out = {"name": str(raw["name"]), "paired_with": str(raw["paired_with"]), "source": str(raw.get("source", "")),
               "file": os.path.basename(path), "scores": {}}
        for protocol, by_seed in raw["scores"].items():
            out["scores"][protocol] = {str(int(seed)): {m: float(v[m]) for m in EXTERNAL_METRICS}
                                       for seed, v in by_seed.items()}
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"config.external_rows: {path}: not an external result file ({type(exc).__name__}: "
                          f"{exc}); see tofjax.studies.sweep.EXTERNAL_FORMAT") from None
    return out


def external_rows(config) -> list[dict]:
    """The loaded external result files of config.external_rows (a comma list; "" for none)."""
    return [load_external_row(resolve_external(p)) for p in parse_list(config.get("external_rows", ""), "external_rows")]


def _rescore_external(summary: dict) -> None:
    """Each external row against its tofjax row, paired by seed, per protocol and metric (Holm
    over the external row's comparisons)."""
    from tofjax.studies import paired as paired_stats

    for ext in summary.get("external_rows") or []:
        family = []
        for p, by_seed in ext["scores"].items():
            for m in EXTERNAL_METRICS:
                mine = cell_values(summary, ext["paired_with"], p, m)
                theirs = {int(s): v[m] for s, v in by_seed.items() if math.isfinite(v[m])}
                if mine:
                    a, b, seeds = _pairs(theirs, mine)
                    family.append({"protocol": p, "metric": m, "a": a, "b": b, "seeds": seeds, "expected": None})
        ext["comparison"] = {}
        for c in paired_stats.compare_family(family):
            ext["comparison"].setdefault(c["protocol"], {})[c["metric"]] = _comparison_record(c)


# -- paired statistics (tofjax.studies.paired): differences to the reference row, the claims --

def cell_values(summary: dict, row: str, protocol: str, metric: str, method: str = "model") -> dict[int, float]:
    """{seed: score} of a row's cells (finite scores only), from summary["cells"]."""
    out = {}
    for c in summary["cells"]:
        if c["row"] != row:
            continue
        v = c["results"].get(protocol, {}).get(method, {}).get(metric)
        if v is not None and math.isfinite(v):
            out[int(c["seed"])] = float(v)
    return out


def _pairs(a: dict[int, float], b: dict[int, float]) -> tuple[list[float], list[float], list[int]]:
    """The scores of the seeds both rows have, in seed order: a seed gives every row the same
    data order, so its two cells form a pair."""
    common = sorted(set(a) & set(b))
    return [a[s] for s in common], [b[s] for s in common], common


def _paper_direction(summary: dict, row: str, ref: str, metric: str) -> str | None:
    """"lower" / "higher": the sign of row - ref in the paper's ablation table (RMSE and REL)."""
    key = {"rmse": "rmse_mm", "rel": "rel"}.get(metric)
    by_row = {e["row"]: (e.get("paper") or {}) for e in summary["rows"]}
    x, y = by_row.get(row, {}).get(key), by_row.get(ref, {}).get(key)
    if key is None or x is None or y is None or x == y:
        return None
    return "lower" if x < y else "higher"


def _comparison_record(c: dict) -> dict:
    st = c["stats"]
    return {"mean": st["mean"], "n": st["n"], "seeds": c["seeds"], "differences": st["differences"],
            "std": st["std"], "ci95": st["ci95"], "p_t": st["p_t"], "p_sign_flip": st["p_sign_flip"],
            "p_holm": c["p_holm"], "expected": c.get("expected"), "verdict": c["verdict"],
            "detectable": st["detectable"], "seeds_needed": st["seeds_needed"]}


def rescore(summary: dict) -> dict:
    """summary with diff_to_reference (every row's paired difference to the reference row, per
    protocol and metric; Holm over each protocol's table) and claims (the paper's, Holm over
    the claims) computed from its cells. Needs only summary["cells"], "rows" and "baselines":
    a results.json of an earlier tofjax re-scores without retraining."""
    from tofjax.studies import paired as paired_stats

    ref = summary["reference_row"]
    for p in {p for e in summary["rows"] for p in e["protocols"]}:
        family = []
        for e in summary["rows"]:
            if e["row"] == ref or p not in e["protocols"]:
                continue
            for m, _, _ in TABLE_METRICS:
                a, b, seeds = _pairs(cell_values(summary, e["row"], p, m), cell_values(summary, ref, p, m))
                family.append({"row": e["row"], "metric": m, "a": a, "b": b, "seeds": seeds,
                               "expected": _paper_direction(summary, e["row"], ref, m)})
        done = paired_stats.compare_family(family)
        for e in summary["rows"]:
            if p in e["protocols"]:
                e.setdefault("diff_to_reference", {})[p] = {m: None for m, _, _ in TABLE_METRICS}
        by_row = {e["row"]: e for e in summary["rows"]}
        for c in done:
            by_row[c["row"]]["diff_to_reference"][p][c["metric"]] = _comparison_record(c)
    summary["claims"] = paper_checks(summary)
    _rescore_external(summary)
    return summary


# The SLAM table's protocols are scored on the same checkpoints as this one (the paper's ORB-SLAM3).
SLAM_REFERENCE = "tof_visual"


def paired_differences(protocols: dict, reference: str, num_seeds: int, metric: str = "rmse") -> dict:
    """{protocol: [per-seed metric minus the reference protocol's]} for a row's protocols scored
    on the same checkpoints (one per seed), so each difference is paired: a sign shared by every
    seed is an effect of the inputs even where the seed spread of the metric itself is larger.
    A protocol is left out where it or the reference lacks a finite score for any of the
    `num_seeds` seeds (_stats drops those, so the pairs would shift)."""
    ref = protocols.get(reference)
    if ref is None or len(ref[metric]["values"]) != num_seeds:
        return {}
    return {p: [x - y for x, y in zip(stats[metric]["values"], ref[metric]["values"])]
            for p, stats in protocols.items()
            if p != reference and len(stats[metric]["values"]) == num_seeds}


# -- the paper's claims (tofjax.studies.paper.PAIRS), checked on the table --


def paper_checks(summary: dict, protocol: str = "tof_visual", metric: str = "rmse") -> list[dict]:
    """The paper's claims on `protocol`'s RMSE, each a paired comparison over seeds (Holm over
    all of them): [{"claim", "holds" (on the means, in the claim's direction), "mean", "ci95",
    "p_t", "p_sign_flip", "p_holm", "verdict", "detectable", "seeds_needed", "detail"}] for the
    claims whose rows were run.

    "F has the lowest RMSE" is tested as F against the best other row; "SPN helps more with MXCA
    and 3D" as the per-seed (C - F) - (A - B); "F beats a fill" as F against the fill's score on
    the same inputs."""
    from tofjax.studies import paired as paired_stats
    from tofjax.studies.paper import PAIRS

    values = {e["row"]: cell_values(summary, e["row"], protocol, metric)
              for e in summary["rows"] if protocol in e["protocols"]}
    values = {r: v for r, v in values.items() if v}
    if not values:
        return []
    means = {r: float(np.mean(list(v.values()))) for r, v in values.items()}
    family = []

    def claim(text, a_vals, b_vals, expected, detail_rows, expected_by="the paper's"):
        a, b, seeds = _pairs(a_vals, b_vals)
        family.append({"claim": text, "a": a, "b": b, "seeds": seeds, "expected": expected,
                       "expected_by": expected_by, "rows": detail_rows})

    if "F" in values and len(values) > 1:
        best_other = min((r for r in values if r != "F"), key=means.get)
        claim(f"F has the lowest RMSE of all rows (F against the best other row, {best_other})",
              values["F"], values[best_other], "lower", ("F", best_other))
    for text, better, worse in PAIRS:
        if better in values and worse in values:
            claim(text, values[better], values[worse], "lower", (better, worse))
    if all(r in values for r in "ABCF"):
        seeds = sorted(set.intersection(*(set(values[r]) for r in "ABCF")))
        gain_full = {s: values["C"][s] - values["F"][s] for s in seeds}
        gain_plain = {s: values["A"][s] - values["B"][s] for s in seeds}
        claim("SPN helps more with MXCA and 3D (C - F larger than A - B)", gain_full, gain_plain,
              "higher", ("C - F", "A - B"))
    if "F" in values:
        for method in sorted(summary["baselines"].get(protocol, {})):
            fill = cell_values(summary, "F", protocol, metric, method)
            claim(f"F beats {method} fill", values["F"], fill, "lower", ("F", f"{method} fill"),
                  expected_by="the study's criterion")
    out = []
    for c in paired_stats.compare_family(family):
        rec = _comparison_record(c)
        holds = rec["mean"] is not None and ((rec["mean"] < 0) == (c["expected"] == "lower")) and rec["mean"] != 0
        a_name, b_name = (f"({r})" if " " in r and " fill" not in r else r for r in c["rows"])
        out.append({"claim": c["claim"], "holds": holds, **rec,
                    "detail": f"{a_name} - {b_name} = {rec['mean'] * 1000:+.1f} mm" if rec["mean"] is not None
                    else "no common seeds"})
    return out


# -- the paper's numbers (tofjax.studies.paper) --

def paper_tables(config) -> dict:
    """{"ablation": {row: {"rmse_mm", "rel", ...}}, "slam": {label: {"protocol", "rmse_mm",
    "mae_mm"}}}: the numbers packaged in tofjax.studies.paper, or those of config.paper_tables,
    a file laid out as PAPER_TABLES.md ("" = the packaged ones); {} and a warning if it is missing."""
    from tofjax.studies import paper

    path = config.get("paper_tables", "")
    if not path:
        return paper.tables()
    if not os.path.exists(path):
        print(f"tofjax sweep: warning: {path}: not found; the paper's columns stay empty", file=sys.stderr)
        return {}
    out = paper.read_tables(path)
    if len(out["ablation"]) < 7:
        print(f"tofjax sweep: warning: {path}: found the paper's numbers for rows "
              f"{sorted(out['ablation'])} only", file=sys.stderr)
    return out


# -- writing --

def _fmt(stats: dict | None, factor: float, digits: int) -> str:
    if not stats or stats["mean"] is None:
        return "-"
    if stats["std"] is None:
        return f"{stats['mean'] * factor:.{digits}f} ({stats['n']} seed)"
    return f"{stats['mean'] * factor:.{digits}f} ± {stats['std'] * factor:.{digits}f}"


def _fmt_diff(diff: dict | None, factor: float, digits: int) -> str:
    """Mean paired difference and its 95 % CI, e.g. "-134.2 [-210.5, -57.9]"."""
    if not diff or diff["mean"] is None:
        return "-"
    text = f"{diff['mean'] * factor:+.{digits}f}"
    if diff.get("ci95"):
        lo, hi = diff["ci95"]
        text += f" [{lo * factor:+.{digits}f}, {hi * factor:+.{digits}f}]"
    return text


def _fmt_p(p: float | None) -> str:
    return "-" if p is None else f"{p:.3g}"


def _fmt_amount(x: float | None, factor: float, digits: int) -> str:
    return "-" if x is None else f"{x * factor:.{digits}f}"


def _comparison_cells(c: dict, factor: float, digits: int) -> str:
    """The columns every paired comparison shows (markdown), after its label."""
    return (f"{_fmt_diff(c, factor, digits)} | {_fmt_p(c['p_t'])} | {_fmt_p(c['p_sign_flip'])} | "
            f"{_fmt_p(c['p_holm'])} | {c['verdict']} | {_fmt_amount(c['detectable'], factor, digits)} | "
            f"{c['seeds_needed'] if c['seeds_needed'] is not None else '-'}")


COMPARISON_HEADER = ("mean difference [95 % CI] | p, paired t | p, sign flip (exact) | p, Holm | verdict | "
                     "smallest detectable | seeds to detect it")


def _fmt_per_seed(paired: dict, protocol: str) -> str:
    """A protocol's paired RMSE differences to SLAM_REFERENCE in mm, e.g. "+126.0, +105.2, +128.4"."""
    if protocol == SLAM_REFERENCE:
        return "-"
    return ", ".join(f"{d * 1000:+.1f}" for d in paired[protocol]) if protocol in paired else "?"


def _switches(sw: dict) -> tuple[str, str, str]:
    yes = lambda flag: "yes" if flag else "-"  # noqa: E731
    three_d = yes(sw["use_branch3d"])
    if sw["use_branch3d"] and sw["branch3d_interaction"] != "jpp":
        three_d = sw["branch3d_interaction"].replace("_", "-")
    return yes(sw["use_dyspn"]), yes(sw["use_stage0_lgfi"]), three_d


DIGITS = {"rmse": 1, "mae": 1, "rel": 4}


def markdown(summary: dict) -> str:
    ref = summary["reference_row"]
    n = len(summary["seeds"])
    lines = [f"# Sweep `{summary['name']}`: {len(summary['rows'])} rows x {n} seeds", "",
             f"Command: `{summary.get('command') or '(not recorded)'}`", "", provenance_line(summary), ""]
    protocols = []
    for e in summary["rows"]:
        protocols += [p for p in e["protocols"] if p not in protocols]
    main = [p for p in protocols if all(p in e["protocols"] for e in summary["rows"])]
    for p in main:
        lines += [f"## Protocol `{p}`", "",
                  "| row | SPN | MXCA | 3D | RMSE (mm) | Δ RMSE vs " + ref + " | MAE (mm) | REL | Δ REL vs " + ref
                  + " | params | GFLOPs 640x480 | train s / seed | paper RMSE | paper REL |",
                  "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for e in summary["rows"]:
            st, diff = e["protocols"][p], e.get("diff_to_reference", {}).get(p) or {}
            spn, mxca, three_d = _switches(e["switches"])
            pap = e.get("paper") or {}
            lines.append(
                f"| {e['row']} | {spn} | {mxca} | {three_d} | {_fmt(st['rmse'], 1000, 1)} | "
                f"{_fmt_diff(diff.get('rmse'), 1000, 1) if e['row'] != ref else '-'} | {_fmt(st['mae'], 1000, 1)} | "
                f"{_fmt(st['rel'], 1, 4)} | {_fmt_diff(diff.get('rel'), 1, 4) if e['row'] != ref else '-'} | "
                f"{e['parameters']:,} | {e['gflops_paper_convention']:.2f} | "
                f"{_fmt(e['train_seconds'], 1, 0)} | {pap.get('rmse_mm', '-') or '-'} | {pap.get('rel') or '-'} |")
        for method, scores in sorted(summary["baselines"].get(p, {}).items()):
            lines.append(f"| {method} fill | | | | {scores['rmse'] * 1000:.1f} | | {scores['mae'] * 1000:.1f} | "
                         f"{scores['rel']:.4f} | | | | | | |")
        lines.append("")
        lines += [f"Differences to row {ref}, paired by seed (protocol `{p}`; Holm over the "
                  f"{sum(1 for e in summary['rows'] for m, _, _ in TABLE_METRICS if (e.get('diff_to_reference', {}).get(p) or {}).get(m))}"
                  " comparisons of this table; RMSE and MAE in mm):", "",
                  f"| row | metric | {COMPARISON_HEADER} |", "|---|---|---:|---:|---:|---:|---|---:|---:|"]
        for e in summary["rows"]:
            for m, _, factor in TABLE_METRICS:
                c = (e.get("diff_to_reference", {}).get(p) or {}).get(m)
                if c:
                    lines.append(f"| {e['row']} | {m.upper()} | {_comparison_cells(c, factor, DIGITS[m])} |")
        lines.append("")
    val_protocols = [p for p in main if all(p in (e.get("validation") or {}) for e in summary["rows"])]
    for p in val_protocols:
        lines += [f"## Validation split, protocol `{p}` (what a study decides on)", "",
                  "| row | RMSE (mm) | MAE (mm) | REL |", "|---|---:|---:|---:|"]
        for e in summary["rows"]:
            v = e["validation"][p]
            lines.append(f"| {e['row']} | {_fmt(v['rmse'], 1000, 1)} | {_fmt(v['mae'], 1000, 1)} | "
                         f"{_fmt(v['rel'], 1, 4)} |")
        lines.append("")
    lines += [f"Mean ± standard deviation over the {n} seeds {summary['seeds']}. Δ: the mean over seeds "
              f"of the row's score minus row {ref}'s under the same seed (a seed gives every row the "
              "same data order, so the cells are paired), with its 95 % confidence interval (t, n - 1 "
              "degrees of freedom). p: paired t-test, exact sign-flip permutation test (2^n sign "
              "patterns; with 3 seeds its smallest value is 0.25), and the paired t p adjusted by "
              "Holm's method over the table's comparisons. The verdict follows from the Holm p at "
              "5 % family-wise and, where the paper's table gives the direction (RMSE, REL), says "
              "whether the data go with it or against it. Smallest detectable: the true difference a "
              "paired t-test on these seeds finds with 80 % power at 5 % (two-sided, one comparison), "
              "at the observed paired spread; seeds to detect it: how many seeds that test would need "
              "for the observed mean difference. "
              "GFLOPs in the paper's convention at 640x480 with 2000 points (tofjax.models.flops), whatever "
              "size was trained. Train s / seed: wall time of training; with seeds side by side the "
              "group's time divided by its seeds. Paper: PAPER_TABLES.md (LASER-ToF, 640x480, "
              "ToF&Visual input), not comparable in absolute value with a synthetic run.", ""]
    for ext in summary.get("external_rows") or []:
        row = ext["paired_with"]
        if not ext.get("comparison"):  # its row was not run here
            continue
        lines += [f"## {ext['name']} beside row {row}, paired by seed", "",
                  f"From `{ext['file']}`{': ' + ext['source'] if ext.get('source') else ''}. Differences are "
                  f"theirs minus tofjax's row {row} under the same seed (the same batches); Holm over the "
                  f"{sum(len(v) for v in ext.get('comparison', {}).values())} comparisons. RMSE and MAE in mm.", "",
                  f"| protocol | metric | theirs | tofjax {row} | {COMPARISON_HEADER} |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---|---:|---:|"]
        for p, by_metric in ext.get("comparison", {}).items():
            for m, _, factor in TABLE_METRICS:
                c = by_metric.get(m)
                if c is None:
                    continue
                theirs = _stats([ext["scores"][p][str(s)][m] for s in c["seeds"]])
                mine = _stats([cell_values(summary, row, p, m)[s] for s in c["seeds"]])
                lines.append(f"| {p} | {m.upper()} | {_fmt(theirs, factor, DIGITS[m])} | {_fmt(mine, factor, DIGITS[m])} | "
                             f"{_comparison_cells(c, factor, DIGITS[m])} |")
        lines.append("")
    checks = summary.get("claims")
    if checks is None:
        checks = paper_checks(summary)
    if checks:
        lines += ["## The paper's claims on this table (protocol `tof_visual`, RMSE in mm)", "",
                  f"Each claim is a paired comparison over seeds; Holm over the {len(checks)} claims.", "",
                  f"| claim | holds on the means | {COMPARISON_HEADER} |",
                  "|---|---|---:|---:|---:|---:|---|---:|---:|"]
        for c in checks:
            lines.append(f"| {c['claim']} | {'yes' if c['holds'] else 'no'} | {_comparison_cells(c, 1000, 1)} |")
        lines.append("")
    for row, stats in summary["slam"].items():
        paired = summary.get("slam_paired", {}).get(row, {})
        lines += [f"## SLAM table, row {row} (zero-shot, one checkpoint per seed)", "",
                  f"| paper's SLAM / behaviour | protocol | RMSE (mm) | Δ RMSE vs {SLAM_REFERENCE}, each seed "
                  "| MAE (mm) | REL | paper RMSE | paper MAE |",
                  "|---|---|---:|---:|---:|---:|---:|---:|"]
        shown = set()
        for label, pap in summary["paper_slam"].items():
            p = pap["protocol"]
            if p is None:
                lines.append(f"| {label} | (none: SuperPoint needs learned weights, not available offline) "
                             f"| - | - | - | - | {pap['rmse_mm']} | {pap['mae_mm']} |")
                continue
            if p in stats:
                shown.add(p)
                lines.append(f"| {label} | {p} | {_fmt(stats[p]['rmse'], 1000, 1)} | {_fmt_per_seed(paired, p)} | "
                             f"{_fmt(stats[p]['mae'], 1000, 1)} | {_fmt(stats[p]['rel'], 1, 4)} | "
                             f"{pap['rmse_mm']} | {pap['mae_mm']} |")
        for p, st in stats.items():
            if p not in shown:
                lines.append(f"| - | {p} | {_fmt(st['rmse'], 1000, 1)} | {_fmt_per_seed(paired, p)} | "
                             f"{_fmt(st['mae'], 1000, 1)} | "
                             f"{_fmt(st['rel'], 1, 4)} | - | - |")
        lines += ["", f"Δ each seed: that seed's checkpoint under the protocol minus the same checkpoint "
                  f"under `{SLAM_REFERENCE}` (seeds {summary['seeds']} in order), a paired difference: a "
                  "sign shared by every seed is an effect of the input points, even where the seed "
                  "spread of the RMSE is larger.", ""]
    return "\n".join(lines)


def provenance_line(summary: dict) -> str:
    """Where the cells ran, in one paragraph: commits (dirty or not), libraries, XLA flags,
    devices, processes, CPUs, each with how many training and evaluation calls had it."""
    records = []
    for c in summary.get("cells", []):
        prov = c.get("provenance") or {}
        records += list(prov.get("train") or []) + ([prov["evaluate"]] if prov.get("evaluate") else [])
    if not records:
        return "Provenance: not recorded (cells written before tofjax recorded it)."

    def count(describe) -> str:
        seen: dict = {}
        for r in records:
            seen[describe(r)] = seen.get(describe(r), 0) + 1
        return "; ".join(f"{k} ({v})" for k, v in sorted(seen.items(), key=lambda kv: -kv[1]))

    def commit(r):
        git = r.get("git") or {}
        return (git.get("commit") or "no git")[:10] + (" dirty" if git.get("dirty") else "")

    def libraries(r):
        return ", ".join(f"{k} {r['libraries'].get(k)}" for k in ("jax", "flax", "optax"))

    def devices(r):
        return f"{r['device_count']} x {r['device_kind']}"

    return (f"Provenance ({len(records)} training and evaluation calls over {len(summary.get('cells', []))} "
            f"cells): commits {count(commit)}; {count(libraries)}; XLA_FLAGS {count(lambda r: repr(r['xla_flags']))}; "
            f"devices {count(devices)}; processes {count(lambda r: r['process_count'])}; "
            f"CPU {count(lambda r: r['cpu'])}.")


def write_csv(path: str, summary: dict) -> None:
    ref = summary["reference_row"]
    header = ["row", "protocol", "use_dyspn", "use_stage0_lgfi", "use_branch3d", "branch3d_interaction", "seeds"]
    for m, _, _ in TABLE_METRICS:
        header += [f"{m}_mean", f"{m}_std", f"{m}_diff_to_{ref}", f"{m}_diff_ci95_low", f"{m}_diff_ci95_high",
                   f"{m}_diff_p_t", f"{m}_diff_p_sign_flip", f"{m}_diff_p_holm", f"{m}_diff_verdict"]
    header += ["parameters", "gflops_640x480", "train_seconds_mean", "paper_rmse_mm", "paper_rel"]
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(header)
        for e in summary["rows"]:
            sw = e["switches"]
            for p, st in e["protocols"].items():
                diff = e.get("diff_to_reference", {}).get(p) or {}
                out = [e["row"], p, sw["use_dyspn"], sw["use_stage0_lgfi"], sw["use_branch3d"],
                       sw["branch3d_interaction"], st["rmse"]["n"]]
                for m, _, factor in TABLE_METRICS:
                    d = diff.get(m)
                    ci = (d or {}).get("ci95") or (None, None)
                    out += [_scaled(st[m]["mean"], factor), _scaled(st[m]["std"], factor),
                            _scaled(d["mean"], factor) if d else "", _scaled(ci[0], factor), _scaled(ci[1], factor)]
                    out += [("" if d is None or d[f] is None else d[f]) for f in ("p_t", "p_sign_flip", "p_holm")]
                    out += [d["verdict"] if d else ""]
                pap = e.get("paper") or {}
                out += [e["parameters"], round(e["gflops_paper_convention"], 3),
                        _scaled(e["train_seconds"]["mean"], 1.0), pap.get("rmse_mm", ""), pap.get("rel") or ""]
                w.writerow(out)


def _scaled(value, factor):
    return "" if value is None else round(value * factor, 6)


def bar_chart(path: str, summary: dict) -> None:
    """RMSE per row (mean, error bar = std over seeds), one bar per protocol, nearest/IDW as lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summary["rows"]
    protocols = [p for p in rows[0]["protocols"] if all(p in e["protocols"] for e in rows)]
    width = 0.8 / max(len(protocols), 1)
    fig, ax = plt.subplots(figsize=(1.3 * len(rows) + 4.5, 4.2))
    x = np.arange(len(rows))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, p in enumerate(protocols):
        means = [(e["protocols"][p]["rmse"]["mean"] or np.nan) * 1000 for e in rows]
        stds = [(e["protocols"][p]["rmse"]["std"] or 0.0) * 1000 for e in rows]
        ax.bar(x + (j - (len(protocols) - 1) / 2) * width, means, width, yerr=stds, capsize=3,
               label=f"model, {p}", color=colours[j % len(colours)])
        for k, (method, scores) in enumerate(sorted(summary["baselines"].get(p, {}).items())):
            ax.axhline(scores["rmse"] * 1000, color=colours[j % len(colours)], lw=1,
                       ls=("--", ":", "-.")[k % 3], label=f"{method} fill, {p}")
    ax.set_xticks(x, [e["row"].replace("_", "\n") for e in rows])
    ax.set_ylabel("RMSE (mm)")
    ax.set_title(f"{summary['name']}: mean ± std over seeds {summary['seeds']}")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside, never over a bar
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_results(workdir: str, summary: dict) -> dict:
    """results.{json,csv,md,png}, each written aside and renamed into place (two workers
    finishing together never leave a half-written file)."""
    paths = {ext: os.path.join(workdir, f"results.{ext}") for ext in ("json", "csv", "md", "png")}
    _write_json(paths["json"], summary)
    tag = f".tmp{os.getpid()}"
    write_csv(paths["csv"] + tag, summary)
    with open(paths["md"] + tag, "w", encoding="utf-8") as f:
        f.write(markdown(summary) + "\n")
    bar_chart(paths["png"] + tag + ".png", summary)
    os.replace(paths["csv"] + tag, paths["csv"])
    os.replace(paths["md"] + tag, paths["md"])
    os.replace(paths["png"] + tag + ".png", paths["png"])
    return paths
