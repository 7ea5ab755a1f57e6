"""Stopping a run cleanly: SIGTERM / SIGINT at a step boundary, and a lost peer process.

SLURM (`scancel`, `--signal`, the end of a time limit), preemptible TPU VMs and a user's
Ctrl-C all send a signal and kill the job a little later. `train.run_training_loop` asks
`stop_reason(step)` at every step boundary; when it names a signal the loop saves a checkpoint
(state and data position), waits for pending saves and raises `Stopped`, which the command line
prints as one line and turns into exit status STOPPED_STATUS: a requeue script reruns the same
command and the run resumes bit for bit.

- One process: `stop_signals()` installs handlers for SIGTERM and SIGINT that only set a flag.
  A second signal of either kind stops at once (a user pressing Ctrl-C twice): SIGINT raises
  KeyboardInterrupt, SIGTERM gets the default action (the process ends).
- Several processes: `jax.distributed.initialize()` installs JAX's preemption notifier, a C++
  SIGTERM handler that tells every process through the coordination service; every process
  stops at the same step, the one `multihost_utils.reached_preemption_sync_point` names. SIGTERM
  is left to it; SIGINT forwards a SIGTERM to this process (so it reaches the notifier too).

The flag below is the only global mutable state a signal handler needs; `stop_signals` restores
the previous handlers when the outermost run ends.

A lost peer (a process killed, a machine gone): a collective that waits for it fails (gloo at
once when the connection closes, else after its 30 s timeout) and the loop raises `PeerLost`,
which the command line prints as one line before it ends the process at once with
PEER_LOST_STATUS (an ordinary exit would wait at jax.distributed's shutdown barrier for the
peer that is gone). Outside collectives `start_peer_watchdog` says so after half of
`--peer_timeout`. Where JAX's coordination service sees the loss first (no heartbeat for the
full `--peer_timeout`, or the coordinator's connection closed), JAX itself ends the process
("Terminating process because the JAX distributed service detected fatal errors", SIGABRT).
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import threading
import time

from tofjax.errors import TofjaxError

# sysexits.h EX_TEMPFAIL ("temporary failure; the user is invited to retry"): stopped by a signal
# with a checkpoint saved; rerunning the same command resumes.
STOPPED_STATUS = 75
# sysexits.h EX_PROTOCOL: another process of a multi-process run was lost; restart all of them.
PEER_LOST_STATUS = 76


class Stopped(TofjaxError):
    """The run stopped at a step boundary on SIGTERM / SIGINT, with a checkpoint of that step."""

    exit_status = STOPPED_STATUS

    def __init__(self, step: int | None, signal_name: str, where: str | None = None):
        self.step, self.signal_name = step, signal_name
        where = where or f"at step {step}"
        super().__init__(f"stopped {where} by {signal_name}; checkpoint saved; run the same command to resume")


class PeerLost(TofjaxError):
    """A collective failed because another process of the run is gone."""

    exit_status = PEER_LOST_STATUS


# -- the signal flag (module state: written by the handlers, read by the training loop) --

_state = {"signal": None, "depth": 0, "previous": {}}
_lock = threading.Lock()


def _handler(signum, frame):
    if _state["signal"] is not None:  # the second signal: stop at once
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)
        return
    _state["signal"] = signal.Signals(signum).name
    if signum == signal.SIGINT and _multiprocess():
        # JAX's notifier listens for SIGTERM only; through it every process stops at one step.
        os.kill(os.getpid(), signal.SIGTERM)


def _multiprocess() -> bool:
    import jax

    return jax.process_count() > 1


@contextlib.contextmanager
def stop_signals():
    """Within: SIGTERM and SIGINT request a stop at the next step boundary (module doc).

    Nested uses (a sweep around its cells' runs) share one installation; the outermost restores
    the previous handlers and clears the flag. Outside the main thread nothing is installed
    (Python only lets the main thread set handlers).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    with _lock:
        outermost = _state["depth"] == 0
        _state["depth"] += 1
        if outermost:
            _state["signal"] = None
            names = [signal.SIGINT] + ([] if _multiprocess() else [signal.SIGTERM])
            _state["previous"] = {s: signal.signal(s, _handler) for s in names}
    try:
        yield
    finally:
        with _lock:
            _state["depth"] -= 1
            if _state["depth"] == 0:
                for s, previous in _state["previous"].items():
                    signal.signal(s, previous if previous is not None else signal.SIG_DFL)
                _state["previous"] = {}
                _state["signal"] = None


def requested() -> str | None:
    """The name of the signal that asked this process to stop ("SIGTERM", "SIGINT"), or None."""
    return _state["signal"]


def stop_reason(step: int) -> str | None:
    """At the boundary after `step` steps: the signal name if the run stops here, else None.

    With several processes this must be called at every step by every process (JAX's
    preemption sync protocol counts the calls) and is true at the same step in all of them.
    """
    if not _multiprocess():
        return requested()
    from jax.experimental import multihost_utils

    if multihost_utils.reached_preemption_sync_point(int(step)):
        return requested() or "SIGTERM"
    return None


# -- a lost peer --

# Substrings of the runtime's errors when a collective's peer is gone (gloo's "Connection closed
# by peer", a timed-out or unavailable coordination service).
_PEER_ERRORS = ("gloo", "connection closed", "connection reset", "broken pipe", "unavailable",
                "deadline_exceeded", "heartbeat", "socket closed")


def is_peer_loss(error: BaseException) -> bool:
    """Whether `error`, raised by a step or a fetch in a multi-process run, says a peer is gone."""
    if not _multiprocess() or isinstance(error, TofjaxError):
        return False
    text = str(error).lower()
    return any(s in text for s in _PEER_ERRORS)


def peer_lost(error: BaseException, step: int, latest_checkpoint: int | None) -> PeerLost:
    """The one-line PeerLost for `error` met at `step`."""
    import jax

    text = str(error)
    if m := re.search(r"Task (\d+) heartbeat timeout", text):
        detail = f"process {m.group(1)} sent no heartbeat within --peer_timeout"
    elif m := re.search(r"Connection closed by peer \S+", text):
        detail = m.group(0)
    else:
        detail = next((line.strip() for line in text.splitlines() if line.strip()), type(error).__name__)[:160]
    resume = (f"the last complete checkpoint is step {latest_checkpoint}" if latest_checkpoint is not None
              else "there is no checkpoint yet")
    return PeerLost(f"process {jax.process_index()} of {jax.process_count()} lost a peer process at step "
                    f"{step} ({detail}); {resume}; restart every process with the same command to resume")


def start_peer_watchdog(peer_timeout_s: float, prog: str = "tofjax") -> threading.Thread | None:
    """Several processes: a daemon thread that ends this process with one line and
    PEER_LOST_STATUS when another process has not advanced its heartbeat for peer_timeout_s / 2
    seconds, or the coordination service cannot be reached (returns it; None in one process).

    Each process bumps a counter under tofjax/heartbeat/<i> in the coordination service every
    second and watches the others' (by the local clock, so machines' clocks need not agree).
    Half the timeout: JAX's own heartbeat check (the full --peer_timeout) would otherwise end the
    survivors first, with its stack trace instead of a line naming the lost process. Stopped at
    exit, before jax.distributed shuts down.
    """
    import atexit

    from jax._src import distributed

    client = distributed.global_state.client
    if client is None or not _multiprocess():
        return None
    import jax

    me, n = jax.process_index(), jax.process_count()
    limit = max(float(peer_timeout_s) / 2, 1.0)
    stop = threading.Event()
    atexit.register(stop.set)  # after jax's own atexit handler in registration, so it runs before

    def finished() -> None:
        # A process whose work is done stops beating; without this the others, still writing
        # their last files, would take its silence for a loss (the fault soak's two-process
        # sweeps ended 76 / 134 this way when process 0 wrote its tables for > limit seconds).
        stop.set()
        with contextlib.suppress(Exception):
            client.key_value_set(f"tofjax/heartbeat/{me}", DONE, allow_overwrite=True)

    _FINISHED.append(finished)

    def watch():
        beat, seen = 0, {p: (None, time.monotonic()) for p in range(n) if p != me}
        while not stop.wait(1.0):
            beat += 1
            try:
                client.key_value_set(f"tofjax/heartbeat/{me}", str(beat), allow_overwrite=True)
            except Exception as e:  # the service (process 0) is gone
                if stop.is_set():
                    return
                _lost(prog, f"process {me} of {n} lost the coordinator (process 0: "
                            f"{next(iter(str(e).splitlines()), type(e).__name__)[:120]})")
            now = time.monotonic()
            for p, (value, since) in seen.items():
                try:
                    current = client.key_value_try_get(f"tofjax/heartbeat/{p}")
                except Exception:  # not written yet
                    current = value
                if current == DONE:
                    continue  # finished its work: silence from now on is no loss
                if current != value:
                    seen[p] = (current, now)
                elif now - since > limit and not stop.is_set():
                    _lost(prog, f"process {me} of {n} lost process {p} (no heartbeat for {now - since:.0f} s)")

    thread = threading.Thread(target=watch, name="tofjax-peer-watchdog", daemon=True)
    thread.start()
    return thread


DONE = "done"
_FINISHED: list = []


def work_finished() -> None:
    """Tell the other processes' watchdogs that this one ended its work normally (`tofjax train`
    and `tofjax sweep` call it before returning 0): its heartbeat stops without counting as lost.
    A process that fails or is killed never says so, and is reported as before."""
    while _FINISHED:
        _FINISHED.pop()()


def _lost(prog: str, what: str) -> None:
    import sys

    print(f"{prog}: error: {what}; restart every process with the same command to resume from the last "
          "complete checkpoint", file=sys.stderr, flush=True)
    exit_now(PEER_LOST_STATUS)


def exit_now(status: int) -> None:
    """End this process at once with `status`, skipping jax.distributed's shutdown barrier
    (which would wait for the lost peer) and other exit handlers. Output is flushed first."""
    import sys

    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(status)
