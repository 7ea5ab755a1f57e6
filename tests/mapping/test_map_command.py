"""`tofjax map` end to end on tiny data: a make-data sequence, the living-room sequence, the
model-completed depth of the shared tiny demo checkpoint (slow), and one-line errors."""

import json
import os
import shutil

import cv2
import numpy as np
import pytest

from tofjax.commands import map as map_cmd
from tofjax.mapping import build
from tofjax.mapping.occupancy import OCCUPIED

from test_cli import demo_dir  # noqa: F401  (the session's shared tiny demo run)


def _seq(root):
    return os.path.join(root, sorted(d for d in os.listdir(root) if d.startswith("seq"))[0])


def _one_error(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("tofjax map: error: "), err
    return err[0]


def test_map_synthetic_sequence_gt_and_tof(tiny_dataset, tmp_path):
    seq = _seq(tiny_dataset)
    pos = np.loadtxt(os.path.join(seq, "poses.txt")).reshape(-1, 4, 4)[:, :3, 3]
    lo, hi = pos.min(axis=0) - 6.5, pos.max(axis=0) + 6.5
    bounds = ",".join(f"{v:.2f}" for v in [lo[0], lo[1], -0.5, hi[0], hi[1], 4.0])
    out = {}
    for depth in ("gt", "tof"):
        d = str(tmp_path / depth)
        assert map_cmd.main(["--data", seq, "--depth", depth, "--out", d, "--stride", "2", "--progress=false",
                             "--max_range", "6", "--bounds", bounds]) == 0
        assert sorted(os.listdir(d)) == ["grid.npz", "map.json", "slice.png", "topdown.png"]
        grid, spec, params, rest = build.load_grid(os.path.join(d, "grid.npz"))
        assert params.stride == 2 and rest["poses"].shape == (3, 4, 4) and list(rest["up"][:1]) == [2]
        assert cv2.imread(os.path.join(d, "topdown.png")).shape[2] == 3
        out[depth] = rest["states"]
        summary = json.load(open(os.path.join(d, "map.json")))
        assert summary["voxels"]["occupied"] == int((rest["states"] == OCCUPIED).sum()) > 0
    # the same grid for both (given bounds): the exact depth maps much more than the 3 m ToF
    assert (out["gt"] == OCCUPIED).sum() > 2 * (out["tof"] == OCCUPIED).sum()


def test_map_livingroom_with_octomap_agreement(shared_dir, tmp_path, capsys):
    pytest.importorskip("octomap")
    d = str(tmp_path / "lr")
    assert map_cmd.main(["--data", str(shared_dir / "data" / "livingroom_seq"), "--depth", "tof", "--out", d,
                         "--stride", "8", "--frames", "0:2", "--octomap", "--progress=false"]) == 0
    assert "OctoMap agreement" in capsys.readouterr().out
    s = json.load(open(os.path.join(d, "map.json")))
    assert s["layout"] == "redwood" and s["frames"] == 2 and s["up_axis"] == [1, -1.0]
    assert s["octomap"]["agree_fraction"] > 0.995 and s["octomap"]["observed"] > 500


def test_bad_inputs_are_one_line_errors_and_write_nothing(tiny_dataset, tmp_path, capsys):
    seq = tmp_path / "seq"
    shutil.copytree(_seq(tiny_dataset), seq)
    shutil.copy(os.path.join(tiny_dataset, "intrinsics.json"), tmp_path / "intrinsics.json")
    out = str(tmp_path / "out")
    base = ["--data", str(seq), "--out", out, "--progress=false"]
    assert map_cmd.main(base + ["--depth", "model"]) == 2
    assert "--workdir is required" in _one_error(capsys)
    assert map_cmd.main(base + ["--bounds", "1,2,3"]) == 2
    assert "--bounds" in _one_error(capsys)
    assert map_cmd.main(base + ["--p_hit", "0.3"]) == 2
    assert "p_hit" in _one_error(capsys)
    poses = np.loadtxt(seq / "poses.txt")
    poses[1, 3] = np.nan
    np.savetxt(seq / "poses.txt", poses)
    assert map_cmd.main(base) == 2
    assert "poses.txt: frame 1: pose has NaN" in _one_error(capsys)
    np.savetxt(seq / "poses.txt", poses[:2])
    assert map_cmd.main(base) == 2
    assert "2 poses for 3 colour frames" in _one_error(capsys)
    os.remove(seq / "poses.txt")
    assert map_cmd.main(base) == 2
    assert "poses.txt: missing" in _one_error(capsys)
    assert not os.path.exists(out)


@pytest.mark.slow
def test_map_model_completed_depth(demo_dir, tiny_dataset, tmp_path):  # noqa: F811
    d = str(tmp_path / "model")
    assert map_cmd.main(["--data", _seq(tiny_dataset), "--depth", "model", "--workdir",
                         os.path.join(demo_dir, "run"), "--out", d, "--stride", "4", "--progress=false"]) == 0
    s = json.load(open(os.path.join(d, "map.json")))
    assert s["checkpoint_step"] >= 1 and s["model_input"] == "tof" and s["voxels"]["free"] > 0
