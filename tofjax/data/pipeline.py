"""Deterministic grain input pipelines yielding CONTRACTS batch dicts.

Every random choice is derived from (seed, record index, epoch) with numpy Generators, never
from grain's or numpy's global state, and batching happens after the (optional) worker
processes, so the same seed gives the same batches bit for bit with 0, 1 or 2 workers.

    global index i -> epoch = i // n, position = i % n
                   -> record = permutation(seed, epoch)[position]   (train; identity otherwise)
                   -> load, (augment), assemble with rng(seed, record, epoch)
"""

from __future__ import annotations

import json
import logging
import os

import grain
import numpy as np

from tofjax.data.augment import AugmentConfig, augment
from tofjax.data.fit import FIT_MODES, fit_maps, size_error
from tofjax.data.laser_tof import VISUAL_FOLDER, load_split, read_entry
from tofjax.errors import DataError
from tofjax.data.sample import assemble_sample
from tofjax.data.slam_sim import combine_tof_visual
from tofjax.data.synthetic import intrinsics_for_size

INPUT_MODES = ("tof", "tof_visual")
DATA_FORMATS = ("laser_tof", "nyu")
_log = logging.getLogger("tofjax.data")


def read_dataset_intrinsics(root: str, name: str = "intrinsics.json"):
    """(K (4,) fx, fy, cx, cy pixels, (height, width) they are for) from <root>/<name>, or None
    if absent."""
    path = os.path.join(root, name)
    if not os.path.exists(path):
        return None
    try:
        with open(path, encoding="utf-8") as f:
            d = json.load(f)
        return np.array([d["fx"], d["fy"], d["cx"], d["cy"]], np.float64), (int(d["height"]), int(d["width"]))
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise DataError(f"{path}: need fx, fy, cx, cy, height, width ({type(e).__name__}: {e})") from None


class LaserToFSource:
    """Records of a LASER-ToF-layout split; load(i) -> dict rgb, tof, visual, gt, K.

    K comes from <root>/<sequence>/intrinsics.json when present (a test set may mix cameras),
    else <root>/intrinsics.json, each scaled if a record has another size than the file states,
    else the LASER-ToF intrinsics scaled from 640x480.

    image_size (H, W): every record must have it (one-line error naming the file otherwise).
    fit: None (sizes as they are), or "none" / "crop" / "pad" (`tofjax.data.fit`): records of any
    size are accepted and made a multiple of 16 ("none": must already be one).
    visual_folder: where the ToF&Visual maps are read from (input_mode "tof_visual"): the default
    SLAM's sparse_visual/, or another simulated SLAM's (tofjax.data.slam_sim.SLAM_VARIANTS).
    """

    def __init__(self, root: str, split: str, input_mode: str = "tof", split_file: str | None = None,
                 image_size: tuple[int, int] | None = None, fit: str | None = None,
                 visual_folder: str = VISUAL_FOLDER):
        if input_mode not in INPUT_MODES:
            raise DataError(f"input_mode: unknown {input_mode!r}; use one of {INPUT_MODES}")
        if fit is not None and fit not in FIT_MODES:
            raise DataError(f"fit: unknown {fit!r}; use one of {', '.join(FIT_MODES)}")
        path = split_file or os.path.join(root, "split.json")
        splits = load_split(path)
        if split not in splits:
            raise DataError(f"{path}: no split {split!r} (has {sorted(splits)})")
        self.root, self.input_mode, self.entries = root, input_mode, list(splits[split])
        self.image_size = None if image_size is None else tuple(int(v) for v in image_size)
        self.fit = fit
        self.visual_folder = visual_folder
        self.intrinsics = read_dataset_intrinsics(root)
        self._sequence_intrinsics: dict[str, tuple | None] = {}

    def __len__(self) -> int:
        return len(self.entries)

    def intrinsics_for(self, entry: dict):
        """(K, (h, w)) of the entry's sequence file, else of the root's, else None."""
        seq = os.path.normpath(entry["rgb_name"]).split(os.sep)[0]
        if seq not in self._sequence_intrinsics:
            own = read_dataset_intrinsics(os.path.join(self.root, seq))
            self._sequence_intrinsics[seq] = own if own is not None else self.intrinsics
        return self._sequence_intrinsics[seq]

    def load(self, i: int) -> dict:
        entry = self.entries[i]
        rec = read_entry(self.root, entry, self.input_mode, self.visual_folder)
        h, w = rec["gt"].shape
        where = os.path.join(self.root, entry["rgb_name"])
        if self.image_size is not None and (h, w) != self.image_size:
            raise DataError(f"{where}: {h}x{w} image, "
                            f"the config expects {self.image_size[0]}x{self.image_size[1]}")
        intrinsics = self.intrinsics_for(entry)
        if intrinsics is None:
            rec["K"] = intrinsics_for_size(h, w)
        else:
            K, (kh, kw) = intrinsics
            rec["K"] = K * np.array([w / kw, h / kh, w / kw, h / kh])
        if self.fit == "none" and (reason := size_error(w, h)):
            raise DataError(f"{where}: {reason}")
        if self.fit in ("crop", "pad"):
            try:
                maps, rec["K"] = fit_maps({k: rec[k] for k in ("rgb", "tof", "visual", "gt")}, rec["K"], self.fit)
            except ValueError as e:
                raise DataError(f"{where}: {e}") from None
            rec.update(maps)
        return rec


