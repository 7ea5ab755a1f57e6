"""`tofjax predict`: complete depth with a trained checkpoint, one frame or whole sequences.

One frame:
    tofjax predict --workdir W --rgb X.png --sparse Y.png [--visual Z.png]
                   --intrinsics fx,fy,cx,cy|intrinsics.json --out D.png
Folders (LASER-ToF layout: <seq>/color/<name>.png, <seq>/sparse/<name>.png, intrinsics.json in
the sequence folder or the one above it):
    tofjax predict --workdir W --input SEQ_OR_ROOT --out OUT_DIR [--batch_size 4] [--use_visual]

Depth PNGs are uint16 millimetres (0 = missing); --visual is a visual-SLAM (or ToF&Visual) depth
map merged where the ToF has no return. One frame writes D.png and D_preview.png (colour,
0 .. max depth of the prediction); folders write OUT_DIR[/<seq>]/depth/<name>.png and
OUT_DIR[/<seq>]/preview/<name>.png, batched, with a progress bar. Sizes must be multiples of 16,
or use --fit pad (output at the input size) or --fit crop (output at the centre crop's size).
Inputs are checked before the checkpoint is loaded; nothing is written on an error.
"""

from __future__ import annotations

import contextlib
import os
import sys

import numpy as np

from tofjax.errors import NonFiniteError
from tofjax.commands.common import UsageError, one_line_errors, parse, require, warn
from tofjax.logging_utils import compiling

PROG = "tofjax predict"


def _define(fv):
    from absl import flags

    from tofjax.data.fit import FIT_MODES

    flags.DEFINE_string("workdir", None, "run folder with checkpoints", flag_values=fv)
    flags.DEFINE_string("checkpoint", "latest", "latest, best or a step number", flag_values=fv)
    flags.DEFINE_string("rgb", None, "one frame: colour image (8-bit PNG/JPG)", flag_values=fv)
    flags.DEFINE_string("sparse", None, "one frame: ToF depth, uint16 mm PNG", flag_values=fv)
    flags.DEFINE_string("visual", None, "one frame: optional visual-point depth, uint16 mm PNG", flag_values=fv)
    flags.DEFINE_string("input", None, "folders: a sequence folder (color/, sparse/) or a folder of them",
                        flag_values=fv)
    flags.DEFINE_bool("use_visual", False, "folders: read sparse_visual/ (ToF&Visual) instead of sparse/",
                      flag_values=fv)
    flags.DEFINE_integer("batch_size", 4, "folders: frames per forward pass", flag_values=fv)
    flags.DEFINE_string("intrinsics", None, "fx,fy,cx,cy in pixels of this image size, or an intrinsics.json "
                        "(folders: overrides the folders' intrinsics.json)", flag_values=fv)
    flags.DEFINE_enum("fit", "none", FIT_MODES,
                      "sizes that are not a multiple of 16: none (refuse), crop (centre) or pad (zeros)",
                      flag_values=fv)
    flags.DEFINE_string("out", None, "one frame: depth PNG to write (uint16 mm); folders: output folder",
                        flag_values=fv)
    flags.DEFINE_integer("seed", 0, "seed of the point subsample", flag_values=fv)
    flags.DEFINE_bool("progress", True, "show a progress bar", flag_values=fv)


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

def _single(fv) -> int:
    from tofjax.data.laser_tof import depth_to_png16, read_depth_png, read_rgb, write_png
    from tofjax.data.sample import assemble_sample
    from tofjax.data.slam_sim import combine_tof_visual
    from tofjax.evaluate import load_checkpoint

    require(fv, "rgb", "sparse", "intrinsics", "out")
    if not fv.out.lower().endswith(".png"):
        raise UsageError(f"--out {fv.out}: depth is written as a 16-bit PNG in millimetres; use a .png name "
                         "(JPEG and other 8-bit formats cannot hold it)")
    if os.path.isdir(fv.out):
        raise UsageError(f"--out {fv.out}: is a folder; give a .png file name")
    K, k_size = parse_intrinsics(fv.intrinsics)
    rgb = read_rgb(fv.rgb)
    sparse = read_depth_png(fv.sparse)
    if fv.visual:
        visual = read_depth_png(fv.visual)
        if visual.shape != sparse.shape:
            raise UsageError(f"{fv.visual}: size {visual.shape[1]}x{visual.shape[0]} differs from "
                             f"{fv.sparse} {sparse.shape[1]}x{sparse.shape[0]}")
        sparse = combine_tof_visual(sparse, visual)
    if sparse.shape != rgb.shape[:2]:
        raise UsageError(f"{fv.sparse}: size {sparse.shape[1]}x{sparse.shape[0]} differs from "
                         f"{fv.rgb} {rgb.shape[1]}x{rgb.shape[0]}")
    h, w = sparse.shape
    K = scaled_intrinsics(K, k_size, h, w)
    if not (0 <= K[2] <= w and 0 <= K[3] <= h):
        warn(PROG, f"--intrinsics: principal point ({K[2]:g}, {K[3]:g}) lies outside the {w}x{h} image; "
                   "are these intrinsics for another image size?")
    rgb_in, sparse_in, K_in, (top, left, oh, ow) = prepare(rgb, sparse, K, fv.fit, fv.rgb)

    config, model, variables, step = load_checkpoint(fv.workdir, fv.checkpoint)
    max_depth = float(config.data.get("max_depth", config.model.max_depth))  # as the loader clips
    valid, far = sparse_report(sparse_in, max_depth)
    src = fv.sparse + (f" + {fv.visual}" if fv.visual else "")
    if valid == 0:
        warn(PROG, f"{src}: no valid sparse depth pixel (all 0); the prediction rests on the RGB alone")
    elif far:
        warn(PROG, f"{src}: {far} of {valid} sparse pixels are beyond max depth {max_depth:g} m "
                   f"and are clipped to it (units: the PNG must hold millimetres)")
    sample = assemble_sample(rgb_in, sparse_in, np.zeros_like(sparse_in), K_in, config.data.num_points,
                             np.random.default_rng(fv.seed), max_depth=max_depth)
    batch = {k: v[None] for k, v in sample.items()}
    with compiling(f"the model for {sparse_in.shape[1]}x{sparse_in.shape[0]} images"):
        pred = np.asarray(predictor(model)(variables, batch))[0, ..., 0]
    pred = pred[:oh, :ow] if fv.fit == "pad" else pred
    if not np.all(np.isfinite(pred)):
        raise NonFiniteError(f"{fv.rgb}: the network returned non-finite depth; nothing written")
    preview = os.path.splitext(fv.out)[0] + "_preview.png"
    write_png(fv.out, depth_to_png16(pred))  # atomic: a temporary file, then a rename
    write_png(preview, colour_preview(pred, max_depth))
    crop = f" (centre crop at row {top}, column {left})" if fv.fit == "crop" else ""
    print(f"{PROG}: step {step}, {pred.shape[1]}x{pred.shape[0]}{crop}, depth {pred.min():.2f}.."
          f"{pred.max():.2f} m -> {fv.out}, {preview}")
    return 0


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


