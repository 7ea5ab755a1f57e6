"""Evaluation under the paper's protocols, for the network and the classical baselines alike.

Protocols: "tof" (ToF depth only), "tof_visual" (ToF + all visual-SLAM points: the default SLAM,
Oriented-FAST keypoints and a bundle-adjusted map), the SLAM degradation rows "slam50", "slam20",
"slam0" (ToF + 50 / 20 / 0 % of the visual points), and the other SLAMs of the paper's SLAM table,
"shi_tomasi" (VINS-Mono-like keypoints) and "no_ba" (no backend optimisation), which read the maps
`tofjax make-data --slam_variants shi_tomasi,no_ba` writes (tofjax.data.slam_sim.SLAM_VARIANTS).
SuperPoint-SLAM has no protocol: its learned detector needs weights not available offline.
`Evaluator.run` makes one pass over a split and scores every method on the same batches with the
same metric code; `evaluate_workdir` restores a checkpoint and writes the report.
"""

from __future__ import annotations

import functools
import os
from typing import Callable, Sequence

import jax
import ml_collections
import numpy as np
from tqdm.auto import tqdm

from tofjax import baselines, checkpointing, metrics, parallel
from tofjax.builders import abstract_train_state, build_model, data_source_kwargs, default_loader_fn
from tofjax.errors import ConfigError
from tofjax.logging_utils import compiling

# protocol -> (loader input_mode, visual_keep_fraction)
PROTOCOLS = {
    "tof": ("tof", 1.0),
    "tof_visual": ("tof_visual", 1.0),
    "slam50": ("tof_visual", 0.5),
    "slam20": ("tof_visual", 0.2),
    "slam0": ("tof_visual", 0.0),
    "shi_tomasi": ("tof_visual", 1.0),
    "no_ba": ("tof_visual", 1.0),
}
# Protocols that read their ToF&Visual maps from another folder than sparse_visual/.
PROTOCOL_VISUAL_FOLDERS = {"shi_tomasi": "sparse_visual_shi_tomasi", "no_ba": "sparse_visual_no_ba"}


# The evaluation inputs (point subsample, kept SLAM points) are drawn with this fixed seed, not the
# training seed, so that models trained with different seeds are scored on the same inputs.
EVAL_SEED = 0


def eval_step(variables: dict, batch: dict, *, model, max_depth: float) -> dict:
    """Inference + metrics. Returns pred (B,H,W,1), per-sample metrics {name: (B,)} and the
    REL-by-range sums/counts (B, nbins) of each sample (per sample, so that each process can add
    up its own samples)."""
    pred = model.apply(variables, batch, train=False)["pred"]
    per = metrics.per_sample_metrics(pred, batch["gt"], max_depth)
    sums, counts = jax.vmap(lambda p, g: metrics.rel_by_range(p[None], g[None], max_depth))(pred, batch["gt"])
    return {"pred": pred, "per_sample": per, "range_sums": sums, "range_counts": counts}


def make_eval_loader(config, split: str, protocol: str, loader_fn: Callable | None = None,
                     batch_size: int | None = None, source_overrides: dict | None = None):
    """The deterministic (no augmentation, one epoch, no dropped remainder) loader of a split.

    source_overrides replace entries of builders.data_source_kwargs(config), e.g.
    {"image_size": None, "fit": "crop"} to take records of any size (see `any_size_source`).
    """
    if protocol not in PROTOCOLS:
        raise ConfigError(f"unknown protocol {protocol!r}; known: {', '.join(PROTOCOLS)}")
    input_mode, keep = PROTOCOLS[protocol]
    loader_fn = loader_fn or default_loader_fn()
    batch_size = parallel.local_batch_size(batch_size or config.eval_batch_size)  # this process's part
    # Only the protocols of another SLAM name their folder, so stand-in loaders need not know it.
    folder = {"visual_folder": PROTOCOL_VISUAL_FOLDERS[protocol]} if protocol in PROTOCOL_VISUAL_FOLDERS else {}
    return loader_fn(config.data.root, split, batch_size=batch_size,
                     num_points=config.data.num_points, seed=EVAL_SEED, train=False,
                     input_mode=input_mode, visual_keep_fraction=keep, num_epochs=1,
                     worker_count=config.data.worker_count, drop_remainder=False,
                     **{**data_source_kwargs(config), **folder, **(source_overrides or {})})


def any_size_source(config, fit: str = "none") -> dict:
    """Loader overrides that evaluate records of any multiple of 16 (fit "none"), or of any size
    centre-cropped / zero-padded to one (fit "crop" / "pad"), instead of only the config's size.

    The network runs at any multiple of 16; only a batch must share one size. NYUv2 frames are
    always cropped to the config's size.
    """
    return {"image_size": None, "fit": fit} if config.data.format == "laser_tof" else {}


