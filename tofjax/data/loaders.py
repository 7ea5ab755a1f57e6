"""The training and evaluation loaders of a run's config: the one place that turns config.data
(and the evaluation protocols) into `tofjax.data.pipeline.make_loader` arguments, for a single
run, seeds side by side, evaluation and the sweep alike.
"""

from __future__ import annotations

import os
from typing import Callable

import ml_collections

from tofjax import parallel
from tofjax.seeding import source_seeds
from tofjax.errors import ConfigError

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



def default_loader_fn() -> Callable:
    from tofjax.data.pipeline import make_loader

    return make_loader


def make_train_loader(config: ml_collections.ConfigDict, *, loader_fn: Callable | None = None,
                      start_batch: int = 0):
    """The training loader of `config`, for a single run and for seeds side by side alike.

    Shuffled with the data-order seed, augmented (config.data.augment) and subsampled with the
    augmentation seed (both config.seed unless config.seed_sources says otherwise), endless, full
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
    seeds = source_seeds(config)
    if seeds["data_order"] != seeds["augmentation"]:  # stand-in loaders need not know it either
        extra["order_seed"] = seeds["data_order"]
    return loader_fn(d.root, d.train_split, batch_size=parallel.local_batch_size(config.batch_size),
                     num_points=d.num_points, seed=seeds["augmentation"], train=True, input_mode=d.input_mode,
                     visual_keep_fraction=d.visual_keep_fraction, num_epochs=None,
                     worker_count=d.worker_count, drop_remainder=True, augment=d.augment.to_dict(),
                     **data_source_kwargs(config), **extra)


def make_eval_loader(config, split: str, protocol: str, loader_fn: Callable | None = None,
                     batch_size: int | None = None, source_overrides: dict | None = None):
    """The deterministic (no augmentation, one epoch, no dropped remainder) loader of a split.

    source_overrides replace entries of data_source_kwargs(config), e.g.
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


def data_source_kwargs(config) -> dict:
    """What the loader needs besides the split to find and check the records (format, size)."""
    d = config.data
    return {"data_format": d.format, "image_size": (d.height, d.width), "nyu_samples": d.nyu_samples,
            "max_depth": float(config.model.max_depth)}  # the one depth range: the model's


def num_split_samples(config, split: str) -> int:
    """Size of a split of config.data.root, from the data package."""
    from tofjax.data.pipeline import num_samples

    source = {k: v for k, v in data_source_kwargs(config).items() if k != "max_depth"}  # a loader setting
    return num_samples(config.data.root, split, input_mode=config.data.input_mode, seed=config.seed, **source)


def num_train_samples(config) -> int:
    """Size of the training split (needed for epoch-based schedules)."""
    return num_split_samples(config, config.data.train_split)
