"""Model, train state, optimiser and data loaders built from a config: what training,
evaluation, inference and the tools share (so none of them imports another's module).
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax.training import train_state
from jax import flatten_util

from tofjax import parallel
from tofjax.errors import ConfigError, DataError


class TrainState(train_state.TrainState):
    """flax TrainState plus the BatchNorm running statistics (a separate, non-trained collection),
    whose optimiser runs on all parameters as one flat vector.

    `params` is the model's tree; `opt_state` is the optax state of `flat(params)`
    (`jax.flatten_util.ravel_pytree`'s order), so AdamW's moments are two vectors of all 7.6 M
    parameters. The update is a per-tensor AdamW's, element by element (to 1-2 ulp where XLA's
    vectorised and scalar loops round a division differently, as jitted and eager optax do); a
    per-tensor state costs a kernel or three per tensor and per moment (~2,000 of the train
    step's ~6,500, and half its compile time on XLA:CPU: experiments/results/train_speed.md).
    """

    batch_stats: Any = None

    @classmethod
    def create(cls, *, apply_fn, params, tx, **kwargs):
        # An int32 array, not flax's Python 0 (a weakly typed int32 once on the device): a restored
        # step is a plain int32, and the train step compiled ahead (train.CompiledAhead) is
        # found again only for the exact input types.
        return cls(step=jnp.zeros((), jnp.int32), apply_fn=apply_fn, params=params, tx=tx,
                   opt_state=init_optimizer(tx, params), **kwargs)

    def apply_gradients(self, *, grads, **kwargs):
        """One optimiser step on flat(params) with flat(grads); other fields from kwargs."""
        flat_params, unravel = flatten_util.ravel_pytree(self.params)
        updates, opt_state = self.tx.update(flatten_util.ravel_pytree(grads)[0], self.opt_state, flat_params)
        return self.replace(step=self.step + 1, params=unravel(optax.apply_updates(flat_params, updates)),
                            opt_state=opt_state, **kwargs)


def init_optimizer(tx: optax.GradientTransformation, params) -> Any:
    """The optimiser state of a TrainState: `tx` initialised on the flat parameter vector."""
    return tx.init(flatten_util.ravel_pytree(params)[0])


def model_config_from(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """tofjax.models.toformer.model_config() with config.model's fields applied (unknown = error)."""
    from tofjax.models.toformer import model_config

    mcfg = model_config()
    for key, value in config.model.items():
        if key not in mcfg:
            raise ConfigError(f"config.model.{key}: not a field of tofjax.models.toformer.model_config()")
        mcfg[key] = value
    return mcfg


def build_model(config: ml_collections.ConfigDict):
    from tofjax.models.toformer import ToFormer

    return ToFormer(model_config_from(config))


def dummy_batch(config: ml_collections.ConfigDict, batch_size: int = 1) -> dict[str, np.ndarray]:
    """A well-formed batch of the configured shapes (CONTRACTS.md), for init and shape checks."""
    from tofjax.models.toformer import example_batch

    return example_batch(batch_size, config.data.height, config.data.width, config.data.num_points)


def learning_rate_fn(config: ml_collections.ConfigDict, steps_per_epoch: int) -> Callable:
    """lr(step) for the 0-based optimiser step: warm-up over `warmup_epochs`, then x decay_factor
    after each of `decay_epochs` (1-based paper epochs: "x0.5 at 28" acts from epoch 29 on).

    optim.schedule "reference" (the default; what the paper trained with, main.py + MultiStepLR
    of the torch reference): with S warm-up steps, step s < S uses lr * (s + 1) / (S + 1); after
    warm-up the rate stays at the last warm-up value lr * S / (S + 1) (MultiStepLR scales the
    rate it finds), halved at each decay epoch. "linear_warmup": lr * (s + 1) / S up to the full
    lr, then the same decays of lr.
    """
    o = config.optim
    style = o.get("schedule", "reference")
    if style not in ("reference", "linear_warmup"):
        raise ConfigError(f"config.optim.schedule={style!r}: use 'reference' or 'linear_warmup'")
    warmup = max(int(round(o.warmup_epochs * steps_per_epoch)), 1)
    ramp_end = warmup + 1 if style == "reference" else warmup
    # numpy, not jnp: this closure outlives any trace it is first built in (eval_shape).
    boundaries = np.asarray([int(e) * steps_per_epoch for e in o.decay_epochs] or [2**31 - 1])

    def schedule(step):
        s = jnp.asarray(step, jnp.float32)
        ramp = jnp.minimum(s + 1.0, float(warmup)) / ramp_end  # step 0 already moves
        passed = jnp.sum(s >= boundaries).astype(jnp.float32)
        return o.learning_rate * ramp * o.decay_factor**passed

    return schedule


def create_train_state(rng: jax.Array, config: ml_collections.ConfigDict, model,
                       steps_per_epoch: int) -> TrainState:
    """Initialise model variables (jitted, on a dummy batch of the config's shapes) and AdamW."""
    init = jax.jit(functools.partial(model.init, train=False))
    variables = init({"params": rng}, dummy_batch(config, 1))
    return train_state_from_variables(variables, config, model, steps_per_epoch)


def make_optimizer(config: ml_collections.ConfigDict, steps_per_epoch: int) -> optax.GradientTransformation:
    """AdamW as torch.optim.AdamW: decoupled decay lr * wd * p on every parameter (BN and
    biases included), on the schedule of `learning_rate_fn`."""
    o = config.optim
    return optax.adamw(learning_rate=learning_rate_fn(config, steps_per_epoch), b1=o.b1, b2=o.b2,
                       eps=o.eps, weight_decay=o.weight_decay)


def train_state_from_variables(variables: dict, config, model, steps_per_epoch: int) -> TrainState:
    """A fresh TrainState (step 0, new optimiser state) around given variables, e.g. converted
    reference weights."""
    return TrainState.create(apply_fn=model.apply, params=variables["params"],
                             tx=make_optimizer(config, steps_per_epoch),
                             batch_stats=variables.get("batch_stats", {}))


def abstract_train_state(config, model, steps_per_epoch: int, mesh) -> TrainState:
    """The TrainState's shapes/dtypes (replicated on `mesh`) without compiling the model init."""
    shapes = jax.eval_shape(lambda k: create_train_state(k, config, model, steps_per_epoch),
                            jax.random.PRNGKey(0))
    rep = parallel.replicated(mesh)
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=rep), shapes)


