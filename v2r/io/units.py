"""Length units: mm per unit, and the sizes a liver, a laparoscopic cloud and its depth can have.

A file carries no unit. A wrong one is off by 10x or 1000x, far outside what a liver can
measure, so a plausible range of sizes in mm is enough to catch it and to name the likely
unit (cases in :mod:`v2r.io.plausibility`, imports in :mod:`v2r.importers.units`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError

UNIT_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
UNIT_NAME = {"mm": "millimetres", "cm": "centimetres", "m": "metres"}

# A whole liver is ~120-300 mm across; anything outside 30 mm - 1 m is another unit.
LIVER_EXTENT_MM = (30.0, 1000.0)
# A partial surface seen by a laparoscope is a few mm to a few hundred mm across.
CLOUD_EXTENT_MM = (1.0, 2000.0)
# Geometry warped into a registration (a tumour, vessels, landmarks) lies in and around the
# liver: from half a millimetre (a small lesion's mesh) to twice the liver across.
STRUCTURE_MIN_MM = 0.5
# Laparoscopic working distances are ~20-300 mm; median depths outside 5 mm - 5 m are another unit.
DEPTH_MM = (5.0, 5000.0)


def unit_scale(unit: str) -> float:
    """mm per ``unit`` ("mm", "cm" or "m")."""
    if unit not in UNIT_MM:
        raise InputError(None, f"unknown length unit {unit!r} (choose from {', '.join(UNIT_MM)})")
    return UNIT_MM[unit]


def likely_unit(size_in_file: float, plausible_mm: tuple[float, float]) -> str | None:
    """The unit among mm / cm / m under which ``size_in_file`` falls in ``plausible_mm``,
    nearest the range's geometric middle when several do; None when none does."""
    fits = [u for u, k in UNIT_MM.items() if plausible_mm[0] <= size_in_file * k <= plausible_mm[1]]
    middle = np.sqrt(plausible_mm[0] * plausible_mm[1])
    return min(fits, key=lambda u: abs(np.log(size_in_file * UNIT_MM[u] / middle)), default=None)


def check_size(path: Path, size_in_file: float, unit: str, plausible_mm: tuple[float, float],
               what: str, hint: str = "") -> None:
    """Raise InputError when ``size_in_file`` (in ``unit``) is implausible in mm.

    what: e.g. "mesh extent"; hint: how the user can state the right unit.
    """
    mm = size_in_file * unit_scale(unit)
    if plausible_mm[0] <= mm <= plausible_mm[1]:
        return
    guess = likely_unit(size_in_file, plausible_mm)
    looks = f"looks like {UNIT_NAME[guess]}" if guess else "fits no length unit"
    raise InputError(path, f"{what} {size_in_file:.4g} {looks}, but {UNIT_NAME[unit]} are expected "
                           f"({mm:.4g} mm; plausible: {plausible_mm[0]:g}-{plausible_mm[1]:g} mm)"
                           + (f"; {hint}" if hint else ""))
