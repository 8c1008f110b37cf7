"""Distance to data: how far each point of the registered liver lies from the observations the
fit used, and the error band that distance implies (issue 34, item 3).

Where the views see the liver, the registration is pinned by data; elsewhere its shape is the
elastic model's extrapolation (or the rigid pose's), and its error grows with the distance
from what was seen. A result says so with two per-point maps:

- ``distance_to_data_mm``: the Euclidean distance, **world frame** (view0's camera, mm), from
  the point's registered position ``s R (x + Δ(x)) + t`` to the nearest observed point the
  fit used (:func:`data_points`: every view's cloud, which is mask-gated, at the depth the fit
  corrected it to, less the points farther than ``gate_mm`` from the registered surface, which
  elastic ICP leaves out too). Interior points count their depth below the seen surface.
- ``uncertainty_mm``: :data:`CALIBRATION`'s band at that distance, piecewise linear in d
  through its knots: the 90th percentile of the per-vertex error of the default pipeline at
  that distance on synthetic cases with ground truth (``benchmarks/uncertainty.py``,
  ``benchmarks/results/uncertainty.md``). A proxy: it knows the distance only, not the case.

numpy and scipy only (no torch, no Open3D): ``report`` and ``deformation`` import it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

# The summary's thresholds (mm): "the surface within 5 / 10 / 20 mm of data".
WITHIN_MM = (5.0, 10.0, 20.0)
# Observed points farther than this from the registered surface were not used by the fit
# (elastic ICP's default max_distance_mm); the outputs pass the pipeline's own value.
GATE_MM = 20.0
NAMES = ("distance_to_data_mm", "uncertainty_mm")


class Calibration(NamedTuple):
    """The uncertainty band of a distance d (mm), piecewise linear through the points
    (``knots_mm[i]``, ``band_mm[i]``) and constant beyond the last knot: the 90th percentile
    of the per-vertex error at that distance, measured as ``source`` says. Both tuples are
    increasing, the knots from 0 mm."""

    knots_mm: tuple[float, ...]
    band_mm: tuple[float, ...]
    source: str

    MODEL = ("piecewise linear in distance_to_data_mm through (knots_mm, band_mm), constant beyond the last knot: "
             "the 90th percentile of the per-vertex error at that distance")

    def band(self, distance_mm: np.ndarray) -> np.ndarray:
        """(N,) distances to data, mm (inf: none) -> (N,) the error band, mm."""
        return np.interp(np.asarray(distance_mm, dtype=np.float64), self.knots_mm, self.band_mm)

    @property
    def cap_mm(self) -> float:
        """The band far from any data, mm."""
        return float(self.band_mm[-1])

    def to_json(self) -> dict:
        return {"model": self.MODEL, "knots_mm": list(self.knots_mm), "band_mm": list(self.band_mm),
                "source": self.source}

    @classmethod
    def from_json(cls, d: dict) -> "Calibration":
        """A result.json's ``distance_to_data.uncertainty``; one written before the knots (the
        line ``min(floor_mm + slope · d, cap_mm)``) as the same band."""
        if "knots_mm" in d:
            return cls(tuple(d["knots_mm"]), tuple(d["band_mm"]), d.get("source", ""))
        floor, slope, cap = float(d["floor_mm"]), float(d["slope"]), float(d["cap_mm"])
        if slope <= 0 or cap <= floor:  # the line is its floor or its cap everywhere
            return cls((0.0,), (min(floor, cap),), d.get("source", ""))
        return cls((0.0, (cap - floor) / slope), (floor, cap), d.get("source", ""))

    def describe(self) -> str:
        """The band in words, mm: at the data, 20 mm from it and far from it."""
        at = self.band(np.array([0.0, 20.0]))
        return f"{at[0]:.1f} mm at the data, {at[1]:.1f} mm 20 mm from it, {self.cap_mm:.0f} mm far from it"


# Measured by benchmarks/uncertainty.py (benchmarks/results/uncertainty.md holds the table,
# the date, the commit and the command): see that file before trusting it on other livers.
# Fitted on the bench's 20 cases over four real livers with the default of 2026-12-24 (90 %
# covered in every distance bin there); on 14 cases of livers no sweep saw it covered 91 % of
# the vertices, 85-88 % within 20 mm of data and 94-98 % beyond 30 mm. A line fitted to the
# same cases covered 82-86 % and 96-97 %; the band of 2026-12-23 (one liver) 88 % in all.
# Re-measured with the default of 2026-12-25 (benchmarks/results/uncertainty-2026-12-25.md):
# 93 % on the swept sets, 95 % on three sets no sweep saw, 88 % or more in every distance bin;
# a refit would cover only 83 % within 2 mm of data there, so this band stays.
CALIBRATION = Calibration(knots_mm=(0.0, 2.0, 5.0, 10.0, 20.0, 30.0, 50.0, 80.0, 141.3),
                          band_mm=(3.14, 6.68, 6.68, 8.05, 10.54, 13.0, 16.33, 26.02, 50.01),
                          source="benchmarks/results/uncertainty.md: default pipeline, 17 bench cases over four real "
                                 "livers (smooth and fem), 90th percentile of the per-vertex error")


class Confidence(NamedTuple):
    """Per point: distance_mm (N,) to the nearest observed point the fit used, world frame,
    mm; uncertainty_mm (N,) the calibrated error band there, mm."""

    distance_mm: np.ndarray
    uncertainty_mm: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        """{name: (N,) float64} under the files' names (:data:`NAMES`)."""
        return dict(zip(NAMES, (np.asarray(self.distance_mm, np.float64), np.asarray(self.uncertainty_mm, np.float64))))

    def take(self, index) -> "Confidence":
        return Confidence(self.distance_mm[index], self.uncertainty_mm[index])


