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

import json
import math
import os
import time
from typing import Callable

import ml_collections

from tofjax.errors import ConfigError, UsageError
from tofjax.seeding import SEED_SOURCES
from tofjax.studies import paper, tables
from tofjax.studies.tables import write_json as _write_json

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
    vary = config.get("vary", "all")
    if vary != "all":  # the seed moves one source of randomness (or none); the others stay fixed
        fixed = int(config.get("fixed_seed", 0))
        for source in SEED_SOURCES:
            c.seed_sources[source] = int(seed) if source == vary else fixed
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


def _read_json(path: str, default=None):
    if not os.path.exists(path):
        return default
    with open(path, encoding="utf-8") as f:
        return json.load(f)


# -- one cell: train, evaluate --

def train_cell(config, workdir: str, progress: bool, hosts: list[str] | None = None) -> float:
    """Train (or resume) one cell alone, in this process or together with the other processes of
    a multi-process worker (jax.distributed: every one of them calls this); returns this call's
    wall seconds, also accumulated in WORKDIR/sweep_train_time.json (an interrupted process loses
    the part it did not record). hosts: the worker's processes' hosts, for the record."""
    from tofjax.evaluation.evaluate import Evaluator
    from tofjax.training import train

    start = time.perf_counter()
    try:
        train.train_and_evaluate(config, workdir, progress=progress, make_evaluator=Evaluator)
    finally:  # a stopped cell (SIGTERM) keeps the time it trained
        seconds = time.perf_counter() - start
        _add_train_time(workdir, seconds, "alone", hosts=hosts)
    return seconds


def _add_train_time(workdir: str, seconds: float, how: str, group: list | None = None,
                    hosts: list[str] | None = None) -> None:
    """Accumulate a training call's wall time, and record where it ran (one provenance record per
    call: a cell resumed elsewhere lists both). Process 0 of a worker's processes writes it."""
    from tofjax import parallel
    from tofjax.studies.provenance import provenance

    if not parallel.is_primary():
        return
    path = os.path.join(workdir, TRAIN_TIME_FILE)
    old = _read_json(path, {"seconds": 0.0})
    _write_json(path, {"seconds": float(old["seconds"]) + float(seconds), "how": how, "group": group,
                       "provenance": list(old.get("provenance", [])) + [{**provenance(hosts), "seconds": float(seconds)}]})


def evaluate_cell(workdir: str, config, protocols, sweep_config, split: str | None = None,
                  data_root: str | None = None, per_sample: dict | None = None, weights: str = "model") -> dict:
    """Scores of the cell's final checkpoint on `split` (default sweep_config.eval_split) of
    `data_root` (default the cell's dataset): {protocol: {method: {metric: value}}} (internal
    units: metres, REL as a fraction). per_sample, a dict: filled with the model's score of every
    record, {protocol: {metric: [value or None, ...]}} in the split's order. weights: "model" or
    "ema" (the moving average of a cell trained with train.ema_decay > 0)."""
    from tofjax.evaluation import evaluate

    methods = ("model",) + tuple(parse_list(sweep_config.baselines, "baselines"))
    summary = evaluate.evaluate_workdir(workdir, split=split or sweep_config.eval_split, protocols=protocols,
                                        checkpoint="latest", methods=methods, data_root=data_root or None,
                                        max_batches=sweep_config.eval_max_batches, num_panels=0,
                                        progress=False, keep_samples=per_sample is not None, weights=weights)
    if per_sample is not None:
        per_sample.update({p: item["results"]["model"]["per_sample"] for p, item in summary.items()})
    return {p: {m: {k: float(v) for k, v in r["metrics"].items()} for m, r in item["results"].items()}
            for p, item in summary.items()}


# -- the sweep --

