"""A set of imported cases: frames grouped into F-view windows, all written at once.

An import writes OUT_DIR/<case>/ for every case plus ``OUT_DIR/import.json`` (what was
imported from where, and which frames each case holds). The whole OUT_DIR is one
:func:`v2r.io.atomic.atomic_dir`: cases are built one at a time (memory stays at one case),
and if any of them fails nothing of OUT_DIR is left.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterable, Sequence, TypeVar

import numpy as np

from ..io.atomic import atomic_dir
from ..io.case import Case, write_case_to
from ..io.jsonio import write_json
from ..errors import InputError

T = TypeVar("T")
IMPORT_FORMAT = "v2r-import/1"


def natural_key(text: str) -> tuple:
    """Sort key that orders 'frame_9' before 'frame_10'."""
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", text))


def windows(items: Sequence[T], views: int) -> tuple[list[tuple[T, ...]], list[T]]:
    """Consecutive, non-overlapping groups of ``views`` items, and the items left over at the end."""
    if views < 1:
        raise InputError(None, f"views must be >= 1, got {views}")
    n = len(items) // views * views
    groups = [tuple(items[i:i + views]) for i in range(0, n, views)]
    return groups, list(items[n:])


def subsample(points: np.ndarray, max_points: int | None, seed: int = 0) -> np.ndarray:
    """At most ``max_points`` of (N, 3) points, a seeded random subset in the original order."""
    if max_points is None or len(points) <= max_points:
        return points
    rng = np.random.default_rng(seed)
    return points[np.sort(rng.choice(len(points), max_points, replace=False))]


@dataclass(frozen=True, eq=False)
class ImportedCase:
    """One case to write: its folder name under OUT_DIR, the case, and the source frames it holds."""

    name: str
    case: Case
    frames: tuple[str, ...]


@dataclass(frozen=True)
class ImportReport:
    """What an import wrote: OUT_DIR, case names, and the frames left out (fewer than F
    left at the end of their split, so no case holds them)."""

    out_dir: Path
    cases: tuple[str, ...]
    left_out: tuple[str, ...] = ()

    def summary(self) -> str:
        s = f"wrote {len(self.cases)} case(s) to {self.out_dir}"
        if self.left_out:
            s += (f"; left out {len(self.left_out)} frame(s) that did not fill a last group of views: "
                  + ", ".join(self.left_out[:5]) + (", ..." if len(self.left_out) > 5 else ""))
        return s


def write_case_set(cases: Iterable[ImportedCase], out_dir: str | Path, manifest: dict,
                   overwrite: bool = False, left_out: Sequence[str] = (),
                   posterior: Sequence[float] | None = None) -> ImportReport:
    """Write every case of ``cases`` (an iterable, consumed lazily) under ``out_dir``, atomically.

    manifest: JSON-ready description of the import (importer, source, settings), written
    with the case list to ``out_dir/import.json``. posterior: (3,) the preop frame's
    posterior direction, recorded in every case.json as ``preop_frame`` (None: unknown).
    Raises InputError when there is no case.
    """
    out_dir = Path(out_dir)
    names: list[str] = []
    index = []
    with atomic_dir(out_dir, overwrite) as tmp:
        for item in cases:
            if item.name in names:
                raise InputError(None, f"two cases are named {item.name!r}")
            d = tmp / item.name
            d.mkdir()
            case = item.case if posterior is None else replace(item.case, posterior=np.asarray(posterior, float))
            write_case_to(d, case)
            names.append(item.name)
            index.append({"name": item.name, "frames": list(item.frames)})
        if not names:
            raise InputError(manifest.get("source"), "nothing to import: no group of frames was found "
                                                     "(check the split, the part and --views)")
        write_json(tmp / "import.json", {"format": IMPORT_FORMAT, **manifest, "cases": index,
                                         "left_out": list(left_out)})
    return ImportReport(out_dir, tuple(names), tuple(left_out))