def data_points(case, depth_corrections=None, surface: np.ndarray | None = None,
                gate_mm: float = GATE_MM) -> np.ndarray:
    """(M, 3) world mm: every view's observed cloud as the fit used it.

    depth_corrections: per view {scale, tilt_x, tilt_y[, shift_mm]} the fit applied to its
    depth (the TTO's / elastic ICP's record; None: as given); a point at camera-frame q then
    lies at ``(scale + tilt · (q_x, q_y) / q_z + shift_mm / q_z) q`` (elastic ICP's rule,
    :func:`v2r.nonrigid.elastic_icp.depth_design`). surface: (V, 3) world mm,
    the registered vertices; points farther than ``gate_mm`` from every vertex are left out
    (None: all kept)."""
    from scipy.spatial import cKDTree

    out = []
    for i, v in enumerate(case.views):
        q = np.asarray(v.points, dtype=np.float64).reshape(-1, 3)
        d = (depth_corrections or ())[i] if i < len(depth_corrections or ()) else {}
        z = np.where(q[:, 2:3] != 0, q[:, 2:3], 1.0)
        f = d.get("scale", 1.0) + (q[:, :2] / z) @ np.array([d.get("tilt_x", 0.0), d.get("tilt_y", 0.0)])
        if "shift_mm" in d:  # elastic ICP's solved depth (depth_model = "solve")
            f = f + d["shift_mm"] / z[:, 0]
        w = v.camera.world_from_camera
        out.append((f[:, None] * q) @ w[:3, :3].T + w[:3, 3])
    pts = np.concatenate(out) if out else np.zeros((0, 3))
    if surface is not None and len(pts):
        near, _ = cKDTree(np.asarray(surface, np.float64)).query(pts)
        pts = pts[near <= gate_mm]
    return pts


def fit_depth_corrections(extra: dict):
    """The per-view depth corrections a registration's fit ended with (elastic ICP's when it
    ran, else the TTO's), from ``Registration.extra``; None for the modes without any."""
    for stage in ("elastic_icp", "tto"):
        d = (extra or {}).get(stage, {}).get("depth_corrections")
        if d:
            return d
    return None


def registration_confidence(case, registration, points_world: np.ndarray, gate_mm: float = GATE_MM,
                            calibration: Calibration = CALIBRATION) -> Confidence:
    """The maps at points_world (N, 3) mm, registered positions (e.g.
    :meth:`v2r.nonrigid.deformation.VolumeDeformation.world_nodes`): distance to the data of
    ``registration`` (a :class:`v2r.pipeline.Registration`: its warped vertices gate the clouds,
    its fit's depth corrections place them) and the band there. The one place the outputs and
    the calibration compute them."""
    data = data_points(case, fit_depth_corrections(registration.extra), registration.warped_vertices, gate_mm)
    return confidence_at(points_world, data, calibration)


def confidence_at(points_world: np.ndarray, data: np.ndarray,
                  calibration: Calibration = CALIBRATION) -> Confidence:
    """points_world (N, 3) mm, data (M, 3) mm (:func:`data_points`) -> :class:`Confidence`.
    No data at all: every distance is inf and the band its cap."""
    from scipy.spatial import cKDTree

    p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    if len(data) == 0:
        d = np.full(len(p), np.inf)
    else:
        d, _ = cKDTree(data).query(p)
    return Confidence(d, calibration.band(d))


def summary(surface: Confidence, calibration: Calibration = CALIBRATION) -> dict:
    """result.json's ``distance_to_data``: of the preop surface's vertices (``surface``: their
    :class:`Confidence`), the fraction within each of :data:`WITHIN_MM` of data, the median
    and largest distance, the largest band (mm), and the calibration used."""
    d = np.asarray(surface.distance_mm, np.float64)
    return {"frame": "world (registered positions), Euclidean, mm",
            "fraction_within_mm": {f"{w:g}": float(np.mean(d <= w)) for w in WITHIN_MM},
            "median_mm": float(np.median(d)), "max_mm": float(d.max()),
            "uncertainty_max_mm": float(np.max(surface.uncertainty_mm)),
            "uncertainty": calibration.to_json()}


def summary_line(s: dict) -> str:
    """One line of :func:`summary`'s dict, for the CLI and report.html."""
    f = s["fraction_within_mm"]
    if s["max_mm"] is None or not np.isfinite(s["max_mm"]):  # no data at all (inf, null in result.json)
        return (f"distance to data: no cloud point is left to measure it from (uncertainty up to "
                f"{s['uncertainty_max_mm']:.1f} mm everywhere)")
    return (f"distance to data: {', '.join(f'{v:.0%} within {k} mm' for k, v in f.items())} of the surface, "
            f"max {s['max_mm']:.1f} mm (uncertainty up to {s['uncertainty_max_mm']:.1f} mm)")
