"""grain pipeline: batch format, determinism across worker counts, checkpoints, epochs, shards."""

import numpy as np
import pytest

from tofjax.data.livingroom import LivingRoomSource
from tofjax.data.pipeline import make_dataset, make_loader

KW = dict(batch_size=2, num_points=32, seed=1, shard_index=0, shard_count=1, max_depth=40.0)


def take(ds, n):
    it = iter(ds)
    out = [next(it) for _ in range(n)]
    if hasattr(it, "close"):
        it.close()
    return out


def same(a, b):
    return len(a) == len(b) and all(np.array_equal(x[k], y[k]) for x, y in zip(a, b) for k in x)


def test_batch_format(tiny_dataset):
    b = take(make_loader(tiny_dataset, "train", **KW), 1)[0]
    shapes = {k: v.shape for k, v in b.items()}
    assert shapes == {"rgb": (2, 48, 64, 3), "sparse_depth": (2, 48, 64, 1), "points": (2, 32, 8),
                      "point_mask": (2, 32), "gt": (2, 48, 64, 1), "K": (2, 4)}
    assert b["point_mask"].dtype == bool and all(b[k].dtype == np.float32 for k in b if k != "point_mask")
    assert 0 <= b["rgb"].min() and b["rgb"].max() <= 1 and b["gt"].max() <= 40
    assert not b["points"][~b["point_mask"]].any()


def test_same_batches_with_0_1_2_workers(tiny_dataset):
    ref = take(make_loader(tiny_dataset, "train", train=True, **KW), 4)
    for w in (1, 2):
        assert same(ref, take(make_loader(tiny_dataset, "train", train=True, worker_count=w, **KW), 4)), w


def test_checkpoint_resume(tiny_dataset):
    ds = make_loader(tiny_dataset, "train", train=True, **KW)
    it = iter(ds)
    for _ in range(2):
        next(it)
    state = it.get_state()
    rest = [next(it) for _ in range(3)]
    it2 = iter(ds)
    it2.set_state(state)
    assert same(rest, [next(it2) for _ in range(3)])


def test_epochs_reshuffle_and_eval_is_fixed(tiny_dataset):
    # 6 train records, batch 2: epoch 0 = batches 0-2, epoch 1 = 3-5.
    b = take(make_loader(tiny_dataset, "train", train=True, **KW), 6)
    e0 = np.concatenate([x["gt"] for x in b[:3]])
    e1 = np.concatenate([x["gt"] for x in b[3:]])
    assert not np.array_equal(e0, e1)                                 # another order and augmentation
    ev = take(make_loader(tiny_dataset, "test", num_epochs=2, **KW), 3)   # 3 records: batches 2+1, 2+1
    assert np.array_equal(ev[0]["gt"][:1], ev[1]["gt"][1:])  # epoch 2 starts with record 0 again, unaugmented
    assert ev[1]["gt"].shape[0] == 2 and len(take(make_loader(tiny_dataset, "test", num_epochs=1, **KW), 2)) == 2


def test_sharding_is_disjoint(tiny_dataset):
    kw = dict(KW, shard_count=2, batch_size=1)
    a = take(make_loader(tiny_dataset, "train", num_epochs=1, **dict(kw, shard_index=0)), 3)
    b = take(make_loader(tiny_dataset, "train", num_epochs=1, **dict(kw, shard_index=1)), 3)
    ga = {x["gt"].tobytes() for x in a}
    assert len(ga) == 3 and not ga & {x["gt"].tobytes() for x in b}


def test_tof_visual_and_keep_fraction(tiny_dataset):
    kw = dict(KW, num_epochs=1)
    tof = take(make_loader(tiny_dataset, "test", input_mode="tof", **kw), 1)[0]["sparse_depth"]
    full = take(make_loader(tiny_dataset, "test", input_mode="tof_visual", **kw), 1)[0]["sparse_depth"]
    half = take(make_loader(tiny_dataset, "test", input_mode="tof_visual", visual_keep_fraction=0.5, **kw),
                1)[0]["sparse_depth"]
    none = take(make_loader(tiny_dataset, "test", input_mode="tof_visual", visual_keep_fraction=0.0, **kw),
                1)[0]["sparse_depth"]
    n_t, n_f, n_h = (tof > 0).sum(), (full > 0).sum(), (half > 0).sum()
    assert n_f > n_t and abs((n_h - n_t) - 0.5 * (n_f - n_t)) <= 2
    assert np.array_equal(none, tof)
    again = take(make_loader(tiny_dataset, "test", input_mode="tof_visual", visual_keep_fraction=0.5, **kw),
                 1)[0]["sparse_depth"]
    assert np.array_equal(half, again)


