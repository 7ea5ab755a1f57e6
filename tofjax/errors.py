"""The errors tofjax expects: a bad command line, input file, config or checkpoint.

The command line prints these as one line naming the file or field (`tofjax CMD: error: ...`,
exit status 2; a check that ran and failed, 1). Anything else is a bug or an environment
problem and keeps its traceback. Each class also derives from the builtin a caller would
catch (ValueError for bad values, ...), so library users need not know these names.
"""

from __future__ import annotations


class TofjaxError(Exception):
    """An expected, user-facing error; its message is one line naming the file or field."""

    exit_status = 2


class UsageError(TofjaxError):
    """A mistake in the command line."""


class ConfigError(TofjaxError, ValueError):
    """A config field with a value that cannot work (named as config.a.b)."""


class InputError(TofjaxError, ValueError):
    """An input file or array that is missing, unreadable or malformed (named by path)."""


class MissingFileError(InputError, FileNotFoundError):
    """An input file that does not exist."""


class DataError(InputError):
    """A dataset folder or record that is missing or malformed."""


class CheckpointError(TofjaxError, RuntimeError):
    """A checkpoint that cannot be used; the message names the path."""


class UnreadableCheckpointError(CheckpointError):
    """The files of a checkpoint step are missing or garbled (as opposed to another config's)."""


class NonFiniteError(TofjaxError, FloatingPointError):
    """A training step's loss or gradient was NaN/inf and config.on_nonfinite='stop'."""


class MissingExtraError(TofjaxError, ImportError):
    """An optional dependency (an extra of pyproject.toml) is not installed."""


class CheckFailed(TofjaxError):
    """A check that ran and failed (e.g. a parity tolerance)."""

    exit_status = 1
