"""Inference with a trained checkpoint: restore a run, fit inputs of any size to the network,
predict. The one path that `tofjax predict`, `tofjax map`, export and the experiments use.

Depth maps are metres in memory and uint16 millimetres in PNGs (0 = missing). The network runs
at any multiple of 16; other sizes are centre-cropped or zero-padded (`prepare`, fit "crop" /
"pad"). Sparse depth is clipped at the model's range (config.model.max_depth), as in training.
"""

from __future__ import annotations

import contextlib
import os
import sys
from typing import Callable

import jax
import ml_collections
import numpy as np

from tofjax import parallel
from tofjax.errors import CheckpointError, NonFiniteError, UnreadableCheckpointError, UsageError
from tofjax.logging_utils import compiling
from tofjax.models.toformer import build_model, dummy_batch
from tofjax.training import checkpointing


def print_warning(message: str) -> None:
    """The default `warn`: one line on stderr."""
    print(f"tofjax: warning: {message}", file=sys.stderr, flush=True)


def abstract_variables(config: ml_collections.ConfigDict, model, mesh) -> dict:
    """{"params", "batch_stats"} shapes/dtypes of `model`, replicated on `mesh`, without running
    its init."""
    shapes = jax.eval_shape(lambda k: model.init({"params": k}, dummy_batch(config, 1), train=False),
                            jax.random.PRNGKey(0))
    rep = parallel.replicated(mesh)
    shapes = {"params": shapes["params"], "batch_stats": shapes.get("batch_stats", {})}
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=rep), shapes)


WEIGHTS = ("model", "ema")


def load_checkpoint(workdir: str, checkpoint: str | int | None = None, mesh=None, weights: str = "model"):
    """Restore a run for inference -> (config, model, variables, step). Checks before it builds.

    checkpoint: "latest", "best" or a step number (None: latest). The variables are replicated on
    `mesh` (default: all devices). weights: "model" (the trained weights) or "ema" (their moving
    average, kept by a run trained with config.ema_decay > 0).
    """
    if weights not in WEIGHTS:
        raise CheckpointError(f"weights={weights!r}: use one of {', '.join(WEIGHTS)}")
    if not os.path.isdir(workdir):
        raise CheckpointError(f"{workdir}: no such workdir")
    if not os.path.isdir(checkpointing.checkpoint_dir(workdir)):
        raise CheckpointError(f"{workdir}: no checkpoints folder (train first)")
    manager = checkpointing.make_manager(workdir, read_only=True)
    step = checkpointing.resolve_step(manager, checkpoint)
    config = ml_collections.ConfigDict(checkpointing.read_config(manager, step))
    if weights == "ema" and not float(config.get("ema_decay", 0.0)) > 0:
        manager.close()
        raise CheckpointError(f"{workdir}: trained without a moving average of its weights "
                              "(config.ema_decay 0); score its own weights (weights 'model')")
    mesh = mesh or parallel.make_mesh()
    model = build_model(config)
    target = abstract_variables(config, model, mesh)
    steps = list(manager.all_steps())
    manager.close()
    try:
        if weights == "ema":
            variables = checkpointing.restore_variables(workdir, step, {"ema": target})["ema"]
        else:
            variables = checkpointing.restore_variables(workdir, step, target)
    except UnreadableCheckpointError as e:
        others = sorted(s for s in steps if s != step)
        if not others:
            raise
        raise UnreadableCheckpointError(
            f"{e}; other checkpoints: steps {others} (choose one with --checkpoint STEP)") from e
    return config, model, variables, step


