import numpy as np
import pytest

from tofjax.groundtruth import read_depth_png, read_map, read_poses, write_depth_png, write_ply


def test_ply_binary_and_ascii_roundtrip(tmp_path):
    pts = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    for binary in (True, False):
        path = tmp_path / f"m{int(binary)}.ply"
        write_ply(path, pts, binary=binary)
        np.testing.assert_allclose(read_map(path), pts, atol=1e-5)


def test_ply_with_extra_properties_and_faces(tmp_path):
    # Double-precision xyz after an intensity, colour, a face element after the vertices.
    dt = np.dtype([("intensity", "<f4"), ("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1")])
    rec = np.zeros(3, dt)
    rec["x"], rec["y"], rec["z"] = [1, 2, 3], [4, 5, 6], [7, 8, 9]
    header = (b"ply\nformat binary_little_endian 1.0\ncomment test\nelement vertex 3\n"
              b"property float intensity\nproperty double x\nproperty double y\nproperty double z\n"
              b"property uchar red\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n")
    path = tmp_path / "x.ply"
    path.write_bytes(header + rec.tobytes() + b"\x03" + np.array([0, 1, 2], "<i4").tobytes())
    np.testing.assert_array_equal(read_map(path), [[1, 4, 7], [2, 5, 8], [3, 6, 9]])


def test_map_errors(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        read_map(tmp_path / "missing.ply")
    (tmp_path / "bad.ply").write_bytes(b"hello")
    with pytest.raises(ValueError, match="bad.ply: not a PLY"):
        read_map(tmp_path / "bad.ply")
    np.save(tmp_path / "nan.npy", np.array([[0, 0, np.nan]]))
    with pytest.raises(ValueError, match="non-finite"):
        read_map(tmp_path / "nan.npy")
    np.save(tmp_path / "empty.npy", np.zeros((0, 3)))
    with pytest.raises(ValueError, match="empty"):
        read_map(tmp_path / "empty.npy")
    (tmp_path / "m.xyz").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="unknown map format"):
        read_map(tmp_path / "m.xyz")


def test_pose_formats(tmp_path):
    pose = np.eye(4)
    pose[:3, 3] = [1, 2, 3]
    np.savetxt(tmp_path / "a.txt", np.stack([pose, pose]).reshape(2, 16))
    np.savetxt(tmp_path / "kitti.txt", np.stack([pose, pose])[:, :3].reshape(2, 12))
    (tmp_path / "tum.txt").write_text("# t tx ty tz qx qy qz qw\n1.5 1 2 3 0 0 0 1\n")
    (tmp_path / "o.log").write_text("0 0 1\n" + "\n".join(" ".join(map(str, r)) for r in pose) + "\n")
    np.save(tmp_path / "p.npy", pose[None])
    for name in ("a.txt", "kitti.txt", "tum.txt", "o.log", "p.npy"):
        poses, stamps = read_poses(tmp_path / name)
        np.testing.assert_allclose(poses[0], pose, atol=1e-12)
    assert read_poses(tmp_path / "tum.txt")[1].tolist() == [1.5]
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="bad.txt"):
        read_poses(tmp_path / "bad.txt")


def test_depth_png_roundtrip(tmp_path):
    d = np.array([[0.0, 1.2345], [40.0, np.nan]], np.float32)
    write_depth_png(tmp_path / "gt" / "0.png", d)
    back = read_depth_png(tmp_path / "gt" / "0.png")
    np.testing.assert_allclose(back, [[0.0, 1.234], [40.0, 0.0]], atol=1e-3)
    assert not list((tmp_path / "gt").glob(".tmp-*"))
