"""Native code that can abort the process, run in a forked child that may die instead.

TetGen refuses some surfaces with an exception, but on others (a decimated real liver, 200
collinear faces) it corrupts the heap and glibc aborts the whole process (SIGABRT, exit
134, ``malloc(): invalid size``), which no ``try`` can catch. :func:`run_contained` forks,
runs the function in the child with its own scratch working folder and its output to the
terminal silenced, and hands back its value; a child that dies, hangs past ``timeout_s`` or
raises becomes one :class:`NativeFailure` here, and this process goes on with its heap
intact. Where ``os.fork`` is not safe (:func:`v2r.runtime.ahead.can_fork`), the function runs here.
"""

from __future__ import annotations

import os
import select
import shutil
import signal
import sys
import tempfile
import time
from typing import Any, Callable

from .ahead import _receive, _send, can_fork
from ..errors import NativeFailure

__all__ = ["NativeFailure", "run_contained"]


def run_contained(fn: Callable[..., Any], *args, what: str = "native code", timeout_s: float = 300.0) -> Any:
    """``fn(*args)`` in a forked child; its value (which must pickle), or :class:`NativeFailure`.

    An exception ``fn`` raises in the child comes back as a NativeFailure with its message;
    a child killed by a signal (an abort in native code) or still running after
    ``timeout_s`` seconds (it is then killed) likewise, naming ``what``.
    """
    scratch = tempfile.mkdtemp(prefix="v2r-native-")
    try:
        if not can_fork():
            return _here(fn, args, scratch, what)
        return _forked(fn, args, scratch, what, timeout_s)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _here(fn, args, scratch: str, what: str):
    old = os.getcwd()
    os.chdir(scratch)  # TetGen writes _skipped.* files beside itself
    try:
        return fn(*args)
    except Exception as e:  # noqa: BLE001 - the caller's fallback takes every refusal
        raise NativeFailure(f"{what}: {_one_line(e)}") from None
    finally:
        os.chdir(old)


def _forked(fn, args, scratch: str, what: str, timeout_s: float):
    r, w = os.pipe()
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the child: silenced, in the scratch folder; leaves without exit handlers
        code = 0
        try:
            os.close(r)
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 1)
            os.dup2(devnull, 2)  # glibc's abort message and TetGen's chatter stay off the terminal
            os.chdir(scratch)
            if "torch" in sys.modules:
                sys.modules["torch"].set_num_threads(1)
            try:
                payload = ("ok", fn(*args))
            except BaseException as e:  # noqa: BLE001 - everything goes back as one line
                payload, code = ("error", _one_line(e)), 1
            with os.fdopen(w, "wb") as f:
                _send(f, payload)
        finally:
            os._exit(code)
    os.close(w)
    answer = None
    with os.fdopen(r, "rb") as f:
        deadline = time.monotonic() + timeout_s
        ready, _, _ = select.select([f], [], [], timeout_s)
        if ready:
            try:
                answer = _receive(f)
            except Exception:  # noqa: BLE001 - the child died mid-message or before it
                answer = None
        if answer is None and time.monotonic() >= deadline:
            os.kill(pid, signal.SIGKILL)
    _, status = os.waitpid(pid, 0)
    if answer is not None:
        kind, value = answer
        if kind == "ok":
            return value
        raise NativeFailure(f"{what}: {value}")
    if os.WIFSIGNALED(status):
        sig = os.WTERMSIG(status)
        if sig == signal.SIGKILL and time.monotonic() >= deadline:
            raise NativeFailure(f"{what}: no answer within {timeout_s:.0f} s")
        raise NativeFailure(f"{what}: aborted ({signal.Signals(sig).name})")
    raise NativeFailure(f"{what}: exited with status {os.WEXITSTATUS(status)} without an answer")


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    if isinstance(e, RuntimeError) and text:  # the native libraries' refusals: their message says it
        return text
    return f"{type(e).__name__}: {text}" if text else type(e).__name__