def _folders(fv) -> int:
    from tqdm.auto import tqdm

    from tofjax.data.laser_tof import depth_to_png16, read_depth_png, read_rgb, write_png
    from tofjax.data.sample import assemble_sample
    from tofjax.evaluate import load_checkpoint

    require(fv, "out")
    if fv.batch_size < 1:
        raise UsageError(f"--batch_size {fv.batch_size}: must be at least 1")
    if os.path.isfile(fv.out):
        raise UsageError(f"--out {fv.out}: is a file; with --input give an output folder")
    override = parse_intrinsics(fv.intrinsics) if fv.intrinsics else None
    depth_dir = "sparse_visual" if fv.use_visual else "sparse"
    jobs = []  # (sequence folder, output sub-folder, frames, (K, size))
    for seq, sub in find_sequences(fv.input):
        jobs.append((seq, sub, list_frames(seq, depth_dir), sequence_intrinsics(seq, override)))

    config, model, variables, step = load_checkpoint(fv.workdir, fv.checkpoint)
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
        rgb, sparse, Kf, window = prepare(rgb, sparse, scaled_intrinsics(K, size, h, w), fv.fit, rgb_path)
        sample = assemble_sample(rgb, sparse, np.zeros_like(sparse), Kf, n_points,
                                 np.random.default_rng([fv.seed, index]), max_depth=max_depth)
        return sub, name, sparse_path, window, sparse_report(sparse, max_depth), sample

    items = list(enumerate((seq, sub, frame, k) for seq, sub, frames, k in jobs for frame in frames))

    def run(batch_items):
        """One forward pass; each depth PNG (and preview) is written atomically as it comes."""
        samples = [b[-1] for b in batch_items]
        samples += [samples[-1]] * (fv.batch_size - len(samples))  # one compile per image size
        batch = {k: np.stack([s[k] for s in samples]) for k in samples[0]}
        shape = batch["rgb"].shape
        with contextlib.nullcontext() if shape in compiled else \
                compiling(f"the model for {shape[2]}x{shape[1]} images, batch {shape[0]}"):
            pred = np.asarray(forward(variables, batch))
        compiled.add(shape)
        for (sub, name, sparse_path, (_, _, oh, ow), _, _), p in zip(batch_items, pred):
            p = p[:oh, :ow, 0] if fv.fit == "pad" else p[..., 0]
            if not np.all(np.isfinite(p)):
                raise NonFiniteError(f"{sparse_path}: the network returned non-finite depth; stopped here")
            base = os.path.join(fv.out, sub)
            write_png(os.path.join(base, "depth", name + ".png"), depth_to_png16(p))
            write_png(os.path.join(base, "preview", name + ".png"), colour_preview(p, max_depth))
        bar.update(len(batch_items))

    bar = tqdm(total=len(items), desc="predict", unit="frame", disable=not fv.progress)
    pending = []
    for item in prefetch(load, items, depth=2 * fv.batch_size):
        sub, name, sparse_path, window, (valid, far), sample = item
        if valid == 0:
            empty.append(sparse_path)
        far_frames, far_pixels = far_frames + bool(far), far_pixels + far
        if pending and pending[0][-1]["rgb"].shape != sample["rgb"].shape:
            run(pending)  # frames of another size start a new batch
            pending = []
        pending.append(item)
        if len(pending) == fv.batch_size:
            run(pending)
            pending = []
    if pending:
        run(pending)
    bar.close()
    if empty:
        warn(PROG, f"{len(empty)} of {len(items)} frames have no valid sparse depth pixel "
                   f"(first: {empty[0]}); their prediction rests on the RGB alone")
    if far_pixels:
        warn(PROG, f"{far_pixels} sparse pixels in {far_frames} frames are beyond max depth {max_depth:g} m "
                   "and were clipped to it (units: the PNGs must hold millimetres)")
    print(f"{PROG}: step {step}, {len(items)} frames of {len(jobs)} sequence(s) -> {fv.out}")
    return 0


@one_line_errors(PROG)
def main(argv: list[str]) -> int:
    fv = parse(PROG, argv, _define, doc=__doc__)
    require(fv, "workdir")
    if fv.input and (fv.rgb or fv.sparse or fv.visual):
        raise UsageError("--input (folders) and --rgb/--sparse/--visual (one frame) exclude each other")
    return _folders(fv) if fv.input else _single(fv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
