"""The interruption (SIGTERM, Ctrl-C) a run was sent: the handlers and what they note.

Stdlib only, as the console script installs these handlers before any other import
(:mod:`v2r.cli.console`). A library that catches BaseException around an optional import
(trimesh does) may swallow the exception a handler raised; the note lets the run stop at
the next output instead of completing it (:func:`check_interrupted`, :mod:`v2r.io.atomic`).
"""

from __future__ import annotations

_INTERRUPTED: list[type[BaseException]] = []


class Terminated(BaseException):
    """SIGTERM arrived: unwinds like KeyboardInterrupt (``finally`` and ``atomic_dir`` clean up)."""


def note_interrupt(kind: type[BaseException]) -> None:
    """Remember that the run was interrupted (the CLI's signal handlers call it)."""
    if not _INTERRUPTED:
        _INTERRUPTED.append(kind)


def clear_interrupt() -> None:
    """Forget an earlier interruption (a new command starts in this process)."""
    _INTERRUPTED.clear()


def interrupted() -> type[BaseException] | None:
    """The kind of interruption this process was sent, or None."""
    return _INTERRUPTED[0] if _INTERRUPTED else None


def check_interrupted() -> None:
    """Raise the interruption again where it may have been swallowed: before an output is
    moved into place, and between the stages of a run."""
    if _INTERRUPTED:
        raise _INTERRUPTED[0]()


def on_sigterm(signum, frame):
    note_interrupt(Terminated)
    raise Terminated()


def on_sigint(signum, frame):
    note_interrupt(KeyboardInterrupt)
    raise KeyboardInterrupt()


def interruption_line(kind: type[BaseException]) -> tuple[str, int]:
    """The one line of an interrupted run and its exit status (143 SIGTERM, 130 Ctrl-C)."""
    import signal

    if kind is Terminated:
        return "error: terminated (SIGTERM); no output was left half-written", 128 + signal.SIGTERM
    return "error: interrupted; no output was left half-written", 128 + signal.SIGINT