def missing_inputs(config, split: str, protocol: str) -> str | None:
    """Why `protocol` cannot run on this split (e.g. "no sparse_visual map <path>"), or None."""
    from tofjax.data.laser_tof import VISUAL_FOLDER, load_split, visual_name

    input_mode, _ = PROTOCOLS[protocol]
    folder = PROTOCOL_VISUAL_FOLDERS.get(protocol, VISUAL_FOLDER)
    if input_mode != "tof_visual":
        return None
    if config.data.format != "laser_tof":
        return f"{config.data.format} data has no visual-SLAM points"
    root = config.data.root
    entries = load_split(os.path.join(root, "split.json")).get(split, [])
    for e in entries:
        path = os.path.join(root, visual_name(e["guide_name"], folder))
        if not os.path.exists(path):
            hint = " (written by `tofjax make-data --slam_variants`)" if protocol in PROTOCOL_VISUAL_FOLDERS else ""
            return f"no ToF&Visual map {path}{hint}"
    return None


class Evaluator:
    """Scores the model (if given) and baselines on the same batches.

    run() -> (results, panels): results[method] = MetricAccumulator.result(); panels = the first
    `num_panels` samples as numpy {"rgb", "sparse_depth", "gt", "pred/<method>"} arrays.
    """

    def __init__(self, config: ml_collections.ConfigDict, model=None, mesh=None,
                 loader_fn: Callable | None = None, source_overrides: dict | None = None):
        self.config = config
        self.model = model
        self.mesh = mesh or parallel.make_mesh()
        self.loader_fn = loader_fn
        self.source_overrides = source_overrides
        self._eval_for: dict = {}  # image shape -> the compiled evaluation step
        self.max_depth = float(config.model.max_depth)
        rep, bsh = parallel.replicated(self.mesh), parallel.batch_sharding(self.mesh)
        if model is not None:
            self._eval = jax.jit(functools.partial(eval_step, model=model, max_depth=self.max_depth),
                                 in_shardings=(rep, bsh))
        self._score = jax.jit(lambda pred, gt: (
            metrics.per_sample_metrics(pred, gt, self.max_depth),
            *metrics.rel_by_range(pred, gt, self.max_depth)))

    def run(self, variables: dict | None = None, *, split: str, protocol: str,
            methods: Sequence[str] = ("model",), max_batches: int = -1, num_panels: int = 0,
            progress: bool = True, loader=None) -> tuple[dict, dict]:
        for m in methods:
            if m != "model" and m not in baselines.BASELINES:
                raise ConfigError(f"unknown method {m!r}; known: model, {', '.join(baselines.BASELINES)}")
        if "model" in methods and (self.model is None or variables is None):
            raise ValueError("method 'model' needs a model and its variables")
        loader = loader if loader is not None else make_eval_loader(self.config, split, protocol, self.loader_fn,
                                                                    source_overrides=self.source_overrides)
        accs = {m: metrics.MetricAccumulator(self.max_depth) for m in methods}
        panels: dict[str, list] = {}
        # Several processes: each loads and scores its own part of every global batch (the
        # loader pads the last one so that all run as many batches); the sums meet at the end.
        n_dev = len(self.mesh.local_devices)
        full = 0  # the loader's batch size, taken from its first batch
        bar = tqdm(loader, desc=f"eval {split}/{protocol}", disable=not (progress and parallel.is_primary()),
                   leave=False)
        for i, batch in enumerate(bar):
            if 0 <= max_batches <= i:
                break
            # Padding samples get gt = 0, so they have no valid pixels and drop out of every sum.
            # ... and a short last batch is padded to the full size: one compile per run.
            full = full or len(batch["gt"])
            padded, mask = parallel.pad_batch(batch, n_dev, size=full)
            padded["gt"] = np.where(mask[:, None, None, None], padded["gt"], 0.0).astype(np.float32)
            preds = {}
            for m in methods:
                if m == "model":
                    shape, inputs = padded["rgb"].shape, parallel.shard_batch(padded, self.mesh)
                    if shape not in self._eval_for:  # compiled ahead; every process waits for the slowest
                        with compiling(f"the evaluation step for {shape[1]}x{shape[2]} images"):
                            self._eval_for[shape] = self._eval.lower(variables, inputs).compile()
                        parallel.barrier(f"evaluation step {shape} compiled")
                    out = self._eval_for[shape](variables, inputs)
                    per = {k: parallel.local_rows(v) for k, v in out["per_sample"].items()}
                    sums, counts = (parallel.local_rows(out[k]).sum(0) for k in ("range_sums", "range_counts"))
                    preds[m] = parallel.local_rows(out["pred"])
                else:
                    preds[m] = baselines.run_baseline(m, padded["sparse_depth"])
                    per, sums, counts = self._score(preds[m], padded["gt"])
                accs[m].add(per, sums, counts)
            _collect_panels(panels, batch, preds, num_panels)
        for acc in accs.values():
            acc.merge_across_processes()
        results = {m: acc.result() for m, acc in accs.items()}
        return results, {k: np.stack(v) for k, v in panels.items()}


