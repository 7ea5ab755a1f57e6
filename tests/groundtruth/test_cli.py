import numpy as np

from tofjax.groundtruth import read_depth_png, write_ply
from tofjax.commands.gt import main


def _wall_map(z=3.0, n=200):
    g = np.linspace(-3, 3, n)
    xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    return np.concatenate([xy, np.full((len(xy), 1), z)], 1)


def test_gt_from_ply_map(tmp_path):
    write_ply(tmp_path / "map.ply", _wall_map())
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[1, 2, 3] = 1.0                           # second pose 1 m closer to the wall
    np.savetxt(tmp_path / "poses.txt", poses.reshape(2, 16))
    out = tmp_path / "seq000"
    rc = main(["--map", str(tmp_path / "map.ply"), "--poses", str(tmp_path / "poses.txt"),
               "--intrinsics", "20,20,11.5,8.5", "--height", "18", "--width", "24", "--out", str(out)])
    assert rc == 0
    d0 = read_depth_png(out / "gt" / "000000.png")
    d1 = read_depth_png(out / "gt" / "000001.png")
    assert d0.shape == (18, 24)
    assert np.allclose(d0[d0 > 0], 3.0) and np.allclose(d1[d1 > 0], 2.0)
    assert (d0 > 0).mean() > 0.9
    rc = main(["--map", str(tmp_path / "map.ply"), "--poses", str(tmp_path / "poses.txt"),
               "--intrinsics", "20,20,11.5,8.5", "--height", "18", "--width", "24",
               "--occlusion-filter", "min", "--out", str(tmp_path / "min")])
    assert rc == 0    # one wall, nothing occluded: both filters give the same GT
    np.testing.assert_array_equal(read_depth_png(tmp_path / "min" / "gt" / "000001.png"), d1)


def test_gt_simulate(tmp_path):
    out = tmp_path / "sim"
    rc = main(["--simulate", "stairs", "--seed", "1", "--frames", "2", "--height", "24", "--width", "32",
               "--points-per-second", "20000", "--out", str(out), "--save-map", str(tmp_path / "m.npy")])
    assert rc == 0
    assert sorted(p.name for p in (out / "gt").iterdir()) == ["000000.png", "000001.png"]
    assert (out / "poses.txt").is_file() and np.load(tmp_path / "m.npy").shape[1] == 3
    # The saved map and poses reproduce the same GT through the map route.
    rc = main(["--map", str(tmp_path / "m.npy"), "--poses", str(out / "poses.txt"), "--height", "24",
               "--width", "32", "--intrinsics", ",".join(map(str, _k(24, 32))), "--out", str(tmp_path / "re")])
    assert rc == 0
    a = read_depth_png(out / "gt" / "000001.png")
    b = read_depth_png(tmp_path / "re" / "gt" / "000001.png")
    assert (a > 0).mean() > 0.3 and np.mean(a == b) > 0.99


def _k(h, w):
    from tofjax.data.synthetic import intrinsics_for_size
    return intrinsics_for_size(h, w)


def test_bad_inputs_give_one_line_errors(tmp_path, capsys):
    np.save(tmp_path / "nan.npy", np.array([[0, 0, np.nan]]))
    np.save(tmp_path / "poses.npy", np.eye(4)[None])
    np.save(tmp_path / "skew.npy", np.diag([1.0, 2.0, 1.0, 1.0])[None])
    np.save(tmp_path / "ok.npy", _wall_map(n=10))
    base = ["--intrinsics", "20,20,11.5,8.5", "--height", "18", "--width", "24", "--out", str(tmp_path / "o")]
    cases = [
        (["--map", str(tmp_path / "nan.npy"), "--poses", str(tmp_path / "poses.npy")] + base, "non-finite"),
        (["--map", str(tmp_path / "ok.npy"), "--poses", str(tmp_path / "skew.npy")] + base, "not a rigid"),
        (["--map", str(tmp_path / "ok.npy"), "--poses", str(tmp_path / "poses.npy"),
          "--intrinsics", "1,2,3", "--height", "18", "--width", "24", "--out", str(tmp_path / "o")], "4 values"),
        (["--map", str(tmp_path / "ok.npy"), "--poses", str(tmp_path / "poses.npy"),
          "--intrinsics", "20,20,11.5,8.5", "--height", "0", "--width", "24", "--out", str(tmp_path / "o")],
         "image size"),
        (["--simulate", "moon", "--out", str(tmp_path / "o")], "unknown scene kind"),
        (["--map", str(tmp_path / "ok.npy"), "--poses", str(tmp_path / "poses.npy"), "--window", "4"] + base,
         "window"),
        (["--map", str(tmp_path / "ok.npy"), "--poses", str(tmp_path / "poses.npy"),
          "--occlusion-filter", "median"] + base, "--occlusion-filter: unknown filter 'median'"),
    ]
    for argv, msg in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert msg in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "o").exists()             # nothing written on failure


def test_truncated_npy_map_error_names_the_file(tmp_path, capsys):
    np.save(tmp_path / "poses.npy", np.eye(4)[None])
    full = tmp_path / "full.npy"
    np.save(full, _wall_map(n=30))
    cut = tmp_path / "cut.npy"
    cut.write_bytes(full.read_bytes()[:300])
    rc = main(["--map", str(cut), "--poses", str(tmp_path / "poses.npy"), "--intrinsics", "20,20,11.5,8.5",
               "--height", "18", "--width", "24", "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("tofjax gt: error: ") and str(cut) in err, err
    assert not (tmp_path / "o").exists()
