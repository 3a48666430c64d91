"""The error types front ends report as one line: configuration mistakes and unwritable outputs."""

from __future__ import annotations

import errno as _errno
from pathlib import Path


class ParameterError(ValueError):
    """
    A parameter (or parameter file) that is not allowed.

    ``parameter`` names it; the message says what is allowed. Front ends print
    ``str(error)`` as one line and exit with status 2, without a traceback.
    """

    def __init__(self, parameter: str, message: str):
        super().__init__(f"{parameter}: {message}")
        self.parameter = parameter


class OutputWriteError(OSError):
    """
    A result file that could not be written (disk full, read-only, not a directory, ...).

    Raised by the core's writers (:class:`~liapq_ros.core.tables.AtomicFile` and what is
    built on it) after they removed their temporary file; the file named keeps its old
    content, if it had one. ``str(error)`` is one line naming the file and the errno, for
    example ``cannot write /data/run/summary.json: [Errno 28 ENOSPC] No space left on
    device``. Front ends print it and exit non-zero without a traceback.
    """

    def __init__(self, path: str | Path, cause: OSError):
        super().__init__(cause.errno, cause.strerror or str(cause), str(path))
        self.path = Path(path)
        self.cause = cause

    def __str__(self) -> str:
        code = self.errno
        if code is None:
            return f"cannot write {self.path}: {self.cause}"
        name = _errno.errorcode.get(code, "")
        return f"cannot write {self.path}: [Errno {code}{' ' + name if name else ''}] {self.strerror}"
