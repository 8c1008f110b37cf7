"""Rigid-only synthetic benchmark cases over the shared real livers, cached on disk.

A case is drawn from (liver, noise on/off, visible fraction, instruments); the grid is
fixed by the case index so the same cache folder always holds the same cases. Lengths in mm.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from .livers import Liver, shared_livers


@dataclass(frozen=True)
class BenchCase:
    """What one benchmark case was drawn with (the realised visible fraction is in case.json)."""

    index: int
    liver: Liver
    noise: bool
    visible_fraction: float
    occluders: int
    seed: int

    @property
    def name(self) -> str:
        return f"{self.index:03d}-{self.liver.name}-{'noisy' if self.noise else 'clean'}"


def bench_grid(n: int, livers: list[Liver] | None = None, base_seed: int = 1000) -> list[BenchCase]:
    """``n`` cases cycling over livers and noise on/off; visible fractions spread over
    [0.10, 0.40] by a golden-ratio sequence (evenly, whatever ``n``); 0-2 instruments."""
    livers = shared_livers() if livers is None else livers
    golden = 0.6180339887498949
    out = []
    for i in range(n):
        liver = livers[i % len(livers)]
        noise = (i // len(livers)) % 2 == 0
        vf = 0.10 + 0.30 * ((0.5 + i * golden) % 1.0)
        out.append(BenchCase(i, liver, noise, round(vf, 4), i % 3, base_seed + i))
    return out


def ensure_case(bc: BenchCase, cache: Path, width: int = 960, height: int = 540) -> Path:
    """Synthesize ``bc`` into ``cache/<name>`` unless it is already there; returns the folder."""
    from v2r.io.case import save_case
    from v2r.synth.cases import SynthSettings, synthesize

    folder = Path(cache) / bc.name
    if (folder / "case.json").is_file():
        return folder
    s = SynthSettings(deform="none", visible_fraction=(bc.visible_fraction, bc.visible_fraction),
                      occluders=(bc.occluders, bc.occluders), noise=bc.noise, width=width, height=height)
    case = synthesize(bc.liver.load(), bc.seed, s, source=bc.liver.path.name)
    save_case(case, folder, overwrite=True)
    return folder


def realised_visible_fraction(folder: Path) -> float:
    with open(Path(folder) / "case.json") as f:
        return float(json.load(f)["synth"]["visible_fraction"])


def deformed_grid(n: int, livers: list[Liver] | None = None, base_seed: int = 2000) -> list[tuple[str, Liver, str, int]]:
    """``n`` deformed cases (name, liver, deformation, seed), cycling over livers and the
    ``smooth`` (RBF) and ``fem`` (linear-elastic) deformations; everything else (visible
    fraction 10-40 %, instruments, depth bias and noise) is drawn by ``v2r synth``'s defaults."""
    livers = shared_livers() if livers is None else livers
    out = []
    for i in range(n):
        liver = livers[(i // 2) % len(livers)]
        deform = ("smooth", "fem")[i % 2]
        out.append((f"{i:03d}-{liver.name}-{deform}", liver, deform, base_seed + i))
    return out


def ensure_deformed(n: int, cache: Path, livers: list[Liver] | None = None, base_seed: int = 2000) -> list[Path]:
    """Synthesize the first ``n`` cases of :func:`deformed_grid` (over ``livers``, seeds from
    ``base_seed``) into ``cache`` (kept across runs)."""
    from v2r.io.case import save_case
    from v2r.synth.cases import SynthSettings, synthesize

    folders = []
    for name, liver, deform, seed in deformed_grid(n, livers, base_seed):
        folder = Path(cache) / name
        if not (folder / "case.json").is_file():
            case = synthesize(liver.load(), seed, SynthSettings(deform=deform), source=liver.path.name)
            save_case(case, folder, overwrite=True)
        folders.append(folder)
    return folders


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="write the deformed benchmark cases (v2r bench CASES_DIR)")
    ap.add_argument("--out", default="bench-out/deformed")
    ap.add_argument("--n", type=int, default=24)
    a = ap.parse_args()
    for folder in ensure_deformed(a.n, Path(a.out)):
        print(folder)
