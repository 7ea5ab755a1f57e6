"""make-data determinism and layout; show-sample output."""

import filecmp
import json
import os

import cv2
import numpy as np

from tofjax.cli import main as cli
from tofjax.data.laser_tof import load_split


def tree(root):
    return sorted(os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs)


def test_layout_split_and_determinism(tiny_dataset, tmp_path):
    again = tmp_path / "again"
    assert cli(["make-data", "--out", str(again), "--seed", "3", "--sequences", "4", "--frames", "3",
                "--height", "48", "--width", "64", "--quiet"]) == 0
    files = tree(tiny_dataset)
    assert files == tree(again) and not any(f.endswith(".tmp") for f in files)
    assert all(filecmp.cmp(os.path.join(tiny_dataset, f), again / f, shallow=False) for f in files)
    seqs = sorted({f.split("/")[0] for f in files if "/" in f})
    assert len(seqs) == 4
    for sub in ("color", "gt", "sparse", "sparse_visual"):
        img = cv2.imread(os.path.join(tiny_dataset, seqs[0], sub, "000000.png"), cv2.IMREAD_UNCHANGED)
        assert img.shape[:2] == (48, 64) and img.dtype == (np.uint8 if sub == "color" else np.uint16)
    split = load_split(os.path.join(tiny_dataset, "split.json"))
    seq_of = {k: {e["rgb_name"].split("/")[0] for e in v} for k, v in split.items()}
    assert seq_of["test"] and seq_of["val"] and not (seq_of["test"] | seq_of["val"]) & seq_of["train"]
    assert sum(len(v) for v in split.values()) == 12
    # The ToF&Visual map contains the ToF map.
    e = split["train"][0]
    tof = cv2.imread(os.path.join(tiny_dataset, e["guide_name"]), cv2.IMREAD_UNCHANGED)
    vis = cv2.imread(os.path.join(tiny_dataset, e["guide_name"].replace("/sparse/", "/sparse_visual/")),
                     cv2.IMREAD_UNCHANGED)
    assert np.array_equal(vis[tof > 0], tof[tof > 0]) and (vis > 0).sum() >= (tof > 0).sum()
    with open(os.path.join(tiny_dataset, "intrinsics.json")) as f:
        assert json.load(f)["width"] == 64


def test_other_seed_differs(tiny_dataset, tmp_path):
    out = tmp_path / "s4"
    assert cli(["make-data", "--out", str(out), "--seed", "4", "--sequences", "2", "--frames", "1",
                "--height", "48", "--width", "64", "--quiet"]) == 0
    a = os.path.join(tiny_dataset, "seq000_corridor", "color", "000000.png")
    assert not filecmp.cmp(a, out / "seq000_corridor" / "color" / "000000.png", shallow=False)


def test_bad_arguments(tmp_path):
    assert cli(["make-data", "--out", str(tmp_path / "x"), "--kinds", "cave", "--quiet"]) == 2
    assert cli(["make-data", "--out", str(tmp_path / "x"), "--sequences", "4", "--test_sequences", "2",
                "--val_sequences", "2", "--quiet"]) == 2  # no training sequence left
    assert not (tmp_path / "x").exists()


def test_held_out_sequence_counts(tmp_path):
    out = tmp_path / "d"
    assert cli(["make-data", "--out", str(out), "--sequences", "7", "--frames", "2", "--height", "16",
                "--width", "16", "--test_sequences", "3", "--val_sequences", "2", "--quiet"]) == 0
    split = json.loads((out / "split.json").read_text())
    seqs = {k: {e["rgb_name"].split("/")[0] for e in v} for k, v in split.items()}
    assert [len(seqs[k]) for k in ("train", "val", "test")] == [2, 2, 3]
    assert not (seqs["train"] & seqs["test"]) and not (seqs["train"] & seqs["val"]) and not (seqs["val"] & seqs["test"])
    assert len(split["test"]) == 3 * 2


