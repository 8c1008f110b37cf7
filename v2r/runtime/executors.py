"""Where the benchmark's cases run: this machine's process pool, or a Ray cluster.

``v2r bench`` and ``v2r compare`` hand :func:`run_jobs` a picklable function and one job
per case (a frozen dataclass with a ``case_dir`` field); it returns the function's results
in job order, so the tables are made the same way whatever ran them.

- ``local`` (the default): the caller's own pool (``v2r bench``: a process pool of
  ``--workers``; ``v2r compare``: a fresh process per run).
- ``ray``: each job is a Ray task that asks for ``cpus`` CPUs (its torch thread count).
  Without an address a local Ray instance with ``--workers`` CPUs is started and stopped
  again; with one (``auto``, ``HOST:6379`` or ``ray://HOST:10001``) the tasks go to that
  cluster, which must have v2r installed on every node (``pip install -e ".[ray]"``).
  A case reaches a worker by its path (a folder every node mounts at the same place), or,
  with ``ship_cases``, through Ray's object store: the driver reads the case's files, the
  worker writes them to a temporary folder of the same name and runs there (for small
  cases; a case is a few MB).

Ray is an optional dependency (the ``ray`` extra), imported only here and only when asked for.
"""

from __future__ import annotations

import dataclasses
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from ..errors import InputError

EXECUTORS = ("local", "ray")
# Small: the object store only carries shipped cases and the result rows.
_LOCAL_OBJECT_STORE_BYTES = 256 * 1024 * 1024


@dataclass(frozen=True)
class ExecutorSettings:
    """kind: "local" or "ray". address: a Ray cluster (None: a local instance with
    ``workers`` CPUs). ship_cases: send case files through the object store instead of
    relying on a shared path."""

    kind: str = "local"
    address: str | None = None
    workers: int = 1
    ship_cases: bool = False

    def __post_init__(self):
        if self.kind not in EXECUTORS:
            raise ValueError(f"unknown executor {self.kind!r}; choose from {', '.join(EXECUTORS)}")
        if self.kind == "local" and (self.address or self.ship_cases):
            raise ValueError("--address and --ship-cases apply to --executor ray")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")


class WorkerDied(Exception):
    """The process running a job ended without its result: a native crash (SIGABRT from a
    corrupted heap, SIGSEGV), the OOM killer's SIGKILL, or an exit from native code."""

    def __init__(self, exitcode: int | None):
        import signal

        how = (f"was killed by {signal.Signals(-exitcode).name}" if exitcode is not None and exitcode < 0
               and -exitcode in signal.valid_signals() else f"exited with code {exitcode}" if exitcode is not None
               else "died")
        super().__init__(f"its worker process {how} (a native crash or out of memory)")


def run_local(fn: Callable, jobs: Sequence, workers: int = 1, failed: Callable | None = None, fresh: bool = False,
              context=None):
    """Yield ``(index, fn(job))`` for each job, run in ``workers`` worker processes (in the
    order they finish), or each in a fresh process of its own with ``fresh``.

    A worker that dies natively (SIGABRT, SIGKILL: nothing Python can catch) takes no other
    job with it and stops nothing: its job's result is ``failed(job, WorkerDied)`` (None:
    raised). A dead worker breaks a process pool, failing every job in flight there; those
    are run again each alone, so that only the one that kills its own process fails, and
    the pool is rebuilt for the rest. context: a multiprocessing context (default the platform's).
    """
    import multiprocessing as mp
    from collections import deque

    ctx = context or mp.get_context()
    todo = deque(() if fresh else range(len(jobs)))
    alone = deque(range(len(jobs)) if fresh else ())
    while todo or alone:
        if alone:  # a job alone in its own process: its death is its own
            i = alone.popleft()
            try:
                yield i, _in_own_process(fn, jobs[i], ctx)
            except WorkerDied as e:
                if failed is None:
                    raise
                yield i, failed(jobs[i], e)
            continue
        broken = []
        yield from _in_pool(fn, jobs, todo, workers, ctx, broken)
        alone.extend(sorted(broken))


def _in_pool(fn, jobs, todo, workers: int, ctx, broken: list):
    """Jobs from ``todo`` in a pool of ``workers``, at most ``workers`` in flight (so that a
    broken pool fails only those), until it is empty or the pool breaks: the jobs it failed
    are added to ``broken``."""
    from concurrent.futures import ALL_COMPLETED, FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        running = {}
        while todo or running:
            while todo and len(running) < workers and not broken:
                i = todo.popleft()
                running[pool.submit(fn, jobs[i])] = i
            if not running:
                return
            done, _ = wait(running, return_when=ALL_COMPLETED if broken else FIRST_COMPLETED)
            for f in done:
                i = running.pop(f)
                try:
                    result = f.result()
                except BrokenProcessPool:
                    broken.append(i)
                    continue
                yield i, result
            if broken and not running:
                return


def _in_own_process(fn, job, ctx):
    """``fn(job)`` in a new process; :class:`WorkerDied` when it ends without a result."""
    receive, send = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_serve, args=(send, fn, job), daemon=True)
    p.start()
    send.close()
    try:
        result = receive.recv()
    except EOFError:  # the child's end closed unsent: it died
        p.join()
        raise WorkerDied(p.exitcode) from None
    except BaseException:  # an interruption: the child is not left running on its own
        p.terminate()
        p.join()
        raise
    finally:
        receive.close()
    p.join()
    return result