def default_loader_fn() -> Callable:
    from tofjax.data.pipeline import make_loader

    return make_loader


def make_train_loader(config: ml_collections.ConfigDict, *, loader_fn: Callable | None = None,
                      start_batch: int = 0):
    """The training loader of `config`, for a single run and for seeds side by side alike.

    Shuffled, augmented (config.data.augment) and subsampled with config.seed, endless, full
    batches only; each process loads its share of every global batch of config.batch_size
    (parallel.local_batch_size). start_batch skips that many global batches (resuming a run
    written by another number of processes). loader_fn defaults to the data package's
    make_loader (CONTRACTS.md); tests pass stand-ins with the same keywords.
    """
    loader_fn = loader_fn or default_loader_fn()
    d = config.data
    extra = {"start_batch": start_batch} if start_batch else {}  # stand-in loaders need not know it
    if d.get("max_unreadable", 0) > 0:
        extra["max_unreadable"] = int(d.max_unreadable)
    return loader_fn(d.root, d.train_split, batch_size=parallel.local_batch_size(config.batch_size),
                     num_points=d.num_points, seed=config.seed, train=True, input_mode=d.input_mode,
                     visual_keep_fraction=d.visual_keep_fraction, num_epochs=None,
                     worker_count=d.worker_count, drop_remainder=True, augment=d.augment.to_dict(),
                     **data_source_kwargs(config), **extra)


def data_source_kwargs(config) -> dict:
    """What the loader needs besides the split to find and check the records (format, size)."""
    d = config.data
    return {"data_format": d.format, "image_size": (d.height, d.width), "nyu_samples": d.nyu_samples,
            # (checkpoints written before data.max_depth existed clipped at the model's range)
            "max_depth": float(d.get("max_depth", config.model.max_depth))}


def num_split_samples(config, split: str) -> int:
    """Size of a split of config.data.root, from the data package."""
    from tofjax.data.pipeline import num_samples

    source = {k: v for k, v in data_source_kwargs(config).items() if k != "max_depth"}  # a loader setting
    return num_samples(config.data.root, split, input_mode=config.data.input_mode, seed=config.seed, **source)


def num_train_samples(config) -> int:
    """Size of the training split (needed for epoch-based schedules)."""
    return num_split_samples(config, config.data.train_split)


def resolve_steps_per_epoch(config) -> int:
    if config.steps_per_epoch > 0:
        return int(config.steps_per_epoch)
    n = num_train_samples(config)
    if n < config.batch_size:
        raise DataError(f"{config.data.root}/{config.data.train_split}: {n} samples, fewer than "
                         f"config.batch_size={config.batch_size}")
    return n // config.batch_size
