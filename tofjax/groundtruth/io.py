"""Point-cloud maps (PLY ascii / binary_little_endian, .npy), pose files and GT PNGs.

Only what reconstruction GT needs: the x, y, z of the `vertex` element of a PLY (other
properties and elements are skipped), (M, >=3) .npy arrays, pose lists and uint16 millimetre
depth PNGs. Every reader raises a one-line ValueError naming the file on bad input.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from tofjax.errors import InputError

__all__ = ["read_map", "read_ply", "write_ply", "read_poses", "write_depth_png", "read_depth_png"]

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _parse_header(raw: bytes, path: str):
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise InputError(f"{path}: not a PLY file (missing 'ply' magic or 'end_header')")
    body_start = raw.index(b"\n", end) + 1
    lines = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt, elements = None, []  # elements: [name, count, [(prop, dtype or ('list', ...))]]
    for line in lines[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append([tok[1], int(tok[2]), []])
        elif tok[0] == "property":
            if not elements:
                raise InputError(f"{path}: PLY property before any element")
            if tok[1] == "list":
                elements[-1][2].append((tok[4], ("list", tok[2], tok[3])))
            elif tok[1] in _PLY_TYPES:
                elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
            else:
                raise InputError(f"{path}: unknown PLY property type {tok[1]!r}")
    if fmt not in ("ascii", "binary_little_endian"):
        raise InputError(f"{path}: PLY format {fmt!r} not supported (ascii, binary_little_endian)")
    return fmt, elements, body_start


def read_ply(path) -> np.ndarray:
    """x, y, z of a PLY's vertices -> (M, 3) float64. Elements after `vertex` are ignored."""
    path = str(path)
    raw = Path(path).read_bytes()
    fmt, elements, start = _parse_header(raw, path)
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise InputError(f"{path}: PLY has no 'vertex' element")
    vi = names.index("vertex")
    _, count, props = elements[vi]
    pnames = [p[0] for p in props]
    if not {"x", "y", "z"} <= set(pnames):
        raise InputError(f"{path}: PLY vertex element lacks x/y/z properties (has {pnames})")
    if any(isinstance(p[1], tuple) for p in props):
        raise InputError(f"{path}: list properties in the vertex element are not supported")
    if fmt == "ascii":
        text = raw[start:].decode("ascii", errors="replace").splitlines()
        skip = sum(e[1] for e in elements[:vi])  # elements before vertex take one line each
        rows = text[skip : skip + count]
        if len(rows) < count:
            raise InputError(f"{path}: PLY truncated, {len(rows)} of {count} vertex lines")
        try:
            table = np.array([r.split()[: len(props)] for r in rows], dtype=np.float64)
        except ValueError as exc:
            raise InputError(f"{path}: bad PLY vertex line ({exc})") from None
        if table.shape != (count, len(props)):
            raise InputError(f"{path}: PLY vertex lines do not have {len(props)} values")
        cols = [pnames.index(c) for c in "xyz"]
        pts = table[:, cols] if count else np.zeros((0, 3))
    else:
        offset = start
        for name, n, eprops in elements[:vi]:
            if any(isinstance(p[1], tuple) for p in eprops):
                raise InputError(f"{path}: list element {name!r} before 'vertex' not supported")
            offset += n * np.dtype([(p, "<" + t) for p, t in eprops]).itemsize
        dtype = np.dtype([(p, "<" + t) for p, t in props])
        if len(raw) < offset + count * dtype.itemsize:
            raise InputError(f"{path}: PLY truncated, fewer than {count} vertices")
        rec = np.frombuffer(raw, dtype=dtype, count=count, offset=offset)
        pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    return pts


