"""Held-out synthetic cases for ``v2r compare``: only the training config's test livers.

    python benchmarks/heldout_cases.py [--out bench-out/heldout] [--per-liver 8] [--seed 7000]

Per test liver (``role = "test"`` in training/vis2reg-cpu.toml, so never seen in training):
half the cases with a smooth deformation (5-20 mm), a quarter biomechanical (``fem``,
5-30 mm), a quarter rigid; 960 x 540 views with the default depth noise and instruments.
Cases already in the folder are kept (the same seed gives the same case).
"""

from __future__ import annotations

import argparse
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def deformation(k: int, n: int) -> str:
    """smooth for the first half, fem for the next quarter, none for the rest."""
    return "smooth" if k < n // 2 else "fem" if k < (3 * n) // 4 else "none"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(ROOT / "bench-out" / "heldout"))
    ap.add_argument("--per-liver", type=int, default=8)
    ap.add_argument("--seed", type=int, default=7000)
    ap.add_argument("--config", default=str(ROOT / "training" / "vis2reg-cpu.toml"))
    ap.add_argument("--data-dir", default=str(ROOT.parent / "shared" / "data"), help="the config's liver folder")
    a = ap.parse_args()

    from v2r.amortized.training import load_train_config
    from v2r.io.case import save_case
    from v2r.synth.cases import SynthSettings, synthesize

    test = [lv for lv in load_train_config(a.config, a.data_dir).livers if lv.role == "test"]
    out = Path(a.out)
    for li, lv in enumerate(test):
        mesh = lv.load()
        for k in range(a.per_liver):
            deform = deformation(k, a.per_liver)
            folder = out / f"{lv.name}-{k:02d}-{deform}"
            if (folder / "case.json").is_file():
                continue
            seed = a.seed + 100 * li + k
            case = synthesize(mesh, seed, SynthSettings(deform=deform), source=Path(lv.path).name)
            save_case(case, folder, overwrite=True)
            print(f"wrote {folder}: {case.notes}", flush=True)


if __name__ == "__main__":
    main()
