"""Error types a user can cause. The CLI prints them without a traceback.

Every message names the file (and line/key where there is one) and says what was expected.
"""

from __future__ import annotations

from pathlib import Path


class FlowreelError(Exception):
    """Base class for errors caused by user input (files, options, job files)."""


class InputError(FlowreelError):
    """A file or option is unusable. `path`/`line` locate it when known."""

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        where = ""
        if self.path is not None:
            where = self.path + (f":{line}" if line is not None else "") + ": "
        super().__init__(where + message)


class BVHError(InputError):
    """Malformed BVH: raised for every parsing failure, always with file and line."""


class JobError(InputError):
    """Invalid job file: names file, line and column, and what was expected."""


class OutputError(InputError):
    """The output folder cannot be written (read-only, no permission, disk full): names the file."""


class InputWarning(UserWarning):
    """A usable but suspicious input (Z-up data converted, implausible character height): issued with
    `warnings.warn`, the message starting with the file; the CLI prints it as "flowreel CMD: warning: ..."."""


class SamplingError(FlowreelError):
    """Sampling or editing produced non-finite values; `step` is the 1-based solver step."""

    def __init__(self, message: str, step: int | None = None):
        self.step = step
        super().__init__(message)
