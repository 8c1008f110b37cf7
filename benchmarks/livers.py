"""The real liver meshes of ``../shared/data`` used by benchmarks, scaled to mm.

Benchmarks only: the product and its tests run without ``../shared``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@dataclass(frozen=True)
class Liver:
    name: str
    path: Path
    scale: float  # multiply the file's coordinates by this to get mm

    def load(self):
        from v2r.io.case import load_mesh

        return load_mesh(self.path, self.scale)


def shared_livers(root: Path = SHARED_DATA) -> list[Liver]:
    """Distinct patients' livers (the P2ILF registered.obj is the same patient as source.obj,
    so it is left out). SOFA meshes are in arbitrary units: scaled to ~200 mm across."""
    livers = [
        Liver("p2ilf-patient2", root / "p2ilf-patient2" / "liver.obj", 1.0),
        Liver("p2ilf-meshgt", root / "p2ilf-meshgt-pair" / "source.obj", 1.0),
        Liver("sofa-liver-smooth", root / "sofa-liver" / "liver-smooth.obj", 200.0 / 6.39),
        Liver("sofa-liver2", root / "sofa-liver" / "liver2.obj", 200.0 / 2.15),
    ]
    missing = [lv.path for lv in livers if not lv.path.exists()]
    if missing:
        raise FileNotFoundError(f"benchmark livers missing: {', '.join(map(str, missing))} "
                                f"(expected ../shared/data beside the repository)")
    return livers
