"""Would a wider search repair the gross rigid seeds? Multi-start around the seed's candidates,
scored by the default's own start ranking (issue 12, docs/tto.md "Tried after the new default").

    python -m benchmarks.multistart CASES_DIR CASE [CASE ...] [--deg 10,20,30] [--tto warmup_iters=20]

For each case: the default pipeline's rigid seed and its distinct candidates (as the TTO's
start chooses them); each candidate turned by ±deg about the camera's x, y and z axes
through the posed liver's centroid; every start through the seed's own short trimmed ICP
(``icp_points`` observations); the distinct results (≥ 5° from each other and from the
candidates) and the candidates ranked by the TTO's rigid warm-up (:func:`v2r.tto.start.rank_poses`,
the default's settings, ``--tto key=value,...`` changed), with the true pose's warm-up beside them. Prints per pose its
rotation error from the truth before and after the warm-up and its lowest warm-up loss;
the lowest loss is what the default would start from. One thread; angles in degrees.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

from .elastic_pose import _typed


def main(argv=None) -> None:
    import torch

    from v2r.case import load_case
    from v2r.pipeline import load_pipeline
    from v2r.rigid import rigid_seed
    from v2r.rigid.prosac import rotation_angle_deg
    from v2r.rigid.seed import _setup
    from v2r.transform import Similarity, rotation_from_axis_angle
    from v2r.tto.start import rank_poses

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cases")
    ap.add_argument("names", nargs="+")
    ap.add_argument("--deg", default="10,20,30", help="turns of each candidate, degrees")
    ap.add_argument("--tto", default="", help="changes to the default's [tto], key=value,...")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    s = load_pipeline("tto")
    s = dataclasses.replace(s, tto=dataclasses.replace(s.tto, **_typed(s.tto, args.tto)))
    turns = [float(x) for x in args.deg.split(",")]
    for name in args.names:
        case = load_case(Path(args.cases) / name)
        gt = case.gt.transform
        seed = rigid_seed(case, s.rigid, 0)
        model, _, _, judge = _setup(case, s.rigid, np.random.default_rng(0))
        kept = []
        for c in seed.candidates:
            if len(kept) < s.tto.candidates and all(
                    rotation_angle_deg(c.transform.rotation, k.transform.rotation) >= s.tto.candidate_deg for k in kept):
                kept.append(c)
        centre = np.asarray(case.preop.vertices).mean(0)
        to_model = Similarity(1.0, np.eye(3), model.centre)  # the judge's poses are of the centred model
        starts = []
        for c in kept:
            p = c.transform
            cw = p.apply(centre[None])[0]
            for deg in turns:
                for axis in np.eye(3):
                    for sign in (-1.0, 1.0):
                        r = rotation_from_axis_angle(axis * np.radians(deg) * sign)
                        turned = Similarity(p.scale, r @ p.rotation, r @ (p.translation - cw) + cw)
                        starts.append((turned.compose(to_model), 0.0))
        t = time.perf_counter()
        refined = [c for _, c in judge.coarse(starts)]
        icp_s = time.perf_counter() - t
        distinct = []
        for c in refined:
            if all(rotation_angle_deg(c.transform.rotation, u.transform.rotation) >= 5.0 for u in distinct + kept):
                distinct.append(c)
        poses = [c.transform for c in kept + distinct] + [gt]
        rank = rank_poses(case, poses, s.tto, 0)
        print(f"{name}: seed {rotation_angle_deg(seed.transform.rotation, gt.rotation):.1f} deg off, "
              f"low confidence {seed.low_confidence}; {len(starts)} starts, ICP {icp_s:.2f} s, "
              f"{len(distinct)} new distinct poses")
        for i, p in enumerate(poses):
            tag = "candidate" if i < len(kept) else "true pose" if i == len(poses) - 1 else "new"
            after = rank.fits[i].transform
            print(f"  {tag:9s} {rotation_angle_deg(p.rotation, gt.rotation):5.1f} -> "
                  f"{rotation_angle_deg(after.rotation, gt.rotation):5.1f} deg, warm-up loss {rank.losses[i]:.4f}"
                  + ("  <- lowest" if i == rank.best else ""))


if __name__ == "__main__":
    main()
