"""Errors that mean "the user's input is bad", as opposed to a bug in sotif.

The CLI turns an :class:`InputError` into one line on stderr and exit status 2; library callers
catch it like any ``ValueError``.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad user input. The message names the file (and line) or the member at fault."""

    def __init__(self, message: str, *, source: str | None = None, line: int | None = None):
        self.source = source
        self.line = line
        where = ""
        if source is not None:
            where = f"{source}:{line}: " if line is not None else f"{source}: "
        super().__init__(f"{where}{message}")
