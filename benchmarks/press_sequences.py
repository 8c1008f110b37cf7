"""Neo-Hookean press sequences: large, finite-strain indentations, frame by frame.

    python -m benchmarks.press_sequences --out bench-out/press [--novel] [--depths 10,20,30,40] [--no-noise]

Per liver, one sequence: the same seed, so the same supports (the posterior side held, one
or two instruments pressing in or lifting out) and the same draw of the views, at each
indentation depth in turn (``v2r synth --deform neohookean --amplitude D``,
:mod:`v2r.synth.hyperelastic`). The instruments may lie in the views or on the part no view
sees. Each frame carries 64 subsurface targets (``gt/targets*.ply``) for the interior.

Livers: the four shared real ones; with ``--novel``, the first four shapes of the shape
augmentation that ``benchmarks.novel_livers`` draws from (no sweep saw them: report them
apart). Benchmarks only (needs ``../shared/data``). Lengths in mm.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from .livers import shared_livers


def sequence_livers(novel: bool, seed: int = 4242) -> list[tuple[str, object]]:
    """(name, trimesh) of the sequences' livers: the real four, or four augmented shapes."""
    livers = [(lv.name, lv.load()) for lv in shared_livers()]
    if not novel:
        return livers
    from v2r.amortized.shapes import ShapeSettings, generate_patients

    patients = [p for p in generate_patients(livers, 3, ShapeSettings(interpolations=1), np.random.default_rng(seed))
                if p.kind != "real"]
    # one morph of each real liver: four different anatomies
    return [(p.name.replace("+", "_"), p.mesh) for p in patients[0:8:2]]


def write_sequences(out: Path, depths: list[float], novel: bool, base_seed: int, noise: bool = True) -> list[Path]:
    from v2r.io.case import save_case
    from v2r.synth.cases import SynthSettings, synthesize

    folders = []
    for i, (name, mesh) in enumerate(sequence_livers(novel)):
        for k, depth in enumerate(depths):
            folder = out / f"{i:02d}{k}-{name}-neohookean-{depth:g}mm"
            if not (folder / "case.json").is_file():
                s = SynthSettings(deform="neohookean", amplitude_mm=(depth, depth), noise=noise)
                save_case(synthesize(mesh, base_seed + i, s, source=name), folder, overwrite=True)
            folders.append(folder)
    return folders


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="bench-out/press")
    ap.add_argument("--novel", action="store_true", help="shape-augmented livers in place of the real four")
    ap.add_argument("--depths", default="10,20,30,40", help="indentation depths of the frames, mm")
    ap.add_argument("--seed", type=int, default=None,
                    help="the first sequence's seed, one per liver (default 7700; with --novel 7800: other supports)")
    ap.add_argument("--no-noise", action="store_true", help="exact depth (no bias, tilt, waves, noise or outliers)")
    a = ap.parse_args(argv)
    for folder in write_sequences(Path(a.out), [float(d) for d in a.depths.split(",")], a.novel,
                                  (7800 if a.novel else 7700) if a.seed is None else a.seed, not a.no_noise):
        print(folder)


if __name__ == "__main__":
    main()