def write_missing_data(config) -> None:
    """Write config.train.data.root from config.make_data (a DatasetSpec) if the folder is missing
    and config.write_missing_data; an existing dataset is used as it is."""
    from tofjax.data.synthetic_dataset import DatasetSpec, write_dataset

    root = config.train.data.root
    if os.path.isdir(root) or not config.get("write_missing_data", True):
        return  # without data, check_inputs says why
    fields = config.make_data.to_dict()
    unknown = sorted(set(fields) - set(DatasetSpec.__dataclass_fields__))
    if unknown:
        raise ConfigError(f"config.make_data.{unknown[0]}: not a field of tofjax.data.synthetic_dataset.DatasetSpec")
    spec = DatasetSpec(**fields)
    try:
        spec.check()
    except ConfigError as e:
        raise ConfigError(f"config.make_data: {e}") from None
    print(f"tofjax sweep: {root} does not exist: writing config.make_data's dataset there", flush=True)
    try:
        split = write_dataset(root, spec, progress=False)
    except (OSError, UsageError):
        if not os.path.isdir(root):
            raise
        # Another worker's copy was renamed into place first; the same spec writes the same files.
        print(f"tofjax sweep: another worker wrote {root} meanwhile: using that one", flush=True)
        return
    print(f"tofjax sweep: wrote {spec.sequences} sequences x {spec.frames} frames to {root} (train "
          f"{len(split['train'])}, val {len(split['val'])}, test {len(split['test'])} frames)", flush=True)


def check_inputs(config, rows) -> None:
    """Before any training: every protocol's inputs exist (one-line DataError otherwise)."""
    from tofjax.data import loaders
    from tofjax.errors import DataError

    check_seed_design(config)
    weight_list(config)
    train_cfg = config.train
    if not os.path.isdir(train_cfg.data.root):
        raise DataError(f"config.train.data.root={train_cfg.data.root!r}: no such folder "
                        "(write one with `tofjax make-data`)")
    eval_cfg = ml_collections.ConfigDict(train_cfg.to_dict())
    if config.get("eval_data_root", ""):
        if not os.path.isdir(config.eval_data_root):
            raise DataError(f"config.eval_data_root={config.eval_data_root!r}: no such folder")
        eval_cfg.data.root = config.eval_data_root
    needed = sorted({p for r in rows for p in protocols_of(config, r)})
    for p in needed:
        reason = loaders.missing_inputs(eval_cfg, config.eval_split, p)
        if reason:
            raise DataError(f"protocol {p}: {reason}")


def weight_list(config) -> list[str]:
    """config.weights: the weights scored, "model" and / or "ema" (the first fills the tables)."""
    from tofjax.inference import WEIGHTS

    ws = parse_list(config.get("weights", "model"), "weights")
    if not ws or len(set(ws)) != len(ws) or any(w not in WEIGHTS for w in ws):
        raise ConfigError(f"config.weights={config.get('weights')!r}: a comma list of {', '.join(WEIGHTS)}")
    if "ema" in ws and not float(config.train.get("ema_decay", 0.0)) > 0:
        raise ConfigError("config.weights names ema: train with --config.train.ema_decay > 0 (e.g. 0.99)")
    return ws


def check_seed_design(config) -> None:
    """config.vary names a source of tofjax.seeding (or "all" / "none"); one-line ConfigError."""
    vary = config.get("vary", "all")
    if vary not in ("all", "none", *SEED_SOURCES):
        raise ConfigError(f"config.vary={vary!r}: use all, none, or one of {', '.join(SEED_SOURCES)}")
    if vary != "all" and int(config.get("seeds_in_parallel", 1)) > 1:
        raise ConfigError(f"config.vary={vary!r} with seeds_in_parallel > 1: seeds side by side share "
                          "the first seed's data; train one seed at a time")
    if vary != "all" and int(config.get("fixed_seed", 0)) < 0:
        raise ConfigError(f"config.fixed_seed={config.fixed_seed}: a seed >= 0")
    if config.get("per_sample_scores", False) and worker_processes(config) > 1:
        raise ConfigError("config.per_sample_scores: per-record scores need one process per worker "
                          "(config.processes_per_worker = 1)")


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


