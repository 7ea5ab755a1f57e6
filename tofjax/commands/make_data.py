"""`tofjax make-data`: write a synthetic dataset in the LASER-ToF layout.

    tofjax make-data --out DIR [--sequences 4 --frames 20 --height 480 --width 640 --seed 0 ...]

The layout, the determinism (the same arguments give byte-identical files) and the atomic write
(--out must be new or empty; --overwrite replaces an earlier make-data output) are
tofjax.data.synthetic_dataset's, which does the work.
"""

from __future__ import annotations

import sys

from tofjax.commands.common import one_line_errors, parse, require
from tofjax.data.synthetic_dataset import DETECTORS, GT_SOURCES, DatasetSpec, write_dataset

PROG = "tofjax make-data"
SPEC_FIELDS = tuple(f.name for f in DatasetSpec.__dataclass_fields__.values())


def _define(fv):
    from absl import flags

    from tofjax.data.slam_sim import SLAM_VARIANTS
    from tofjax.data.synthetic import SCENE_KINDS

    d = DatasetSpec()
    flags.DEFINE_string("out", None, "output folder (must be new or empty, see --overwrite)", flag_values=fv)
    flags.DEFINE_bool("overwrite", False, "replace an earlier make-data output in --out (only once the new "
                      "dataset is complete)", flag_values=fv)
    flags.DEFINE_integer("seed", d.seed, "seed of every random draw", flag_values=fv)
    flags.DEFINE_integer("sequences", d.sequences, "number of sequences", flag_values=fv)
    flags.DEFINE_integer("frames", d.frames, "frames per sequence", flag_values=fv)
    flags.DEFINE_integer("height", d.height, "image height, pixels", flag_values=fv)
    flags.DEFINE_integer("width", d.width, "image width, pixels", flag_values=fv)
    flags.DEFINE_integer("test_sequences", d.test_sequences, "whole sequences held out for test (never seen "
                         "in train)", flag_values=fv)
    flags.DEFINE_integer("val_sequences", d.val_sequences, "whole sequences held out for validation (none when "
                         "--sequences is 2)", flag_values=fv)
    flags.DEFINE_bool("balance_kinds", d.balance_kinds, "hold out test and val sequences kind by kind, so that "
                      "they cover the scene kinds evenly (default: a seeded draw over all sequences)", flag_values=fv)
    flags.DEFINE_string("kinds", ",".join(SCENE_KINDS), "scene kinds to cycle through", flag_values=fv)
    flags.DEFINE_enum("gt_source", d.gt_source, GT_SOURCES,
                      "render: exact ray-cast depth; reconstruction: simulated LiDAR map (tofjax.groundtruth)",
                      flag_values=fv)
    flags.DEFINE_enum("detector", d.detector, DETECTORS, "visual-SLAM keypoints", flag_values=fv)
    flags.DEFINE_integer("max_visual_points", d.max_visual_points, "per 640x480 frame", flag_values=fv)
    flags.DEFINE_list("slam_variants", [], "also write the ToF&Visual maps of these simulated SLAMs "
                      f"(comma list of {', '.join(SLAM_VARIANTS)}; for the shi_tomasi / no_ba protocols)",
                      flag_values=fv)
    flags.DEFINE_float("step", d.step, "camera travel per frame, metres", flag_values=fv)
    flags.DEFINE_bool("quiet", False, "no progress bar", flag_values=fv)


@one_line_errors(PROG)
def main(argv: list[str]) -> int:
    fv = parse(PROG, argv, _define, doc=__doc__)
    require(fv, "out")
    spec = DatasetSpec(**{name: fv[name].value for name in SPEC_FIELDS})
    split = write_dataset(fv.out, spec, overwrite=fv.overwrite, progress=not fv.quiet)
    print(f"{PROG}: wrote {spec.sequences} sequences x {spec.frames} frames to {fv.out} "
          f"(train {len(split['train'])}, val {len(split['val'])}, test {len(split['test'])} frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
