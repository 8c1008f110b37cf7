"""The TTO's pose ranking (``v2r.tto.start.choose_start``) one warm-up after the other and
side by side (``v2r.runtime.threads.spread``), interleaved, on one case.

    python benchmarks/ranking.py CASE_DIR [--runs 3]

The case's rigid seed (the default pipeline's) is computed once; each run then chooses the
start among its distinct candidates (and, for an ambiguous seed, the turned ones) inside
``torch_threads(1)`` (every warm-up in turn, one torch thread) and ``torch_threads(2)``
(two Python threads, each warm-up on one torch thread), alternating. Prints the medians,
their ratio, how many poses were ranked, and whether the chosen pose, the warm-up losses and
the depth corrections are the same bit for bit. A seed with one distinct candidate ranks
nothing: pick a case whose ``result.json`` has ``extra.tto.start.candidates_tried`` > 1.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("case", type=Path)
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args(argv)

    import numpy as np

    from v2r.io.case import load_case
    from v2r.pipeline import load_pipeline
    from v2r.rigid import rigid_seed
    from v2r.runtime.threads import torch_threads
    from v2r.tto.start import choose_start

    case = load_case(args.case)
    s = load_pipeline("tto")
    seed = rigid_seed(case, s.rigid, 0)
    times: dict[int, list[float]] = {1: [], 2: []}
    picks: dict[int, list] = {1: [], 2: []}
    for _ in range(args.runs):
        for n in (1, 2):
            with torch_threads(n):
                t = time.perf_counter()
                start = choose_start(case, seed, s.tto, 0, rigid=s.rigid)
                times[n].append(time.perf_counter() - t)
            picks[n].append((start.pose.matrix(), start.record.get("warmup_losses"),
                             None if start.warmup is None else start.warmup.depth_corrections))
    ref = picks[1][0]
    same = all(np.array_equal(p[0], ref[0]) and p[1:] == ref[1:] for n in picks for p in picks[n])
    poses = start.record.get("candidates_tried", 1)
    m1, m2 = statistics.median(times[1]), statistics.median(times[2])
    print(f"{args.case}: {poses} poses ranked ({start.record.get('turned_candidates', 0)} turned), "
          f"{args.runs} runs each, interleaved")
    print(f"  one after the other, 1 torch thread: median {m1:.2f} s")
    print(f"  side by side, 2 x 1 torch thread:    median {m2:.2f} s")
    print(f"  side by side / one after the other = {m2 / m1:.2f}; chosen pose, losses and depth "
          f"{'bit-identical' if same else 'DIFFER'}")


if __name__ == "__main__":
    main()
