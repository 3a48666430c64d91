"""The one error type for user mistakes in configuration."""

from __future__ import annotations


class ParameterError(ValueError):
    """
    A parameter (or parameter file) that is not allowed.

    ``parameter`` names it; the message says what is allowed. Front ends print
    ``str(error)`` as one line and exit with status 2, without a traceback.
    """

    def __init__(self, parameter: str, message: str):
        super().__init__(f"{parameter}: {message}")
        self.parameter = parameter
