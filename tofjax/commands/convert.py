"""`tofjax convert --torch CKPT --out WORKDIR [--config C]`: a reference (torch) checkpoint ->
an orbax checkpoint at step 0 of WORKDIR, with a fresh AdamW state, ready for eval, predict or
fine-tuning with `tofjax train --workdir WORKDIR` (the data then starts from the beginning).

`tofjax convert --torch CKPT --keys [--config C]` writes nothing: it lists every key of CKPT that
the config's model is missing, does not expect, or expects in another shape (the error of a
failed conversion counts them and names a few).

A `.pt`/`.pth` is read as data only (tofjax.interop.torch_checkpoint): a file whose pickle
names anything but tensors and plain containers is refused, and nothing of it runs."""

from __future__ import annotations

import os

from tofjax.errors import UsageError
from tofjax.commands.common import one_line_errors, parse, require
from tofjax.configs import CONFIG_DIR

DEFAULT_CONFIG = os.path.join(CONFIG_DIR, "laser_tof.py")


def _define(fv):
    from absl import flags

    flags.DEFINE_string("torch", None, "reference state dict: .npz, or .pt/.pth (needs torch)", flag_values=fv)
    flags.DEFINE_string("out", None, "workdir to create", flag_values=fv)
    flags.DEFINE_bool("keys", False, "list every missing, unexpected and mis-shaped key; write nothing",
                      flag_values=fv)


@one_line_errors("tofjax convert")
def main(argv: list[str]) -> int:
    if not any(a == "--config" or a.startswith("--config=") for a in argv):
        argv = ["--config", DEFAULT_CONFIG] + list(argv)
    fv = parse("tofjax convert", argv, _define, with_config=True, doc=__doc__)
    require(fv, "torch")
    if not os.path.isfile(fv.torch):
        raise UsageError(f"--torch {fv.torch}: no such file")
    if fv.keys:
        return _list_keys(fv)
    require(fv, "out")
    import jax
    import jax.numpy as jnp

    from tofjax.training import checkpointing, train
    from tofjax.models import toformer
    from tofjax import parallel
    from tofjax.interop.torch_convert import convert_state_dict, load_state_dict

    config = fv.config
    if os.path.isdir(checkpointing.checkpoint_dir(fv.out)) and os.listdir(checkpointing.checkpoint_dir(fv.out)):
        raise UsageError(f"--out {fv.out}: already holds checkpoints; choose a new folder")
    variables = convert_state_dict(load_state_dict(fv.torch), toformer.model_config_from(config), source=fv.torch)
    model = toformer.build_model(config)
    mesh = parallel.make_mesh()
    target = train.abstract_train_state(config, model, 1, mesh)
    params = jax.tree.map(lambda t, v: jnp.asarray(v, t.dtype), target.params, variables["params"])
    stats = jax.tree.map(lambda t, v: jnp.asarray(v, t.dtype), target.batch_stats, variables.get("batch_stats", {}))
    state = train.TrainState.create(apply_fn=model.apply, params=params, tx=target.tx, batch_stats=stats)
    state = parallel.replicate(state, mesh)
    manager = checkpointing.make_manager(fv.out)
    checkpointing.save(manager, 0, state, None, config)
    manager.wait_until_finished()
    manager.close()
    n = sum(x.size for x in jax.tree.leaves(params))
    print(f"tofjax convert: {fv.torch} -> {checkpointing.checkpoint_dir(fv.out)}/0 ({n:,} parameters)")
    return 0


def _list_keys(fv) -> int:
    from tofjax.interop.torch_convert import key_mismatches, load_state_dict
    from tofjax.models import toformer

    mismatches = key_mismatches(load_state_dict(fv.torch), toformer.model_config_from(fv.config))
    for kind, keys in mismatches.items():
        print(f"{kind}: {len(keys)}")
        for key in keys:
            print(f"  {key}")
    return 0 if not any(mismatches.values()) else 1
