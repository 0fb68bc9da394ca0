"""The station's error types. Each carries the CLI exit code it maps to.

Exit codes (all commands): 0 pass/success, 1 fail (limits), 2 bad input or config,
3 device error, 4 aborted.
"""

from __future__ import annotations


class RigError(Exception):
    exit_code = 3


class BadInput(RigError):
    """Input that the station refuses: a file, an option, a pose set, a probe identity."""

    exit_code = 2


class ConfigError(BadInput):
    """A station config problem, naming the file, the key path and what was expected."""

    def __init__(self, file: str, key_path: str, problem: str) -> None:
        self.file, self.key_path, self.problem = file, key_path, problem
        where = f"{file}: {key_path}" if key_path else file
        super().__init__(f"{where}: {problem}")


class DeviceError(RigError):
    """A device did not do what was asked and retries did not cure it."""

    exit_code = 3


class Aborted(RigError):
    """The operator (Ctrl-C, SIGTERM, API) or the station stopped the run."""

    exit_code = 4


class RecordsError(RigError, OSError):
    """The run's records could not be written (a full disk, no inodes left, a read-only or
    lost file system). Still an ``OSError`` for the code that handles those; the run it
    ends is an error of the station (exit 3), never a traceback."""

    exit_code = 3

    def __str__(self) -> str:
        return self.strerror or super().__str__()


def quoted(value: object, limit: int = 64) -> str:
    """``value`` as an error message echoes it: its ``repr``, clipped to ``limit``
    characters with its length said (a 5,000-character run id is not echoed whole)."""
    text = repr(value)
    if len(text) <= limit:
        return text
    size = f" ({len(value)} characters)" if isinstance(value, str | bytes) else ""
    return f"{text[:limit]}…{size}"
