"""Seeds side by side: K seeds of one network trained in one jitted step, `jax.vmap` over stacked
parameters, BatchNorm statistics and optimiser states (what `tofjax sweep` runs with
`--config.seeds_in_parallel=K`).

What each seed gets, and what it shares:
- its own initialisation and dropout keys, exactly those of `tofjax train --config.seed=s`
  (`seed_keys`): PRNGKey(s) split into the init key and the dropout base, fold_in(base, step);
- the *same batches*: one loader, the first seed's (its shuffling, augmentation and point
  subsampling). So the first seed of a group reproduces its own single run (to float rounding:
  the vmapped step sums its convolutions in another order), and every other seed differs from
  its single run in the data order only. Seed spreads measured this way leave the
  data-order part out for all but the first seed.

Per seed the result is an ordinary run folder: train.jsonl with that seed's losses, and the final
checkpoint (its own config, seed = s) that `tofjax eval` reads. The group's stacked checkpoints
(to resume an interrupted group) live in the group's own folder.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import shutil
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import ml_collections

from tofjax import parallel, seeding
from tofjax.errors import ConfigError
from tofjax.data.loaders import make_train_loader
from tofjax.models import toformer
from tofjax.training import checkpointing, train


seed_keys = train.seed_keys  # (init key, dropout base key) of config.seed, as train_and_evaluate draws them


def stack_trees(trees: Sequence):
    """[tree, ...] of K trees of equal structure -> one tree with a leading axis K on every leaf.

    The first tree's static fields are kept (TrainStates built one by one carry equal but not
    identical optimiser objects, which jax.tree.map would refuse)."""
    leaves = [jax.tree.leaves(t) for t in trees]
    return jax.tree.unflatten(jax.tree.structure(trees[0]), [jnp.stack(x) for x in zip(*leaves)])


def unstack_tree(tree, index: int):
    """Seed `index` of a stacked tree (leading axis K removed)."""
    return jax.tree.map(lambda x: x[index], tree)


def create_stacked_train_state(seeds: Sequence[int], config, model, steps_per_epoch: int):
    """K TrainStates, initialised one by one with each seed's init key exactly as
    train.create_train_state does for a single run (one jitted init: compiled once, then loaded
    from the persistent cache), stacked along a leading axis K.

    (An op-by-op init was tried: in a fresh process it took 130 s at 48x64 on the 2 shared CPU
    cores, where the cached jitted init loads in 5-20 s.)
    """
    states = [train.create_train_state(seed_keys(s)[0], config, model, steps_per_epoch) for s in seeds]
    return stack_trees(states)


def stacked_train_step(state, batch: dict, scale_weights: jax.Array, dropout_keys: jax.Array,
                       *, model, loss_cfg, lr_fn: Callable):
    """train.train_step of K seeds at once: state stacked (K, ...), dropout_keys (K, 2) uint32 (this
    step's key of each seed: train.run_training_loop folds the step into each seed's base key),
    batch and scale_weights shared. Returns (stacked state, metrics with a leading axis K)."""
    one = functools.partial(train.train_step, model=model, loss_cfg=loss_cfg, lr_fn=lr_fn)
    return jax.vmap(one, in_axes=(0, None, None, 0))(state, batch, scale_weights, dropout_keys)


def make_stacked_train_step(model, config, steps_per_epoch: int, mesh):
    """stacked_train_step jitted: state replicated (all K seeds on every device), batch split over
    `mesh`, the stacked state donated."""
    rep, bsh = parallel.replicated(mesh), parallel.batch_sharding(mesh)
    fn = functools.partial(stacked_train_step, model=model, loss_cfg=train.loss_settings(config),
                           lr_fn=train.learning_rate_fn(config, steps_per_epoch))
    return jax.jit(fn, in_shardings=(rep, bsh, rep, rep), out_shardings=(rep, rep), donate_argnums=(0,),
                   compiler_options=train.step_compiler_options(config))


def seed_config(config: ml_collections.ConfigDict, seed: int) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict(config.to_dict())
    c.seed = int(seed)
    return c


def train_seeds_in_parallel(config: ml_collections.ConfigDict, seeds: Sequence[int], group_workdir: str,
                            seed_workdirs: Sequence[str], *, model=None, loader_fn: Callable | None = None,
                            progress: bool = False):
    """Train len(seeds) seeds of `config` side by side (module doc), resuming group_workdir's
    stacked checkpoint if there is one. At the end, seed i's state is saved as the final
    checkpoint of seed_workdirs[i] (config.seed = seeds[i]) and the group's checkpoints are
    removed. Validation during training is not run (config.eval_every_epochs is ignored): the
    sweep evaluates every seed afterwards. Returns the stacked final TrainState.

    The loader is a single run's (loaders.make_train_loader of the first seed's config) and the
    loop is train.run_training_loop; only the state (stacked init), the step and the final
    unstacking are this module's.
    """
    seeds = [int(s) for s in seeds]
    if len(seeds) != len(seed_workdirs) or not seeds:
        raise ValueError(f"train_seeds_in_parallel: {len(seeds)} seeds for {len(seed_workdirs)} workdirs")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"train_seeds_in_parallel: seeds {seeds} repeat")
    if seeding.uses_own_seeds(config):  # each seed's keys are those of its config.seed alone
        raise ConfigError("config.seed_sources: seeds side by side take every source from the seed; "
                          "leave config.seed_sources at -1 or train one seed at a time")
    group_config = seed_config(config, seeds[0])  # the loader (data order) is the first seed's
    train.validate_config(group_config)
    mesh = parallel.make_mesh()
    model = model if model is not None else toformer.build_model(group_config)
    spe = train.resolve_steps_per_epoch(group_config)
    os.makedirs(group_workdir, exist_ok=True)
    _write_group_note(group_workdir, seeds, seed_workdirs)
    manager = checkpointing.make_manager(group_workdir, keep=1, keep_best=0)
    if manager.latest_step() is not None:
        train.check_resume_config(manager, group_config, allow_config_change=False)

    def abstract_state():
        single = train.abstract_train_state(group_config, model, spe, mesh)
        rep = parallel.replicated(mesh)
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct((len(seeds),) + x.shape, x.dtype, sharding=rep), single)

    p_step = train.CompiledAhead(make_stacked_train_step(model, group_config, spe, mesh), abstract_state,
                                 group_config, mesh, seeds=len(seeds))
    manager, state, start, data_it = train.restore_or_init(
        manager, group_config, group_workdir, mesh=mesh, abstract_state=abstract_state,
        init_state=lambda: create_stacked_train_state(seeds, group_config, model, spe),
        make_loader=lambda start_batch=0: make_train_loader(group_config, loader_fn=loader_fn,
                                                            start_batch=start_batch),
        what=f"the model's initialisation ({len(seeds)} seeds)",
        compile_ahead=p_step)
    dropout_bases = jnp.stack([seed_keys(s)[1] for s in seeds])
    with contextlib.ExitStack() as stack:
        logs = [stack.enter_context(train.metric_writer(wd, "train", resume_step=start)) for wd in seed_workdirs]
        state = train.run_training_loop(state, p_step, data_it, config=group_config, mesh=mesh, manager=manager,
                                        steps_per_epoch=spe, start=start, dropout_base=dropout_bases,
                                        train_logs=logs, seeds=seeds, progress=progress)
    # Each seed's own run folder: its final state under its own config, the shared data position.
    total = train.total_train_steps(group_config, spe)
    for i, (s, wd) in enumerate(zip(seeds, seed_workdirs)):
        own = seed_config(config, s)
        m = checkpointing.make_manager(wd, own.keep_checkpoints, own.keep_best)
        checkpointing.save(m, total, unstack_tree(state, i), data_it, own)
        m.wait_until_finished()
        m.close()
    shutil.rmtree(checkpointing.checkpoint_dir(group_workdir), ignore_errors=True)
    return state


def _write_group_note(group_workdir: str, seeds: list[int], seed_workdirs: Sequence[str]) -> None:
    """seeds_in_parallel.json in the group folder and in each seed's: who trained with whom."""
    note = {"seeds": seeds, "data_order_seed": seeds[0], "group_workdir": os.path.abspath(group_workdir),
            "seed_workdirs": [os.path.abspath(w) for w in seed_workdirs],
            "note": "trained side by side (jax.vmap); every seed saw the batches of data_order_seed"}
    for wd in [group_workdir, *seed_workdirs]:
        os.makedirs(wd, exist_ok=True)
        with open(os.path.join(wd, "seeds_in_parallel.json"), "w", encoding="utf-8") as f:
            json.dump(note, f, indent=1)

