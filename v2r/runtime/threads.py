"""How many torch threads to use: the cores nobody else is using.

torch's intra-op pool is sized to the machine's cores by default, and on a shared machine
that is the wrong figure: when another process keeps a core busy, a 2-thread pool waits
for time slices at every parallel op and runs several times slower than one thread
(measured on the 2-core machine: the rasterizer's median went from 34 to 691 ms).
:func:`free_cores` counts the cores this process may run on (its CPU affinity) minus
those other processes keep busy right now (the kernel's run queue, ``/proc/loadavg``).
The 1-minute load average is not used: it lags, and still counts a process that has
just ended (the previous case of a benchmark run).
"""

from __future__ import annotations

import contextvars
import functools
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor

_workers = 1  # the current torch_threads block's count (see workers())


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity, else the machine's count)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):
        return max(os.cpu_count() or 1, 1)


def _running_here() -> int:
    """This process's threads running now (at least the caller): torch's pool spins for a
    while after its last parallel op, and those threads are not another process's work."""
    n = 0
    try:
        for task in os.listdir("/proc/self/task"):
            try:
                with open(f"/proc/self/task/{task}/stat") as f:
                    n += f.read().rpartition(")")[2].split()[0] == "R"
            except (OSError, IndexError):
                continue
    except OSError:
        pass
    return max(n, 1)


def busy_cores(samples: int = 5, interval_s: float = 0.005) -> int:
    """Cores other processes keep busy: the median, over a few samples ``interval_s``
    apart, of the tasks running (``/proc/loadavg``'s fourth field) less this process's own
    running threads. 0 where the kernel does not tell (not Linux)."""
    counts = []
    for i in range(samples):
        try:
            with open("/proc/loadavg") as f:
                counts.append(int(f.read().split()[3].split("/")[0]) - _running_here())
        except (OSError, IndexError, ValueError):
            return 0
        if i + 1 < samples:
            time.sleep(interval_s)
    return max(sorted(counts)[len(counts) // 2], 0)


def workers() -> int:
    """Threads for the CPU work beside torch's (scipy's k-d tree queries, ``workers=``) inside
    a :class:`torch_threads` block: its count; 1 outside one. A query's answers do not depend
    on it (each point is looked up alone), so results stay bit-identical."""
    return _workers


def free_cores() -> int:
    """Cores not busy with other work, at least 1."""
    n = usable_cores()
    return min(max(n - busy_cores(), 1), n)


def thread_count(requested: int = 0, share: int = 1) -> int:
    """``requested`` if > 0, else the free cores shared by ``share`` processes run side by side
    (a benchmark's workers), at least 1 each: what ``--threads 0`` means in every command."""
    return requested if requested > 0 else max(free_cores() // max(share, 1), 1)


class torch_threads:
    """``with torch_threads(requested) as n:`` torch's intra-op threads (torch imported
    before the block) and :func:`workers` are ``requested`` if > 0, else :func:`free_cores`,
    inside the block, and as before after it (a caller in the same process, e.g. a test,
    keeps its own setting)."""

    def __init__(self, requested: int = 0):
        self.requested = requested

    def __enter__(self) -> int:
        global _workers
        # torch only if it is imported: a process that has none (``v2r register`` of the
        # rigid pipeline) is spared its ~2 s import. Whatever uses torch in the block is
        # imported before it (:func:`v2r.pipeline.import_fit`, the amortized network's load).
        self.torch = sys.modules.get("torch")
        self.before = (self.torch.get_num_threads() if self.torch else None), _workers
        n = thread_count(self.requested)
        if self.torch:
            self.torch.set_num_threads(n)
        _workers = n
        return n

    def __exit__(self, *exc):
        global _workers
        if self.torch:
            self.torch.set_num_threads(self.before[0])
        _workers = self.before[1]


def one_blas_thread():
    """``with one_blas_thread():`` numpy's and scipy's BLAS (OpenBLAS) pools on one thread.

    Those pools are sized to the machine's cores, so their last bits depended on it, and
    they ran beside torch's pool and the seed's child. The registration's numpy work is small
    (k-d trees, sparse solves and 3 x 3 algebra): ``v2r register`` of the shipped case on the
    2-core machine, six alternating runs each, took 4.57 s median with one BLAS thread
    against 4.83 s with two (the TTO stage 0.78 against 0.86 s)."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(1, user_api="blas")


def on_one_blas_thread(fn):
    """``fn``, each call run inside :func:`one_blas_thread` (the rigid seed's entry points,
    so their bits are the same wherever they are called from: a fit, its forked child, the
    benchmark)."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with one_blas_thread():
            return fn(*args, **kwargs)
    return wrapper


def spread(fn, items) -> list:
    """``[fn(x) for x in items]``, the calls spread over :func:`workers` Python threads.

    Each call runs on one torch thread and one k-d tree worker, in a copy of the caller's
    context (the patient cache of :mod:`v2r.io.cache` is a context variable). For independent
    fits of several poses: torch's and scipy's kernels release the GIL, and the rasterizer
    gains nothing from a second intra-op thread (25-27 ms a step on one thread or two,
    benchmarks/speed.py): benchmarks/ranking.py's start choice among six poses took 0.76 x the
    time of one warm-up after the other on two cores, its turned candidates' ICP (which does
    not gain) included. A one-thread fit is bit-identical run to run, so
    the results are too, whatever the count; with one worker the calls run here, one after
    the other, unchanged.
    """
    items = list(items)
    n = min(_workers, len(items))
    if n <= 1:
        return [fn(x) for x in items]
    with torch_threads(1), ThreadPoolExecutor(n, thread_name_prefix="v2r-spread") as pool:
        futures = [pool.submit(contextvars.copy_context().run, fn, x) for x in items]
        return [f.result() for f in futures]
