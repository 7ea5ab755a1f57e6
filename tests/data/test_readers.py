"""Readers (LASER-ToF, NYUv2) and bad input: one-line errors naming the file."""

import json
import os
import shutil

import cv2
import h5py
import numpy as np
import pytest

from tofjax.errors import DataError
from tofjax.data.laser_tof import load_split, make_split, read_depth_png, read_entry
from tofjax.data.nyu import NyuSource
from tofjax.data.pipeline import make_loader

KW = dict(batch_size=1, num_points=16, seed=0, shard_index=0, shard_count=1, num_epochs=1, max_depth=40.0)


@pytest.fixture
def ds(tiny_dataset, tmp_path):
    """A private, writable copy of the tiny dataset."""
    dst = tmp_path / "ds"
    shutil.copytree(tiny_dataset, dst)
    return str(dst)


def first(ds_, split="train"):
    return load_split(os.path.join(ds_, "split.json"))[split][0]


def one_line_error(fn, *names):
    with pytest.raises(DataError) as e:
        fn()
    msg = str(e.value)
    assert "\n" not in msg and all(n in msg for n in names), msg
    return msg


def test_make_split_keeps_sequences_unseen(tiny_dataset):
    a, b = make_split(tiny_dataset, seed=0), make_split(tiny_dataset, seed=0)
    assert a == b
    seqs = {k: {e["rgb_name"].split("/")[0] for e in v} for k, v in a.items()}
    assert len(seqs["test"]) == 1 and not seqs["test"] & seqs["train"] and not seqs["val"] & seqs["train"]
    assert any(make_split(tiny_dataset, seed=s)["test"] != a["test"] for s in range(1, 6))


def test_missing_file(ds):
    e = first(ds)
    os.remove(os.path.join(ds, e["gt_name"]))
    one_line_error(lambda: read_entry(ds, e), e["gt_name"], "not found")


def test_8bit_depth(ds):
    e = first(ds)
    cv2.imwrite(os.path.join(ds, e["guide_name"]), np.zeros((48, 64), np.uint8))
    one_line_error(lambda: read_entry(ds, e), e["guide_name"], "16-bit")


def test_size_mismatch(ds):
    e = first(ds)
    cv2.imwrite(os.path.join(ds, e["gt_name"]), np.zeros((24, 32), np.uint16))
    one_line_error(lambda: read_entry(ds, e), e["gt_name"], "differs")


def test_corrupt_png(ds):
    e = first(ds)
    with open(os.path.join(ds, e["rgb_name"]), "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n garbage")
    one_line_error(lambda: read_entry(ds, e), e["rgb_name"], "corrupt")


def test_unknown_split_key(ds):
    path = os.path.join(ds, "split.json")
    with open(path, "w") as f:
        json.dump({"train": [], "holdout": []}, f)
    one_line_error(lambda: load_split(path), "split.json", "holdout")
    with open(path, "w") as f:
        json.dump({"train": [{"rgb_name": "a"}]}, f)
    one_line_error(lambda: load_split(path), "split.json", "train[0]")


def test_empty_sparse_map_is_all_masked(ds):
    e = first(ds)
    cv2.imwrite(os.path.join(ds, e["guide_name"]), np.zeros((48, 64), np.uint16))
    b = next(iter(make_loader(ds, "train", **KW)))
    assert not b["point_mask"].any() and not b["sparse_depth"].any() and b["gt"].any()


@pytest.mark.parametrize("workers", [0, 1])
def test_error_in_pipeline_names_file(ds, workers):
    e = first(ds)
    os.remove(os.path.join(ds, e["rgb_name"]))
    it = iter(make_loader(ds, "train", worker_count=workers, **KW))
    with pytest.raises(Exception) as exc:
        next(it)
    assert e["rgb_name"] in str(exc.value) or e["rgb_name"] in repr(exc.value.__cause__)


def write_h5(path, rgb, depth):
    with h5py.File(path, "w") as f:
        f["rgb"], f["depth"] = rgb, depth


