"""Argument parsing shared by the commands: absl flags on a private FlagValues per call (so
commands can run in-process, e.g. from tests and the demo), ml_collections config files with
`--config path.py[:arg]` and `--config.field=value` overrides, and one-line errors."""

from __future__ import annotations

import functools
import os
import re
import sys
from typing import Callable

from absl import flags
from ml_collections import config_flags


class UsageError(Exception):
    """A mistake in the command line or its files; printed as one line, exit status 2."""


def parse(prog: str, argv: list[str], define: Callable[[flags.FlagValues], None],
          with_config: bool = False, config_required: bool = True) -> flags.FlagValues:
    """Define flags with `define(fv)`, parse argv, return the FlagValues. Errors -> UsageError."""
    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.ERROR)  # orbax's informational warnings are noise here
    fv = flags.FlagValues()
    argv = list(argv)
    if with_config:
        config_path = _config_path(argv)
        if config_path is None and config_required:
            raise UsageError("--config is required (e.g. --config experiments/configs/laser_tof.py)")
        if config_path is not None and not os.path.isfile(config_path):
            raise UsageError(f"--config {config_path}: no such file")
        config_flags.DEFINE_config_file("config", None, "config file (get_config()), path.py[:arg]",
                                        flag_values=fv, sys_argv=[prog] + argv)
    define(fv)
    if "-h" in argv or "--help" in argv:
        print(f"usage: {prog} [flags]\n" + fv.get_help())
        raise SystemExit(0)
    try:
        fv([prog] + argv)
        if with_config and fv["config"].present:
            _ = fv.config  # loads the file and applies the overrides now, inside this try
    except (AttributeError, KeyError) as e:
        field = str(e).strip("'\"")
        given = [a for a in argv if a.startswith(f"--config.") and field in a]
        raise UsageError(f"unknown config field {field!r} ({given[0] if given else 'override'})") from None
    except flags.Error as e:
        lines = [line.strip() for line in str(e).splitlines() if line.strip()]
        # A config file that raised: its own exception (the last line) is the useful part.
        msg = lines[0] if len(lines) < 3 else f"{lines[0].split(': Error')[0]}: {lines[-1]}"
        raise UsageError(msg) from None
    except (ValueError, TypeError) as e:
        raise UsageError(f"--config: {str(e).splitlines()[0]}") from None
    for name in fv:
        if fv[name].value is None and getattr(fv[name], "_required_", False):
            raise UsageError(f"--{name} is required")
    return fv


def require(fv: flags.FlagValues, *names: str) -> None:
    for n in names:
        if fv[n].value in (None, ""):
            raise UsageError(f"--{n} is required")


def _config_path(argv: list[str]) -> str | None:
    for i, a in enumerate(argv):
        if a == "--config" and i + 1 < len(argv):
            return argv[i + 1].split(":", 1)[0]
        m = re.match(r"--config=(.*)", a)
        if m:
            return m.group(1).split(":", 1)[0]
    return None


def one_line_errors(prog: str):
    """Decorator: known user-facing errors -> 'prog: error: message' on stderr, exit status 2."""

    def wrap(fn):
        @functools.wraps(fn)
        def main(argv=None):
            from tofjax.checkpointing import CheckpointError

            argv = list(sys.argv[1:] if argv is None else argv)
            known: tuple = (UsageError, CheckpointError, FileNotFoundError, ValueError, FloatingPointError)
            try:
                return int(fn(argv) or 0)
            except known as e:
                msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                print(f"{prog}: error: {msg}", file=sys.stderr)
                return 2

        return main

    return wrap
