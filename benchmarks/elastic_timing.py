"""Setup and solve times of the elastic prior (v2r.nonrigid.elastic) and of the FEM synthetic
deformation (v2r.synth.fem) on the benchmark livers: medians of a few runs, seconds.

    PYTHONPATH=$PWD python -m benchmarks.elastic_timing [--runs 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks.livers import shared_livers
from v2r.nonrigid import elastic
from v2r.synth import fem as synth_fem


def _median_time(fn, runs: int) -> tuple[float, object]:
    ts, out = [], None
    for _ in range(runs):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), out


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=5)
    a = p.parse_args()
    for lv in shared_livers():
        m = lv.load()
        v, f = m.vertices, m.faces
        s = elastic.ElasticSettings()
        t_tet, mesh = _median_time(lambda: elastic.tetrahedralize(v, f, s), a.runs)
        nodes, tets = mesh.nodes, mesh.tets  # a v2r.geometry.volume.VolumeMesh
        t_asm, (k, _) = _median_time(lambda: elastic.assemble_stiffness(nodes, tets, s.young_kpa, s.poisson), a.runs)
        t_link, _ = _median_time(lambda: elastic.surface_link(v, nodes, tets), a.runs)

        def build():
            elastic.clear_cache()
            return elastic.elastic_model(v, f, s)

        t_model, model = _median_time(build, a.runs)
        x = v - v.mean(0)
        h = x @ np.array([0.6, 0.0, 0.8])
        seen = np.nonzero(h > np.quantile(h, 0.7))[0]
        disp = 0.02 * x[seen] ** 2 / 10.0
        t_soft, _ = _median_time(lambda: elastic.extrapolate(model, seen, disp), a.runs)
        t_anch, _ = _median_time(lambda: elastic.extrapolate(model, seen, disp, rigid_free=True), a.runs)
        t_fem_first, _ = _median_time(lambda: (synth_fem._CACHE.clear(),
                                               synth_fem.fem_deformation(v, f, np.random.default_rng(0), 10.0)),
                                      max(1, a.runs // 2))
        t_fem, d = _median_time(lambda: synth_fem.fem_deformation(v, f, np.random.default_rng(1), 10.0), a.runs)
        print(f"{lv.name:18s} V {len(v):5d}: elastic {model.n_nodes} nodes / {len(model.tets)} tets "
              f"({'surface kept' if (model.surface_nodes >= 0).all() else 'decimated'}), "
              f"tetrahedralise {t_tet:.2f} s, assemble {t_asm:.2f} s, link {t_link:.3f} s, whole model {t_model:.2f} s; "
              f"extrapolate ({len(seen)} vertices) {t_soft:.2f} s, rigid-free {t_anch:.2f} s | "
              f"synth fem {d.meta['volume_nodes']} nodes / {d.meta['volume_tets']} tets: "
              f"first {t_fem_first:.2f} s, cached mesh {t_fem:.2f} s", flush=True)


if __name__ == "__main__":
    main()
