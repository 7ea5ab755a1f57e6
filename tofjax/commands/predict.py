"""`tofjax predict`: complete depth with a trained checkpoint, one frame or whole sequences.

One frame:
    tofjax predict --workdir W --rgb X.png --sparse Y.png [--visual Z.png]
                   --intrinsics fx,fy,cx,cy|intrinsics.json --out D.png
Folders (LASER-ToF layout: <seq>/color/<name>.png, <seq>/sparse/<name>.png, intrinsics.json in
the sequence folder or the one above it):
    tofjax predict --workdir W --input SEQ_OR_ROOT --out OUT_DIR [--batch_size 4] [--use_visual]

Depth PNGs are uint16 millimetres (0 = missing); --visual is a visual-SLAM (or ToF&Visual) depth
map merged where the ToF has no return. Sparse depth is clipped at the model's range. One frame
writes D.png and D_preview.png (colour, 0 .. max depth of the prediction); folders write
OUT_DIR[/<seq>]/depth/<name>.png and OUT_DIR[/<seq>]/preview/<name>.png, batched, with a
progress bar. Sizes must be multiples of 16, or use --fit pad (output at the input size) or
--fit crop (output at the centre crop's size). Inputs are checked before the checkpoint is
loaded; nothing is written on an error. The work is tofjax.inference's.
"""

from __future__ import annotations

import sys

from tofjax.commands.common import one_line_errors, parse, require, warn
from tofjax.errors import UsageError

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


@one_line_errors(PROG)
def main(argv: list[str]) -> int:
    from tofjax import inference

    fv = parse(PROG, argv, _define, doc=__doc__)
    require(fv, "workdir")
    if fv.input and (fv.rgb or fv.sparse or fv.visual):
        raise UsageError("--input (folders) and --rgb/--sparse/--visual (one frame) exclude each other")
    common = dict(checkpoint=fv.checkpoint, fit=fv.fit, seed=fv.seed, warn=lambda m: warn(PROG, m))
    if fv.input:
        require(fv, "out")
        done = inference.predict_folders(fv.workdir, input_path=fv.input, out=fv.out, intrinsics=fv.intrinsics,
                                         use_visual=fv.use_visual, batch_size=fv.batch_size,
                                         progress=fv.progress, **common)
        print(f"{PROG}: step {done['step']}, {done['frames']} frames of {done['sequences']} sequence(s) -> {fv.out}")
        return 0
    require(fv, "rgb", "sparse", "intrinsics", "out")
    done = inference.predict_frame(fv.workdir, rgb_path=fv.rgb, sparse_path=fv.sparse, visual_path=fv.visual,
                                   intrinsics=fv.intrinsics, out=fv.out, **common)
    depth, (top, left, _, _) = done["depth"], done["window"]
    crop = f" (centre crop at row {top}, column {left})" if fv.fit == "crop" else ""
    print(f"{PROG}: step {done['step']}, {depth.shape[1]}x{depth.shape[0]}{crop}, depth {depth.min():.2f}.."
          f"{depth.max():.2f} m -> {done['out']}, {done['preview']}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
