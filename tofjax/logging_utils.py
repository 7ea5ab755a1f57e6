"""Training logs: one JSON object per line (metrics.jsonl) plus TensorBoard event files, both
flushed at every logged step (a run killed with kill -9 keeps all it logged), and the message
shown while XLA compiles."""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import time


class MetricWriter:
    """Writes scalars to WORKDIR/<name>.jsonl and a TensorBoard event file in WORKDIR/tb/<name>.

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
        self._tb = EventFile(os.path.join(workdir, "tb", name)) if tensorboard else None

    def write_scalars(self, step: int, scalars: dict) -> None:
        row = {"step": int(step), "time": round(time.time(), 3)}
        for key, value in scalars.items():
            value = float(value)
            row[key] = value if math.isfinite(value) else None
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()
        if self._tb is not None:
            self._tb.write_scalars(int(step), {k: v for k, v in row.items()
                                               if k not in ("step", "time") and v is not None}, row["time"])

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class EventFile:
    """A TensorBoard event file in `logdir` written synchronously and flushed at every call.

    tensorboardX's SummaryWriter hands events to a thread that writes them out every 120 s, so a
    run killed (kill -9, OOM) in between lost its curves while its JSONL was complete.
    """

    def __init__(self, logdir: str):
        from tensorboardX.event_file_writer import EventsWriter  # late: slow to import

        os.makedirs(logdir, exist_ok=True)
        self._writer = EventsWriter(os.path.join(logdir, "events"))  # SummaryWriter's file name

    def write_scalars(self, step: int, scalars: dict, wall_time: float) -> None:
        from tensorboardX.proto import event_pb2
        from tensorboardX.summary import scalar

        for tag, value in scalars.items():
            self._writer.write_event(event_pb2.Event(wall_time=wall_time, step=step, summary=scalar(tag, value)))
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


def read_jsonl(path: str) -> list[dict]:
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]


# -- XLA compilation: say what is happening instead of XLA's alarm --

def _set_xla_min_log_level(level: int) -> None:
    try:
        from jax._src.lib import utils  # private, so guarded: without it XLA's alarm just shows
        utils.absl_set_min_log_level(level)
    except (ImportError, AttributeError):
        pass


@contextlib.contextmanager
def compiling(what: str):
    """Around the first call of a jitted function: say that XLA is compiling `what`, and keep
    XLA's own "Very slow compile? ... file a bug" alarm (an ERROR log after 2 minutes, which
    reads like a crash) quiet meanwhile. XLA errors still surface as Python exceptions.
    """
    import jax

    where = jax.config.jax_compilation_cache_dir
    note = f"cached in {where} for next time" if where else "no cache: set TOFJAX_COMPILATION_CACHE to keep it"
    _write(f"tofjax: compiling {what} (minutes on a CPU the first time; {note})")
    start = time.perf_counter()
    _set_xla_min_log_level(3)  # absl: 3 = FATAL only
    try:
        yield
    finally:
        _set_xla_min_log_level(int(os.environ.get("TF_CPP_MIN_LOG_LEVEL", "0") or 0))
        _write(f"tofjax: {what} ready after {time.perf_counter() - start:.1f} s")


def _write(msg: str) -> None:
    try:
        from tqdm.auto import tqdm

        tqdm.write(msg, file=sys.stderr)  # keeps an open progress bar intact
    except ImportError:
        print(msg, file=sys.stderr)
    sys.stderr.flush()
