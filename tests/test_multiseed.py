"""Seeds side by side (tofjax.multiseed): K seeds in one vmapped step give each seed the losses of
its own single run on the same batches."""

import os

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from standin import loader_fn_for, make_records, tiny_config
from tofjax import checkpointing, multiseed, train
from tofjax.logging_utils import read_jsonl


class TinyDropoutNet(nn.Module):
    """The stand-in net with dropout, so that the per-seed dropout keys matter too. (No bias before
    the BatchNorm: its exact gradient is 0, so Adam would turn rounding noise into full steps.)"""

    @nn.compact
    def __call__(self, batch, train: bool = False):
        x = jnp.concatenate([batch["rgb"], batch["sparse_depth"]], -1)
        x = nn.Conv(4, (3, 3), use_bias=False)(x)
        x = nn.BatchNorm(use_running_average=not train, momentum=0.9)(x)
        x = nn.Dropout(0.3, deterministic=not train)(nn.relu(x))
        pred = nn.softplus(nn.Conv(1, (3, 3))(x)) + jnp.mean(batch["points"][..., 4:5]) * 0.0
        pred_2 = nn.avg_pool(pred, (2, 2), (2, 2))
        return {"pred": pred, "pred_init": pred, "pred_2": pred_2, "pred_4": nn.avg_pool(pred_2, (2, 2), (2, 2))}


def _pinned_loader(records, data_seed):
    """The stand-in loader with its shuffling seed fixed: a single run on the group's data order."""
    inner = loader_fn_for(records)
    return lambda *a, seed=0, **k: inner(*a, seed=data_seed, **k)


def _losses(workdir):
    return {r["step"]: r["loss"] for r in read_jsonl(os.path.join(workdir, "train.jsonl"))}


def test_seeds_side_by_side_equal_separate_runs(tmp_path):
    records = make_records(8, 16, 24, 8)
    seeds, steps = (3, 5, 8), 4
    cfg = tiny_config(num_train_steps=steps, seed=seeds[0])
    side = [str(tmp_path / f"side_{s}") for s in seeds]
    stacked = multiseed.train_seeds_in_parallel(cfg, seeds, str(tmp_path / "group"), side, model=TinyDropoutNet(),
                                                loader_fn=_pinned_loader(records, seeds[0]))
    for i, s in enumerate(seeds):
        alone = str(tmp_path / f"alone_{s}")
        state = train.train_and_evaluate(multiseed.seed_config(cfg, s), alone, model=TinyDropoutNet(),
                                         progress=False, loader_fn=_pinned_loader(records, seeds[0]))
        got, want = _losses(side[i]), _losses(alone)
        assert sorted(got) == sorted(want) == list(range(1, steps + 1))
        np.testing.assert_allclose([got[k] for k in sorted(got)], [want[k] for k in sorted(want)], rtol=2e-5)
        mine = multiseed.unstack_tree(stacked, i)
        for a, b in zip(jax.tree.leaves(mine.params), jax.tree.leaves(state.params)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=1e-6)
        # The seed's own folder holds a final checkpoint under its own seed.
        manager = checkpointing.make_manager(side[i], read_only=True)
        assert manager.latest_step() == steps and checkpointing.read_config(manager, steps)["seed"] == s
    # Seeds really differ (own init and dropout), and the group's stacked checkpoints are gone.
    firsts = {_losses(w)[1] for w in side}
    assert len(firsts) == len(seeds)
    assert not os.path.exists(checkpointing.checkpoint_dir(str(tmp_path / "group")))


def test_interrupted_group_resumes_exactly(tmp_path, monkeypatch):
    records = make_records(8, 16, 24, 8)
    seeds, cfg = (0, 1), tiny_config(num_train_steps=4, checkpoint_every_steps=1)
    straight = [str(tmp_path / f"straight_{s}") for s in seeds]
    multiseed.train_seeds_in_parallel(cfg, seeds, str(tmp_path / "g1"), straight, model=TinyDropoutNet(),
                                      loader_fn=_pinned_loader(records, 0))
    resumed, group = [str(tmp_path / f"resumed_{s}") for s in seeds], str(tmp_path / "g2")
    calls, real = [], multiseed.parallel.shard_batch

    def stop_at_third_batch(batch, mesh):  # the process "dies" after step 2 was checkpointed
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(batch, mesh)

    monkeypatch.setattr(multiseed.parallel, "shard_batch", stop_at_third_batch)
    with pytest.raises(KeyboardInterrupt):
        multiseed.train_seeds_in_parallel(cfg, seeds, group, resumed, model=TinyDropoutNet(),
                                          loader_fn=_pinned_loader(records, 0))
    monkeypatch.setattr(multiseed.parallel, "shard_batch", real)
    assert checkpointing.make_manager(group, read_only=True).latest_step() == 2
    multiseed.train_seeds_in_parallel(cfg, seeds, group, resumed, model=TinyDropoutNet(),
                                      loader_fn=_pinned_loader(records, 0))
    for a, b in zip(straight, resumed):
        got, want = _losses(b), _losses(a)
        assert sorted(got) == [1, 2, 3, 4]
        assert [got[k] for k in range(1, 5)] == [want[k] for k in range(1, 5)]  # bit for bit