def test_show_sample(tiny_dataset, tmp_path):
    out = tmp_path / "s.png"
    assert cli(["show-sample", tiny_dataset, "--index", "1", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img.shape[1] == 4 * 64 and img.shape[0] > 48
    assert cli(["show-sample", tiny_dataset, "--index", "99", "--out", str(out)]) == 2


def test_reconstruction_gt_source(tmp_path):
    out = tmp_path / "rec"
    assert cli(["make-data", "--out", str(out), "--seed", "1", "--sequences", "2", "--frames", "2",
                "--height", "48", "--width", "64", "--gt-source", "reconstruction", "--quiet"]) == 0
    gt = cv2.imread(str(out / "seq000_corridor" / "gt" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert gt.dtype == np.uint16 and gt.shape == (48, 64) and (gt > 0).any()


SMALL = ["--seed", "1", "--frames", "1", "--height", "16", "--width", "16", "--quiet"]


def test_non_empty_out_is_refused_or_replaced_whole(tmp_path, capsys):
    out, fresh = tmp_path / "ds", tmp_path / "fresh"
    assert cli(["make-data", "--out", str(out), "--sequences", "3"] + SMALL) == 0
    # Same folder again with fewer sequences: refused, nothing touched.
    before = {f: open(out / f, "rb").read() for f in tree(out)}
    assert cli(["make-data", "--out", str(out), "--sequences", "2"] + SMALL) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("tofjax make-data: error: ") and "--overwrite" in err[0]
    assert {f: open(out / f, "rb").read() for f in tree(out)} == before
    # --overwrite replaces it whole: no stale seq002 in split.json, byte-identical to a fresh run.
    assert cli(["make-data", "--out", str(out), "--sequences", "2", "--overwrite"] + SMALL) == 0
    assert cli(["make-data", "--out", str(fresh), "--sequences", "2"] + SMALL) == 0
    assert tree(out) == tree(fresh) and not any(f.startswith("seq002") for f in tree(out))
    assert all(filecmp.cmp(out / f, fresh / f, shallow=False) for f in tree(out))
    assert "seq002" not in open(out / "split.json").read()
    assert sorted(os.listdir(tmp_path)) == ["ds", "fresh"]  # no temporary folders left
    # A folder holding anything make-data does not write is never cleared.
    (out / "notes.txt").write_text("mine")
    assert cli(["make-data", "--out", str(out), "--sequences", "2", "--overwrite"] + SMALL) == 2
    assert "notes.txt" in capsys.readouterr().err and (out / "notes.txt").exists()


def test_show_sample_titles_never_overlap_at_96_px():
    from tofjax.data.preview import render_sample

    rng = np.random.default_rng(0)
    h, w = 48, 96
    gt = rng.uniform(1, 5, (h, w)).astype(np.float32)
    tof = np.where(rng.random((h, w)) < 0.5, gt, 0).astype(np.float32)   # "ToF (2300 px)"
    rec = {"rgb": np.full((h, w, 3), 200, np.uint8), "tof": tof, "visual": gt.copy(), "gt": gt}
    img = render_sample(rec)
    assert img.shape[1] == 4 * w
    strip = img[: img.shape[0] - h - 40]          # above the panels, below nothing
    assert strip.shape[0] >= 14
    for k in range(4):
        panel = strip[:, k * w:(k + 1) * w]
        assert panel[:, 2:-2].max() > 128, k      # each title is there ...
        assert panel[:, -2:].max() == 0, k        # ... and ends inside its own panel
    # The panels below the strip are the images themselves, untouched by text.
    assert np.array_equal(img[strip.shape[0]:strip.shape[0] + h, :w], rec["rgb"])


def test_show_sample_of_a_tof_only_folder(tiny_dataset, tmp_path, capsys):
    import shutil

    root = tmp_path / "tof_only"
    shutil.copytree(tiny_dataset, root)
    for seq in os.listdir(root):
        shutil.rmtree(root / seq / "sparse_visual", ignore_errors=True)
    out = tmp_path / "s.png"
    assert cli(["show-sample", str(root), "--index", "0", "--out", str(out)]) == 0
    assert "no ToF&Visual map" in capsys.readouterr().err
    assert cv2.imread(str(out)).shape[1] == 4 * 64


def test_slam_variants_for_the_slam_table(tiny_dataset, tmp_path):
    from tofjax.data import loaders
    from tofjax.data.pipeline import make_loader
    from standin import load_config

    out = tmp_path / "variants"
    assert cli(["make-data", "--out", str(out), "--seed", "3", "--sequences", "4", "--frames", "3",
                "--height", "48", "--width", "64", "--quiet", "--slam_variants", "shi_tomasi,no_ba"]) == 0
    # The default maps are untouched by the variants: byte-identical to the fixture's.
    for f in tree(tiny_dataset):
        assert filecmp.cmp(os.path.join(tiny_dataset, f), out / f, shallow=False), f
    read = lambda seq, sub: cv2.imread(str(out / seq / sub / "000000.png"), cv2.IMREAD_UNCHANGED)  # noqa: E731
    seq = "seq000_corridor"
    tof, orb = read(seq, "sparse"), read(seq, "sparse_visual")
    shi, no_ba = read(seq, "sparse_visual_shi_tomasi"), read(seq, "sparse_visual_no_ba")
    only = lambda m: (m > 0) & (tof == 0)  # noqa: E731
    assert np.array_equal(only(no_ba), only(orb)) and only(orb).any()  # the same ORB points ...
    assert not np.array_equal(no_ba[only(orb)], orb[only(orb)])        # ... with other depths
    assert not np.array_equal(only(shi), only(orb))                    # other keypoints
    assert all(np.array_equal(m[tof > 0], tof[tof > 0]) for m in (shi, no_ba))
    # The protocols read them; on a folder without them they say where the maps come from.
    cfg = load_config()
    cfg.data.root, cfg.data.height, cfg.data.width = str(out), 48, 64
    batches = {p: next(iter(loaders.make_eval_loader(cfg, "test", p, make_loader))) for p in ("tof_visual", "no_ba")}
    assert not np.array_equal(batches["tof_visual"]["sparse_depth"], batches["no_ba"]["sparse_depth"])
    assert loaders.missing_inputs(cfg, "test", "shi_tomasi") is None
    cfg.data.root = tiny_dataset
    assert "--slam_variants" in loaders.missing_inputs(cfg, "test", "no_ba")
    assert cli(["make-data", "--out", str(tmp_path / "bad"), "--slam_variants", "superpoint"]) == 2


def test_balance_kinds_holds_out_every_scene_kind(tmp_path):
    out = tmp_path / "d"
    assert cli(["make-data", "--out", str(out), "--sequences", "8", "--frames", "1", "--height", "16",
                "--width", "16", "--test_sequences", "4", "--val_sequences", "2", "--balance_kinds",
                "--quiet"]) == 0
    split = json.loads((out / "split.json").read_text())
    kinds = {k: sorted(e["rgb_name"].split("/")[0].split("_", 1)[1] for e in v) for k, v in split.items()}
    assert kinds["test"] == ["corridor", "courtyard", "hall", "stairs"]  # one sequence of each kind
    assert len(set(kinds["val"])) == 2 and len(kinds["train"]) == 2
