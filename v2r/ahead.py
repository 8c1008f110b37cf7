"""Work started ahead in a forked child while this process goes on.

A cold ``v2r register`` of one case spends ~2 s importing torch and the fit's modules on
one core, and the rigid seed (~1-2 s) needs none of them; in a batch, the next case's
seed needs nothing of this case's outputs. :func:`start` forks, runs a function in the
child, and :meth:`Ahead.result` takes back what it returned, with what the child did to
the patient cache (:mod:`v2r.cache`): the statuses it recorded and the items it kept in
memory. The parent ends in the state it would have reached by calling the function
itself, so the result is the same bit for bit. :meth:`Ahead.wait` collects the answer
without touching the cache, so that a caller can wait before it counts the free cores
(the child would count as busy) and take the answer in later, inside the block that
records what the cache did.

Without a child (no safe ``os.fork``, or nothing to overlap) the function runs here when
its result is first asked for, and not at all if it never is; so it does when the child
dies without an answer (killed, crashed). An exception in the child is raised again in
the parent (an :class:`v2r.errors.InputError` keeps its file and message). Leaving the
``with`` block early kills the child.
"""

from __future__ import annotations

import os
import pickle
import signal
import sys
import traceback
import warnings
from typing import Any, Callable

from . import cache
from .errors import InputError


def can_fork() -> bool:
    """Fork where it is safe to: not on macOS, whose system frameworks may abort a child
    forked beside their threads (Python's own multiprocessing spawns there)."""
    return hasattr(os, "fork") and sys.platform != "darwin"


class Ahead:
    """A function running in a forked child (``forked``), or waiting to run here."""

    def __init__(self, fn: Callable[..., Any], args: tuple, fork: bool):
        self.fn, self.args = fn, args
        self.pid = None
        self.done = False
        self.answer = None
        self.forked = bool(fork and can_fork())
        if self.forked:
            try:
                self._fork()
            except OSError:  # no process to spare (limits, memory): it runs here instead
                self.forked = False

    def _fork(self) -> None:
        r, w = os.pipe()
        sys.stdout.flush()  # nothing buffered is written twice
        sys.stderr.flush()
        before = set(cache.memory_keys())
        with warnings.catch_warnings():
            # Python >= 3.12 warns on any fork beside other threads. Here they are numpy's and
            # scipy's OpenBLAS pools, which OpenBLAS makes safe across fork, and in a batch
            # torch's intra-op pool, which the child never uses (the seed runs no torch)
            warnings.filterwarnings("ignore", message=".*multi-threaded.*fork", category=DeprecationWarning)
            try:
                pid = os.fork()
            except OSError:
                os.close(r)
                os.close(w)
                raise
        if pid == 0:  # the child: compute, send, leave without the parent's exit handlers
            os.close(r)
            code = 0
            if "torch" in sys.modules:  # one core beside the parent; no parallel region after fork
                sys.modules["torch"].set_num_threads(1)
            try:
                with cache.recording() as record:
                    payload = ("ok", self.fn(*self.args))
                payload += (record, cache.memory_items(exclude=before))
            except BaseException as e:  # noqa: BLE001 - everything goes back to the parent
                payload, code = ("error", _portable(e, traceback.format_exc()), {}, {}), 1
            try:
                with os.fdopen(w, "wb") as f:
                    pickle.dump(payload, f, protocol=pickle.HIGHEST_PROTOCOL)
            finally:
                os._exit(code)
        os.close(w)
        self.pid, self.pipe = pid, r

    def wait(self) -> None:
        """Wait for the child's answer, if there is a child; the cache's part of it is taken
        in by :meth:`result`."""
        if self.done or self.pid is None:
            return
        with os.fdopen(self.pipe, "rb") as f:
            data = f.read()
        os.waitpid(self.pid, 0)
        self.pid = None
        if data:
            self.answer, self.done = pickle.loads(data), True
        else:  # the child died without a word (killed, crashed): the work is done here instead
            self.forked = False

    def result(self) -> Any:
        """The function's return value (waits for it); the first call takes in the child's
        cache statuses and items (into the :func:`v2r.cache.recording` block open now)."""
        self.wait()
        if not self.done:  # no child: the function runs here, once
            self.answer, self.done = ("ok", self.fn(*self.args), {}, {}), True
        status, value, record, items = self.answer
        if status == "error":
            raise value
        if record or items:
            cache.adopt(items, record)
            self.answer = (status, value, {}, {})
        return value

    def cancel(self) -> None:
        if self.pid is not None:
            try:
                os.kill(self.pid, signal.SIGKILL)
                os.waitpid(self.pid, 0)
            except OSError:
                pass
            os.close(self.pipe)
            self.pid = None

    def __enter__(self) -> "Ahead":
        return self

    def __exit__(self, *exc) -> None:
        self.cancel()


def start(fn: Callable[..., Any], *args, fork: bool = True) -> Ahead:
    """``fn(*args)`` started in a forked child (``fork`` and ``os.fork`` permitting); its
    return value and arguments must pickle."""
    return Ahead(fn, args, fork)


def _portable(e: BaseException, trace: str) -> BaseException:
    """``e`` if it survives pickling, else a RuntimeError with its type and message; an
    unexpected error carries the child's traceback as a note (its own is the parent's)."""
    try:
        e = pickle.loads(pickle.dumps(e))
    except Exception:  # noqa: BLE001
        e = RuntimeError(f"{type(e).__name__}: {e}")
    if not isinstance(e, InputError) and hasattr(e, "add_note"):  # an InputError is one line
        e.add_note("raised in the forked child of v2r.ahead:\n" + trace.rstrip())
    return e
