"""Timing of the amortized network on a case: medians over repeats, 1 and 2 torch threads.

    python benchmarks/amortized.py [CASE_DIR] [--repeats 15] [--checkpoint PATH]

Prints, per thread count, the median (and minimum) milliseconds of each part of one
amortized registration: input sampling (P, Q, normals, FPFH), the network's forward pass
(matcher: E_m, GeoTransformer block, Sinkhorn; registration encoder E_r and field at the
vertices), the rigid seed on the network's matches (PROSAC + trimmed ICP + choice), and the
whole registration. The "forward" row is the target of issue 6 (≤ 300 ms on 2 cores).
On a machine shared with other jobs, read medians; with 2 threads and the second core
busy, parallel torch ops wait for time slices (see README, Rendering).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def _ms(f, repeats: int) -> tuple[float, float, object]:
    out, times = None, []
    for _ in range(repeats):
        t = time.perf_counter()
        out = f()
        times.append(1e3 * (time.perf_counter() - t))
    return float(np.median(times)), float(np.min(times)), out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("case", nargs="?", default=str(ROOT / "cases" / "p2ilf-deformed"))
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--threads", default="1,2")
    a = ap.parse_args()

    from v2r.amortized.checkpoint import load_network
    from v2r.amortized.inputs import interpolation_weights, prepare_inputs
    from v2r.amortized.network import as_tensors
    from v2r.amortized.register import amortized_fit, network_seed
    from v2r.amortized.settings import AmortizedSettings
    from v2r.io.case import load_case
    from v2r.rigid import RigidSettings

    case = load_case(a.case)
    net = load_network(a.checkpoint)
    verts = np.asarray(case.preop.vertices)
    print(f"case {a.case}: {len(verts)} vertices, {sum(len(v.points) for v in case.views)} observed points; "
          f"checkpoint {a.checkpoint or 'shipped'}; {a.repeats} repeats")
    for threads in (int(t) for t in a.threads.split(",")):
        torch.set_num_threads(threads)
        x = prepare_inputs(case, net.settings.inputs, 0)
        idx, w = interpolation_weights(x.model_points, verts)
        interp = (torch.from_numpy(idx), torch.from_numpy(w))
        vt = torch.as_tensor(verts, dtype=torch.float32)
        rs = network_seed(case, net, AmortizedSettings(), RigidSettings(), 0)

        def forward():
            with torch.no_grad():
                t = as_tensors(x, net.settings.k)
                z = net.match(t)
                f = net.registration_features(t, rs.transform)
                return z, net.displacement(t, f, vt, interp, rs.transform)

        def match():
            with torch.no_grad():
                return net.match(as_tensors(x, net.settings.k))

        rows = [("inputs (sampling, normals, FPFH)", lambda: prepare_inputs(case, net.settings.inputs, 0)),
                ("network forward: matcher", match),
                ("network forward: matcher + E_r + field", forward),
                ("rigid seed on the network's matches + field (all)",
                 lambda: amortized_fit(case, net, network_seed(case, net, AmortizedSettings(), RigidSettings(), 0)))]
        print(f"\ntorch threads {threads}: P {len(x.model_points)} points / {len(x.model_nodes)} nodes, "
              f"Q {len(x.obs_points)} / {len(x.obs_nodes)}")
        for name, f in rows:
            med, lo, _ = _ms(f, a.repeats if "all" not in name else max(3, a.repeats // 3))
            print(f"  {name:<52s} median {med:8.1f} ms   (min {lo:7.1f})")


if __name__ == "__main__":
    main()
