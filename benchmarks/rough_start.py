"""The fit from a rough given start: what a firmer or looser prior on ``--init`` costs when
the start is not the truth.

    python -m benchmarks.rough_start CASES --out OUT [--pipeline tto --pipeline research/X]
                                     [--deg 5] [--mm 5] [--seed 123] [--workers 2]

Each case's true pose (``gt/transform.json``) is turned by ``--deg`` about a random axis
through the posed liver's centre and shifted by ``--mm`` in a random direction (one generator,
``--seed``, in case order, so every pipeline gets the same starts). ``OUT/<case>/init.json``
holds that start, and each pipeline runs ``v2r register CASE --init OUT/<case>/init.json
--threads 1`` into ``OUT/<case>/<pipeline>``. Prints each pipeline's mean surface TRE (mm) and,
against the first, how many cases it does better and its largest loss. Lengths in mm.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np


def rough_starts(cases: list[Path], deg: float, mm: float, seed: int) -> list[dict]:
    """Each case's true pose turned ``deg`` and shifted ``mm`` (a similarity in
    gt/transform.json's schema, preop -> world, mm)."""
    from v2r.geometry.transform import Similarity, turned_about
    from v2r.io.case import load_case

    rng = np.random.default_rng(seed)
    starts = []
    for case in cases:
        gt = Similarity.from_json(json.loads((case / "gt" / "transform.json").read_text()))
        centre = np.asarray(load_case(case).preop.vertices, dtype=np.float64).mean(0)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        shift = rng.normal(size=3)
        shift *= mm / np.linalg.norm(shift)
        turned = turned_about(gt, np.radians(deg) * axis, centre)
        starts.append(Similarity(turned.scale, turned.rotation, turned.translation + shift).to_json())
    return starts


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cases", type=Path, help="a folder of cases with ground truth")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--pipeline", action="append", help="repeatable; the first is the reference (default: tto)")
    ap.add_argument("--deg", type=float, default=5.0)
    ap.add_argument("--mm", type=float, default=5.0)
    ap.add_argument("--seed", type=int, default=123)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    pipelines = a.pipeline or ["tto"]
    cases = sorted(p for p in a.cases.iterdir() if (p / "case.json").exists() and (p / "gt" / "transform.json").exists())
    jobs = []
    for case, start in zip(cases, rough_starts(cases, a.deg, a.mm, a.seed)):
        init = a.out / case.name / "init.json"
        init.parent.mkdir(parents=True, exist_ok=True)
        init.write_text(json.dumps(start, indent=2))
        jobs += [(case, init, p, a.out / case.name / Path(p).name) for p in pipelines]

    def run(job) -> float:
        case, init, pipeline, out = job
        subprocess.run([sys.executable, "-m", "v2r", "register", str(case), "--init", str(init), "--pipeline", pipeline,
                        "--threads", "1", "--quiet", "--overwrite", "--out", str(out)],
                       check=True, stdout=subprocess.DEVNULL)
        return float(json.loads((out / "result.json").read_text())["gt"]["tre_mean_mm"])

    with ThreadPoolExecutor(max(1, a.workers)) as ex:
        tre = list(ex.map(run, jobs))
    per = {p: np.array([x for (_, _, q, _), x in zip(jobs, tre) if q == p]) for p in pipelines}
    print(f"{len(cases)} cases from the true pose turned {a.deg:g}° and shifted {a.mm:g} mm (seed {a.seed})")
    for p, xs in per.items():
        line = f"{p}: mean TRE {xs.mean():.2f} mm"
        if p != pipelines[0]:
            d = xs - per[pipelines[0]]
            line += f"; better than {pipelines[0]} in {int((d < 0).sum())}/{len(d)}, worst {d.max():+.2f} mm"
        print(line)


if __name__ == "__main__":
    main()
