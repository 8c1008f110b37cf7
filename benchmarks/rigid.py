"""Benchmark of the rigid seed against Open3D's stock global registration (not a timed test).

    python benchmarks/rigid.py [--cases DIR] [--n 48] [--out benchmarks/results]

Generates (once, cached in --cases) rigid-only synthetic cases with ``v2r.synth.cases`` over the
four real livers of ``benchmarks/livers.py`` — visible fractions 10-40 %, depth noise on
and off, 0-2 instruments — then runs, on the same cases, v2r's ``rigid_seed`` and Open3D's
stock pipeline (FPFH + ``registration_ransac_based_on_feature_matching`` with
``with_scaling=False`` + ``registration_icp``), and prints side by side: success rate
(RRE < 2° and RTE < 5 mm), median and 90th-percentile RRE / RTE, seconds per case
(median), split by visible fraction (< 15 % vs ≥ 15 %) and noise. The table is also
written as Markdown, CSV (per case) and JSON.

RTE is ``v2r.evaluation.metrics.rte_mm``: the error of the translation, i.e. at the origin of the
preop mesh's own frame. That origin can lie far from the liver (sofa-liver2's is ~1.4 m
away), where a rotation error of 0.1° alone moves it 2.5 mm, so the table also gives
the error at the liver's centre (``RTE@c``, the vertex mean) and the success rate with it.
Noisy cases carry a ±3 % per-view depth-scale bias: sub-millimetre RTE is only expected
on noise-free cases.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from benchmarks.bench_cases import bench_grid, ensure_case  # noqa: E402

SUCCESS_RRE_DEG = 2.0
SUCCESS_RTE_MM = 5.0


def open3d_stock(case, seed: int = 0, voxel_fraction: float = 0.02):
    """Open3D's documented global registration, preop (source) onto the merged views (target).

    FPFH on voxel-downsampled clouds (normals radius 2 voxels, FPFH radius 5 voxels, as
    in Open3D's tutorial), RANSAC on feature matches (mutual filter, edge-length 0.9 and
    distance checkers, 100 000 iterations, confidence 0.999, ``with_scaling=False``), then
    point-to-plane ICP. Normals are given the same orientation knowledge v2r uses
    (towards view0's camera for the views; outward for the mesh). Returns a Similarity.
    """
    import open3d as o3d

    from v2r.geometry.mesh import outward_vertex_normals
    from v2r.geometry.transform import Similarity

    reg = o3d.pipelines.registration
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    o3d.utility.random.seed(seed)
    verts = np.asarray(case.preop.vertices)
    voxel = float(np.linalg.norm(np.ptp(verts, 0))) * voxel_fraction
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts),
                                     o3d.utility.Vector3iVector(np.asarray(case.preop.faces)))
    mesh.vertex_normals = o3d.utility.Vector3dVector(np.array(outward_vertex_normals(verts, case.preop.faces)))
    n_dense = max(20000, int(mesh.get_surface_area() / (voxel / 3) ** 2))
    src = mesh.sample_points_uniformly(number_of_points=n_dense).voxel_down_sample(voxel)
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate([v.points_world for v in case.views])))
    tgt = tgt.voxel_down_sample(voxel)
    # estimate_normals keeps the sign of existing normals: the source's stay outward.
    for pcd in (src, tgt):
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    tgt.orient_normals_towards_camera_location(np.zeros(3))
    fs = reg.compute_fpfh_feature(src, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
    ft = reg.compute_fpfh_feature(tgt, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
    dist = 1.5 * voxel
    ransac = reg.registration_ransac_based_on_feature_matching(
        src, tgt, fs, ft, True, dist, reg.TransformationEstimationPointToPoint(with_scaling=False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    icp = reg.registration_icp(src, tgt, 0.4 * voxel, ransac.transformation,
                               reg.TransformationEstimationPointToPlane())
    return Similarity.from_matrix(icp.transformation)


def run_v2r(case, seed: int = 0, method: str = "prosac", scale: str = "bounded"):
    from v2r.rigid import RigidSettings, rigid_seed

    r = rigid_seed(case, RigidSettings(method=method, scale=scale), seed)
    return r.transform, {"low_confidence": r.low_confidence}


METHODS = {
    "v2r": lambda case, seed: run_v2r(case, seed, "prosac"),
    "open3d": lambda case, seed: (open3d_stock(case, seed), {}),
    "v2r-fixed": lambda case, seed: run_v2r(case, seed, "prosac", "fixed"),
    "v2r-weak": lambda case, seed: run_v2r(case, seed, "weak"),
}


def evaluate_case(case, tf) -> dict:
    from v2r.evaluation.metrics import rigid_errors

    e = rigid_errors(tf, case.gt.transform)
    c = np.asarray(case.preop.vertices).mean(0)[None]
    e["rte_centre_mm"] = float(np.linalg.norm(tf.apply(c) - case.gt.transform.apply(c)))
    e["scale"] = tf.scale
    e["success"] = bool(e["rre_deg"] < SUCCESS_RRE_DEG and e["rte_mm"] < SUCCESS_RTE_MM)
    e["success_centre"] = bool(e["rre_deg"] < SUCCESS_RRE_DEG and e["rte_centre_mm"] < SUCCESS_RTE_MM)
    return e


GROUPS = {
    "all": lambda r: True,
    "visible < 15 %": lambda r: r["visible_fraction"] < 0.15,
    "visible >= 15 %": lambda r: r["visible_fraction"] >= 0.15,
    "noise-free": lambda r: not r["noise"],
    "noisy": lambda r: r["noise"],
    "noise-free, visible >= 15 %": lambda r: not r["noise"] and r["visible_fraction"] >= 0.15,
    "noisy, visible >= 15 %": lambda r: r["noise"] and r["visible_fraction"] >= 0.15,
}


def summarise(rows: list[dict], methods: list[str]) -> list[dict]:
    out = []
    for gname, pred in GROUPS.items():
        for m in methods:
            sel = [r for r in rows if r["method"] == m and pred(r)]
            if not sel:
                continue

            def col(k):
                return np.array([r[k] for r in sel], dtype=np.float64)

            out.append({
                "group": gname, "method": m, "n": len(sel),
                "success": float(col("success").mean()), "success_centre": float(col("success_centre").mean()),
                "rre_median_deg": float(np.median(col("rre_deg"))), "rre_p90_deg": float(np.percentile(col("rre_deg"), 90)),
                "rte_median_mm": float(np.median(col("rte_mm"))), "rte_p90_mm": float(np.percentile(col("rte_mm"), 90)),
                "rte_centre_median_mm": float(np.median(col("rte_centre_mm"))),
                "seconds_median": float(np.median(col("seconds"))),
            })
    return out


def markdown(summary: list[dict], header: str) -> str:
    lines = [header, "",
             "| cases | method | n | success | success (RTE@c) | RRE median ° | RRE p90 ° | RTE median mm | "
             "RTE p90 mm | RTE@c median mm | s / case (median) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        lines.append(
            f"| {s['group']} | {s['method']} | {s['n']} | {s['success']:.0%} | {s['success_centre']:.0%} | "
            f"{s['rre_median_deg']:.3f} | {s['rre_p90_deg']:.2f} | {s['rte_median_mm']:.2f} | {s['rte_p90_mm']:.1f} | "
            f"{s['rte_centre_median_mm']:.2f} | {s['seconds_median']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=Path, default=Path("/tmp/v2r-rigid-bench"), help="case cache folder")
    ap.add_argument("--n", type=int, default=48, help="number of cases (>= 30)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results", help="where to write the table")
    ap.add_argument("--methods", default="v2r,open3d", help=f"comma-separated, from {', '.join(METHODS)}")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    from v2r.io.case import load_case

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS]
    if bad:
        ap.error(f"unknown method(s) {', '.join(bad)}; valid: {', '.join(METHODS)}")
    grid = bench_grid(args.n)
    rows = []
    for bc in grid:
        folder = ensure_case(bc, args.cases)
        case = load_case(folder)
        vf = float(case.extra["synth"]["visible_fraction"])
        for m in methods:
            t = time.perf_counter()
            tf, info = METHODS[m](case, args.seed)
            dt = time.perf_counter() - t
            e = evaluate_case(case, tf)
            rows.append({"case": bc.name, "liver": bc.liver.name, "noise": bc.noise, "occluders": bc.occluders,
                         "visible_fraction": vf, "method": m, "seconds": dt, **e, **info})
            print(f"{bc.name:40s} vis {vf:4.0%} {m:8s} RRE {e['rre_deg']:8.3f} deg  RTE {e['rte_mm']:8.2f} mm  "
                  f"RTE@c {e['rte_centre_mm']:7.2f} mm  s {e['scale']:.3f}  {dt:5.2f} s  "
                  f"{'ok' if e['success'] else 'FAIL'}", flush=True)
    summary = summarise(rows, methods)
    cmd = "python benchmarks/rigid.py " + " ".join(argv if argv is not None else sys.argv[1:])
    header = (f"# Rigid seed benchmark\n\n`{cmd.strip()}` — {len(grid)} rigid-only synthetic cases over "
              f"{len({r['liver'] for r in rows})} livers, success = RRE < {SUCCESS_RRE_DEG:g}° and RTE < "
              f"{SUCCESS_RTE_MM:g} mm (RTE@c: translation error at the liver centre). Seconds are wall-clock "
              f"on this machine's shared CPUs.")
    table = markdown(summary, header)
    print()
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "rigid.md").write_text(table)
    with open(args.out / "rigid.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        w.writeheader()
        w.writerows(rows)
    with open(args.out / "rigid.json", "w") as f:
        json.dump({"command": cmd.strip(), "summary": summary, "cases": rows}, f, indent=1)
    print(f"wrote {args.out / 'rigid.md'}, rigid.csv, rigid.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
