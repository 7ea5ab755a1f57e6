"""`tofjax map --data ROOT/SEQ --depth tof|tof_visual|gt|model [--workdir W] --out DIR`.

Builds the log-odds occupancy map (`tofjax.mapping`, OctoMap's update on a dense voxel grid) of a
sequence with poses from the chosen depth: the raw ToF, ToF&Visual, the exact / GT depth, or the
depth a checkpoint in W completes from the ToF (--model_input tof_visual: from ToF&Visual).
Sequences: a `tofjax make-data` sequence (color/, gt/, sparse/, sparse_visual/, poses.txt) or a
Redwood one such as ../shared/data/livingroom_seq (rgbd.match, odometry.log; ToF simulated from
its depth, clipped at --tof_range).

Writes DIR/grid.npz (log_odds, observed, states 0 unknown / 1 free / 2 occupied, voxel, origin_key,
lower corner, params, poses), DIR/topdown.png (the heights within --band of the cameras' collapsed
to a plan), DIR/slice.png (the voxel layer at --slice_height, default the mean camera height) and
DIR/map.json (counts, bounds, timing); with --octomap also the same scans in an OctoMap OcTree
and their voxel agreement in map.json. Frames and flags are checked before anything is computed;
nothing is written on an error.
"""

from __future__ import annotations

import math
import os
import sys
import time

import numpy as np

from tofjax.errors import NonFiniteError
from tofjax.errors import UsageError

from tofjax.commands.common import one_line_errors, parse, require, warn
PROG = "tofjax map"
DEPTHS = ("tof", "tof_visual", "gt", "model")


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


def complete_depth(frames, workdir, checkpoint, fit, seed, progress):
    """Replace each frame's depth by the network's prediction from it (rgb + that depth), in place.
    Crops change the frame's size and K; pads are removed from the prediction."""
    from tqdm.auto import tqdm

    from tofjax.inference import predictor, prepare
    from tofjax.data.sample import assemble_sample
    from tofjax.inference import load_checkpoint
    from tofjax.logging_utils import compiling

    config, model, variables, step = load_checkpoint(workdir, checkpoint)
    max_depth, n_points = float(config.model.max_depth), int(config.data.num_points)
    forward = predictor(model)
    compiled = set()
    for i, f in enumerate(tqdm(frames, desc="complete", unit="frame", disable=not progress)):
        rgb, sparse, K, (_, _, oh, ow) = prepare(f["rgb"], f["depth"], f["K"], fit, f["path"])
        sample = assemble_sample(rgb, sparse, np.zeros_like(sparse), K, n_points,
                                 np.random.default_rng([seed, i]), max_depth=max_depth)
        batch = {k: v[None] for k, v in sample.items()}
        shape = batch["rgb"].shape
        if shape in compiled:
            pred = np.asarray(forward(variables, batch))[0, ..., 0]
        else:
            with compiling(f"the model for {shape[2]}x{shape[1]} images"):
                pred = np.asarray(forward(variables, batch))[0, ..., 0]
            compiled.add(shape)
        if not np.all(np.isfinite(pred)):
            raise NonFiniteError(f"{f['path']}: the network returned non-finite depth; nothing written")
        f["depth"], f["K"] = (pred[:oh, :ow], f["K"]) if fit == "pad" else (pred, K)
        f["rgb"] = None
    return step


def octomap_agreement(frames, grid, spec, params, progress) -> dict:
    """The scans in an OcTree, compared with the grid (tofjax.mapping.octomap_check)."""
    from tqdm.auto import tqdm

    from tofjax.mapping import occupancy as occ
    from tofjax.mapping import octomap_check

    tree = octomap_check.make_octree(spec, params)
    t0 = time.perf_counter()
    for f in tqdm(frames, desc="octomap", unit="frame", disable=not progress):
        origin, pts, valid = (np.asarray(a) for a in occ.depth_rays(f["depth"], f["K"], f["pose"], params.stride))
        octomap_check.insert_scan(tree, origin, pts[valid], params)
    seconds = time.perf_counter() - t0
    theirs, their_lo = octomap_check.octree_states(tree, spec, params)
    ours = np.asarray(occ.classify(grid, params))
    out = octomap_check.compare_states(ours, theirs)
    both = (ours > 0) & (theirs > 0)
    out["max_log_odds_difference"] = float(np.abs(np.asarray(grid.log_odds)[both] - their_lo[both]).max()) \
        if both.any() else 0.0
    out["octomap_insert_seconds"] = seconds
    return out


