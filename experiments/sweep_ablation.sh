#!/usr/bin/env bash
# Train and evaluate the ablation rows A-F and F_sparse_to_dense (experiments/configs/ablation.py)
# on one dataset, then print one table per row. Extra arguments go to every `tofjax train`,
# e.g. a CPU-sized run on synthetic data:
#
#   tofjax make-data --out data/synth --sequences 6 --frames 20 --height 240 --width 320
#   bash experiments/sweep_ablation.sh runs/ablation data/synth \
#        --config.data.height=240 --config.data.width=320 --config.num_epochs=4 --config.batch_size=4
set -euo pipefail
out=${1:?usage: sweep_ablation.sh OUT_DIR DATA_ROOT [--config.x=... overrides]}
data=${2:?usage: sweep_ablation.sh OUT_DIR DATA_ROOT [--config.x=... overrides]}
shift 2
here=$(cd "$(dirname "$0")" && pwd)
for row in A B C D E F F_sparse_to_dense; do
  echo "=== row ${row}"
  tofjax train --config "${here}/configs/ablation.py:${row}" --workdir "${out}/${row}" \
    --config.data.root="${data}" "$@"
  tofjax eval --workdir "${out}/${row}" --split test --protocol tof --out "${out}/${row}/report"
done
for row in A B C D E F F_sparse_to_dense; do
  echo "=== row ${row}"
  cat "${out}/${row}/report/"*/metrics.md 2>/dev/null || true
done
