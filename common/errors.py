"""Errors that reach the user as one line: ``error: <path>: <problem>``.

Every layer raises :class:`InputError` for bad input (a file that is missing, truncated, of the
wrong shape, an unwritable output...). The CLI catches it, prints ``error: {err}`` on stderr and
exits with status 1, never a traceback.
"""

from __future__ import annotations

import os


class InputError(Exception):
    """Bad input or an output that cannot be produced.

    Args:
        path: the file or folder concerned (shown first on the error line).
        problem: what is wrong, one short line without a trailing period.
    """

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = os.fspath(path)
        self.problem = " ".join(str(problem).split())  # always one line
        super().__init__(f"{self.path}: {self.problem}")
