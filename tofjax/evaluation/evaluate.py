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

from tofjax import inference, parallel
from tofjax.data import loaders
from tofjax.errors import ConfigError, DataError, UsageError
from tofjax.evaluation import baselines, metrics
from tofjax.logging_utils import compiling


def eval_step(variables: dict, batch: dict, *, model, max_depth: float) -> dict:
    """Inference + metrics. Returns pred (B,H,W,1), per-sample metrics {name: (B,)} and the
    REL-by-range sums/counts (B, nbins) of each sample (per sample, so that each process can add
    up its own samples)."""
    pred = model.apply(variables, batch, train=False)["pred"]
    per = metrics.per_sample_metrics(pred, batch["gt"], max_depth)
    sums, counts = jax.vmap(lambda p, g: metrics.rel_by_range(p[None], g[None], max_depth))(pred, batch["gt"])
    return {"pred": pred, "per_sample": per, "range_sums": sums, "range_counts": counts}


class Evaluator:
    """Scores the model (if given) and baselines on the same batches.

    run() -> (results, panels): results[method] = MetricAccumulator.result(); panels = the first
    `num_panels` samples as numpy {"rgb", "sparse_depth", "gt", "pred/<method>"} arrays.
    keep_samples (one process only): results[method]["per_sample"] = {metric: [value per record
    of the split, in its order]}, None for a record without valid GT, for analyses over frames
    and scenes (tofjax.studies.variance).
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
            progress: bool = True, loader=None, keep_samples: bool = False) -> tuple[dict, dict]:
        for m in methods:
            if m != "model" and m not in baselines.BASELINES:
                raise ConfigError(f"unknown method {m!r}; known: model, {', '.join(baselines.BASELINES)}")
        if "model" in methods and (self.model is None or variables is None):
            raise ValueError("method 'model' needs a model and its variables")
        loader = loader if loader is not None else loaders.make_eval_loader(self.config, split, protocol, self.loader_fn,
                                                                    source_overrides=self.source_overrides)
        if keep_samples and jax.process_count() > 1:
            raise UsageError("Evaluator.run(keep_samples=True): per-record scores need a one-process evaluation")
        accs = {m: metrics.MetricAccumulator(self.max_depth) for m in methods}
        kept: dict = {m: {name: [] for name in metrics.METRIC_NAMES} for m in methods} if keep_samples else {}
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
                if keep_samples:  # the batch's real samples (padding comes after them)
                    valid = np.asarray(per["valid"])[:len(batch["gt"])] > 0
                    for name in metrics.METRIC_NAMES:
                        values = np.asarray(per[name], np.float64)[:len(batch["gt"])]
                        kept[m][name] += [float(v) if ok else None for v, ok in zip(values, valid)]
            _collect_panels(panels, batch, preds, num_panels)
        for acc in accs.values():
            acc.merge_across_processes()
        results = {m: acc.result() for m, acc in accs.items()}
        for m, per_record in kept.items():
            results[m]["per_sample"] = per_record
        return results, {k: np.stack(v) for k, v in panels.items()}


def _collect_panels(panels: dict, batch: dict, preds: dict, num_panels: int) -> None:
    have = len(panels.get("gt", []))
    take = min(num_panels - have, len(batch["gt"]))
    for j in range(max(take, 0)):
        for key in ("rgb", "sparse_depth", "gt"):
            panels.setdefault(key, []).append(np.asarray(batch[key][j]))
        for m, p in preds.items():
            panels.setdefault(f"pred/{m}", []).append(np.asarray(p[j]))



def evaluate_workdir(workdir: str, *, split: str = "test", protocols: Sequence[str] = ("tof",),
                     checkpoint: str | int | None = None, data_root: str | None = None,
                     methods: Sequence[str] = ("model",) + baselines.BASELINES, max_batches: int = -1,
                     num_panels: int = 4, out_dir: str | None = None, progress: bool = True,
                     fit: str | None = None, skip_missing: bool = False, keep_samples: bool = False,
                     weights: str = "model") -> dict:
    """Evaluate a checkpoint of `workdir` under each protocol; write one report folder per protocol.

    Returns {protocol: {"results": ..., "paths": ...}}, and {protocol: {"skipped": reason}} for a
    protocol whose inputs the split lacks when skip_missing (else that is a DataError, raised
    before anything is evaluated). Reports go to out_dir (default
    WORKDIR/eval/step_<k>)/<split>_<protocol>/. fit: None evaluates only records of the config's
    size; "none" / "crop" / "pad" any size (`any_size_source`). keep_samples: see Evaluator.
    weights: "model" or "ema" (inference.load_checkpoint).
    """
    from tofjax.evaluation import report

    mesh = parallel.make_mesh()
    methods = ("model",) + tuple(m for m in methods if m != "model")
    config, model, variables, step = inference.load_checkpoint(workdir, checkpoint, mesh, weights=weights)
    if data_root:
        config.data.root = data_root
    summary = {}
    for protocol in protocols:
        reason = loaders.missing_inputs(config, split, protocol)
        if reason and not skip_missing:
            raise DataError(f"protocol {protocol}: {reason}")
        if reason:
            summary[protocol] = {"skipped": reason}
    if len(summary) == len(protocols):
        raise DataError(f"no protocol can run on split {split!r} of {config.data.root}: "
                        + "; ".join(f"{p}: {v['skipped']}" for p, v in summary.items()))
    evaluator = Evaluator(config, model, mesh, source_overrides=None if fit is None else loaders.any_size_source(config, fit))
    out_dir = out_dir or os.path.join(workdir, "eval", f"step_{step}")
    for protocol in protocols:
        if protocol in summary:
            continue
        results, panels = evaluator.run(variables, split=split, protocol=protocol, methods=methods,
                                        max_batches=max_batches, num_panels=num_panels, progress=progress,
                                        keep_samples=keep_samples)
        if not parallel.is_primary():  # the report is process 0's
            summary[protocol] = {"results": results, "paths": {}}
            continue
        where = os.path.join(out_dir, f"{split}_{protocol}" + ("_ema" if weights == "ema" else ""))
        meta = {"workdir": os.path.abspath(workdir), "step": step, "split": split, "protocol": protocol,
                "weights": weights,
                "data_root": config.data.root, "config_name": config.get("name", "")}
        paths = report.write_eval_report(where, results, panels, title=f"{split} / {protocol} (step {step})",
                                         max_depth=float(config.model.max_depth), meta=meta)
        summary[protocol] = {"results": results, "paths": paths}
    return summary
