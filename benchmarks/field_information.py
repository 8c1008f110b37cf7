"""What the amortized field could learn: where the seed's error lies, and what E_r tells the field.

    python -m benchmarks.field_information CACHE [--split stage2-val] [--limit 12] [--checkpoint PT]

CACHE: a training case cache built with ``[data] stage2_gt = true`` (``v2r train`` with
``training/vis2reg-supervised.toml`` writes it under ``OUT/cache/<key>``). Each case of the
split is seeded as stage 2 seeds it (the network's matches, PROSAC, ICP, the seed check;
low-confidence seeds left out), then per case, surface TRE over the even surface samples, mm:

- ``seed``: the seed pose, Δ ≡ 0; ``field``: with the checkpoint's field;
- ``best rigid``: the rigid motion closest to the truth (Umeyama, an oracle): what a pose
  correction alone could reach;
- ``seen``: the seed's error on the samples whose true position has an observed point
  within 3 mm (what the clouds show), and their share of the surface;
- E_r's features at P: mean |f|, the share saturated (|f| > 0.99) and the mean standard
  deviation over the points (near 0: the field sees the same features everywhere).

Benchmarks only (the cache is made from ``../shared/data``). Lengths in mm.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("cache", type=Path)
    ap.add_argument("--split", default="stage2-val")
    ap.add_argument("--limit", type=int, default=12)
    ap.add_argument("--checkpoint", default=None)
    a = ap.parse_args()

    import torch
    from scipy.spatial import cKDTree

    from v2r.amortized.checkpoint import load_network
    from v2r.amortized.objective import field_loss
    from v2r.amortized.training import TrainSettings, stage2_objectives
    from v2r.amortized.dataset import DataSettings
    from v2r.geometry.transform import umeyama

    torch.set_num_threads(1)
    net = load_network(a.checkpoint)
    s = TrainSettings(data=DataSettings(stage2_gt=True), network=net.settings)
    paths = sorted((a.cache / a.split).iterdir())[:a.limit]
    print(f"{a.split}: {len(paths)} cases of {a.cache}; checkpoint {a.checkpoint or 'shipped'}")
    print("| case | seed | field | best rigid | seen | seen share | mean abs f | saturated | std over P |")
    print("|---|---|---|---|---|---|---|---|---|")
    rows = []
    for p in paths:
        objs, skipped = stage2_objectives(net, [p], s)
        if not objs:
            print(f"| {p.name} | low-confidence seed, left out | | | | | | | |")
            continue
        o = objs[0]
        x, truth = o.points.double().numpy(), o.truth.double().numpy()
        seed_err = np.linalg.norm(o.pose.apply(x) - truth, axis=1)
        best = umeyama(x, truth, with_scale=False)
        best_err = np.linalg.norm(best.apply(x) - truth, axis=1).mean()
        seen = cKDTree(o.tensors.obs_points.double().numpy()).query(truth)[0] < 3.0
        with torch.no_grad():
            _, terms, _ = field_loss(net, o, s.objective, self_weight=0.0, truth_weight=1.0)
            f = net.registration_features(o.tensors, o.pose)
        row = [seed_err.mean(), float(terms["truth_mm"]), best_err,
               seed_err[seen].mean() if seen.any() else float("nan"), seen.mean(),
               float(f.abs().mean()), float((f.abs() > 0.99).float().mean()), float(f.std(0).mean())]
        rows.append(row)
        print(f"| {p.name} | " + " | ".join(f"{v:.3f}" if k >= 5 else f"{v:.2f}" for k, v in enumerate(row)) + " |")
    if rows:
        m = np.nanmean(np.array(rows), 0)
        print(f"| mean ({len(rows)}) | " + " | ".join(f"{v:.3f}" if k >= 5 else f"{v:.2f}" for k, v in enumerate(m))
              + " |")


if __name__ == "__main__":
    main()