@one_line_errors(PROG)
def main(argv: list[str]) -> int:
    fv = parse(PROG, argv, _define, doc=__doc__)
    require(fv, "data", "out")
    from tqdm.auto import tqdm

    from tofjax.errors import DataError
    from tofjax.data.laser_tof import write_json, write_png
    from tofjax.mapping import build, views
    from tofjax.mapping import occupancy as occ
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
    up = _up(fv.up, seq.poses[idx])
    spec = _bounds(fv.bounds, fv.voxel) if fv.bounds else None
    inputs = fv.model_input if fv.depth == "model" else fv.depth
    frames = [seq.load(i, inputs) for i in tqdm(idx, desc="read", unit="frame", disable=not fv.progress)]
    for f in frames:
        if f["depth"] is None:
            raise DataError(f"{fv.data}: has no {inputs} depth")
    summary = {"data": os.path.abspath(fv.data), "layout": seq.layout, "depth": fv.depth, "frames": len(frames),
               "frame_names": [seq.names[i] for i in idx[:1] + idx[-1:]]}
    if fv.depth == "model":
        step = complete_depth(frames, fv.workdir, fv.checkpoint, fv.fit, fv.seed, fv.progress)
        summary.update(workdir=os.path.abspath(fv.workdir), checkpoint_step=int(step), model_input=fv.model_input)
    if spec is None:
        spec = build.bounds_for_frames(frames, params, fv.voxel)
    summary.update(grid_shape=list(spec.shape), voxel=spec.voxel, lower=spec.lower.tolist(), upper=spec.upper.tolist(),
                   params={k: getattr(params, k) for k in params.__dataclass_fields__}, up_axis=list(up))
    t0 = time.perf_counter()
    bar = tqdm(total=len(frames), desc="map", unit="frame", disable=not fv.progress)
    grid = build.build_map(frames, spec, params, bar)
    states = np.asarray(occ.classify(grid, params))
    bar.close()
    summary["map_seconds"] = time.perf_counter() - t0
    summary["voxels"] = {"free": int((states == occ.FREE).sum()), "occupied": int((states == occ.OCCUPIED).sum()),
                         "unknown": int((states == occ.UNSEEN).sum())}
    if fv.octomap:
        summary["octomap"] = octomap_agreement(frames, grid, spec, params, fv.progress)

    poses = np.stack([f["pose"] for f in frames])
    heights = up[1] * poses[:, up[0], 3]
    top = views.band_plan(states, spec, up, heights.min() - fv.band, heights.max() + fv.band)
    h = float(np.mean(heights)) if fv.slice_height is None else float(fv.slice_height)
    half = spec.voxel / 2
    sl = views.band_plan(states, spec, up, h - half, h + half - 1e-9)
    label = f"{os.path.basename(os.path.normpath(fv.data))}, {fv.depth}"
    top_img = views.plan_image(top, spec, up, poses[:, :3, 3],
                               f"{label}, heights {heights.min() - fv.band:.1f}..{heights.max() + fv.band:.1f} m")
    slice_img = views.plan_image(sl, spec, up, poses[:, :3, 3], f"{label}, slice at {h:.2f} m")
    summary.update(slice_height=h, band=[float(heights.min() - fv.band), float(heights.max() + fv.band)])
    os.makedirs(fv.out, exist_ok=True)
    build.save_grid(os.path.join(fv.out, "grid.npz"), grid, spec, params, poses=poses,
                    up=np.array([up[0], up[1]]))
    write_png(os.path.join(fv.out, "topdown.png"), top_img)
    write_png(os.path.join(fv.out, "slice.png"), slice_img)
    write_json(os.path.join(fv.out, "map.json"), summary)
    v = summary["voxels"]
    extra = ""
    if fv.octomap:
        o = summary["octomap"]
        extra = f"; OctoMap agreement {o['agree']}/{o['observed']} voxels ({100 * o['agree_fraction']:.3f} %)"
    print(f"{PROG}: {len(frames)} frames of {fv.depth} depth -> {spec.shape} voxels of {spec.voxel} m: "
          f"{v['occupied']} occupied, {v['free']} free{extra} -> {fv.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
