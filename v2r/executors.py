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

from .errors import InputError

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