def make_source(root: str, split: str, *, data_format: str = "laser_tof", input_mode: str = "tof",
                split_file: str | None = None, image_size: tuple[int, int] | None = None,
                nyu_samples: int = 500, seed: int = 0, fit: str | None = None,
                visual_folder: str = VISUAL_FOLDER):
    """The record source of one split: LASER-ToF layout, or NYUv2 .h5 files (`tofjax.data.nyu`).

    image_size (H, W): LASER-ToF records must have it (one-line error otherwise); NYU frames are
    centre-cropped to it (e.g. 224x304 for the model's multiple-of-16 sizes). fit: see
    LaserToFSource (NYU frames are always cropped). visual_folder: see LaserToFSource.
    """
    if data_format == "laser_tof":
        return LaserToFSource(root, split, input_mode, split_file, image_size, fit, visual_folder)
    if data_format == "nyu":
        from tofjax.data.nyu import CROP_H, CROP_W, NyuSource

        if input_mode != "tof":
            raise DataError(f"input_mode: NYUv2 has only the uniform samples ('tof'), not {input_mode!r}")
        return NyuSource(root, split_file or os.path.join(root, "split.json"), split, nyu_samples, seed,
                         image_size or (CROP_H, CROP_W))
    raise DataError(f"data format: unknown {data_format!r}; use one of {DATA_FORMATS}")


def num_samples(root: str, split: str, **source_kwargs) -> int:
    """Number of records in a split (for epoch-based schedules)."""
    return len(make_source(root, split, **source_kwargs))


def keep_visual(tof: np.ndarray, visual: np.ndarray, fraction: float, rng: np.random.Generator):
    """ToF&Visual map keeping `fraction` of its visual-only pixels (the SLAM-degradation protocol)."""
    if fraction >= 1.0:
        return visual
    only = np.flatnonzero((visual > 0) & (tof <= 0))
    drop = rng.permutation(only)[int(round(fraction * len(only))):]
    out = visual.copy().ravel()
    out[drop] = 0.0
    return out.reshape(visual.shape)


