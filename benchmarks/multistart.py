"""Would a wider search repair the gross rigid seeds? Multi-start around the seed's candidates,
scored by the default's own start ranking (issue 12, docs/research/tto-log.md "Tried after the new default").

    python -m benchmarks.multistart CASES_DIR CASE [CASE ...] [--deg 10,20,30] [--tto warmup_iters=20]

For each case, whether or not its seed is ambiguous: the default pipeline's rigid seed and
its distinct candidates (as the TTO's start chooses them), their turned candidates
(:func:`v2r.rigid.seed.turned_candidates`: each turned by ±deg about the world axes through
the posed liver's centroid, through the seed's own short trimmed ICP, the distinct results),
and all of them ranked by the TTO's rigid warm-up (:func:`v2r.tto.start.rank_poses`,
the default's settings, ``--tto key=value,...`` changed), with the true pose's warm-up beside them. Prints per pose its
rotation error from the truth before and after the warm-up and its lowest warm-up loss;
the lowest loss is what the default would start from. One thread; angles in degrees.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

from .elastic_pose import _typed


def main(argv=None) -> None:
    import torch

    from v2r.io.case import load_case
    from v2r.pipeline import load_pipeline
    from v2r.rigid import rigid_seed
    from v2r.geometry.transform import rotation_angle_deg
    from v2r.rigid.seed import turned_candidates
    from v2r.tto.start import distinct_candidates, rank_poses

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cases")
    ap.add_argument("names", nargs="+")
    ap.add_argument("--deg", default="10,20,30", help="turns of each candidate, degrees")
    ap.add_argument("--tto", default="", help="changes to the default's TTO settings (v2r.tto.TTOSettings fields), key=value,...")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    s = load_pipeline("tto")
    s = dataclasses.replace(s, tto=dataclasses.replace(s.tto, **_typed(s.tto, args.tto)))
    turns = [float(x) for x in args.deg.split(",")]
    for name in args.names:
        case = load_case(Path(args.cases) / name)
        gt = case.gt.transform
        seed = rigid_seed(case, s.rigid, 0)
        kept = distinct_candidates(seed, s.tto)
        t = time.perf_counter()
        distinct = turned_candidates(case, kept, s.rigid, turns, 0)
        icp_s = time.perf_counter() - t
        n_starts = 6 * len(turns) * len(kept)
        poses = [c.transform for c in kept + distinct] + [gt]
        rank = rank_poses(case, poses, s.tto, 0)
        print(f"{name}: seed {rotation_angle_deg(seed.transform.rotation, gt.rotation):.1f} deg off, "
              f"low confidence {seed.low_confidence}; {n_starts} starts, ICP {icp_s:.2f} s, "
              f"{len(distinct)} new distinct poses")
        for i, p in enumerate(poses):
            tag = "candidate" if i < len(kept) else "true pose" if i == len(poses) - 1 else "new"
            after = rank.fits[i].transform
            print(f"  {tag:9s} {rotation_angle_deg(p.rotation, gt.rotation):5.1f} -> "
                  f"{rotation_angle_deg(after.rotation, gt.rotation):5.1f} deg, warm-up loss {rank.losses[i]:.4f}"
                  + ("  <- lowest" if i == rank.best else ""))


if __name__ == "__main__":
    main()
