"""`tofjax map --data ROOT/SEQ --depth tof|tof_visual|gt|model [--workdir W] --out DIR`.

Builds the log-odds occupancy map (`tofjax.mapping`, OctoMap's update on a dense voxel grid) of a
sequence with poses from the chosen depth: the raw ToF, ToF&Visual, the exact / GT depth, or the
depth a checkpoint in W completes from the ToF (--model_input tof_visual: from ToF&Visual).
Sequences: a `tofjax make-data` sequence (color/, gt/, sparse/, sparse_visual/, poses.txt) or a
Redwood one such as ../shared/data/livingroom_seq (rgbd.match, odometry.log; ToF simulated from
its depth, clipped at --tof_range).

Writes DIR/grid.npz, DIR/topdown.png, DIR/slice.png and DIR/map.json (tofjax.mapping.run, which
does the work); with --octomap also the voxel agreement with an OctoMap OcTree of the same scans.
Frames and flags are checked before anything is computed; nothing is written on an error.
"""

from __future__ import annotations

import math
import os
import sys

from tofjax.commands.common import one_line_errors, parse, require, warn
from tofjax.errors import UsageError
from tofjax.mapping.run import DEPTHS

PROG = "tofjax map"


def _define(fv):
    from absl import flags

    from tofjax.data.fit import FIT_MODES

    flags.DEFINE_string("data", None, "sequence folder: make-data ROOT/SEQ or a Redwood sequence", flag_values=fv)
    flags.DEFINE_enum("depth", "gt", DEPTHS, "depth to map: raw ToF, ToF&Visual, GT/exact, or model-completed",
                      flag_values=fv)
    flags.DEFINE_string("workdir", None, "--depth model: run folder with checkpoints", flag_values=fv)
    flags.DEFINE_string("checkpoint", "latest", "--depth model: latest, best or a step number", flag_values=fv)
    flags.DEFINE_enum("model_input", "tof", ("tof", "tof_visual"), "--depth model: what the network completes",
                      flag_values=fv)
    flags.DEFINE_enum("fit", "none", FIT_MODES, "--depth model: sizes that are not a multiple of 16", flag_values=fv)
    flags.DEFINE_string("out", None, "output folder", flag_values=fv)
    flags.DEFINE_float("voxel", 0.1, "voxel edge, metres", flag_values=fv)
    flags.DEFINE_float("max_range", 15.0, "rays are cut at this range, metres", flag_values=fv)
    flags.DEFINE_integer("stride", 4, "every stride-th pixel (rows and columns) casts a ray", flag_values=fv)
    flags.DEFINE_float("p_hit", 0.7, "occupancy probability of a hit", flag_values=fv)
    flags.DEFINE_float("p_miss", 0.4, "occupancy probability of a pass-through", flag_values=fv)
    flags.DEFINE_float("clamp_min", 0.12, "lower clamping probability", flag_values=fv)
    flags.DEFINE_float("clamp_max", 0.97, "upper clamping probability", flag_values=fv)
    flags.DEFINE_float("occupied", 0.5, "probability at or above which a voxel is occupied", flag_values=fv)
    flags.DEFINE_string("bounds", None, "xmin,ymin,zmin,xmax,ymax,zmax metres (default: what the rays reach)",
                        flag_values=fv)
    flags.DEFINE_string("up", "auto", "world up axis for the images: auto (from the cameras), x, y, z, -x, -y, -z",
                        flag_values=fv)
    flags.DEFINE_float("band", 1.0, "topdown.png: heights within this many metres of the cameras' heights",
                       flag_values=fv)
    flags.DEFINE_float("slice_height", None, "slice.png: height along the up axis, metres (default: mean camera "
                       "height)", flag_values=fv)
    flags.DEFINE_string("frames", None, "first:last (Python slice of the frame list), default all", flag_values=fv)
    flags.DEFINE_float("tof_range", 1.5, "Redwood sequences: range of the simulated ToF, metres", flag_values=fv)
    flags.DEFINE_integer("seed", 0, "seed of the simulated ToF (Redwood) and the model's point subsample",
                         flag_values=fv)
    flags.DEFINE_bool("octomap", False, "also insert the scans into an OctoMap OcTree (octomap-python) and report "
                      "the voxel agreement", flag_values=fv)
    flags.DEFINE_bool("progress", True, "show a progress bar", flag_values=fv)