def _collect_panels(panels: dict, batch: dict, preds: dict, num_panels: int) -> None:
    have = len(panels.get("gt", []))
    take = min(num_panels - have, len(batch["gt"]))
    for j in range(max(take, 0)):
        for key in ("rgb", "sparse_depth", "gt"):
            panels.setdefault(key, []).append(np.asarray(batch[key][j]))
        for m, p in preds.items():
            panels.setdefault(f"pred/{m}", []).append(np.asarray(p[j]))


def load_checkpoint(workdir: str, checkpoint: str | int | None = None, mesh=None):
    """Restore a run for inference -> (config, model, variables, step). Checks before it builds."""
    if not os.path.isdir(workdir):
        raise checkpointing.CheckpointError(f"{workdir}: no such workdir")
    if not os.path.isdir(checkpointing.checkpoint_dir(workdir)):
        raise checkpointing.CheckpointError(f"{workdir}: no checkpoints folder (train first)")
    manager = checkpointing.make_manager(workdir, read_only=True)
    step = checkpointing.resolve_step(manager, checkpoint)
    config = ml_collections.ConfigDict(checkpointing.read_config(manager, step))
    mesh = mesh or parallel.make_mesh()
    model = build_model(config)
    state = abstract_train_state(config, model, 1, mesh)
    steps = list(manager.all_steps())
    manager.close()
    try:
        variables = checkpointing.restore_variables(
            workdir, step, {"params": state.params, "batch_stats": state.batch_stats})
    except checkpointing.UnreadableCheckpointError as e:
        others = sorted(s for s in steps if s != step)
        if not others:
            raise
        raise checkpointing.UnreadableCheckpointError(
            f"{e}; other checkpoints: steps {others} (choose one with --checkpoint STEP)") from e
    return config, model, variables, step


def evaluate_workdir(workdir: str, *, split: str = "test", protocols: Sequence[str] = ("tof",),
                     checkpoint: str | int | None = None, data_root: str | None = None,
                     methods: Sequence[str] = ("model",) + baselines.BASELINES, max_batches: int = -1,
                     num_panels: int = 4, out_dir: str | None = None, progress: bool = True,
                     fit: str | None = None, skip_missing: bool = False) -> dict:
    """Evaluate a checkpoint of `workdir` under each protocol; write one report folder per protocol.

    Returns {protocol: {"results": ..., "paths": ...}}, and {protocol: {"skipped": reason}} for a
    protocol whose inputs the split lacks when skip_missing (else that is a DataError, raised
    before anything is evaluated). Reports go to out_dir (default
    WORKDIR/eval/step_<k>)/<split>_<protocol>/. fit: None evaluates only records of the config's
    size; "none" / "crop" / "pad" any size (`any_size_source`).
    """
    from tofjax import report
    from tofjax.data.laser_tof import DataError

    mesh = parallel.make_mesh()
    methods = ("model",) + tuple(m for m in methods if m != "model")
    config, model, variables, step = load_checkpoint(workdir, checkpoint, mesh)
    if data_root:
        config.data.root = data_root
    summary = {}
    for protocol in protocols:
        reason = missing_inputs(config, split, protocol)
        if reason and not skip_missing:
            raise DataError(f"protocol {protocol}: {reason}")
        if reason:
            summary[protocol] = {"skipped": reason}
    if len(summary) == len(protocols):
        raise DataError(f"no protocol can run on split {split!r} of {config.data.root}: "
                        + "; ".join(f"{p}: {v['skipped']}" for p, v in summary.items()))
    evaluator = Evaluator(config, model, mesh, source_overrides=None if fit is None else any_size_source(config, fit))
    out_dir = out_dir or os.path.join(workdir, "eval", f"step_{step}")
    for protocol in protocols:
        if protocol in summary:
            continue
        results, panels = evaluator.run(variables, split=split, protocol=protocol, methods=methods,
                                        max_batches=max_batches, num_panels=num_panels, progress=progress)
        if not parallel.is_primary():  # the report is process 0's
            summary[protocol] = {"results": results, "paths": {}}
            continue
        where = os.path.join(out_dir, f"{split}_{protocol}")
        meta = {"workdir": os.path.abspath(workdir), "step": step, "split": split, "protocol": protocol,
                "data_root": config.data.root, "config_name": config.get("name", "")}
        paths = report.write_eval_report(where, results, panels, title=f"{split} / {protocol} (step {step})",
                                         max_depth=float(config.model.max_depth), meta=meta)
        summary[protocol] = {"results": results, "paths": paths}
    return summary