class ProcessRecord:
    """Picklable per-index transform: this process's stream index -> one sample dict.

    The data order is global and independent of the process count: global sample g of the
    stream is record perm_epoch[g % n] (train: a fresh permutation per epoch; else in order),
    global batch t holds samples [t G, (t + 1) G), and process p of P reads its slice
    [t G + p L, t G + (p + 1) L) with L = G / P. So P processes see, together, exactly the
    batches one process would, and a run may resume with another process count.
    """

    def __init__(self, source, *, num_points: int, seed: int, train: bool, visual_keep_fraction: float,
                 augment_cfg: AugmentConfig | None, local_batch: int = 1, process_index: int = 0,
                 max_depth: float, process_count: int = 1, num_real: int | None = None,
                 max_unreadable: int = 0, order_seed: int | None = None):
        self.source, self.num_points, self.seed, self.train = source, num_points, int(seed), train
        # The shuffling may take its own seed (config.seed_sources.data_order); the draws of the
        # augmentation and point subsampling take `seed`.
        self.order_seed = self.seed if order_seed is None else int(order_seed)
        if not 0.0 <= float(visual_keep_fraction) <= 1.0:
            raise DataError(f"visual_keep_fraction: must be in [0, 1], got {visual_keep_fraction}")
        self.visual_keep_fraction = float(visual_keep_fraction)
        self.augment_cfg = augment_cfg or AugmentConfig()
        self.max_depth = float(max_depth)
        self.n = len(source)
        self.local_batch, self.process_index, self.process_count = (
            int(local_batch), int(process_index), int(process_count))
        # Global samples from num_real on only pad the last global batch of a multi-process
        # evaluation (every process must run as many batches): their GT is zero, so they have no
        # valid pixel and drop out of every metric.
        self.num_real = None if num_real is None else int(num_real)
        # > 0: a record that cannot be read is replaced by the next readable one and the sample
        # names those it passed over ("unreadable"); the training loop counts them.
        self.max_unreadable = int(max_unreadable)
        self._perm = (None, None)

    def global_index(self, index: int) -> int:
        """This process's stream index -> the global stream index."""
        step, r = divmod(int(index), self.local_batch)
        return (step * self.process_count + self.process_index) * self.local_batch + r

    def record_for(self, index: int) -> tuple[int, int]:
        """(record, epoch) of this process's stream index."""
        epoch, pos = divmod(self.global_index(index), self.n)
        if self.train:
            cached = self._perm   # one read: reader threads may replace it concurrently
            if cached[0] != epoch:
                cached = (epoch, np.random.default_rng([self.order_seed, epoch, 11]).permutation(self.n))
                self._perm = cached
            pos = int(cached[1][pos])
        return int(pos), epoch

    def load(self, record: int) -> tuple[dict, list[int]]:
        """(the record's maps, the unreadable records passed over to get them).

        Any failure to read is a DataError whose message starts with the file; with
        max_unreadable > 0 the next records are tried in order (the same ones every time, so
        batches and resumes stay exact) and each skipped one is logged by name.
        """
        passed = []
        for tried in range(self.n):
            r = (record + tried) % self.n
            try:
                return self.source.load(r), passed
            except (DataError, OSError, ValueError, KeyError, IndexError) as e:
                error = e if isinstance(e, DataError) else DataError(f"record {r}: {type(e).__name__}: {e}")
                if self.max_unreadable <= 0:
                    raise error from None
                _log.warning("skipping an unreadable training file (config.data.max_unreadable=%d): %s",
                             self.max_unreadable, str(error).splitlines()[0])
                passed.append(r)
        raise DataError(f"dataset: none of its {self.n} records can be read")

    def __call__(self, index: int, _element=None) -> dict:
        record, epoch = self.record_for(index)
        rec, passed_over = self.load(record)
        sparse = rec["tof"]
        if rec.get("visual") is not None:
            # Fixed per record (no epoch): an evaluation protocol must see the same points.
            vis = keep_visual(rec["tof"], rec["visual"], self.visual_keep_fraction,
                              np.random.default_rng([self.seed, record, 3]))
            sparse = combine_tof_visual(rec["tof"], vis)
        rng = np.random.default_rng([self.seed, record, epoch if self.train else 0])
        rgb = rec["rgb"]
        if rgb.dtype == np.uint8:
            rgb = rgb.astype(np.float32)
            rgb /= 255.0  # (in place: one 640x480x3 float array fewer per sample)
        gt, K = rec["gt"], rec["K"]
        if self.train:
            rgb, sparse, gt, K = augment(rgb, sparse, gt, K, rng, self.augment_cfg)
        if self.num_real is not None and self.global_index(index) >= self.num_real:
            gt = np.zeros_like(gt)
        sample = assemble_sample(rgb, sparse, gt, K, self.num_points, rng, max_depth=self.max_depth)
        if self.max_unreadable > 0:  # the records passed over, -1 padded (more is an error anyway)
            ids = np.full(self.max_unreadable + 1, -1, np.int64)
            ids[:min(len(passed_over), len(ids))] = passed_over[:len(ids)]
            sample["unreadable"] = ids
        return sample


def _shard(shard_index, shard_count):
    if shard_index is None or shard_count is None:
        import jax   # lazily: only the sharding needs it
        return jax.process_index(), jax.process_count()
    return int(shard_index), int(shard_count)


