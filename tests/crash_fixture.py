"""Jobs whose worker process dies natively, for the tests of v2r.runtime.executors.run_local and of
bench's and compare's worker processes. Light on purpose: a spawned worker imports it."""

from __future__ import annotations

import os
import signal
from pathlib import Path

# the case folder whose job kills its worker, and how
DOOMED = "b"
SIGNAL = "V2R_TEST_CRASH_SIGNAL"


def die() -> None:
    import faulthandler

    faulthandler.disable()  # pytest's, inherited by a forked worker: its dump is not the test's
    if os.environ.get(SIGNAL, "SIGKILL") == "SIGABRT":
        os.abort()  # what a corrupted heap (TetGen's malloc(): invalid size) does
    os.kill(os.getpid(), signal.SIGKILL)  # what the OOM killer does


def square_unless_doomed(job: int) -> int:
    if job in (2, 4):
        die()
    return job * job


def compare_job(job):
    """v2r.evaluation.compare._run_job, except that the doomed case's worker dies."""
    from v2r.evaluation import compare

    if Path(job.case_dir).name == DOOMED:
        die()
    return compare._run_job(job)  # a spawned worker's own import: the real one


def bench_case(job):
    """v2r.evaluation.bench.bench_case, except that the doomed case's worker dies."""
    from v2r.evaluation import bench

    if Path(job.case_dir).name == DOOMED:
        die()
    return bench._bench_case(job)  # a forked worker's bench_case is this one