def _params(fv):
    from tofjax.mapping.occupancy import MapParams

    try:
        return MapParams(p_hit=fv.p_hit, p_miss=fv.p_miss, clamp_min=fv.clamp_min, clamp_max=fv.clamp_max,
                         occupied_threshold=fv.occupied, max_range=fv.max_range, stride=fv.stride)
    except ValueError as e:
        raise UsageError(str(e).replace("map params: ", "--")) from None


def _up(text: str, poses):
    from tofjax.mapping.sequence import up_axis

    if text == "auto":
        return up_axis(poses)
    names = {"x": 0, "y": 1, "z": 2}
    t = text.strip().lower()
    sign = -1.0 if t.startswith("-") else 1.0
    if t.lstrip("+-") not in names:
        raise UsageError(f"--up {text!r}: auto, x, y, z, -x, -y or -z")
    return names[t.lstrip("+-")], sign


def _bounds(text: str, voxel: float):
    from tofjax.mapping.occupancy import grid_for_bounds

    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 6:
        raise UsageError(f"--bounds {text!r}: need six numbers xmin,ymin,zmin,xmax,ymax,zmax (metres)")
    try:
        return grid_for_bounds(v[:3], v[3:], voxel)
    except ValueError as e:
        raise UsageError(f"--bounds {text!r}: {e}") from None


def _frame_range(text, n):
    if not text:
        return list(range(n))
    try:
        a, b = (None if not p.strip() else int(p) for p in text.split(":"))
    except ValueError:
        raise UsageError(f"--frames {text!r}: give first:last (e.g. 0:20)") from None
    idx = list(range(n))[slice(a, b)]
    if not idx:
        raise UsageError(f"--frames {text!r}: selects none of the {n} frames")
    return idx






@one_line_errors(PROG)
def main(argv: list[str]) -> int:
    fv = parse(PROG, argv, _define, doc=__doc__)
    require(fv, "data", "out")
    from tofjax.mapping.run import map_sequence
    from tofjax.mapping.sequence import open_sequence

    if fv.depth == "model":
        require(fv, "workdir")
    elif fv.workdir:
        warn(PROG, f"--workdir is only read with --depth model (mapping {fv.depth}); ignored")
    if os.path.isfile(fv.out):
        raise UsageError(f"--out {fv.out}: is a file; give a folder")
    if not (fv.voxel > 0 and math.isfinite(fv.voxel)):
        raise UsageError(f"--voxel {fv.voxel}: must be a positive number of metres")
    if not fv.band >= 0:
        raise UsageError(f"--band {fv.band}: must be >= 0 metres")
    params = _params(fv)
    if fv.octomap:
        from tofjax.mapping.octomap_check import import_octomap

        import_octomap()
    seq = open_sequence(fv.data, tof_range=fv.tof_range, seed=fv.seed)
    idx = _frame_range(fv.frames, len(seq))
    summary = map_sequence(seq, idx, fv.out, depth=fv.depth, params=params, voxel=fv.voxel,
                           up=_up(fv.up, seq.poses[idx]), spec=_bounds(fv.bounds, fv.voxel) if fv.bounds else None,
                           band=fv.band, slice_height=fv.slice_height, workdir=fv.workdir,
                           checkpoint=fv.checkpoint, model_input=fv.model_input, fit=fv.fit, seed=fv.seed,
                           octomap=fv.octomap, progress=fv.progress)
    v, shape = summary["voxels"], tuple(summary["grid_shape"])
    extra = ""
    if fv.octomap:
        o = summary["octomap"]
        extra = f"; OctoMap agreement {o['agree']}/{o['observed']} voxels ({100 * o['agree_fraction']:.3f} %)"
    print(f"{PROG}: {summary['frames']} frames of {fv.depth} depth -> {shape} voxels of {summary['voxel']} m: "
          f"{v['occupied']} occupied, {v['free']} free{extra} -> {fv.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