def write_ply(path, points, *, binary: bool = True) -> None:
    """Write (M, 3) points as a PLY (float32 x, y, z), atomically."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    header = (
        f"ply\nformat {'binary_little_endian' if binary else 'ascii'} 1.0\n"
        f"element vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    ).encode("ascii")
    if binary:
        body = pts.astype("<f4").tobytes()
    else:
        body = "".join(f"{x:.6g} {y:.6g} {z:.6g}\n" for x, y, z in pts).encode("ascii")
    _atomic_write(Path(path), header + body)


def read_map(path) -> np.ndarray:
    """A point-cloud map from .ply or .npy ((M, >=3) array, first three columns x, y, z)."""
    path = str(path)
    if not os.path.isfile(path):
        raise InputError(f"{path}: map file not found")
    suffix = Path(path).suffix.lower()
    if suffix == ".ply":
        pts = read_ply(path)
    elif suffix == ".npy":
        arr = _load_npy(path, "map")
        if arr.ndim != 2 or arr.shape[1] < 3:
            raise InputError(f"{path}: expected an (M, >=3) array, got shape {arr.shape}")
        pts = arr[:, :3].astype(np.float64)
    else:
        raise InputError(f"{path}: unknown map format {suffix!r} (use .ply or .npy)")
    if len(pts) == 0:
        raise InputError(f"{path}: the map is empty")
    if not np.isfinite(pts).all():
        raise InputError(f"{path}: the map contains non-finite points")
    return pts


def _load_npy(path: str, what: str) -> np.ndarray:
    """np.load with the file named in the error (numpy's own messages for a truncated or
    garbled file do not name it)."""
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, EOFError, OSError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{path}: not a readable .npy {what} (truncated or corrupt? {msg})") from None


def _quat_to_rot(qx, qy, qz, qw) -> np.ndarray:
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError("zero quaternion")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def read_poses(path):
    """Camera-to-world poses -> ((F, 4, 4) float64, timestamps (F,) float64 or None).

    Formats: .npy of shape (F, 4, 4) or (F, 3, 4); text with one pose per line as 16 values
    (row-major 4x4), 12 values (row-major 3x4, KITTI) or 8 values `t tx ty tz qx qy qz qw` (TUM,
    gives timestamps); or 4x4 blocks, one row per line, optionally each preceded by a
    3-integer header line (Redwood / Open3D `.log`).
    """
    path = str(path)
    if not os.path.isfile(path):
        raise InputError(f"{path}: pose file not found")
    stamps = None
    if path.lower().endswith(".npy"):
        arr = _load_npy(path, "pose array").astype(np.float64)
        if arr.ndim != 3 or arr.shape[1:] not in ((4, 4), (3, 4)):
            raise InputError(f"{path}: expected (F, 4, 4) or (F, 3, 4) poses, got {arr.shape}")
    else:
        rows = []
        for line in Path(path).read_text().splitlines():
            line = line.split("#")[0].strip()
            if line:
                try:
                    rows.append([float(x) for x in line.replace(",", " ").split()])
                except ValueError:
                    raise InputError(f"{path}: non-numeric pose line {line[:40]!r}") from None
        widths = {len(r) for r in rows}
        if not rows:
            raise InputError(f"{path}: no poses in file")
        if widths == {16} or widths == {12}:
            arr = np.array(rows).reshape(len(rows), -1, 4)
        elif widths == {8}:
            tab = np.array(rows)
            stamps = tab[:, 0]
            arr = np.tile(np.eye(4), (len(tab), 1, 1))
            for i, (_, tx, ty, tz, qx, qy, qz, qw) in enumerate(tab):
                arr[i, :3, :3] = _quat_to_rot(qx, qy, qz, qw)
                arr[i, :3, 3] = (tx, ty, tz)
        elif widths <= {3, 4} and 4 in widths:
            mat_rows = [r for r in rows if len(r) == 4]
            if len(mat_rows) % 4:
                raise InputError(f"{path}: 4x4 pose blocks incomplete ({len(mat_rows)} rows)")
            arr = np.array(mat_rows).reshape(-1, 4, 4)
        else:
            raise InputError(f"{path}: unrecognised pose layout (values per line: {sorted(widths)})")
    if arr.shape[1] == 3:
        arr = np.concatenate([arr, np.tile([[[0.0, 0.0, 0.0, 1.0]]], (len(arr), 1, 1))], axis=1)
    if len(arr) == 0:
        raise InputError(f"{path}: no poses in file")
    return arr, stamps


def _atomic_write(path: Path, data: bytes) -> None:
    # Write to a temporary file in the same folder, then rename: a reader never sees half a file.
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=path.suffix)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_depth_png(path, depth) -> None:
    """Save (H, W) metres as uint16 millimetres (0 = invalid, clipped to 65.535 m), atomically."""
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2 or d.size == 0:
        raise InputError(f"{path}: depth must be a non-empty (H, W) map, got shape {d.shape}")
    mm = np.where(np.isfinite(d) & (d > 0), np.round(d * 1000.0), 0.0)
    ok, buf = cv2.imencode(".png", np.clip(mm, 0, 65535).astype(np.uint16))
    if not ok:
        raise InputError(f"{path}: PNG encoding failed")
    _atomic_write(Path(path), buf.tobytes())


def read_depth_png(path, scale: float = 1000.0) -> np.ndarray:
    """uint16 depth PNG -> (H, W) float32 metres (value / scale), 0 = invalid."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{path}: cannot read depth PNG")
    if img.ndim != 2 or img.dtype != np.uint16:
        raise InputError(f"{path}: expected a single-channel uint16 PNG, got {img.dtype} {img.shape}")
    return (img.astype(np.float32) / np.float32(scale)).astype(np.float32)


def write_gt_sequence(out: str, gts, *, stamps=None, poses=None, world=None, map_path: str | None = None) -> None:
    """OUT/gt/<name>.png for each GT frame (F,H,W) metres (name: the 6-digit index, or the TUM
    timestamp when `stamps` are given), each written atomically; with `poses` also
    OUT/poses.txt, and with `map_path` the map `world` (.ply, or .npy float32)."""
    names = [f"{t:.6f}" for t in stamps] if stamps is not None else [f"{i:06d}" for i in range(len(gts))]
    for name, gt in zip(names, gts):
        write_depth_png(os.path.join(out, "gt", f"{name}.png"), gt)
    if poses is not None:
        tmp = os.path.join(out, "poses.txt.tmp")
        np.savetxt(tmp, np.asarray(poses).reshape(len(poses), 16), fmt="%.9f",
                   header="camera-to-world 4x4 row-major per frame, metres, OpenCV camera axes")
        os.replace(tmp, os.path.join(out, "poses.txt"))
    if map_path:
        if map_path.endswith(".npy"):
            np.save(map_path, np.asarray(world, np.float32))
        else:
            write_ply(map_path, world)