def worker_processes(config) -> int:
    """The processes of one worker, which train each of its cells together (jax.distributed):
    config.processes_per_worker for the local launcher; a SLURM job's slurm.nodes x
    slurm.tasks_per_node tasks (processes_per_worker, when not 1, must say the same)."""
    p = int(config.get("processes_per_worker", 1))
    if p < 1:
        raise ConfigError(f"config.processes_per_worker={p}: must be >= 1")
    if config.get("launcher", "none") == "slurm":
        sl = config.get("slurm", ml_collections.ConfigDict())
        tasks = int(sl.get("nodes", 1)) * int(sl.get("tasks_per_node", 1))
        if p not in (1, tasks):
            raise ConfigError(f"config.processes_per_worker={p}: a SLURM worker's processes are its "
                              f"config.slurm.nodes x tasks_per_node = {tasks} tasks; set those")
        return tasks
    return p


def _check_seeds_in_parallel(k: int, processes: int) -> None:
    if k < 1:
        raise ConfigError(f"config.seeds_in_parallel={k}: must be >= 1")
    if k > 1 and processes > 1:
        raise ConfigError(f"config.seeds_in_parallel={k} with a worker of {processes} processes: seeds side by "
                          "side train in one process; use seeds_in_parallel=1 or one process per worker")


def launch_workers(config, workdir: str, *, say=None, command: str = "", prepare_data=None) -> dict:
    """config.workers jobs running this sweep (launcher "none") over `workdir`, through submitit:
    local processes ("local") or SLURM jobs ("slurm", config.slurm's fields); waits for them,
    then writes the tables from the cells. A worker of several processes (worker_processes) is
    one job of that many tasks, joined by jax.distributed: on 127.0.0.1 at a port chosen here
    (local), or where JAX finds the SLURM job's. Job logs: WORKDIR/_workers/. A worker's error
    is raised here (one line)."""
    say = say or (lambda line: print(line, flush=True))
    n = int(config.get("workers", 1))
    if n < 1:
        raise ConfigError(f"config.workers={n}: must be >= 1")
    tasks = worker_processes(config)
    _check_seeds_in_parallel(int(config.seeds_in_parallel), tasks)  # before any job starts
    _check_and_prepare(config, workdir, prepare_data)  # once, before any worker starts
    worker_config = ml_collections.ConfigDict(config.to_dict())
    worker_config.launcher = "none"
    _share_compilation_cache()
    import submitit  # after the checks: its import sets up logging to the stderr of the moment

    folder = os.path.join(workdir, WORKERS_FOLDER)
    executor = submitit.AutoExecutor(folder=folder, cluster="local" if config.launcher == "local" else "slurm")
    sl = config.get("slurm", ml_collections.ConfigDict())
    params = {"timeout_min": int(sl.get("timeout_min", 24 * 60)), "name": f"tofjax-sweep-{config.name}"}
    if config.launcher == "local":
        params["tasks_per_node"] = tasks
    else:
        params.update(slurm_partition=sl.get("partition") or None, cpus_per_task=int(sl.get("cpus_per_task", 2)),
                      mem_gb=float(sl.get("mem_gb", 24)), gpus_per_node=int(sl.get("gpus_per_node", 0)),
                      nodes=int(sl.get("nodes", 1)), tasks_per_node=int(sl.get("tasks_per_node", 1)),
                      slurm_additional_parameters=dict(sl.get("additional_parameters", {}) or {}))
        params = {k: v for k, v in params.items() if v is not None}
    executor.update_parameters(**params)
    # Local workers of several processes meet at a coordinator on this machine, one port each.
    coordinators = [f"127.0.0.1:{_free_port()}" if tasks > 1 and config.launcher == "local" else None
                    for _ in range(n)]
    jobs = [executor.submit(_worker, worker_config.to_json_best_effort(), os.path.abspath(workdir), address)
            for address in coordinators]
    each = f" of {tasks} processes each" if tasks > 1 else ""
    say(f"tofjax sweep: {n} {config.launcher} worker(s){each} started ({', '.join(str(j.job_id) for j in jobs)}); "
        f"logs in {folder}")
    for job in jobs:
        try:
            job.results()  # every task's: a multi-process worker fails when any of its processes does
        except Exception as exc:  # submitit's FailedJobError carries the worker's traceback
            last = [ln for ln in str(exc).strip().splitlines() if ln.strip()][-1:] or [type(exc).__name__]
            raise ConfigError(f"sweep worker {job.job_id} failed: {last[0][:300]} (log: {folder})") from None
    return _run_sweep(config, workdir, say=say, progress=False, command=command, prepare_data=None,
                      collect_only=True)


