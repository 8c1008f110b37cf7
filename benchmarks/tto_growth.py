"""What the TTO's cost per iteration grows with: liver and image shape.

    python benchmarks/tto_growth.py [--tree PATH] [--cases DIR]

Synthesises (once, into ``--cases``, default ``bench-out/growth``) one case of each real
liver of ``../shared/data`` that is in mm (P2ILF patient 2: 4002 vertices; P2ILF meshGT:
2002) at 960 x 540 (16:9, like the shipped case) and 1280 x 1024 (5:4), seed 7, then times
the default pipeline's TTO cut to 14 iterations (CPU seconds per iteration, one torch
thread, after one warm-up fit) and the rigid seed, with the v2r of ``--tree`` (default:
this tree; pass a worktree of an older commit to compare). The TTO renders at 160 px on
the longer side, so 5:4 images are 160 x 128 = 20480 working pixels against 160 x 90 =
14400 for 16:9.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
LIVERS = {"p2ilf-patient2": SHARED / "p2ilf-patient2" / "liver.obj",
          "p2ilf-meshgt": SHARED / "p2ilf-meshgt-pair" / "source.obj"}
SIZES = ((960, 540), (1280, 1024))


def make_cases(folder: Path) -> list[Path]:
    out = []
    for name, mesh in LIVERS.items():
        for w, h in SIZES:
            case = folder / f"{name}-{w}x{h}"
            if not (case / "case.json").is_file():
                subprocess.run([sys.executable, "-m", "v2r", "synth", str(case), "--mesh", str(mesh), "--seed", "7",
                                "--width", str(w), "--height", str(h)], cwd=ROOT, check=True,
                               stdout=subprocess.DEVNULL)
            out.append(case)
    return out


def measure(cases: list[Path]) -> dict:
    import torch

    from v2r.io.case import load_case
    from v2r.pipeline import load_pipeline
    from v2r.rigid import rigid_seed
    from v2r.tto import fit_tto

    torch.set_num_threads(1)
    s = load_pipeline("tto")
    short = dataclasses.replace(s.tto, warmup_iters=2, iters=12, patience=1000)
    out = {}
    for path in cases:
        case = load_case(path)
        t = time.process_time()
        rs = rigid_seed(case, s.rigid, 0)
        seed_s = time.process_time() - t
        fit_tto(case, rs.transform, short, 0)  # warm: imports, elastic model
        t = time.process_time()
        r = fit_tto(case, rs.transform, short, 0)
        out[path.name] = {"vertices": len(case.preop.vertices), "observed": sum(len(v.points) for v in case.views),
                          "rigid_seed_cpu_s": round(seed_s, 2),
                          "tto_cpu_ms_per_iteration": round(1e3 * (time.process_time() - t) / r.iterations, 1)}
        print(path.name, out[path.name], flush=True)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", type=Path, default=ROOT, help="the v2r source tree to time")
    ap.add_argument("--cases", type=Path, default=ROOT / "bench-out" / "growth")
    args = ap.parse_args(argv)
    cases = make_cases(args.cases)
    sys.path.insert(0, str(args.tree))
    print(json.dumps(measure(cases)))


if __name__ == "__main__":
    main()
