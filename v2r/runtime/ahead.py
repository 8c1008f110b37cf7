"""Work started ahead in a forked child while this process goes on.

A cold ``v2r register`` of one case spends ~2 s importing torch and the fit's modules on
one core, and the rigid seed (~1-2 s) needs none of them; in a batch, the next case's
seed needs nothing of this case's outputs. :func:`start` forks, runs a function in the
child, and :meth:`Ahead.result` takes back what it returned, with what the child did to
the patient cache (:mod:`v2r.io.cache`): the statuses it recorded and the items it kept in
memory. The parent ends in the state it would have reached by calling the function
itself, so the result is the same bit for bit. :meth:`Ahead.wait` collects the answer
without touching the cache, so that a caller can wait before it counts the free cores
(the child would count as busy) and take the answer in later, inside the block that
records what the cache did.

Without a child (no safe ``os.fork``, or nothing to overlap) the function runs here when
its result is first asked for, and not at all if it never is; so it does when the child
dies without an answer (killed, crashed), and when it is stuck: alive, but using no CPU for
``STUCK_S`` seconds while this process waits for it. A fork leaves a native thread pool's
workers behind, and the child can then wait for them for ever: Open3D's ray casting (TBB)
hung so in a child forked after this process had cast rays. An exception in the child is
raised again in the parent (an :class:`v2r.errors.InputError` keeps its file and message).
Leaving the ``with`` block early kills the child.
"""

from __future__ import annotations

import os
import pickle
import select
import signal
import struct
import sys
import time
import traceback
import warnings
from typing import Any, Callable

from ..io import cache
from ..errors import InputError, NativeFailure

# Signals of a crash in native code (not of a kill from outside, whose work can be redone here)
_CRASHES = {signal.SIGSEGV, signal.SIGABRT, signal.SIGBUS, signal.SIGILL, signal.SIGFPE}
# A child waited for that has used no CPU for this long (s) is stuck, not slow: a seed or a ray
# cast computes all the time it runs, and even on a loaded machine it gets a tick in seconds.
STUCK_S = 10.0
POLL_S = 0.5


def can_fork() -> bool:
    """Fork where it is safe to: not on macOS, whose system frameworks may abort a child
    forked beside their threads (Python's own multiprocessing spawns there)."""
    return hasattr(os, "fork") and sys.platform != "darwin"