def _worker(config_json: str, workdir: str, coordinator: str | None = None) -> dict:
    """One worker of launch_workers (one submitit task of it): the sweep's cells it can claim,
    then the tables if it finished last. Returns {"missing": [...]} or {"done": n}.

    A job of several tasks is one worker of several processes: they join through jax.distributed
    (at `coordinator`, or where JAX finds the SLURM job's) before anything touches a device, and
    a watchdog ends them all when one is lost (tofjax.training.preemption.start_peer_watchdog)."""
    import submitit

    from tofjax import cpu_flags, parallel
    from tofjax.training import preemption

    cpu_flags.apply()
    config = ml_collections.ConfigDict(json.loads(config_json))
    job = submitit.JobEnvironment()
    if job.num_tasks > 1:
        if coordinator:
            parallel.initialize(coordinator, job.num_tasks, job.global_rank)
        else:
            parallel.initialize()
        preemption.start_peer_watchdog(parallel.DEFAULT_PEER_TIMEOUT_S, "tofjax sweep worker")
    with preemption.stop_signals():
        out = _run_sweep(config, workdir, say=None, progress=False, command="(worker)", prepare_data=None,
                         collect_only=False)
    return {"missing": out["missing"]} if "missing" in out else {"done": len(out.get("cells", []))}


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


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
        from tofjax import parallel

        if parallel.is_primary():  # one writer; a worker's other processes wait for the files
            prepare_data(config)
        parallel.barrier("sweep inputs")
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
    import jax

    from tofjax import parallel

    say = (say or (lambda line: print(line, flush=True))) if parallel.is_primary() else (lambda line: None)
    k = int(config.seeds_in_parallel)
    _check_seeds_in_parallel(k, jax.process_count())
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
        if not parallel.is_primary():
            return {"cells": cells}
        return _write_summary(config, workdir, rows, seeds, results, command, say, t0)
    with _Worker(config, workdir) as worker:
        _work_on_cells(config, workdir, rows, seeds, k, results, worker, line, ran, progress, index, n)
    # Cells other workers finished meanwhile count too: the worker that finishes last writes the tables.
    if parallel.is_primary():
        _collect_finished(config, workdir, rows, seeds, results)
    missing = parallel.from_primary("missing", [(r, s) for r, s in cells if (r, s) not in results])
    if not parallel.is_primary():  # process 0 of the worker writes the tables
        return {"missing": [f"{r}/seed_{s}" for r, s in missing]} if missing else {"cells": cells}
    if missing:
        say(f"tofjax sweep: {len(missing)} of {n} cells are being worked on by other workers "
            f"({', '.join(f'{r}/seed_{s}' for r, s in missing)}); the last worker to finish writes the "
            "tables, or run this command again with --collect")
        return {"missing": [f"{r}/seed_{s}" for r, s in missing]}
    return _write_summary(config, workdir, rows, seeds, results, command, say, t0)


