"""Seeds side by side (tofjax.training.multiseed): K seeds in one vmapped step give each seed the losses of
its own single run on the same batches."""

import os

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from standin import loader_fn_for, make_records, tiny_config
from tofjax.training import checkpointing, multiseed, train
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


def test_side_by_side_with_augmentation_equals_single_runs(tiny_dataset, tmp_path):
    """config.data.augment reaches the stacked loader: through the real loader, with augmentation
    other than the defaults (what a loader given no augment= would use), each seed of the group
    still equals its single run on the same (first seed's) augmented batches."""
    from tofjax.data.pipeline import make_loader

    seeds, steps = (3, 5), 3
    cfg = tiny_config(num_train_steps=steps, seed=seeds[0], batch_size=2, **{
        "data.root": tiny_dataset, "data.height": 48, "data.width": 64, "data.num_points": 16})
    cfg.data.augment.flip_p, cfg.data.augment.hole_p, cfg.data.augment.brightness = 1.0, 0.0, 0.0
    pinned = lambda *a, seed=0, **k: make_loader(*a, seed=seeds[0], **k)  # noqa: E731
    side = [str(tmp_path / f"side_{s}") for s in seeds]
    multiseed.train_seeds_in_parallel(cfg, seeds, str(tmp_path / "group"), side, model=TinyDropoutNet(),
                                      loader_fn=pinned)
    for s, wd in zip(seeds, side):
        alone = str(tmp_path / f"alone_{s}")
        train.train_and_evaluate(multiseed.seed_config(cfg, s), alone, model=TinyDropoutNet(), progress=False,
                                 loader_fn=pinned)
        got, want = _losses(wd), _losses(alone)
        assert sorted(got) == sorted(want) == list(range(1, steps + 1))
        np.testing.assert_allclose([got[k] for k in sorted(got)], [want[k] for k in sorted(want)], rtol=2e-5)


class _TwoProcesses:
    """jax as tofjax.parallel sees it in process 0 of 2 (everything else is the real jax)."""

    def __getattr__(self, name):
        return getattr(jax, name)

    @staticmethod
    def process_count():
        return 2


def test_stacked_loader_is_the_single_runs_under_two_processes(tmp_path, monkeypatch):
    """Under 2 processes each loads its half of config.batch_size, side by side as alone (and
    with the same augmentation, seed, source...: the loader arguments are the same)."""
    calls = []

    class Built(Exception):
        pass

    def recording_loader(root, split, **kwargs):
        calls.append({"root": root, "split": split, **kwargs})
        raise Built  # the arguments are all this test needs

    monkeypatch.setattr(multiseed.parallel, "jax", _TwoProcesses())
    cfg = tiny_config(num_train_steps=2)
    with pytest.raises(Built):
        train.train_and_evaluate(cfg, str(tmp_path / "alone"), model=TinyDropoutNet(), progress=False,
                                 loader_fn=recording_loader)
    with pytest.raises(Built):
        multiseed.train_seeds_in_parallel(cfg, (cfg.seed, cfg.seed + 1), str(tmp_path / "group"),
                                          [str(tmp_path / "a"), str(tmp_path / "b")], model=TinyDropoutNet(),
                                          loader_fn=recording_loader)
    alone, stacked = calls
    assert cfg.batch_size == 4 and (alone["batch_size"], stacked["batch_size"]) == (2, 2)
    assert stacked == alone


def test_nonfinite_step_between_log_steps_is_counted_for_every_seed(tmp_path):
    """Steps 1 and 3 see a NaN sample, the log is written at steps 2 and 4: each seed's log still
    counts both skipped updates."""
    records = make_records(8, 16, 24, 8, nan_sample=1)
    inner = loader_fn_for(records)
    in_order = lambda *a, **k: inner(*a, **{**k, "train": False})  # noqa: E731  (unshuffled: batch 1 holds it)
    cfg = tiny_config(num_train_steps=4, log_every_steps=2)
    seeds = (0, 1)
    side = [str(tmp_path / f"side_{s}") for s in seeds]
    multiseed.train_seeds_in_parallel(cfg, seeds, str(tmp_path / "group"), side, model=TinyDropoutNet(),
                                      loader_fn=in_order)
    for wd in side:
        rows = read_jsonl(os.path.join(wd, "train.jsonl"))
        assert [(r["step"], r["skipped_steps"], r["finite"]) for r in rows] == [(2, 1, 1.0), (4, 2, 1.0)]
