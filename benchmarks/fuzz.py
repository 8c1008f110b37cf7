"""A long fuzzing run of every loader (the targets of tests/fuzz_targets.py, which the test
suite runs with a small derandomized budget).

    python benchmarks/fuzz.py [--examples 2000] [--targets mesh.ply,mask.png] [--seed N]

Random (not derandomized) unless ``--seed`` is given. Prints, per target, the examples run,
how many gave InputError, and the seconds taken; stops at the first failure with the
falsifying example (hypothesis shrinks it first).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]


def _run(t, strategy, work, cfg, seed_value, given, seed, run_one) -> tuple[int, int]:
    """Run one target under one strategy; (examples, refused)."""
    counts = [0, 0]

    @cfg
    @given(strategy)
    def prop(data):
        counts[0] += 1
        counts[1] += run_one(t, data, work)

    if seed_value is not None:
        prop = seed(seed_value)(prop)
    try:
        prop()
    except Exception as e:  # hypothesis re-raises the shrunk failure; keep the report readable
        print(f"FAILED {t.name}: {type(e).__name__}: {str(e)[:500]}", flush=True)
        raise SystemExit(1) from None
    return counts[0], counts[1]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--examples", type=int, default=2000, help="examples per target and strategy")
    ap.add_argument("--targets", default="", help="comma-separated target names (default: all)")
    ap.add_argument("--seed", type=int, default=None, help="hypothesis seed (reproducible run)")
    a = ap.parse_args()

    from hypothesis import HealthCheck, Verbosity, given, seed, settings, strategies as st

    from fuzz_targets import mutate, run_one, targets

    ops = st.lists(st.tuples(st.integers(0, 6), st.integers(0, 2**20), st.integers(0, 2**16)), min_size=1,
                   max_size=16)
    cfg = settings(max_examples=a.examples, deadline=None, database=None, verbosity=Verbosity.quiet,
                   suppress_health_check=list(HealthCheck))
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        chosen = [t for t in targets(work) if not a.targets or t.name in a.targets.split(",")]
        print(f"{'target':<18s} {'strategy':<8s} {'examples':>8s} {'InputError':>10s} {'s':>7s}", flush=True)
        for t in chosen:
            for name, strategy in (("mutated", st.tuples(st.sampled_from(range(len(t.seeds))), ops)
                                    .map(lambda x, t=t: mutate(t.seeds[x[0]], x[1]))),
                                   ("random", st.binary(max_size=8192))):
                t0 = time.perf_counter()
                n, refused = _run(t, strategy, work, cfg, a.seed, given, seed, run_one)
                print(f"{t.name:<18s} {name:<8s} {n:>8d} {refused:>10d} {time.perf_counter() - t0:>7.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