class _Worker:
    """This worker: its processes (one, or several that train each cell together through
    jax.distributed) and the cell claims it holds (tofjax.studies.claims), all released on exit.

    In a multi-process worker process 0 claims the cells, reads the shared workdir and writes
    cell.json; it tells the others what it found (`decide`), so every process trains and scores
    the same cells in the same order whatever other workers change in the workdir meanwhile."""

    def __init__(self, config, workdir: str):
        import socket

        from tofjax import parallel

        self.workdir = workdir
        self.stale = float(config.get("stale_lock_seconds", 120.0))
        self.beat = float(config.get("heartbeat_seconds", 10.0))
        self.held: dict = {}
        self.primary = parallel.is_primary()
        self.hosts = parallel.gather_json("hosts", socket.gethostname())

    def decide(self, name: str, compute: Callable[[], object]):
        """compute() in process 0, its result (JSON) in every process of the worker."""
        from tofjax import parallel

        return parallel.from_primary(name, compute() if self.primary else None)

    def take(self, cell) -> bool:
        return bool(self.decide(f"take {cell[0]} {cell[1]}", lambda: self._claim(cell)))

    def _claim(self, cell) -> bool:
        from tofjax.studies import claims

        if cell in self.held:
            return True
        c = claims.claim(cell_workdir(self.workdir, *cell), stale_after_s=self.stale, heartbeat_s=self.beat)
        if c is not None:
            self.held[cell] = c
        return c is not None

    def give(self, cell) -> None:
        c = self.held.pop(cell, None)  # only process 0 holds claims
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
    """Train and score every cell of `rows` x `seeds` this worker (`held`) can claim, in order."""
    from tofjax import parallel
    from tofjax.data import loaders
    from tofjax.training import preemption
    from tofjax.studies.provenance import provenance

    for row in rows:
        protocols = protocols_of(config, row)
        todo = []
        for s in seeds:
            cfg, wd = cell_config(config, row, s), cell_workdir(workdir, row, s)
            done = held.decide(f"finished {row} {s}", lambda: finished_cell(wd, cfg, protocols))
            if done is not None:
                results[(row, s)] = done
                line((row, s), "finished before, skipped")
            else:
                todo.append(s)
        # Training: alone, or in groups of k seeds side by side. A group is trained only when
        # every cell of it could be claimed.
        total = total_steps(cell_config(config, row, seeds[0])) if todo else 0
        # Every process opens the checkpoints (orbax's managers may wait for each other); process 0's view counts.
        steps = parallel.from_primary(f"trained {row}", [trained_step(cell_workdir(workdir, row, s)) for s in todo])
        untrained = [s for s, step in zip(todo, steps) if step != total]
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
            done = held.decide(f"finished {row} {s}", lambda: finished_cell(wd, cfg, protocols))  # by another worker meanwhile
            if done is not None:
                results[cell] = done
                held.give(cell)
                line(cell, "finished by another worker")
                continue
            start = time.perf_counter()
            if k == 1 and s in untrained:
                train_cell(cfg, wd, progress, hosts=held.hosts)
            trained = time.perf_counter() - start
            # Validation first: whatever a study decides is decided on these; test is scored
            # once per cell and chooses nothing (the final checkpoint, no selection).
            t_val = time.perf_counter()
            keep = bool(config.get("per_sample_scores", False))
            has_val = loaders.num_split_samples(cfg, cfg.data.val_split) > 0  # a dataset may have no val split
            by_weights = {}
            for w in weight_list(config):  # the first is the tables'; the others are kept beside
                per_sample = {"validation": {}, "results": {}} if keep else {}
                validation = (evaluate_cell(wd, cfg, validation_protocols(config), config, split=cfg.data.val_split,
                                            per_sample=per_sample.get("validation"), weights=w) if has_val else {})
                if not by_weights:
                    validated = time.perf_counter() - t_val
                    t_eval = time.perf_counter()
                scores = evaluate_cell(wd, cfg, protocols, config, data_root=config.get("eval_data_root", ""),
                                       per_sample=per_sample.get("results"), weights=w)
                by_weights[w] = {"results": scores, "validation": validation,
                                 **({"per_sample": per_sample} if keep else {})}
            first = by_weights[weight_list(config)[0]]
            scores, validation, per_sample = first["results"], first["validation"], first.get("per_sample", {})
            evaluated = time.perf_counter() - t_eval
            step = parallel.from_primary(f"step {row} {s}", trained_step(wd))
            stop = next((why for why in parallel.gather_json("stop", preemption.requested()) if why), None)
            if not held.primary:  # process 0 writes the cell; the others go on with it to the next
                results[cell] = {"row": row, "seed": s}
                if stop:
                    raise preemption.Stopped(None, stop, where=f"after cell [{index[cell]}/{n}] (row {row} seed {s})")
                continue
            timing = _read_json(os.path.join(wd, TRAIN_TIME_FILE), {})
            cell_result = {"row": row, "seed": s, "workdir": os.path.abspath(wd), "step": step,
                           "config": json.loads(cfg.to_json_best_effort()), "results": scores,
                           "train_seconds": timing.get("seconds"), "trained": timing.get("how"),
                           "group": timing.get("group"), "eval_seconds": evaluated,
                           "validation_split": cfg.data.val_split, "validation": validation,
                           "seconds": {"train": timing.get("seconds"), "validate": validated, "evaluate": evaluated},
                           **({"per_sample": per_sample} if keep else {}),
                           **({"weights": weight_list(config)[0],
                               "by_weights": {w: v for w, v in by_weights.items() if w != weight_list(config)[0]}}
                              if len(by_weights) > 1 or weight_list(config)[0] != "model" else {}),
                           "provenance": {"train": timing.get("provenance", []), "evaluate": provenance(held.hosts)}}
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
            if stop:  # a signal to any process of the worker stops all of them here
                raise preemption.Stopped(None, stop, where=f"after cell [{index[cell]}/{n}] (row {row} seed {s})")


