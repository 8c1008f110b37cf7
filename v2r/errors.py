"""Errors that reach the user as one line: the file, then the problem."""

from __future__ import annotations

from pathlib import Path


# Control characters as a Python string literal writes them (\n, \t, \x01).
_ESCAPED = {i: repr(chr(i))[1:-1] for i in (*range(32), 127)}


class InputError(Exception):
    """Bad user input. ``str(err)`` is ``"<path>: <problem>"``, one line, no traceback needed.

    The CLI turns it into exit code 2.
    """

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        text = problem if path is None else f"{path}: {problem}"
        super().__init__(text.translate(_ESCAPED))  # a newline in a file name would break the one line

    def __reduce__(self):  # pickled with its own arguments (a forked child's error, v2r.runtime.ahead)
        return type(self), (self.path, self.problem)


class NativeFailure(RuntimeError):
    """Native code that failed in a forked child (raised, aborted, or ran out of time): one line,
    and this process goes on (:mod:`v2r.runtime.contained`, :mod:`v2r.runtime.ahead`). The CLI prints it as
    ``error: <what>: <how>``, exit 1."""


def missing(path: str | Path, what: str = "") -> InputError:
    """The error for a file (``what``, e.g. "checkpoint") that is not there, or not a regular
    file: a folder, FIFO or device in its place is named as such, since the path is wrong
    rather than the file absent."""
    if Path(path).is_dir():
        return InputError(path, f"is a folder, not a {what or 'file'}")
    if Path(path).exists():  # there, but no regular file: reading a FIFO would block, a device never end
        return InputError(path, "is a device, FIFO or socket, not a regular file")
    return InputError(path, f"{what} missing" if what else "missing")


def missing_folder(path: str | Path, what: str = "folder") -> InputError:
    """:func:`missing` for a folder: a file in its place is named as such."""
    if Path(path).exists():
        return InputError(path, f"is a file, not a {what}")
    return InputError(path, f"{what} missing")


def first_line(e: BaseException, typed: bool = False) -> str:
    """The first line of an exception's message for a one-line error, or its type's name
    when it has none (an empty file gives torch an ``EOFError()``); ``typed``: after its type's name."""
    lines = str(e).strip().splitlines()
    if not lines:
        return type(e).__name__
    return f"{type(e).__name__}: {lines[0]}" if typed else lines[0]
