"""The volume deformation (v2r.nonrigid.deformation): how well P1 on the tet mesh carries a fitted
field inside the liver, and what building and warping cost.

    python benchmarks/deformation.py [CASE_DIR] [--pipeline tto]

Registers the case (1 torch thread), builds the VolumeDeformation from the fit's own
``displacement_at``, then compares the two at random points inside the volume (mm) and times
the TetGen mesh and a warp of 100 k points. Prints its figures.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("case", nargs="?", default="cases/p2ilf-deformed")
    ap.add_argument("--pipeline", default="tto")
    ap.add_argument("--points", type=int, default=3000)
    a = ap.parse_args()
    torch.set_num_threads(1)
    from v2r.io.case import load_case
    from v2r.nonrigid.deformation import VolumeDeformation, _Surface, volume_mesh
    from v2r.pipeline import load_pipeline, register

    case = load_case(a.case)
    reg = register(case, load_pipeline(a.pipeline), 0)
    v, f = np.asarray(case.preop.vertices), np.asarray(case.preop.faces)
    t = time.perf_counter()
    nodes, tets = volume_mesh(v, f)
    t_mesh = time.perf_counter() - t
    t = time.perf_counter()
    vd = VolumeDeformation.build(v, f, reg.transform, reg.displacement_at)
    t_build = time.perf_counter() - t  # mesh cached: the field at the nodes
    rng = np.random.default_rng(0)
    lo, hi = v.min(0), v.max(0)
    p = rng.uniform(lo, hi, (20 * a.points, 3))
    p = p[_Surface(v, f).query(p)[3]][: a.points]
    direct = reg.displacement_at(p) if reg.displacement_at is not None else np.zeros_like(p)
    err = np.linalg.norm(vd.displacement_at(p)[0] - direct, axis=1)
    big = rng.uniform(lo, hi, (100_000, 3))
    t = time.perf_counter()
    vd.apply(big)
    t_warp = time.perf_counter() - t
    surf = np.abs(vd.apply(v) - reg.warped_vertices).max()
    print(f"case {a.case}, pipeline {a.pipeline}: {len(v)} surface vertices -> {len(nodes)} nodes, {len(tets)} tets")
    print(f"TetGen mesh {t_mesh:.2f} s; field at the nodes {t_build:.2f} s; warp of 100k points {t_warp:.2f} s")
    print(f"|Δ| inside: max {np.linalg.norm(direct, axis=1).max():.2f} mm; P1 vs the field at {len(p)} interior "
          f"points: mean {err.mean():.3f} mm, p95 {np.percentile(err, 95):.3f} mm, max {err.max():.3f} mm")
    print(f"preop vertices through the volume vs warped.ply: max {surf:.2e} mm")


if __name__ == "__main__":
    main()
