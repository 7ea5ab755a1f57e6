"""End to end through the CLI on tiny synthetic data (real ToFormer, 32x48, 64 points):
demo (data -> 1 train step -> checkpoint -> eval vs baselines -> report), then eval, predict,
convert, bench smoke tests and the one-line errors for bad input."""

import json
import os
import shutil

import cv2
import numpy as np
import pytest

from tofjax import bench, demo
from tofjax.commands import convert, eval as eval_cmd, predict, train as train_cmd

from standin import REPO

TINY = ["--config.data.height=32", "--config.data.width=48", "--config.data.num_points=64",
        "--config.batch_size=2", "--config.eval_batch_size=2", "--config.eval_max_batches=1"]
FIXTURE = os.path.join(os.path.dirname(REPO), "shared", "reference", "fixtures",
                       "ref_b1_128x160_seed0_state_dict.npz")


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    """One tiny demo run per test session, shared by the pytest-xdist workers through a file lock
    in their common temp folder (each worker would otherwise compile and train on its own)."""
    import fcntl

    base = tmp_path_factory.getbasetemp()
    # xdist workers get <session>/popen-gwN as base; without xdist the base is the session folder.
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    work = str(shared / "shared_demo")
    with open(shared / "shared_demo.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not os.path.exists(os.path.join(work, "report", "README.md")):
            shutil.rmtree(work, ignore_errors=True)
            rc = demo.main(["--workdir", work, "--sequences", "3", "--frames", "2", "--steps", "1",
                            "--num_panels", "1", "--progress=false"] + TINY)
            assert rc == 0
        fcntl.flock(lock, fcntl.LOCK_UN)
    return work


def test_demo_end_to_end(demo_dir):
    run = os.path.join(demo_dir, "run")
    assert os.listdir(os.path.join(run, "checkpoints")) and os.path.isdir(os.path.join(run, "checkpoints", "1"))
    assert len(open(os.path.join(run, "train.jsonl")).readlines()) == 1
    assert any(f.startswith("events") for f in os.listdir(os.path.join(run, "tb", "train")))
    res = json.load(open(os.path.join(demo_dir, "report", "test_tof", "metrics.json")))
    assert set(res["results"]) == {"model", "nearest", "idw"}
    assert all(np.isfinite(r["metrics"]["rmse"]) for r in res["results"].values())
    readme = open(os.path.join(demo_dir, "report", "README.md")).read()
    assert "| idw |" in readme and "rel_by_range.png" in readme
    assert os.path.exists(os.path.join(demo_dir, "report", "test_tof_visual", "panels", "sample_000.png"))


def test_eval_cli(demo_dir, tmp_path):
    rc = eval_cmd.main(["--workdir", os.path.join(demo_dir, "run"), "--protocol", "slam50", "--max_batches", "1",
                        "--num_panels", "0", "--out", str(tmp_path), "--progress=false"])
    assert rc == 0
    res = json.load(open(tmp_path / "test_slam50" / "metrics.json"))
    assert res["meta"]["protocol"] == "slam50" and res["results"]["model"]["num_samples"] == 2


def test_predict_cli(demo_dir, tmp_path):
    split = json.load(open(os.path.join(demo_dir, "data", "split.json")))
    entry = split["test"][0]
    out = str(tmp_path / "pred.png")
    rc = predict.main(["--workdir", os.path.join(demo_dir, "run"),
                       "--rgb", os.path.join(demo_dir, "data", entry["rgb_name"]),
                       "--sparse", os.path.join(demo_dir, "data", entry["guide_name"]),
                       "--intrinsics", "40.2,40.2,24.3,18.8", "--out", out])
    assert rc == 0
    img = cv2.imread(out, cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint16 and img.shape == (32, 48)
    assert os.path.exists(str(tmp_path / "pred_preview.png"))


def test_convert_cli(tmp_path):
    rc = convert.main(["--torch", FIXTURE, "--out", str(tmp_path / "conv")])
    assert rc == 0 and os.path.isdir(tmp_path / "conv" / "checkpoints" / "0" / "state")


def test_bench_cli_tiny(tmp_path):
    out = str(tmp_path / "bench.json")
    assert bench.main(["--sizes", "32x48", "--points", "64", "--repeats", "1", "--out", out]) == 0
    res = json.load(open(out))
    assert res["parameters"] == 7_610_537 and res["sizes"][0]["gflops"] > 0
    assert res["paper"] == {"row": "F", "gflops_480x640": 507.49, "parameters": 7_610_537}
    assert 0 < res["sizes"][0]["gflops_conv_linear"] < res["sizes"][0]["gflops_paper_convention"]


def test_bad_inputs_are_one_line_errors(demo_dir, tmp_path, capsys):
    cfg = os.path.join(REPO, "experiments", "configs", "synthetic_demo.py")

    def err(main, argv):
        assert main(argv) == 2
        lines = [ln for ln in capsys.readouterr().err.splitlines() if "error:" in ln]
        assert len(lines) == 1, lines
        return lines[0]

    assert "unknown config field 'nope'" in err(train_cmd.main, ["--config", cfg, "--config.nope=1", "--workdir", str(tmp_path)])
    assert "no such workdir" in err(eval_cmd.main, ["--workdir", str(tmp_path / "missing")])
    run = os.path.join(demo_dir, "run")
    assert "model.knn_k" in err(train_cmd.main, ["--config", cfg, "--workdir", run, "--config.model.knn_k=10"] + TINY)
    broken = str(tmp_path / "broken")
    shutil.copytree(run, broken)
    for root, _, files in os.walk(os.path.join(broken, "checkpoints", "1", "state")):
        for name in files:
            open(os.path.join(root, name), "wb").write(b"garbage")
    assert "corrupt" in err(eval_cmd.main, ["--workdir", broken, "--max_batches", "1"])
