"""`tofjax show-sample DIR --index I --out X.png`: RGB | ToF-only | ToF&Visual | GT side by side.

The picture is tofjax.data.preview's (one colour map in metres with a scale bar; a ToF-only
folder shows an empty ToF&Visual panel).
"""

from __future__ import annotations

import sys

from tofjax.commands.common import one_line_errors, parse, require
from tofjax.data.laser_tof import write_png
from tofjax.data.preview import load_record, render_sample

PROG = "tofjax show-sample"


def _define(fv):
    from absl import flags

    flags.DEFINE_string("root", None, "dataset folder (LASER-ToF layout with split.json); "
                        "may be given as the first argument", flag_values=fv)
    flags.DEFINE_integer("index", 0, "record of the split", flag_values=fv)
    flags.DEFINE_enum("split", "test", ("train", "val", "test"), "dataset split", flag_values=fv)
    flags.DEFINE_string("out", None, "PNG to write", flag_values=fv)


@one_line_errors(PROG)
def main(argv: list[str]) -> int:
    args = parse(PROG, argv, _define, positional=("root",), doc=__doc__)
    require(args, "root", "out")
    rec = load_record(args.root, args.split, args.index, warn=lambda m: print(f"{PROG}: {m}", file=sys.stderr))
    write_png(args.out, render_sample(rec))
    print(f"{PROG}: wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
