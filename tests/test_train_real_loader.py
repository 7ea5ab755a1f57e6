"""Exact resume through the real grain loader (augmentation, per-epoch shuffling, iterator
state in the checkpoint), with the stand-in network to keep it fast."""

import os

from standin import TinyNet, tiny_config
from tofjax.training import train
from tofjax.logging_utils import read_jsonl


def _train(workdir, steps, root):
    cfg = tiny_config(num_train_steps=steps, **{"data.root": root, "data.height": 48,
                                                  "data.width": 64, "data.num_points": 16,
                                                  "batch_size": 2, "steps_per_epoch": -1,
                                                  "checkpoint_every_steps": 1})
    train.train_and_evaluate(cfg, str(workdir), model=TinyNet(), progress=False)
    rows = read_jsonl(os.path.join(workdir, "train.jsonl"))
    assert [r["step"] for r in rows] == list(range(1, steps + 1))  # one row per step, no repeats
    return {r["step"]: r["loss"] for r in rows}


def test_resume_with_the_real_loader_is_exact(tiny_dataset, tmp_path):
    dataset = tiny_dataset
    steps_per_epoch = train.resolve_steps_per_epoch(tiny_config(**{"data.root": dataset,
                                                                   "steps_per_epoch": -1,
                                                                   "batch_size": 2}))
    assert steps_per_epoch >= 2
    total = 2 * steps_per_epoch + 1          # crosses two epoch boundaries (new shuffles)
    half = steps_per_epoch + 1               # stop mid-epoch
    straight = _train(tmp_path / "straight", total, dataset)
    _train(tmp_path / "resumed", half, dataset)
    resumed = _train(tmp_path / "resumed", total, dataset)   # a new run restores the checkpoint
    assert sorted(resumed) == sorted(straight) == list(range(1, total + 1))
    assert resumed == straight               # bit for bit, data order and augmentation included
    assert len(set(straight.values())) > 1
