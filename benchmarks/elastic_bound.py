"""The information bound of issue 8: how well the elastic prior alone carries the *true*
displacement of the seen vertices into the unseen liver.

For each synthetic case (several livers, ``smooth`` and ``fem`` deformations, default
settings: 10-40 % of the surface seen, instruments, depth noise), the true displacement of
every seen vertex (seen = ``v2r.evaluation.metrics.seen_vertices`` of the true deformed mesh), in the
preop frame, is extrapolated with :func:`v2r.nonrigid.elastic.extrapolate` (full 3-D) and
:func:`v2r.nonrigid.elastic.extrapolate_normal` (its normal component only), and the mean TRE that
leaves is reported beside the TRE at the true rigid pose (no displacement). ``*_anchored``
adds ``rigid_free=True``: the extrapolated field may carry no rigid part (the convention of
the ground truth, whose rigid part is the pose; a TTO field with its rigid modes removed).

    PYTHONPATH=$PWD python -m benchmarks.elastic_bound [--per-deform 4] [--weight 1000] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import numpy as np

from benchmarks.livers import shared_livers
from v2r.nonrigid import elastic
from v2r.geometry.mesh import outward_vertex_normals
from v2r.evaluation.metrics import seen_vertices
from v2r.synth.cases import SynthSettings, synthesize


KINDS = ("rigid", "full", "normal", "full_anchored", "normal_anchored")


def bound(case, weight: float) -> dict:
    """TRE (mm) of the rigid pose and of the full / normal-only elastic extrapolations."""
    x = np.asarray(case.preop.vertices, dtype=np.float64)
    faces = np.asarray(case.preop.faces)
    tf = case.gt.transform
    seen = seen_vertices(case.gt.deformed, faces, case.views)
    truth = tf.inverse().apply(case.gt.deformed) - x  # true displacement, preop frame, mm
    t0 = time.perf_counter()
    model = elastic.elastic_model(x, faces)
    t_model = time.perf_counter() - t0
    ids = np.nonzero(seen)[0]
    normals = outward_vertex_normals(x, faces)
    rows = {"rigid": np.zeros_like(x)}
    times = {}
    for anchored in (False, True):
        tag = "_anchored" if anchored else ""
        t0 = time.perf_counter()
        rows["full" + tag] = elastic.extrapolate(model, ids, truth[ids], weight=weight, rigid_free=anchored)
        times["full" + tag] = time.perf_counter() - t0
        t0 = time.perf_counter()
        rows["normal" + tag] = elastic.extrapolate_normal(model, ids, normals[ids], (normals[ids] * truth[ids]).sum(1),
                                                          weight=weight, rigid_free=anchored)
        times["normal" + tag] = time.perf_counter() - t0

    def tre(disp):
        # warped = T(x + disp) against the truth T(x + truth): distances scale by s
        d = tf.scale * np.linalg.norm(disp - truth, axis=1)
        return float(d.mean()), float(d[~seen].mean())

    out = {"seen_vertex_fraction": float(seen.mean()), "amplitude_mm": case.extra["synth"]["amplitude_mm"],
           "nodes": model.n_nodes, "surface_kept": bool((model.surface_nodes >= 0).all()), "t_model_s": t_model}
    out |= {f"t_{k}_s": v for k, v in times.items()}
    for name, disp in rows.items():
        out[f"tre_{name}_mm"], out[f"tre_unseen_{name}_mm"] = tre(disp)
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--per-deform", type=int, default=4, help="cases per deformation (livers cycled)")
    p.add_argument("--weight", type=float, default=1e3, help="soft-constraint weight of the extrapolation")
    p.add_argument("--seed", type=int, default=100)
    p.add_argument("--json", default=None, help="also write the rows here")
    a = p.parse_args()
    livers = shared_livers()
    meshes = {lv.name: lv.load() for lv in livers}
    rows = []
    for deform in ("smooth", "fem"):
        for i in range(a.per_deform):
            lv = livers[i % len(livers)]
            seed = a.seed + i
            case = synthesize(meshes[lv.name], seed, replace(SynthSettings(), deform=deform), source=lv.name)
            r = {"liver": lv.name, "deform": deform, "seed": seed} | bound(case, a.weight)
            rows.append(r)
            print(f"{lv.name:18s} {deform:6s} seed {seed}: seen {r['seen_vertex_fraction']:5.1%}  "
                  f"amp {r['amplitude_mm']:5.1f} mm  TRE " + "  ".join(f"{k} {r[f'tre_{k}_mm']:5.2f}" for k in KINDS)
                  + f"  [{r['nodes']} nodes{'' if r['surface_kept'] else ', decimated'}; model {r['t_model_s']:.2f} s, "
                  f"solve {r['t_full_s']:.2f} s]", flush=True)
    print()
    for deform in ("smooth", "fem", None):
        sel = [r for r in rows if deform is None or r["deform"] == deform]
        m = {k: float(np.mean([r[k] for r in sel])) for k in sel[0] if k.startswith("tre_")}
        print(f"mean {deform or 'all':6s} ({len(sel)} cases)  TRE: "
              + "  ".join(f"{k} {m[f'tre_{k}_mm']:.2f}" for k in KINDS) + "\n" + " " * 26 + "unseen: "
              + "  ".join(f"{k} {m[f'tre_unseen_{k}_mm']:.2f}" for k in KINDS))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
