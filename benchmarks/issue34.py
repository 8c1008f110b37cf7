"""Issue 34's accuracy report over every bench set, from both starts, in one command.

    python -m benchmarks.issue34 [--data /work/bench] [--out bench-out/issue34]
                                 [--set bench --set novel ...] [--pipeline tto --pipeline research/X]

Writes each set that DATA lacks with its generator in ``benchmarks/`` (a minute or a few each;
the sets live outside the repository and are rebuilt case for case), runs ``v2r bench SET
--pipeline rigid --pipeline P ... --seed 0 --threads 1 --no-reports`` from the true rigid pose
(``--init truth``) and from each pipeline's own seed into ``OUT/<set>-truth`` and
``OUT/<set>-seed``, and prints :func:`benchmarks.accuracy.report` for each set. Several
``--pipeline`` run side by side in the same bench runs, so a candidate is compared with the
default on the same machine and load. Lengths in mm.

Only the sets marked ``swept`` may choose a setting; the others are held out (shape-augmented or
new livers that no sweep saw) and are reported apart.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[1]
COMPLETE = ".complete"


def _bench(folder: Path) -> None:
    from .bench_cases import ensure_deformed

    ensure_deformed(20, folder)


def _novel(folder: Path) -> None:
    from . import novel_livers

    novel_livers.main(["--out", str(folder), "--n", "14"])


def _press(novel: bool) -> Callable[[Path], None]:
    def build(folder: Path) -> None:
        from . import press_sequences

        press_sequences.main(["--out", str(folder)] + (["--novel"] if novel else []))
    return build


def _segmented(first: int, case_seed: int, corpus: str, liver_seed: int = 100) -> Callable[[Path], None]:
    def build(folder: Path) -> None:
        from . import awkward_livers

        awkward_livers.main([str(folder.parent / corpus), "--first", str(first), "--count", "8",
                             "--liver-seed", str(liver_seed), "--cases", str(folder), "--case-seed", str(case_seed)])
    return build


@dataclass(frozen=True)
class BenchSet:
    """One bench set: its folder under DATA, whether sweeps may use it, and its generator."""

    name: str
    folder: str
    swept: bool
    build: Callable[[Path], None]


SETS = (
    BenchSet("bench", "deformed-pf", True, _bench),
    BenchSet("seg", "seg-deformed", True, _segmented(0, 7000, "corpus-seg")),
    BenchSet("novel", "novel-pf", False, _novel),
    BenchSet("seg2", "seg2-deformed", False, _segmented(8, 7100, "corpus-seg2")),
    # made after the rigid seed's placement search was set (session 14), seen by no sweep
    BenchSet("seg3", "seg3-deformed", False, _segmented(16, 7300, "corpus-seg3", 200)),
    BenchSet("seg4", "seg4-deformed", False, _segmented(24, 7400, "corpus-seg4", 300)),
    # earlier sweeps chose settings on the press frames too (the support's fraction, the warm-up's
    # depth rate: benchmarks/results/press-sequences.md)
    BenchSet("press", "press", True, _press(False)),
    BenchSet("press-novel", "press-novel", False, _press(True)),
)


def ensure_set(bs: BenchSet, data: Path) -> Path:
    """``data/<folder>``, written by the set's generator unless a complete copy is there."""
    folder = data / bs.folder
    if not (folder / COMPLETE).is_file():
        folder.mkdir(parents=True, exist_ok=True)
        bs.build(folder)
        (folder / COMPLETE).write_text("written by python -m benchmarks.issue34\n")
    return folder


def run_bench(cases: Path, out: Path, pipelines: list[str], truth: bool, workers: int, reuse: bool) -> int:
    """One ``v2r bench`` run of this checkout's v2r (a process, so a native crash stays there);
    its exit code."""
    if reuse and (out / "bench.json").is_file():
        return 0
    cmd = [sys.executable, "-m", "v2r", "bench", str(cases), "--pipeline", "rigid"]
    for p in pipelines:
        cmd += ["--pipeline", p]
    cmd += ["--seed", "0", "--workers", str(workers), "--threads", "1", "--no-reports", "--out", str(out)]
    if truth:
        cmd += ["--init", "truth"]
    print("$", " ".join(cmd[1:]), flush=True)
    return subprocess.run(cmd, cwd=REPO, stdout=subprocess.DEVNULL).returncode


def main(argv=None) -> int:
    from .accuracy import report

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("/work/bench"), help="where the bench sets are (or go)")
    ap.add_argument("--out", type=Path, default=Path("bench-out/issue34"), help="where the bench runs go")
    ap.add_argument("--set", action="append", choices=[s.name for s in SETS],
                    help="a set to run (repeatable; default: all)")
    ap.add_argument("--pipeline", action="append", help="a pipeline beside rigid (repeatable; default: tto)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--reuse", action="store_true", help="keep the runs already in OUT (only for the same code "
                                                         "and pipelines: nothing checks it)")
    a = ap.parse_args(argv)
    pipelines = a.pipeline or ["tto"]
    data, out = a.data.resolve(), a.out.resolve()
    chosen = [s for s in SETS if a.set is None or s.name in a.set]
    reports = []
    for bs in chosen:
        cases = ensure_set(bs, data)
        truth, seed = out / f"{bs.name}-truth", out / f"{bs.name}-seed"
        for folder, from_truth in ((truth, True), (seed, False)):
            rc = run_bench(cases, folder, pipelines, from_truth, a.workers, a.reuse)
            if rc:
                print(f"error: {cases}: v2r bench exited {rc} (its message is above)", file=sys.stderr)
                return rc
        reports.append(f"## {bs.name} ({bs.folder}; {'swept' if bs.swept else 'held out: no sweep'})\n\n"
                       + report(truth, seed))
    print("\n".join(reports))
    return 0


if __name__ == "__main__":
    sys.exit(main())