class Ahead:
    """A function running in a forked child (``forked``), or waiting to run here."""

    def __init__(self, fn: Callable[..., Any], args: tuple, fork: bool, serve: Callable[..., Any] | None = None,
                 then: Callable[[Any], Any] | None = None):
        self.fn, self.args, self.serve, self.then = fn, args, serve, then
        self.pid = None
        self.done = False
        self.answer = None
        self.replies = self.requests = None  # a serving child's pipes (read, write)
        self.asked = None  # the request whose reply is not read yet
        self.forked = bool(fork and can_fork())
        if self.forked:
            try:
                self._fork()
            except OSError:  # no process to spare (limits, memory): it runs here instead
                self.forked = False

    def _fork(self) -> None:
        r, w = os.pipe()
        qr, qw = os.pipe() if self.serve is not None else (None, None)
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
                for fd in (r, w, qr, qw):
                    if fd is not None:
                        os.close(fd)
                raise
        if pid == 0:  # the child: compute, send, leave without the parent's exit handlers
            os.close(r)
            if qw is not None:
                os.close(qw)
            code = 0
            if "torch" in sys.modules:  # one core beside the parent; no parallel region after fork
                sys.modules["torch"].set_num_threads(1)
            try:
                with cache.recording() as record:
                    value = self.fn(*self.args)
                payload = ("ok", value, record, cache.memory_items(exclude=before))
            except BaseException as e:  # noqa: BLE001 - everything goes back to the parent
                payload, code = ("error", _portable(e, traceback.format_exc()), {}, {}), 1
            try:
                with os.fdopen(w, "wb") as f:
                    _send(f, payload)
                    if qr is not None and code == 0:
                        _serve(self.serve, _then(self.then, value), qr, f)
            finally:
                os._exit(code)
        os.close(w)
        if qr is not None:
            os.close(qr)
            self.requests = os.fdopen(qw, "wb")
        # unbuffered: whether a reply has begun is the pipe's to say (select), not a buffer's
        self.pid, self.replies = pid, os.fdopen(r, "rb", buffering=0)

    def _answering(self) -> bool:
        """Wait until the child's next message begins (or it ends); False when the child is
        stuck: alive, its CPU time unchanged for ``STUCK_S`` seconds (see the module doc)."""
        fd = self.replies.fileno()
        last, since = _cpu_ticks(self.pid), time.monotonic()
        while not select.select([fd], [], [], POLL_S)[0]:
            now = _cpu_ticks(self.pid)
            if now is None or now != last:  # no /proc to ask: wait as before
                last, since = now, time.monotonic()
            elif time.monotonic() - since > STUCK_S:
                return False
        return True

    def wait(self) -> None:
        """Wait for the child's answer, if there is a child; the cache's part of it is taken
        in by :meth:`result`."""
        if self.done or self.pid is None:
            return
        if not self._answering():  # stuck: the work is done here
            self.forked = False
            self.cancel()
            return
        try:
            self.answer, self.done = _receive(self.replies), True
        except Exception:  # noqa: BLE001 - the child died without a word: killed, or crashed
            crash = self._crash_signal()
            if crash is not None:  # done here, it would abort this process too: one line instead
                name = getattr(self.fn, "__name__", "work").strip("_").replace("_", " ")
                self.answer = ("error", NativeFailure(f"{name}: aborted in native code ({crash}) in a forked "
                                                      "child; nothing was written"), {}, {})
                self.done = True
                return
            self.forked = False  # killed (memory, a signal): the work is done here
            self.cancel()
            return
        if self.requests is None or self.answer[0] != "ok":  # nothing more will come
            self.close()

    def result(self) -> Any:
        """The function's return value (waits for it); the first call takes in the child's
        cache statuses and items (into the :func:`v2r.io.cache.recording` block open now)."""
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

    def ask(self, *args) -> "Asked":
        """``serve(result(), *args)``, computed by the serving child while this process goes
        on (its :meth:`Asked.result` waits for it), else here when that is read. One request
        at a time: asking again first reads the reply to the last."""
        value = self.result()
        if self.asked is not None:
            self.asked.result()
        asked = Asked(self, args, value)
        if self.pid is not None and self.requests is not None:
            try:
                _send(self.requests, args)
                asked.sent = True
            except OSError:  # the child is gone: the request is served here
                self.cancel()
        self.asked = asked if asked.sent else None
        return asked

    def _reply(self):
        """The serving child's reply to the request sent, or None when it died first."""
        self.asked = None
        if not self._answering():  # stuck: the request is served here
            self.cancel()
            return None
        try:
            return _receive(self.replies)
        except Exception:  # noqa: BLE001 - killed or crashed: the request is served here
            self.cancel()
            return None

    def _crash_signal(self) -> str | None:
        """The name of the signal that ended the child when it crashed (SIGSEGV, SIGABRT, SIGBUS,
        SIGILL, SIGFPE), else None (it exited, or was killed from outside); reaps it."""
        status = self._end(kill=False)
        if status is not None and os.WIFSIGNALED(status) and os.WTERMSIG(status) in _CRASHES:
            return signal.Signals(os.WTERMSIG(status)).name
        return None

    def close(self) -> None:
        """Let the child go (a serving child ends when its requests end) and reap it."""
        self._end(kill=False)

    def cancel(self) -> None:
        """Kill the child, if any, and reap it."""
        self._end(kill=True)

    def _end(self, kill: bool) -> int | None:
        """Kill (``kill``) or let the child go, close its pipes and reap it: its wait status, or
        None when there was none to reap."""
        if self.pid is None:
            return None
        if kill:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except OSError:
                pass
        for f in (self.requests, self.replies):
            if f is not None:
                try:
                    f.close()
                except OSError:  # a request left half-written in the pipe
                    pass
        self.requests = self.replies = None
        try:
            _, status = os.waitpid(self.pid, 0)
        except ChildProcessError:  # reaped already
            status = None
        self.pid = None
        return status

    def __enter__(self) -> "Ahead":
        return self

    def __exit__(self, *exc) -> None:
        self.cancel()


