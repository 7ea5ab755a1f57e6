"""Training: TrainState, jitted data-parallel train/eval steps and the loop (flax imagenet style).

`train_and_evaluate(config, workdir)` is the whole run: build model and loader, restore the latest
checkpoint in WORKDIR if any (exactly: weights, optimiser, step and data position), train with
progress bar + JSONL/TensorBoard logs, validate, checkpoint, repeat.
"""

from __future__ import annotations

import functools
import logging
import os
from typing import Any, Callable

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax.training import train_state

from tofjax import checkpointing, losses, metrics, parallel

log = logging.getLogger("tofjax.train")


class TrainState(train_state.TrainState):
    """flax TrainState plus the BatchNorm running statistics (a separate, non-trained collection)."""

    batch_stats: Any = None


class NonFiniteError(FloatingPointError):
    """Raised with on_nonfinite="stop" when a step's loss or gradient is NaN/inf."""


def model_config_from(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """tofjax.models.toformer.model_config() with config.model's fields applied (unknown = error)."""
    from tofjax.models.toformer import model_config

    mcfg = model_config()
    for key, value in config.model.items():
        if key not in mcfg:
            raise ValueError(f"config.model.{key}: not a field of tofjax.models.toformer.model_config()")
        mcfg[key] = value
    return mcfg


def build_model(config: ml_collections.ConfigDict):
    from tofjax.models.toformer import ToFormer

    return ToFormer(model_config_from(config))


def dummy_batch(config: ml_collections.ConfigDict, batch_size: int = 1) -> dict[str, np.ndarray]:
    """A zero batch of the configured shapes (CONTRACTS.md), for init and shape checks."""
    b, h, w, n = batch_size, config.data.height, config.data.width, config.data.num_points
    return {
        "rgb": np.zeros((b, h, w, 3), np.float32),
        "sparse_depth": np.zeros((b, h, w, 1), np.float32),
        "points": np.zeros((b, n, 8), np.float32),
        "point_mask": np.ones((b, n), bool),
        "gt": np.zeros((b, h, w, 1), np.float32),
        "K": np.tile(np.array([[w, w, w / 2, h / 2]], np.float32), (b, 1)),
    }


def learning_rate_fn(config: ml_collections.ConfigDict, steps_per_epoch: int) -> Callable:
    """lr(step): linear warm-up to lr over `warmup_epochs`, then x decay_factor after each decay epoch.

    decay_epochs are 1-based paper epochs: "x0.5 at 28" means from the first step of epoch 29.
    """
    o = config.optim
    warmup = max(int(round(o.warmup_epochs * steps_per_epoch)), 1)
    boundaries = jnp.asarray([int(e) * steps_per_epoch for e in o.decay_epochs] or [2**31 - 1])

    def schedule(step):
        s = jnp.asarray(step, jnp.float32)
        ramp = jnp.minimum(1.0, (s + 1.0) / warmup)  # step 0 already moves (lr/warmup, not 0)
        passed = jnp.sum(s >= boundaries).astype(jnp.float32)
        return o.learning_rate * ramp * o.decay_factor**passed

    return schedule


def create_train_state(rng: jax.Array, config: ml_collections.ConfigDict, model,
                       steps_per_epoch: int) -> TrainState:
    """Initialise model variables (jitted, on a dummy batch of the config's shapes) and AdamW."""
    init = jax.jit(functools.partial(model.init, train=False))
    variables = init({"params": rng}, dummy_batch(config, 1))
    o = config.optim
    tx = optax.adamw(learning_rate=learning_rate_fn(config, steps_per_epoch), b1=o.b1, b2=o.b2,
                     eps=o.eps, weight_decay=o.weight_decay)
    return TrainState.create(apply_fn=model.apply, params=variables["params"], tx=tx,
                             batch_stats=variables.get("batch_stats", {}))


def train_step(state: TrainState, batch: dict, scale_weights: jax.Array, dropout_key: jax.Array,
               *, model, loss_cfg, lr_fn: Callable) -> tuple[TrainState, dict]:
    """One AdamW step on the global batch. Non-finite loss/gradients leave params and optimiser
    state untouched (the step counter still advances, so the data and log stay aligned).

    scale_weights: (3,) multi-scale loss weights for this epoch; lr_fn only labels the log (the
    optimiser holds its own copy of the schedule). Returns (state, scalar metrics).
    """

    def loss_fn(params):
        out, updates = model.apply({"params": params, "batch_stats": state.batch_stats}, batch,
                                   train=True, mutable=["batch_stats"], rngs={"dropout": dropout_key})
        loss, aux = losses.multiscale_loss(out, batch["gt"], scale_weights, loss_cfg.max_depth,
                                           loss_cfg.l1_weight, loss_cfg.l2_weight)
        return loss, (aux, updates["batch_stats"])

    (loss, (aux, new_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    finite = jnp.isfinite(loss) & jnp.all(jnp.asarray(
        [jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grads)]))
    updated = state.apply_gradients(grads=grads, batch_stats=new_stats)
    # Select per leaf rather than lax.cond so both branches stay one fused program.
    kept = jax.tree.map(lambda new, old: jnp.where(finite, new, old), updated, state)
    kept = kept.replace(step=state.step + 1)
    out = {"loss": loss, "l1": aux["l1_pred"], "l2": aux["l2_pred"], "grad_norm": optax.global_norm(grads),
           "lr": lr_fn(state.step), "finite": finite}
    return kept, out


def eval_step(variables: dict, batch: dict, *, model, max_depth: float) -> dict:
    """Inference + metrics. Returns pred (B,H,W,1), per-sample metrics {name: (B,)} and the
    REL-by-range sums/counts (nbins,) of this batch."""
    pred = model.apply(variables, batch, train=False)["pred"]
    per = metrics.per_sample_metrics(pred, batch["gt"], max_depth)
    sums, counts = metrics.rel_by_range(pred, batch["gt"], max_depth)
    return {"pred": pred, "per_sample": per, "range_sums": sums, "range_counts": counts}
