"""Training logs: one JSON object per line (metrics.jsonl) plus TensorBoard event files."""

from __future__ import annotations

import json
import math
import os
import time


class MetricWriter:
    """Writes scalars to WORKDIR/<name>.jsonl and a tensorboardX SummaryWriter in WORKDIR/tb/<name>.

    Each JSONL line: {"step": int, "time": unix seconds, <name>: float, ...}; non-finite values
    are written as null so that the file stays valid JSON.
    """

    def __init__(self, workdir: str, name: str = "train", tensorboard: bool = True,
                 resume_step: int | None = None):
        os.makedirs(workdir, exist_ok=True)
        self.path = os.path.join(workdir, f"{name}.jsonl")
        if resume_step is not None and os.path.exists(self.path):
            # A run resumed from step S repeats the steps after S: drop their old rows.
            kept = [r for r in read_jsonl(self.path) if r["step"] <= resume_step]
            tmp = self.path + ".tmp"
            with open(tmp, "w", encoding="utf-8") as f:
                f.writelines(json.dumps(r) + "\n" for r in kept)
            os.replace(tmp, self.path)
        self._file = open(self.path, "a", encoding="utf-8")
        self._tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter  # imported late: it is slow to load

            self._tb = SummaryWriter(os.path.join(workdir, "tb", name))

    def write_scalars(self, step: int, scalars: dict) -> None:
        row = {"step": int(step), "time": round(time.time(), 3)}
        for key, value in scalars.items():
            value = float(value)
            row[key] = value if math.isfinite(value) else None
            if self._tb is not None and math.isfinite(value):
                self._tb.add_scalar(key, value, int(step))
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_jsonl(path: str) -> list[dict]:
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]