def colour_preview(depth, max_depth: float):
    """(H,W) metres -> (H,W,3) uint8 BGR turbo colour map, black where depth is 0."""
    import cv2

    top = max(float(depth.max()), 1e-3) if depth.size else max_depth
    img = cv2.applyColorMap(np.clip(depth / top * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[depth <= 0] = 0
    return img


# -- checks on the inputs, all before the checkpoint is loaded --

def parse_intrinsics(text: str, field: str = "--intrinsics"):
    """"fx,fy,cx,cy" or a path to an intrinsics.json -> (K (4,), (h, w) it is for, or None)."""
    from tofjax.data.pipeline import read_dataset_intrinsics

    if text.endswith(".json"):
        if not os.path.isfile(text):
            raise UsageError(f"{field} {text}: no such file")
        K, size = read_dataset_intrinsics(os.path.dirname(os.path.abspath(text)), os.path.basename(text))
    else:
        try:
            K, size = np.array([float(v) for v in text.split(",")]), None
        except ValueError:
            K, size = np.zeros(0), None
        if K.shape != (4,):
            raise UsageError(f"{field} {text!r}: need four numbers fx,fy,cx,cy (pixels) or an intrinsics.json")
    check_intrinsics(K, f"{field} {text}")
    return K, size


def check_intrinsics(K, where: str) -> None:
    """fx, fy > 0 and all four finite; anything else back-projects to NaN or zero depth."""
    fx, fy, cx, cy = (float(v) for v in K)
    if not np.all(np.isfinite(K)):
        raise UsageError(f"{where}: intrinsics must be finite numbers, got fx={fx} fy={fy} cx={cx} cy={cy}")
    if fx <= 0 or fy <= 0:
        raise UsageError(f"{where}: focal lengths must be positive pixels, got fx={fx} fy={fy}")


def scaled_intrinsics(K, size, height: int, width: int):
    """K given for `size` (h, w) -> K for height x width (unchanged when size is None)."""
    if size is None:
        return np.asarray(K, np.float64)
    kh, kw = size
    return np.asarray(K, np.float64) * np.array([width / kw, height / kh, width / kw, height / kh])


def sparse_report(sparse: np.ndarray, max_depth: float) -> tuple[int, int]:
    """(valid pixels, pixels beyond max_depth) of a sparse map in metres."""
    return int((sparse > 0).sum()), int((sparse > max_depth).sum())


def prepare(rgb, sparse, K, fit: str, where: str):
    """Fit one frame to a multiple of 16. Returns (rgb, sparse, K, window (top, left, h, w) of the
    input that the output covers)."""
    from tofjax.data.fit import fit_maps, size_error

    h, w = sparse.shape
    if fit == "none":
        if reason := size_error(w, h):
            raise UsageError(f"{where}: {reason}")
        return rgb, sparse, K, (0, 0, h, w)
    try:
        maps, K = fit_maps({"rgb": rgb, "sparse": sparse}, K, fit)
    except ValueError as e:
        raise UsageError(f"{where}: {e}") from None
    if fit == "pad":
        return maps["rgb"], maps["sparse"], K, (0, 0, h, w)
    ch, cw = maps["sparse"].shape
    return maps["rgb"], maps["sparse"], K, ((h - ch) // 2, (w - cw) // 2, ch, cw)


def predictor(model):
    """The jitted forward pass, one per process (so one compile per batch shape)."""
    import jax

    return jax.jit(lambda v, b: model.apply(v, b, train=False)["pred"])


# -- one frame --

def predict_frame(workdir: str, *, rgb_path: str, sparse_path: str, intrinsics: str, out: str,
                  visual_path: str | None = None, checkpoint: str | int | None = "latest", fit: str = "none",
                  seed: int = 0, warn: Callable[[str], None] = print_warning) -> dict:
    """Complete one frame with a checkpoint of `workdir`; write OUT (uint16 mm PNG) and its colour
    preview OUT_preview.png. Every input is checked before the checkpoint is loaded.

    intrinsics: "fx,fy,cx,cy" (pixels) or an intrinsics.json (scaled to the image's size).
    visual_path: a visual-SLAM depth map merged where the ToF has no return. Returns {"step",
    "depth" (h, w) metres, "window" (top, left, h, w) of the input the output covers, "out",
    "preview"}.
    """
    from tofjax.data.laser_tof import depth_to_png16, read_depth_png, read_rgb, write_png
    from tofjax.data.sample import assemble_sample
    from tofjax.data.slam_sim import combine_tof_visual

    if not out.lower().endswith(".png"):
        raise UsageError(f"--out {out}: depth is written as a 16-bit PNG in millimetres; use a .png name "
                         "(JPEG and other 8-bit formats cannot hold it)")
    if os.path.isdir(out):
        raise UsageError(f"--out {out}: is a folder; give a .png file name")
    K, k_size = parse_intrinsics(intrinsics)
    rgb = read_rgb(rgb_path)
    sparse = read_depth_png(sparse_path)
    if visual_path:
        visual = read_depth_png(visual_path)
        if visual.shape != sparse.shape:
            raise UsageError(f"{visual_path}: size {visual.shape[1]}x{visual.shape[0]} differs from "
                             f"{sparse_path} {sparse.shape[1]}x{sparse.shape[0]}")
        sparse = combine_tof_visual(sparse, visual)
    if sparse.shape != rgb.shape[:2]:
        raise UsageError(f"{sparse_path}: size {sparse.shape[1]}x{sparse.shape[0]} differs from "
                         f"{rgb_path} {rgb.shape[1]}x{rgb.shape[0]}")
    h, w = sparse.shape
    K = scaled_intrinsics(K, k_size, h, w)
    if not (0 <= K[2] <= w and 0 <= K[3] <= h):
        warn(f"--intrinsics: principal point ({K[2]:g}, {K[3]:g}) lies outside the {w}x{h} image; "
                   "are these intrinsics for another image size?")
    rgb_in, sparse_in, K_in, (top, left, oh, ow) = prepare(rgb, sparse, K, fit, rgb_path)

    config, model, variables, step = load_checkpoint(workdir, checkpoint)
    max_depth = float(config.model.max_depth)
    valid, far = sparse_report(sparse_in, max_depth)
    src = sparse_path + (f" + {visual_path}" if visual_path else "")
    if valid == 0:
        warn(f"{src}: no valid sparse depth pixel (all 0); the prediction rests on the RGB alone")
    elif far:
        warn(f"{src}: {far} of {valid} sparse pixels are beyond max depth {max_depth:g} m "
                   f"and are clipped to it (units: the PNG must hold millimetres)")
    sample = assemble_sample(rgb_in, sparse_in, np.zeros_like(sparse_in), K_in, config.data.num_points,
                             np.random.default_rng(seed), max_depth=max_depth)
    batch = {k: v[None] for k, v in sample.items()}
    with compiling(f"the model for {sparse_in.shape[1]}x{sparse_in.shape[0]} images"):
        pred = np.asarray(predictor(model)(variables, batch))[0, ..., 0]
    pred = pred[:oh, :ow] if fit == "pad" else pred
    if not np.all(np.isfinite(pred)):
        raise NonFiniteError(f"{rgb_path}: the network returned non-finite depth; nothing written")
    preview = os.path.splitext(out)[0] + "_preview.png"
    write_png(out, depth_to_png16(pred))  # atomic: a temporary file, then a rename
    write_png(preview, colour_preview(pred, max_depth))
    return {"step": step, "depth": pred, "window": (top, left, oh, ow), "out": out, "preview": preview}


# -- folders --

def find_sequences(path: str) -> list[tuple[str, str]]:
    """[(sequence folder, output sub-folder)]: `path` itself if it has color/, else its
    sub-folders that have one (output OUT/<name>)."""
    if not os.path.isdir(path):
        raise UsageError(f"--input {path}: no such folder")
    if os.path.isdir(os.path.join(path, "color")):
        return [(path, "")]
    seqs = sorted(d for d in os.listdir(path) if os.path.isdir(os.path.join(path, d, "color")))
    if not seqs:
        raise UsageError(f"--input {path}: no color/ folder in it or in its sub-folders")
    return [(os.path.join(path, d), d) for d in seqs]


def list_frames(seq: str, depth_dir: str) -> list[tuple[str, str, str]]:
    """[(name, rgb path, sparse path)] of a sequence; every colour frame needs its depth map."""
    color = os.path.join(seq, "color")
    names = sorted(n for n in os.listdir(color) if n.lower().endswith((".png", ".jpg", ".jpeg")))
    if not names:
        raise UsageError(f"{color}: no .png or .jpg frames")
    frames = []
    for n in names:
        stem = os.path.splitext(n)[0]
        sparse = os.path.join(seq, depth_dir, stem + ".png")
        if not os.path.isfile(sparse):
            raise UsageError(f"{sparse}: missing (the depth map of {os.path.join(color, n)})")
        frames.append((stem, os.path.join(color, n), sparse))
    return frames


def sequence_intrinsics(seq: str, override):
    """(K, size) for a sequence: --intrinsics, else <seq>/intrinsics.json, else the parent's."""
    from tofjax.data.pipeline import read_dataset_intrinsics

    if override is not None:
        return override
    for folder in (seq, os.path.dirname(os.path.abspath(seq))):
        found = read_dataset_intrinsics(folder)
        if found is not None:
            check_intrinsics(found[0], os.path.join(folder, "intrinsics.json"))
            return found
    raise UsageError(f"{seq}: no intrinsics.json in it or its parent folder; pass --intrinsics fx,fy,cx,cy")


def prefetch(fn, items, depth: int):
    """fn(item) for each item in order, computed by two threads at most `depth` items ahead
    (reading PNGs overlaps the forward pass; memory stays bounded)."""
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=2) as pool:
        queue: deque = deque()
        for item in items:
            queue.append(pool.submit(fn, item))
            if len(queue) >= depth:
                yield queue.popleft().result()
        while queue:
            yield queue.popleft().result()


def predict_folders(workdir: str, *, input_path: str, out: str, checkpoint: str | int | None = "latest",
                    intrinsics: str | None = None, use_visual: bool = False, batch_size: int = 4,
                    fit: str = "none", seed: int = 0, progress: bool = True,
                    warn: Callable[[str], None] = print_warning) -> dict:
    """Complete every frame of a sequence folder (color/, sparse/ or sparse_visual/) or of a
    folder of them; write OUT[/<seq>]/depth/<name>.png and preview/<name>.png, batched, one
    compile per image size. Returns {"step", "frames", "sequences"}.
    """
    from tqdm.auto import tqdm

    from tofjax.data.laser_tof import depth_to_png16, read_depth_png, read_rgb, write_png
    from tofjax.data.sample import assemble_sample

    if batch_size < 1:
        raise UsageError(f"--batch_size {batch_size}: must be at least 1")
    if os.path.isfile(out):
        raise UsageError(f"--out {out}: is a file; with --input give an output folder")
    override = parse_intrinsics(intrinsics) if intrinsics else None
    depth_dir = "sparse_visual" if use_visual else "sparse"
    jobs = []  # (sequence folder, output sub-folder, frames, (K, size))
    for seq, sub in find_sequences(input_path):
        jobs.append((seq, sub, list_frames(seq, depth_dir), sequence_intrinsics(seq, override)))

    config, model, variables, step = load_checkpoint(workdir, checkpoint)
    max_depth, n_points = float(config.model.max_depth), config.data.num_points
    forward = predictor(model)
    compiled: set = set()
    empty, far_frames, far_pixels = [], 0, 0

    def load(item):
        """Read and assemble one frame (runs in reader threads, ahead of the network)."""
        index, (seq, sub, (name, rgb_path, sparse_path), (K, size)) = item
        rgb, sparse = read_rgb(rgb_path), read_depth_png(sparse_path)
        if sparse.shape != rgb.shape[:2]:
            raise UsageError(f"{sparse_path}: size {sparse.shape[1]}x{sparse.shape[0]} differs from "
                             f"{rgb_path} {rgb.shape[1]}x{rgb.shape[0]}")
        h, w = sparse.shape
        rgb, sparse, Kf, window = prepare(rgb, sparse, scaled_intrinsics(K, size, h, w), fit, rgb_path)
        sample = assemble_sample(rgb, sparse, np.zeros_like(sparse), Kf, n_points,
                                 np.random.default_rng([seed, index]), max_depth=max_depth)
        return sub, name, sparse_path, window, sparse_report(sparse, max_depth), sample

    items = list(enumerate((seq, sub, frame, k) for seq, sub, frames, k in jobs for frame in frames))

    def run(batch_items):
        """One forward pass; each depth PNG (and preview) is written atomically as it comes."""
        samples = [b[-1] for b in batch_items]
        samples += [samples[-1]] * (batch_size - len(samples))  # one compile per image size
        batch = {k: np.stack([s[k] for s in samples]) for k in samples[0]}
        shape = batch["rgb"].shape
        with contextlib.nullcontext() if shape in compiled else \
                compiling(f"the model for {shape[2]}x{shape[1]} images, batch {shape[0]}"):
            pred = np.asarray(forward(variables, batch))
        compiled.add(shape)
        for (sub, name, sparse_path, (_, _, oh, ow), _, _), p in zip(batch_items, pred):
            p = p[:oh, :ow, 0] if fit == "pad" else p[..., 0]
            if not np.all(np.isfinite(p)):
                raise NonFiniteError(f"{sparse_path}: the network returned non-finite depth; stopped here")
            base = os.path.join(out, sub)
            write_png(os.path.join(base, "depth", name + ".png"), depth_to_png16(p))
            write_png(os.path.join(base, "preview", name + ".png"), colour_preview(p, max_depth))
        bar.update(len(batch_items))

    bar = tqdm(total=len(items), desc="predict", unit="frame", disable=not progress)
    pending = []
    for item in prefetch(load, items, depth=2 * batch_size):
        sub, name, sparse_path, window, (valid, far), sample = item
        if valid == 0:
            empty.append(sparse_path)
        far_frames, far_pixels = far_frames + bool(far), far_pixels + far
        if pending and pending[0][-1]["rgb"].shape != sample["rgb"].shape:
            run(pending)  # frames of another size start a new batch
            pending = []
        pending.append(item)
        if len(pending) == batch_size:
            run(pending)
            pending = []
    if pending:
        run(pending)
    bar.close()
    if empty:
        warn(f"{len(empty)} of {len(items)} frames have no valid sparse depth pixel "
                   f"(first: {empty[0]}); their prediction rests on the RGB alone")
    if far_pixels:
        warn(f"{far_pixels} sparse pixels in {far_frames} frames are beyond max depth {max_depth:g} m "
                   "and were clipped to it (units: the PNGs must hold millimetres)")
    return {"step": step, "frames": len(items), "sequences": len(jobs)}


# -- frames of a sequence (tofjax map) --

def complete_frames(frames: list[dict], workdir: str, *, checkpoint: str | int | None = "latest", fit: str = "none",
                    seed: int = 0, progress: bool = True) -> int:
    """Replace each frame's depth by the network's prediction from it (rgb + that depth), in place;
    returns the checkpoint's step. Frames are dicts rgb (H,W,3), depth (H,W) metres, K (4,),
    path. Crops change the frame's size and K; pads are removed from the prediction."""
    from tqdm.auto import tqdm

    from tofjax.data.sample import assemble_sample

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