def make_dataset(source, *, batch_size: int, max_depth: float, num_points: int = 2000, seed: int = 0,
                 train: bool = False,
                 visual_keep_fraction: float = 1.0, num_epochs: int | None = None, worker_count: int = 0,
                 drop_remainder: bool | None = None, shard_index: int | None = None,
                 shard_count: int | None = None, augment_cfg: AugmentConfig | None = None,
                 read_threads: int = 2, start_batch: int = 0,
                 max_unreadable: int = 0, order_seed: int | None = None) -> grain.IterDataset:
    """grain IterDataset of this process's batches from any source with __len__ and load(i).

    batch_size is the per-process batch L (the global batch is L x shard_count); shard_index /
    shard_count default to jax.process_index() / jax.process_count(). See ProcessRecord for
    the order, which does not depend on the process count. start_batch skips that many global
    batches (resuming a run written by another number of processes). Sparse input and GT are
    clipped to max_depth metres. max_unreadable > 0: see ProcessRecord.load (the batches then
    carry "unreadable" (B, max_unreadable + 1) int64: the records each sample passed over, -1
    padded). order_seed: the shuffling's seed (default `seed`, which the augmentation and point
    subsampling draws take).
    """
    if len(source) == 0:
        raise DataError("dataset: the split has no records")
    index, count = _shard(shard_index, shard_count)
    drop = train if drop_remainder is None else drop_remainder
    global_batch = batch_size * count
    num_real = None
    if num_epochs is None:
        ds = grain.MapDataset.range(len(source)).repeat(None)
    else:
        total = len(source) * int(num_epochs)
        full, rest = divmod(total, global_batch)
        if drop or not rest:
            ds = grain.MapDataset.range(full * batch_size)
        elif count == 1:  # the last, short batch as it is
            ds = grain.MapDataset.range(full * batch_size + rest)
        else:  # every process runs the last global batch, filled with padding samples
            ds = grain.MapDataset.range((full + 1) * batch_size)
            num_real = total
    fn = ProcessRecord(source, num_points=num_points, seed=seed, train=train,
                       visual_keep_fraction=visual_keep_fraction, augment_cfg=augment_cfg,
                       local_batch=batch_size, process_index=index, process_count=count, num_real=num_real,
                       max_depth=max_depth, max_unreadable=max_unreadable, order_seed=order_seed)
    ds = ds.map_with_index(fn)
    if start_batch:
        ds = ds[int(start_batch) * batch_size:]
    ds = ds.to_iter_dataset(grain.ReadOptions(num_threads=read_threads, prefetch_buffer_size=2 * batch_size))
    if worker_count > 0:
        ds = ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=worker_count, per_worker_buffer_size=2))
    return ds.batch(batch_size, drop_remainder=drop)


def make_loader(root: str, split: str, *, batch_size: int, max_depth: float, num_points: int = 2000, seed: int = 0,
                train: bool = False, input_mode: str = "tof", visual_keep_fraction: float = 1.0,
                num_epochs: int | None = None, worker_count: int = 0, drop_remainder: bool | None = None,
                split_file: str | None = None, data_format: str = "laser_tof",
                image_size: tuple[int, int] | None = None, nyu_samples: int = 500,
                fit: str | None = None, augment: dict | None = None, visual_folder: str = VISUAL_FOLDER,
                **kwargs) -> grain.IterDataset:
    """Batches of a dataset at `root` (split JSON root/split.json by default): the LASER-ToF
    layout, or NYUv2 with data_format="nyu" (see `make_source`, also for visual_folder).

    Yields dicts rgb (B,H,W,3), sparse_depth (B,H,W,1), points (B,N,8), point_mask (B,N) bool,
    gt (B,H,W,1), K (B,4), numpy float32. The iterator is checkpointable
    (`it.get_state()` / `it.set_state(state)`). augment: fields of AugmentConfig (training
    only; config.data.augment). Sparse input and GT are clipped to max_depth metres (the
    model's range, config.model.max_depth).
    """
    if augment is not None:
        unknown = sorted(set(augment) - set(AugmentConfig.__dataclass_fields__))
        if unknown:
            raise DataError(f"data.augment: unknown field(s) {unknown}; known: "
                            f"{sorted(AugmentConfig.__dataclass_fields__)}")
        kwargs["augment_cfg"] = AugmentConfig(**dict(augment))
    src = make_source(root, split, data_format=data_format, input_mode=input_mode, split_file=split_file,
                      image_size=image_size, nyu_samples=nyu_samples, seed=seed, fit=fit,
                      visual_folder=visual_folder)
    return make_dataset(src, batch_size=batch_size, max_depth=max_depth, num_points=num_points, seed=seed, train=train,
                        visual_keep_fraction=visual_keep_fraction, num_epochs=num_epochs,
                        worker_count=worker_count, drop_remainder=drop_remainder, **kwargs)