def _write_summary(config, workdir, rows, seeds, results, command, say, t0) -> dict:
    from tofjax.studies.provenance import provenance

    summary = summarize(config, workdir, rows, seeds, results)
    summary["command"] = command
    summary["provenance"] = provenance()
    tables.write_results(workdir, summary)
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

    paper_numbers = paper.paper_tables(config)
    ref = config.reference_row if config.reference_row in rows else rows[0]
    out_rows, baselines = [], {}
    order = list(ABLATION_ROWS)
    for row in sorted(rows, key=order.index):  # the table in the paper's order, whatever order ran
        cells = [results[(row, s)] for s in seeds]
        entry = {"row": row, "switches": ABLATION_ROWS[row], **row_cost(row, workdir),
                 "seeds": seeds, "train_seconds": tables.seed_stats([c.get("train_seconds") for c in cells]),
                 "trained": sorted({c.get("trained") or "?" for c in cells}),
                 "paper": paper_numbers.get("ablation", {}).get(row, {}), "protocols": {}}
        for p in protocols_of(config, row):
            entry["protocols"][p] = {m: tables.seed_stats([c["results"][p]["model"][m] for c in cells])
                                     for m, _, _ in tables.TABLE_METRICS}
            for method, scores in cells[0]["results"][p].items():
                if method != "model":  # the same inputs for every cell: taken from the first seed
                    baselines.setdefault(p, {})[method] = {m: scores[m] for m, _, _ in tables.TABLE_METRICS}
        entry["validation"] = {p: {m: tables.seed_stats([c["validation"][p]["model"][m] for c in cells])
                                   for m, _, _ in tables.TABLE_METRICS}
                               for p in validation_protocols(config) if all(p in c.get("validation", {}) for c in cells)}
        out_rows.append(entry)
    by_row = {e["row"]: e for e in out_rows}
    slam = {row: by_row[row]["protocols"] for row in parse_list(config.slam_rows, "slam_rows") if row in by_row}
    slam_paired = {row: tables.paired_differences(stats, tables.SLAM_REFERENCE, len(seeds)) for row, stats in slam.items()}
    summary = {"name": config.name, "reference_row": ref, "rows": out_rows, "baselines": baselines,
               "slam": slam, "slam_paired": slam_paired, "paper_slam": paper_numbers.get("slam", {}), "seeds": seeds,
               "sweep_config": json.loads(config.to_json_best_effort()),
               "cells": [results[(r, s)] for r in sorted(rows, key=order.index) for s in seeds],
               "external_rows": external_rows(config)}
    return rescore(summary)


def rescore(summary: dict) -> dict:
    """The study's re-score: tofjax.studies.tables.rescore with the paper's claims."""
    return tables.rescore(summary, claims=paper.paper_checks)


def external_rows(config) -> list[dict]:
    """The loaded external result files of config.external_rows (a comma list; "" for none)."""
    return [tables.load_external_row(tables.resolve_external(p)) for p in parse_list(config.get("external_rows", ""), "external_rows")]
