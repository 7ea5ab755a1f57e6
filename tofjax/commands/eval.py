"""`tofjax eval --workdir W [--checkpoint latest|best|STEP] --split test --protocol P [--fit crop|pad]`.

P is one of tof, tof_visual, slam50, slam20, slam0, shi_tomasi, no_ba (the last two need the maps
of `tofjax make-data --slam_variants shi_tomasi,no_ba`), or "all". The network and the classical
baselines are scored on the same batches; metrics JSON, a markdown table, panels and the
REL-by-range plot go to W/eval/step_<k>/<split>_<protocol>/ (or --out).

Images may have any size that is a multiple of 16 (not only the training size); --fit crop or
--fit pad brings other sizes to one. With --protocol all, protocols whose inputs the data lacks
(a ToF-only folder has no sparse_visual/ maps) are skipped, and said so.

Several processes: the same command in each with `--coordinator_address HOST:PORT
--num_processes P --process_id I` (see docs/SCALING.md); each scores its part of every batch,
the metrics are summed over processes, and process 0 writes the report.
"""

from __future__ import annotations

import sys

from tofjax.commands import distributed
from tofjax.errors import UsageError


from tofjax.commands.common import one_line_errors, parse, require
def _define(fv):
    from absl import flags

    from tofjax.data.fit import FIT_MODES

    flags.DEFINE_string("workdir", None, "run folder written by `tofjax train`", flag_values=fv)
    flags.DEFINE_string("checkpoint", "latest", "latest, best (validation RMSE) or a step number", flag_values=fv)
    flags.DEFINE_string("split", "test", "dataset split", flag_values=fv)
    flags.DEFINE_enum("weights", "model", ["model", "ema"],
                      "model: the trained weights; ema: their moving average (a run trained with "
                      "--config.ema_decay > 0)", flag_values=fv)
    flags.DEFINE_string("protocol", "tof", "tof, tof_visual, slam50, slam20, slam0, shi_tomasi, no_ba, a comma list, or all",
                        flag_values=fv)
    flags.DEFINE_string("data_root", None, "dataset folder (default: the one in the checkpoint's config)",
                        flag_values=fv)
    flags.DEFINE_enum("fit", "none", FIT_MODES,
                      "sizes that are not a multiple of 16: none (refuse), crop (centre) or pad (zeros)",
                      flag_values=fv)
    flags.DEFINE_string("baselines", "nearest,idw", "comma list of classical baselines, or none", flag_values=fv)
    flags.DEFINE_integer("max_batches", -1, "-1: the whole split", flag_values=fv)
    flags.DEFINE_integer("num_panels", 4, "PNG panels for the first samples", flag_values=fv)
    flags.DEFINE_string("out", None, "report folder (default under the workdir)", flag_values=fv)
    flags.DEFINE_bool("progress", True, "show a progress bar", flag_values=fv)
    distributed.define_flags(fv)


@one_line_errors("tofjax eval")
def main(argv: list[str]) -> int:
    fv = parse("tofjax eval", argv, _define, doc=__doc__)
    require(fv, "workdir")
    distributed.initialize(fv)
    from tofjax.evaluation import evaluate, report
    from tofjax.data import loaders

    from tofjax import parallel
    protocols = list(loaders.PROTOCOLS) if fv.protocol == "all" else [p.strip() for p in fv.protocol.split(",")]
    for p in protocols:
        if p not in loaders.PROTOCOLS:
            raise UsageError(f"--protocol {p!r}: use one of {', '.join(loaders.PROTOCOLS)} or all")
    extra = () if fv.baselines in ("", "none") else tuple(b.strip() for b in fv.baselines.split(","))
    summary = evaluate.evaluate_workdir(
        fv.workdir, split=fv.split, protocols=protocols, checkpoint=fv.checkpoint, data_root=fv.data_root,
        methods=("model",) + extra, max_batches=fv.max_batches, num_panels=fv.num_panels,
        out_dir=fv.out, progress=fv.progress, fit=fv.fit, skip_missing=fv.protocol == "all", weights=fv.weights)
    if not parallel.is_primary():
        return 0
    skipped = {p: item["skipped"] for p, item in summary.items() if "skipped" in item}
    if skipped:
        reasons = sorted(set(skipped.values()))
        print(f"tofjax eval: skipped {', '.join(skipped)}: {'; '.join(reasons)}", file=sys.stderr)
    for protocol, item in summary.items():
        if "results" in item:
            print(report.markdown_table(item["results"], f"{fv.split} / {protocol}"))
            print(f"report: {item['paths']['markdown']}")
    return 0
