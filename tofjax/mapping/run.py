"""A sequence's occupancy map from the depth of one's choice, written to a folder: what
`tofjax map` runs.

Writes OUT/grid.npz (log_odds, observed, states 0 unknown / 1 free / 2 occupied, voxel,
origin_key, lower corner, params, poses), OUT/topdown.png (the heights within `band` metres of
the cameras' collapsed to a plan), OUT/slice.png (the voxel layer at `slice_height`, default the
mean camera height) and OUT/map.json (counts, bounds, timing); with octomap=True the same scans
in an OctoMap OcTree and their voxel agreement in map.json.
"""

from __future__ import annotations

import os
import time
from typing import Sequence

import numpy as np

from tofjax.errors import DataError
from tofjax.mapping import build, views
from tofjax.mapping import occupancy as occ

DEPTHS = ("tof", "tof_visual", "gt", "model")


def map_sequence(seq, frame_indices: Sequence[int], out: str, *, depth: str, params: occ.MapParams,
                 voxel: float, up: tuple[int, float], spec: occ.GridSpec | None = None, band: float = 1.0,
                 slice_height: float | None = None, workdir: str | None = None,
                 checkpoint: str | int | None = "latest", model_input: str = "tof", fit: str = "none",
                 seed: int = 0, octomap: bool = False, progress: bool = True) -> dict:
    """Map frames `frame_indices` of `seq` (tofjax.mapping.sequence.open_sequence) with `depth`
    (one of DEPTHS; "model": the network of `workdir` completes `model_input`), write OUT's
    files and return map.json's summary. `up` (axis, sign) orients the images; `spec` (default:
    what the rays reach) fixes the grid."""
    from tqdm.auto import tqdm

    from tofjax.data.laser_tof import write_json, write_png

    inputs = model_input if depth == "model" else depth
    frames = [seq.load(i, inputs) for i in tqdm(frame_indices, desc="read", unit="frame", disable=not progress)]
    for f in frames:
        if f["depth"] is None:
            raise DataError(f"{seq.root}: has no {inputs} depth")
    idx = list(frame_indices)
    summary = {"data": os.path.abspath(seq.root), "layout": seq.layout, "depth": depth, "frames": len(frames),
               "frame_names": [seq.names[i] for i in idx[:1] + idx[-1:]]}
    if depth == "model":
        from tofjax import inference

        step = inference.complete_frames(frames, workdir, checkpoint=checkpoint, fit=fit, seed=seed,
                                         progress=progress)
        summary.update(workdir=os.path.abspath(workdir), checkpoint_step=int(step), model_input=model_input)
    if spec is None:
        spec = build.bounds_for_frames(frames, params, voxel)
    summary.update(grid_shape=list(spec.shape), voxel=spec.voxel, lower=spec.lower.tolist(), upper=spec.upper.tolist(),
                   params={k: getattr(params, k) for k in params.__dataclass_fields__}, up_axis=list(up))
    t0 = time.perf_counter()
    bar = tqdm(total=len(frames), desc="map", unit="frame", disable=not progress)
    grid = build.build_map(frames, spec, params, bar)
    states = np.asarray(occ.classify(grid, params))
    bar.close()
    summary["map_seconds"] = time.perf_counter() - t0
    summary["voxels"] = {"free": int((states == occ.FREE).sum()), "occupied": int((states == occ.OCCUPIED).sum()),
                         "unknown": int((states == occ.UNSEEN).sum())}
    if octomap:
        from tofjax.mapping.octomap_check import octomap_agreement

        summary["octomap"] = octomap_agreement(frames, grid, spec, params, progress)

    poses = np.stack([f["pose"] for f in frames])
    heights = up[1] * poses[:, up[0], 3]
    top = views.band_plan(states, spec, up, heights.min() - band, heights.max() + band)
    h = float(np.mean(heights)) if slice_height is None else float(slice_height)
    half = spec.voxel / 2
    layer = views.band_plan(states, spec, up, h - half, h + half - 1e-9)
    label = f"{os.path.basename(os.path.normpath(seq.root))}, {depth}"
    top_img = views.plan_image(top, spec, up, poses[:, :3, 3],
                               f"{label}, heights {heights.min() - band:.1f}..{heights.max() + band:.1f} m")
    slice_img = views.plan_image(layer, spec, up, poses[:, :3, 3], f"{label}, slice at {h:.2f} m")
    summary.update(slice_height=h, band=[float(heights.min() - band), float(heights.max() + band)])
    os.makedirs(out, exist_ok=True)
    build.save_grid(os.path.join(out, "grid.npz"), grid, spec, params, poses=poses, up=np.array([up[0], up[1]]))
    write_png(os.path.join(out, "topdown.png"), top_img)
    write_png(os.path.join(out, "slice.png"), slice_img)
    write_json(os.path.join(out, "map.json"), summary)
    return summary
