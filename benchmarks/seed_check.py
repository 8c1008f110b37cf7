"""Issue 16's seed check, measured: where the network's seed and the FPFH seed disagree, does
the data (the TTO's rigid warm-up, ``v2r.tto.start.rank_poses``) pick the right one?

    python benchmarks/seed_check.py CASES_DIR [CASES_DIR ...] [--checkpoint PT] [--threads 1]

For every case with ground truth: the network's seed (its matches → PROSAC + ICP, unchecked),
the FPFH seed, the rotation between them, each one's RRE against gt/, and — where they are
more than ``agree_deg`` apart — which one the warm-up keeps (``check_against_fpfh`` with the
fallback off, so every disagreement is ranked by the data), whether that is the one with
the smaller RRE ("right"), and whether the ranking was unresolved. Also what the pipeline
does by default (the fallback on). Prints one row per case and the share picked right; the
seconds of the FPFH seed and of the ranking are the check's cost.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("cases", nargs="+")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)

    from v2r.amortized.checkpoint import load_network
    from v2r.amortized.register import check_against_fpfh, network_seed
    from v2r.evaluation.bench import find_cases
    from v2r.io.case import load_case
    from v2r.evaluation.metrics import rre_deg
    from v2r.pipeline import load_pipeline
    from v2r.rigid import rigid_seed
    from v2r.geometry.transform import rotation_angle_deg

    s = load_pipeline("amortized")
    net = load_network(a.checkpoint)
    raw = replace(s.amortized, check_seed=False, fallback=False)
    print("| case | between (°) | RRE network (°) | RRE FPFH (°) | warm-up keeps | right | unresolved | pipeline's source "
          "| FPFH s | ranking s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    ranked = right = 0
    for c in [p for d in a.cases for p in find_cases(d)]:
        case = load_case(c)
        if case.gt is None:
            continue
        ns = network_seed(case, net, raw, s.rigid, 0, s.tto)
        t = time.perf_counter()
        fpfh = rigid_seed(case, s.rigid, 0)
        t_fpfh = time.perf_counter() - t
        gt = case.gt.transform.rotation
        e_net, e_fpfh = rre_deg(ns.transform.rotation, gt), rre_deg(fpfh.transform.rotation, gt)
        t = time.perf_counter()
        chosen, rec = check_against_fpfh(case, ns, fpfh, replace(s.amortized, fallback=False), s.tto, 0)
        t_rank = time.perf_counter() - t
        # the pipeline's default differs only where its fallback fires (a doubtful network seed)
        pipe = check_against_fpfh(case, ns, fpfh, s.amortized, s.tto, 0)[1] if ns.low_confidence else rec
        keeps, ok = "—", "—"
        if rec["disagreement"]:
            ranked += 1
            e_chosen = rre_deg(chosen.transform.rotation, gt)
            good = e_chosen <= min(e_net, e_fpfh) + 1e-6
            right += good
            keeps, ok = rec["source"], "yes" if good else "no"
        print(f"| {c.name} | {rotation_angle_deg(ns.transform.rotation, fpfh.transform.rotation):.1f} | {e_net:.1f} | "
              f"{e_fpfh:.1f} | {keeps} | {ok} | {'yes' if rec['disagreement'] == 'unresolved' else 'no'} | "
              f"{pipe['source']} | {t_fpfh:.2f} | {t_rank:.2f} |", flush=True)
    print(f"\ndisagreements ranked by the warm-up: {ranked}; the better seed kept: {right}"
          + (f" ({right / ranked:.0%})" if ranked else ""))


if __name__ == "__main__":
    main()
