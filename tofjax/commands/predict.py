"""`tofjax predict --workdir W --rgb X.png --sparse Y.png [--visual Z.png] --intrinsics fx,fy,cx,cy --out D.png`

Completes one frame with a trained checkpoint. Depth PNGs are uint16 millimetres (0 = missing);
--visual is a visual-SLAM (or ToF&Visual) depth map merged where the ToF has no return. Writes
D.png (uint16 mm) and D_preview.png (colour, 0 .. max depth of the prediction).
"""

from __future__ import annotations

import os

from tofjax.commands.common import UsageError, one_line_errors, parse, require


def _define(fv):
    from absl import flags

    flags.DEFINE_string("workdir", None, "run folder with checkpoints", flag_values=fv)
    flags.DEFINE_string("checkpoint", "latest", "latest, best or a step number", flag_values=fv)
    flags.DEFINE_string("rgb", None, "colour image (8-bit PNG/JPG)", flag_values=fv)
    flags.DEFINE_string("sparse", None, "ToF depth, uint16 mm PNG", flag_values=fv)
    flags.DEFINE_string("visual", None, "optional visual-point depth, uint16 mm PNG", flag_values=fv)
    flags.DEFINE_string("intrinsics", None, "fx,fy,cx,cy in pixels of this image size", flag_values=fv)
    flags.DEFINE_string("out", None, "output depth PNG (uint16 mm)", flag_values=fv)
    flags.DEFINE_integer("seed", 0, "seed of the point subsample", flag_values=fv)


def colour_preview(depth, max_depth: float):
    """(H,W) metres -> (H,W,3) uint8 BGR turbo colour map, black where depth is 0."""
    import cv2
    import numpy as np

    top = max(float(depth.max()), 1e-3) if depth.size else max_depth
    img = cv2.applyColorMap(np.clip(depth / top * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[depth <= 0] = 0
    return img


@one_line_errors("tofjax predict")
def main(argv: list[str]) -> int:
    fv = parse("tofjax predict", argv, _define)
    require(fv, "workdir", "rgb", "sparse", "intrinsics", "out")
    import cv2
    import jax
    import numpy as np

    from tofjax.data.laser_tof import depth_to_png16, read_depth_png, read_rgb
    from tofjax.data.sample import assemble_sample
    from tofjax.data.slam_sim import combine_tof_visual
    from tofjax.evaluate import load_checkpoint

    try:
        K = np.array([float(v) for v in fv.intrinsics.split(",")])
    except ValueError:
        K = np.zeros(0)
    if K.shape != (4,):
        raise UsageError(f"--intrinsics {fv.intrinsics!r}: need four numbers fx,fy,cx,cy")
    rgb = read_rgb(fv.rgb)
    sparse = read_depth_png(fv.sparse)
    if fv.visual:
        sparse = combine_tof_visual(sparse, read_depth_png(fv.visual))
    if sparse.shape != rgb.shape[:2]:
        raise UsageError(f"{fv.sparse}: size {sparse.shape[::-1]} differs from {fv.rgb} {rgb.shape[1::-1]}")
    if rgb.shape[0] % 16 or rgb.shape[1] % 16:
        raise UsageError(f"{fv.rgb}: {rgb.shape[1]}x{rgb.shape[0]} is not divisible by 16 "
                         "(the model's requirement); crop or pad the images first")
    config, model, variables, step = load_checkpoint(fv.workdir, fv.checkpoint)
    sample = assemble_sample(rgb, sparse, np.zeros_like(sparse), K, config.data.num_points,
                             np.random.default_rng(fv.seed), max_depth=config.model.max_depth)
    batch = {k: v[None] for k, v in sample.items()}
    pred = np.asarray(jax.jit(lambda v, b: model.apply(v, b, train=False)["pred"])(variables, batch))[0, ..., 0]
    os.makedirs(os.path.dirname(os.path.abspath(fv.out)), exist_ok=True)
    if not cv2.imwrite(fv.out, depth_to_png16(pred)):
        raise UsageError(f"--out {fv.out}: cannot write (use a .png name)")
    preview = os.path.splitext(fv.out)[0] + "_preview.png"
    cv2.imwrite(preview, colour_preview(pred, config.model.max_depth))
    print(f"tofjax predict: step {step}, {pred.shape[1]}x{pred.shape[0]}, depth {pred.min():.2f}.."
          f"{pred.max():.2f} m -> {fv.out}, {preview}")
    return 0