def _serve(send, fn, job) -> None:
    send.send(fn(job))
    send.close()


def check_available(settings: ExecutorSettings) -> None:
    """Raise an InputError now (before any work) when the executor cannot run here."""
    if settings.kind == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise InputError(None, "--executor ray needs Ray: pip install -e \".[ray]\"") from None
        check_reachable(settings.address)


# Seconds to wait for a cluster's address to answer: Ray itself retries a dead one for minutes.
CONNECT_TIMEOUT_S = 5.0


def check_reachable(address: str | None, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """InputError within ``timeout`` seconds when ``--address`` (HOST:PORT or
    ray://HOST:PORT) accepts no connection; ``auto`` and None are Ray's own to find."""
    import socket

    if not address or address == "auto":
        return
    hostport = address.removeprefix("ray://").rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError(None, f"--address {address!r}: expected auto, HOST:PORT or ray://HOST:PORT")
    try:
        socket.create_connection((host.strip("[]") or "127.0.0.1", int(port)), timeout=timeout).close()
    except OSError as e:
        why = "no answer" if isinstance(e, TimeoutError) else e.strerror or type(e).__name__
        raise InputError(None, f"--address {address}: cannot reach a Ray cluster there ({why})") from None


def remote_error(e: BaseException) -> BaseException:
    """The exception a Ray task raised, without Ray's wrapper (whose text is the remote
    traceback): the table and the terminal get its one line."""
    cause = getattr(e, "cause", None)
    return cause if isinstance(cause, BaseException) else e


def run_jobs(fn: Callable, jobs: Sequence, settings: ExecutorSettings, cpus: int = 1, fresh_process: bool = False,
             progress: Callable | None = None, failed: Callable | None = None) -> list:
    """``[fn(job) for job in jobs]`` on Ray (``settings.kind == "ray"``), in job order.

    cpus: CPUs each task asks for (its torch threads). fresh_process: a new worker process
    per task (its peak memory is its own, as ``v2r compare``'s local runs). progress(done,
    total, result) as results arrive, in job order. failed(job, exception): the result of a
    task that raised or whose worker died (None: the exception, unwrapped, is raised)."""
    import ray

    check_available(settings)
    started = not ray.is_initialized()
    if started:
        kw = {} if settings.address else {"num_cpus": settings.workers, "object_store_memory": _LOCAL_OBJECT_STORE_BYTES}
        try:
            # the workers' own output (a remote traceback) stays in Ray's logs: v2r prints one line per case
            ray.init(address=settings.address, include_dashboard=False, ignore_reinit_error=True,
                     logging_level="error", log_to_driver=False, **kw)
        except Exception as e:  # noqa: BLE001 - Ray's connection errors are many kinds
            msg = " ".join(str(e).split())[:200] or type(e).__name__
            raise InputError(None, f"--executor ray: could not start or join Ray ({msg})") from None
    try:
        # a task asking for more CPUs than any node has is never scheduled: Ray waits for ever
        # (--threads 0 on an idle machine asks for its cores, a local instance has --workers)
        cpus = max(1, min(cpus, _largest_node_cpus(ray)))
        task = ray.remote(num_cpus=cpus, max_calls=1 if fresh_process else 0)(_run_task)
        refs = []
        for job in jobs:
            shipped = ray.put(_read_case(job.case_dir)) if settings.ship_cases else None
            refs.append(task.remote(fn, job, shipped))
        out = []
        for k, (job, ref) in enumerate(zip(jobs, refs)):
            try:
                out.append(ray.get(ref))
            except Exception as e:  # noqa: BLE001 - RayTaskError, a dead worker, ...
                if failed is None:
                    raise remote_error(e) from None
                out.append(failed(job, remote_error(e)))
            if progress:
                progress(k + 1, len(refs), out[-1])
        return out
    finally:
        if started:
            ray.shutdown()


def _largest_node_cpus(ray) -> int:
    """The CPUs of the cluster's largest live node (its total where nodes are not listed)."""
    try:
        sizes = [n.get("Resources", {}).get("CPU", 0) for n in ray.nodes() if n.get("Alive", True)]
    except Exception:  # noqa: BLE001 - an older or remote API: the cluster's total instead
        sizes = []
    return int(max(sizes, default=ray.cluster_resources().get("CPU", 1)))


def _run_task(fn: Callable, job, shipped: dict | None):
    """On the worker: ``fn(job)``, the case first written from ``shipped`` files if given."""
    if shipped is None:
        return fn(job)
    tmp = Path(tempfile.mkdtemp(prefix="v2r-case-"))
    try:
        local = tmp / shipped["name"]
        for rel, data in shipped["files"].items():
            p = local / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)
        return fn(dataclasses.replace(job, case_dir=str(local)))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _read_case(case_dir: str | Path) -> dict:
    """{"name": the folder's name, "files": {relative path: bytes}} of a case, without
    earlier outputs (``v2r-*`` folders) and hidden temporaries."""
    root = Path(case_dir)
    files = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        if p.is_file() and not rel.parts[0].startswith(("v2r-", ".")):  # nor a run's hidden temporaries
            files[str(rel)] = p.read_bytes()
    return {"name": root.name, "files": files}