def test_nyu_protocol_and_bad_depth(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (3, 480, 640), dtype=np.uint8)
    depth = rng.uniform(0.5, 8, (480, 640)).astype(np.float32)
    write_h5(tmp_path / "a.h5", rgb, depth)
    bad = depth.copy()
    bad[5, 5] = np.nan
    write_h5(tmp_path / "nan.h5", rgb, bad)
    bad[5, 5] = -1.0
    write_h5(tmp_path / "neg.h5", rgb, bad)
    write_h5(tmp_path / "mismatch.h5", rgb, depth[:100])
    (tmp_path / "split.json").write_text(json.dumps({"train": [{"filename": "a.h5"}, "nan.h5", "neg.h5",
                                                              "mismatch.h5"]}))
    src = NyuSource(str(tmp_path), str(tmp_path / "split.json"), "train")
    rec = src.load(0)
    assert rec["rgb"].shape == (228, 304, 3) and rec["gt"].shape == (228, 304)
    assert (rec["tof"] > 0).sum() == 500 and np.array_equal(rec["tof"], src.load(0)["tof"])
    np.testing.assert_allclose(rec["K"][:2], [259.43, 259.73], atol=0.01)
    one_line_error(lambda: src.load(1), "nan.h5", "NaN")
    one_line_error(lambda: src.load(2), "neg.h5", "negative")
    one_line_error(lambda: src.load(3), "mismatch.h5", "differ")
    (tmp_path / "bad.json").write_text(json.dumps({"training": []}))
    one_line_error(lambda: NyuSource(str(tmp_path), str(tmp_path / "bad.json"), "train"), "bad.json", "training")


def test_read_depth_png_units(tmp_path):
    p = str(tmp_path / "d.png")
    cv2.imwrite(p, np.full((4, 4), 1234, np.uint16))
    np.testing.assert_allclose(read_depth_png(p), 1.234)


def test_nyu_through_the_loader_at_the_model_size(tmp_path):
    """data_format="nyu": 224x304 crops (multiple of 16), 500 samples inside the crop, points."""
    rng = np.random.default_rng(1)
    for name in ("a.h5", "b.h5"):
        write_h5(tmp_path / name, rng.integers(0, 255, (3, 480, 640), dtype=np.uint8),
                 rng.uniform(0.5, 8, (480, 640)).astype(np.float32))
    (tmp_path / "split.json").write_text(json.dumps({"train": ["a.h5", "b.h5"]}))
    b = next(iter(make_loader(str(tmp_path), "train", batch_size=2, num_points=500,
                              data_format="nyu", image_size=(224, 304), max_depth=40.0)))
    assert b["rgb"].shape == (2, 224, 304, 3) and b["gt"].shape == (2, 224, 304, 1)
    assert [(s > 0).sum() for s in b["sparse_depth"]] == [500, 500]
    assert b["point_mask"].all()
    # cy moved by the extra 2 rows cropped from 228 to 224 (and by the 304x228 centre crop).
    np.testing.assert_allclose(b["K"][0, 3], 253.736166 / 2 - (240 - 224) // 2, atol=1e-3)
    one_line_error(lambda: make_loader(str(tmp_path), "train", batch_size=1, data_format="kitti", max_depth=40.0),
                   "kitti")


def test_loader_checks_the_configured_image_size(tiny_dataset):
    it = iter(make_loader(tiny_dataset, "train", batch_size=1, num_points=16, image_size=(64, 96), max_depth=40.0))
    with pytest.raises(Exception) as exc:
        next(it)
    assert "the config expects 64x96" in str(exc.value) or "64x96" in repr(exc.value.__cause__)


def test_loader_uses_the_dataset_intrinsics(tiny_dataset, tmp_path):
    import shutil

    b = next(iter(make_loader(tiny_dataset, "test", batch_size=1, num_points=16, max_depth=40.0)))
    written = json.load(open(os.path.join(tiny_dataset, "intrinsics.json")))
    np.testing.assert_allclose(b["K"][0], [written[k] for k in ("fx", "fy", "cx", "cy")], rtol=1e-6)
    other = tmp_path / "other"
    shutil.copytree(tiny_dataset, other)
    (other / "intrinsics.json").write_text(json.dumps(dict(written, fx=100.0, cx=30.0)))
    b2 = next(iter(make_loader(str(other), "test", batch_size=1, num_points=16, max_depth=40.0)))
    assert b2["K"][0, 0] == 100.0 and b2["K"][0, 2] == 30.0
    # Back-projection follows: x = (u - cx) z / fx.
    p, m = b2["points"][0], b2["point_mask"][0]
    u, z = p[m, 1] + 320.0, p[m, 4]
    np.testing.assert_allclose(p[m, 2], (u - 30.0) * z / 100.0, rtol=1e-4, atol=1e-5)
    (other / "intrinsics.json").write_text("{}")
    one_line_error(lambda: make_loader(str(other), "test", batch_size=1, max_depth=40.0), "intrinsics.json")


def test_more_bad_inputs(tmp_path, tiny_dataset):
    (tmp_path / "list.json").write_text(json.dumps([{"filename": "a.h5"}]))
    one_line_error(lambda: NyuSource(str(tmp_path), str(tmp_path / "list.json"), "train"),
                   "list.json", "JSON object")
    one_line_error(lambda: make_loader(tiny_dataset, "test", batch_size=1, input_mode="tof_visual",
                                       visual_keep_fraction=-0.25, max_depth=40.0), "visual_keep_fraction")