def test_livingroom_as_test_set(shared_dir):
    src = LivingRoomSource(str(shared_dir / "data" / "livingroom_seq"), max_range=1.5, input_mode="tof_visual")
    assert len(src) == 5
    rec = src.load(0)
    assert rec["tof"].max() <= 1.5 * 1.05 and (rec["tof"] > 0).mean() < (rec["gt"] > 0).mean()
    assert (rec["visual"] > 0).sum() > (rec["tof"] > 0).sum()
    b = take(make_dataset(src, num_epochs=1, **dict(KW, batch_size=1)), 1)[0]
    assert b["rgb"].shape == (1, 480, 640, 3) and b["point_mask"].all()
    np.testing.assert_allclose(b["K"][0], [525.0, 525.0, 319.5, 239.5])


def test_per_sequence_intrinsics_override_the_roots(tiny_dataset, tmp_path):
    import json
    import shutil

    from tofjax.data.pipeline import LaserToFSource

    root = tmp_path / "mixed"
    shutil.copytree(tiny_dataset, root)
    src = LaserToFSource(str(root), "test")
    seq = src.entries[0]["rgb_name"].split("/")[0]
    root_K = src.load(0)["K"]
    # This sequence was filmed with another camera, described at 96x128: scaled to 48x64.
    (root / seq / "intrinsics.json").write_text(json.dumps(
        {"fx": 100.0, "fy": 110.0, "cx": 60.0, "cy": 50.0, "height": 96, "width": 128}))
    src = LaserToFSource(str(root), "test")
    np.testing.assert_allclose(src.load(0)["K"], [50.0, 55.0, 30.0, 25.0])
    val = LaserToFSource(str(root), "val")                   # another sequence keeps the root's
    assert not val.entries[0]["rgb_name"].startswith(seq + "/")
    np.testing.assert_allclose(val.load(0)["K"], root_K)


def test_fit_crop_and_pad_to_multiples_of_16():
    from tofjax.data.fit import fit_maps

    rgb = np.arange(40 * 56 * 3, dtype=np.float32).reshape(40, 56, 3)
    depth = np.ones((40, 56), np.float32)
    K = np.array([50.0, 50.0, 28.0, 20.0])
    maps, Kc = fit_maps({"rgb": rgb, "depth": depth, "visual": None}, K, "crop")
    assert maps["rgb"].shape == (32, 48, 3) and maps["depth"].shape == (32, 48) and maps["visual"] is None
    np.testing.assert_array_equal(maps["rgb"], rgb[4:36, 4:52])
    np.testing.assert_allclose(Kc, [50.0, 50.0, 24.0, 16.0])   # the principal point moves with the crop
    maps, Kp = fit_maps({"rgb": rgb, "depth": depth}, K, "pad")
    assert maps["depth"].shape == (48, 64) and maps["depth"][40:].max() == 0 and maps["depth"][:, 56:].max() == 0
    np.testing.assert_array_equal(maps["rgb"][:40, :56], rgb)
    np.testing.assert_allclose(Kp, K)


def test_loader_at_any_size_with_fit(tmp_path):
    from tofjax.commands import make_data
    from tofjax.errors import DataError

    root = str(tmp_path / "odd")
    assert make_data.main(["--out", root, "--sequences", "2", "--frames", "1", "--height", "40", "--width", "56",
                           "--quiet"]) == 0
    for fit, shape in (("crop", (32, 48)), ("pad", (48, 64))):
        batch = next(iter(make_loader(root, "test", batch_size=1, num_points=16, fit=fit, max_depth=40.0)))
        assert batch["rgb"].shape == (1, *shape, 3) and batch["gt"].shape == (1, *shape, 1)
    with pytest.raises(DataError, match=r"000000.png: 56x40 is not a multiple of 16.*--fit"):
        next(iter(make_loader(root, "test", batch_size=1, num_points=16, fit="none", max_depth=40.0)))
