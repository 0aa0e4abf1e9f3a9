"""Errors that name their cause.

Every problem caused by the user's input (a file, a row, a parameter) is raised as
:class:`KerbError`. The CLI turns it into one line on stderr and a non-zero exit, never a
traceback. Anything else escaping a stage is a bug in kerb and keeps its traceback.
"""

from __future__ import annotations


class KerbError(Exception):
    """Bad input or an impossible request, described in one line.

    Parameters
    ----------
    message : str
        What is wrong, naming the file, row or parameter at fault.
    """

    exit_code = 2


class InputFileError(KerbError):
    """A whole input file is unusable (missing, empty, truncated, wrong format)."""

    def __init__(self, path, what: str):
        super().__init__(f"{path}: {what}")
        self.path = str(path)
