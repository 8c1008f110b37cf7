"""Deformed cases on livers that no sweep saw: new shapes made from the four real ones.

    python -m benchmarks.novel_livers --out bench-out/novel [--n 14] [--seed 4242]

The shapes are the shape augmentation's (:func:`v2r.amortized.shapes.generate_patients`):
two morphs of each real liver (anisotropic scaling 0.85-1.2, then a large smooth or
biomechanical deformation), then one morphed interpolation per pair of livers. On each,
``v2r synth``'s defaults draw the views (10-40 % seen, instruments, depth bias); the
deformations alternate smooth and FEM, and ``ignore.png`` is deleted on two cases of every
four, as on the main benchmark. The real livers themselves are left out. Benchmarks only
(needs ``../shared/data``). Lengths in mm.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from .livers import shared_livers


def write_cases(out: Path, n: int, seed: int) -> list[Path]:
    from v2r.amortized.shapes import ShapeSettings, generate_patients
    from v2r.io.case import save_case
    from v2r.synth.cases import SynthSettings, synthesize

    livers = [(lv.name, lv.load()) for lv in shared_livers()]
    patients = [p for p in generate_patients(livers, 3, ShapeSettings(interpolations=1), np.random.default_rng(seed))
                if p.kind != "real"]
    folders = []
    for i, p in enumerate(patients[:n]):
        deform = ("smooth", "fem")[i % 2]
        folder = out / f"{i:03d}-{p.name.replace('+', '_')}-{deform}"
        if not (folder / "case.json").is_file():
            save_case(synthesize(p.mesh, 9100 + i, SynthSettings(deform=deform), source=p.name), folder, overwrite=True)
            if i % 4 >= 2:
                for f in folder.glob("**/ignore.png"):
                    f.unlink()
        folders.append(folder)
    return folders


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="bench-out/novel")
    ap.add_argument("--n", type=int, default=14, help="cases (at most 14: 8 morphs, 6 interpolations)")
    ap.add_argument("--seed", type=int, default=4242, help="the shape generator's seed")
    a = ap.parse_args(argv)
    for folder in write_cases(Path(a.out), a.n, a.seed):
        print(folder)


if __name__ == "__main__":
    main()