class Asked:
    """A request to a serving child (:meth:`Ahead.ask`)."""

    def __init__(self, ahead: Ahead, args: tuple, value: Any):
        self.ahead, self.args, self.value = ahead, args, value
        self.sent = False
        self.served = None  # where it was computed: "child" or "here"
        self.reply = None

    def result(self) -> Any:
        if self.reply is None:
            got = self.ahead._reply() if self.sent else None
            if got is None:
                got, self.served = ("ok", self.ahead.serve(self.value, *self.args)), "here"
            else:
                self.served = "child"
            self.reply, self.sent = got, False
        status, value = self.reply
        if status == "error":
            raise value
        return value


def _serve(serve: Callable[..., Any], value: Any, requests_fd: int, replies) -> None:
    """The serving child's loop: one reply per request, until the parent closes its end."""
    with os.fdopen(requests_fd, "rb") as requests:
        while True:
            try:
                args = _receive(requests)
            except EOFError:
                return
            try:
                reply = ("ok", serve(value, *args))
            except BaseException as e:  # noqa: BLE001 - raised again in the parent
                reply = ("error", _portable(e, traceback.format_exc()))
            _send(replies, reply)


def _send(f, obj: Any) -> None:
    """One message on a pipe: its length (8 bytes), then its pickle."""
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    f.write(struct.pack("<Q", len(data)) + data)
    f.flush()


def _receive(f) -> Any:
    """The next message of :func:`_send`; EOFError when the pipe ends before it does."""
    head = _read_exactly(f, 8)
    if len(head) < 8:
        raise EOFError("the pipe ended")
    n = struct.unpack("<Q", head)[0]
    data = _read_exactly(f, n)
    if len(data) < n:
        raise EOFError("the pipe ended inside a message")
    return pickle.loads(data)


def _read_exactly(f, n: int) -> bytes:
    """``n`` bytes from ``f``, fewer only where it ends: an unbuffered pipe returns what it holds."""
    chunks, got = [], 0
    while got < n:
        chunk = f.read(n - got)
        if not chunk:
            break
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def _cpu_ticks(pid: int) -> int | None:
    """The process's user + system CPU time in clock ticks (``/proc/PID/stat``), or None where
    that cannot be read (no /proc, the process gone)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
        return int(fields[11]) + int(fields[12])  # utime, stime: fields 14 and 15 of proc(5)
    except (OSError, IndexError, ValueError):
        return None


def start(fn: Callable[..., Any], *args, fork: bool = True, serve: Callable[..., Any] | None = None,
          then: Callable[[Any], Any] | None = None) -> Ahead:
    """``fn(*args)`` started in a forked child (``fork`` and ``os.fork`` permitting); its
    return value and arguments must pickle. serve: what the child goes on computing for
    :meth:`Ahead.ask` (``serve(fn's value, *args)``; its arguments and values must pickle).
    then: what a serving child computes from fn's value once it has sent it, before its first
    request, while this process goes on: it serves ``serve(then(value), *args)`` (a request
    served here gets the value itself, so ``serve`` must accept either)."""
    return Ahead(fn, args, fork, serve, then)


def _then(then: Callable[[Any], Any] | None, value: Any) -> Any:
    """``then(value)`` in a serving child; ``value`` itself when there is none or it fails
    (the requests then do what it would have)."""
    if then is None:
        return value
    try:
        return then(value)
    except Exception:  # noqa: BLE001 - serve() copes with the value as sent
        return value


def _portable(e: BaseException, trace: str) -> BaseException:
    """``e`` if it survives pickling, else a RuntimeError with its type and message; an
    unexpected error carries the child's traceback as a note (its own is the parent's)."""
    try:
        e = pickle.loads(pickle.dumps(e))
    except Exception:  # noqa: BLE001
        e = RuntimeError(f"{type(e).__name__}: {e}")
    if not isinstance(e, InputError) and hasattr(e, "add_note"):  # an InputError is one line
        e.add_note("raised in the forked child of v2r.runtime.ahead:\n" + trace.rstrip())
    return e
