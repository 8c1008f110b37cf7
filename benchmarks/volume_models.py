"""The elastic model's two volume meshes side by side: TetGen on the decimated preop (the
default where TetGen takes it) against the lattice fallback (v2r.geometry.volume), on the same cases.

    python -m benchmarks.volume_models CASES OUT --model lattice [--init truth] [--workers 2]

runs ``v2r bench CASES --pipeline rigid --pipeline tto --seed 0 --threads 1 --no-reports``
into OUT with the elastic model forced to the lattice (``--model lattice``) or as it is
(``--model default``), each with a patient cache of its own (the cache key does not name the
mesh's method). Then ``python -m benchmarks.accuracy TRUTH SEED`` reads the runs. mm.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile


def force_lattice(nodes_per_vertex: float | None = None) -> None:
    """Make :func:`v2r.geometry.volume.coarse_mesh` skip TetGen (the bench's forked workers inherit
    it), its lattice of ``nodes_per_vertex`` times the target's surface vertices (None: the
    shipped ratio)."""
    from v2r.geometry import volume
    from v2r.runtime.contained import NativeFailure

    if nodes_per_vertex is not None:
        volume._lattice_nodes = lambda n: max(40, int(round(nodes_per_vertex * n)))
    run = volume.run_contained

    def no_coarse_tetgen(fn, *args, **kw):
        if fn is volume._tetgen_coarse:
            raise NativeFailure("TetGen: skipped (benchmarks.volume_models --model lattice)")
        return run(fn, *args, **kw)

    volume.run_contained = no_coarse_tetgen


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases")
    ap.add_argument("out")
    ap.add_argument("--model", choices=("default", "lattice"), required=True)
    ap.add_argument("--init", choices=("seed", "truth"), default="seed")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--limit", type=int, default=0)
    ap.add_argument("--nodes-per-vertex", type=float, default=None, help="the lattice's size (--model lattice)")
    a = ap.parse_args(argv)
    os.environ["V2R_CACHE"] = tempfile.mkdtemp(prefix=f"v2r-cache-{a.model}-")
    if a.model == "lattice":
        force_lattice(a.nodes_per_vertex)
    from v2r.cli.app import app

    args = ["bench", a.cases, "--pipeline", "rigid", "--pipeline", "tto", "--seed", "0", "--workers",
            str(a.workers), "--threads", "1", "--no-reports", "--out", a.out]
    if a.init == "truth":
        args += ["--init", "truth"]
    if a.limit:
        args += ["--limit", str(a.limit)]
    return app(args, standalone_mode=False) or 0


if __name__ == "__main__":
    sys.exit(main())
