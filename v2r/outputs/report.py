"""Outputs of ``v2r register``: result.json, the meshes, the volume deformation, the
transform files, one overlay per view, loss.png and report.html (``OUTPUT_FILES``).

Written through :func:`v2r.io.atomic.atomic_dir`, so an output folder is complete or absent.
See docs/outputs.md and docs/case-format.md ("Outputs"). Lengths in mm, angles in degrees.
"""

from __future__ import annotations

import contextlib
import math
import platform
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_dir
from ..geometry.confidence import summary as distance_summary
from ..geometry.confidence import summary_line as distance_line
from ..io.case import write_mesh
from ..io.jsonio import json_safe, write_json
from ..evaluation.metrics import SeedMetrics, evaluate, reference_metrics, vertices_digest
from ..evaluation.metrics import seed_metrics as score_seed
from ..modes import find as find_mode, fit_summary, get as get_mode
from ..io.outdir import check, claim, own_output
from ..render.raycast import raycast_mesh

RESULT_FORMAT = "v2r-result/1"

# Overlay colours (RGB): blue-cyan and orange stay apart for the common colour deficiencies.
MESH_RGB = (0, 170, 255)
MASK_RGB = (255, 150, 0)
IGNORE_RGB = (90, 90, 90)

# What write_outputs imports when it runs: imported ahead while a case's seed runs in a
# child (v2r.runner), where they would otherwise wait for the fit.
MODULES = ("v2r.nonrigid.deformation", "v2r.outputs.exports", "v2r.outputs.html_report", "plotly.io", "meshio")


def default_out_dir(case_dir: Path) -> Path:
    return Path(case_dir) / "v2r-out"


def _holds_result(out_dir: Path) -> bool | str:
    # files added since (v2r warp's tumour_warped.ply) would go with the folder
    return own_output("register", "result.json", tuple(OUTPUT_FILES), ("overlay_view*.png",))(out_dir)


def _out_rules(out_dir: Path, case_dir: Path | None, overwrite: bool) -> dict:
    """What an output folder of ``register`` may be: not the case, nor anything in it except
    the default ``CASE_DIR/v2r-out``; a previous result (result.json and only the files
    register writes) is replaced, any other non-empty folder only with ``overwrite``."""
    return {"inputs": (case_dir,), "overwrite": overwrite, "replaceable": _holds_result,
            "allowed_inside": default_out_dir(case_dir) if case_dir is not None else None}


def check_out_dir(out_dir: Path, case_dir: Path | None, overwrite: bool) -> bool:
    """Whether ``out_dir`` may receive the outputs (InputError if not; see ``_out_rules``)."""
    check(out_dir, **_out_rules(out_dir, case_dir, overwrite))
    return True


def claim_out_dir(out_dir: Path, case_dir: Path, overwrite: bool) -> Path:
    """:func:`check_out_dir`, then hold ``out_dir`` for this run (:func:`v2r.io.outdir.claim`)."""
    return claim(out_dir, **_out_rules(out_dir, case_dir, overwrite))


def versions() -> dict:
    """Versions of v2r and the libraries that shape its numbers."""
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist, key in (("v2r", "v2r"), ("numpy", "numpy"), ("torch", "torch"), ("open3d-cpu", "open3d"),
                      ("open3d", "open3d"), ("scipy", "scipy")):
        if key in out:
            continue
        try:
            out[key] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


def result_dict(case, registration, settings, seed: int, seed_metrics: SeedMetrics | None = None,
                metrics: dict | None = None) -> dict:
    """The content of result.json (JSON-ready). seed_metrics: the rigid seed's pose scored
    ahead (:func:`v2r.evaluation.metrics.seed_metrics`), used when it scored this registration's
    rigid vertices. metrics: :func:`v2r.evaluation.metrics.evaluate` of the registration, when already
    computed (:func:`figures`)."""
    from ..pipeline import settings_to_dict

    r = registration
    if seed_metrics is not None and seed_metrics.digest != vertices_digest(r.rigid_vertices):
        seed_metrics = None
    reference = None if seed_metrics is None else seed_metrics.reference
    if seed_metrics is None and case.gt is not None and (metrics is None or get_mode(r.mode).deforms):
        reference = reference_metrics(case)
    if metrics is None:
        metrics = evaluate(case, r.warped_vertices, r.transform, reference)
    out = {
        "format": RESULT_FORMAT,
        "case": str(case.path) if case.path is not None else case.name,
        "mode": r.mode,
        "pipeline": r.pipeline,
        "seed": int(seed),
        "transform": r.transform.to_json(),
        "rigid_seed_transform": (r.seed_transform or r.transform).to_json(),
        "dice_per_view": metrics["dice_per_view"],
        "dice": metrics["dice"],
        **{k: metrics[k] for k in ("chamfer_obs_to_surface_mm", "l3d_obs_to_surface_mm2",
                                   "chamfer_sym_visible_mm", "chamfer_sym_visible_sq_sum_mm2")},
        "timings_s": dict(r.timings),
        "confidence": final_confidence(r, metrics),
        "rigid_seed_confidence": r.rigid_seed.confidence() if r.rigid_seed is not None else r.confidence,
        "low_confidence": r.low_confidence,
        "warnings": list(r.warnings),
        "versions": versions(),
        "settings": settings_to_dict(settings),
        "gt": None,
        "extra": r.extra,
    }
    if case.gt is not None:
        out["gt"] = {k: v for k, v in metrics.items()
                     if k not in ("dice_per_view", "dice") and not k.startswith(("chamfer", "l3d"))}
    if get_mode(r.mode).deforms:
        rm = seed_metrics.rigid if seed_metrics is not None else \
            evaluate(case, r.rigid_vertices, r.seed_transform or r.transform, reference)
        out["rigid_metrics"] = {k: v for k, v in rm.items() if not k.startswith("gt_dice")}
    return json_safe(out)


def final_confidence(registration, metrics: dict) -> dict:
    """result.json's ``confidence``: the final result's own figures (its mean Dice and
    Chamfer obs -> surface, mm) and whether to doubt it, with every reason (the rigid seed's
    and the fit's). The seed's numbers are ``rigid_seed_confidence``: a fit may move far
    from the seed, so they do not describe the result."""
    return {"dice": metrics["dice"], "chamfer_obs_to_surface_mm": metrics["chamfer_obs_to_surface_mm"],
            "low_confidence": registration.low_confidence,
            "reasons": list(registration.confidence.get("reasons", [])),
            **({"settled": registration.confidence["settled"]} if registration.confidence.get("settled") else {})}


def seed_confidence(result: dict) -> dict:
    """The rigid seed's confidence figures of a result.json: ``rigid_seed_confidence``, or, in
    a file written before it had that name, ``confidence``."""
    return result.get("rigid_seed_confidence") or result.get("confidence") or {}


def figures(case, warped: np.ndarray, transform, seed_metrics: SeedMetrics | None = None
            ) -> tuple[dict, list[bytes]]:
    """The outputs' ray-cast half: :func:`v2r.evaluation.metrics.evaluate` of the registered liver
    (warped: (V, 3) world, mm; transform: its similarity) and the PNG of each view's overlay.
    seed_metrics: the seed's scores, whose reference figures it reuses. ``v2r register`` has
    the seed's forked child serve it (:meth:`v2r.runtime.ahead.Ahead.ask`): that child holds Open3D
    and the reference already, and this process writes the volume files meanwhile."""
    reference = seed_metrics.reference if seed_metrics is not None else \
        reference_metrics(case) if case.gt is not None else None
    faces = np.asarray(case.preop.faces)
    rays = [raycast_mesh(warped, faces, view.camera) for view in case.views]  # the metrics' and the overlays'
    metrics = evaluate(case, warped, transform, reference, rays)
    return metrics, [png_bytes(overlay(view, warped, faces, d, ray))
                     for view, d, ray in zip(case.views, metrics["dice_per_view"], rays)]


# Every file of a result folder: frame, units, content (result.json's "files", the README).
OUTPUT_FILES = {
    "result.json": "format v2r-result/1: transform (similarity preop -> world, mm), metrics (mm, degrees), "
                   "confidence, warnings, timings (s), settings, and this list",
    "warped.ply": "the registered liver, world frame (view0's camera), mm: s R (x + Δ(x)) + t at the preop vertices; "
                  "vertex properties distance_to_data_mm and uncertainty_mm (float32, mm)",
    "rigid.ply": "the preop liver at the rigid seed's pose, world frame, mm",
    "warped.vtp": "warped.ply as VTK PolyData (ParaView, 3D Slicer), world frame, mm; point data "
                  "displacement_mm (Δ, preop frame), displacement_magnitude_mm, distance_to_data_mm (world frame) "
                  "and uncertainty_mm",
    "deformation.npz": "format v2r-deformation/1: tetrahedral mesh of the preop volume (nodes in the preop frame, "
                       "mm, the first V the preop vertices), Δ at its nodes (preop frame, mm), the similarity, "
                       "distance_to_data_mm and uncertainty_mm at the nodes; "
                       "x_world = s R (x + Δ(x)) + t, P1 inside, nearest surface point outside (v2r warp)",
    "deformation.vtu": "the same volume mesh as VTK unstructured grid (tetrahedra), preop frame, mm; point data "
                       "displacement_mm (Δ), displacement_magnitude_mm, distance_to_data_mm (measured in the world "
                       "frame) and uncertainty_mm",
    "transform.txt": "4 x 4 homogeneous preop -> world matrix [s R | t] (mm), then its inverse",
    "transform.tfm": "ITK text transform (3D Slicer): world -> preop, ITK's fixed -> moving (resampling) "
                     "direction, LPS as the mesh files are read; Slicer applies its inverse to models",
    "report.html": "self-contained page: 3-D view (world frame, mm; the registered liver by |Δ|, distance to data "
                   "or uncertainty), overlays, metrics, confidence, warnings, timings",
    "overlay_viewK.png": "view K's image with the registered mesh's ray-cast silhouette and the mask contour (pixels)",
    "loss.png": "TTO modes: the loss terms per pose warm-up iteration (shaded) and the SIREN phase's when it ran, "
                "then elastic ICP's RMS (mm) per step",
}


def write_outputs(out_dir: str | Path, case, registration, settings, seed: int, overwrite: bool = False,
                  progress=None, plotlyjs: str = "inline", fork: bool = False,
                  seed_metrics: SeedMetrics | None = None, figures_from=None, checked: bool = False,
                  volume=None) -> dict:
    """Write every output (``OUTPUT_FILES``) to ``out_dir`` atomically.

    Returns the result dictionary. See :func:`check_out_dir` for when a folder is replaced.
    plotlyjs: "inline" (a self-contained report.html) or the relative path of a shared
    plotly.min.js (the many reports of a benchmark). fork: a cold patient's volume mesh may
    be built in a forked child beside the metrics (``v2r register``; not inside the workers
    of a benchmark's pool or Ray, whose processes are not ours to fork). seed_metrics: the
    rigid seed's pose scored ahead (:func:`result_dict`). figures_from: the seed's
    :class:`v2r.runtime.ahead.Ahead`, serving :func:`figures` (its ray casts and overlays) and the
    seed's metrics it scored after the seed while the volume files are written here; None:
    they are computed here. checked: the caller has
    checked and claimed ``out_dir`` (:func:`claim_out_dir`, ``v2r register``'s runner) or the
    output that holds it (a benchmark's runs, in its temporary folder, which may sit inside the
    case: ``v2r compare CASE``'s default ``CASE/v2r-compare``), so it is not checked again.
    volume: the registration's :class:`v2r.nonrigid.deformation.VolumeDeformation`, where the
    caller has built it already (a benchmark, for its subsurface targets); None: built here.
    """
    import time

    from ..geometry.confidence import registration_confidence
    from ..nonrigid.deformation import VolumeDeformation, volume_mesh_ahead
    from .exports import write_itk_transform, write_transform_txt, write_vtp
    from .html_report import write_report

    out_dir = Path(out_dir)
    if not checked:
        check_out_dir(out_dir, case.path, overwrite)
    t = time.perf_counter()
    r = registration
    asked = figures_from.ask(r.warped_vertices, r.transform) if figures_from is not None else None
    faces = np.asarray(case.preop.faces)
    vertices = np.asarray(case.preop.vertices, dtype=np.float64)
    # a cold patient's TetGen beside the metrics
    tetgen = volume_mesh_ahead(vertices, faces) if fork and volume is None else None
    from ..io import cache

    with tetgen or contextlib.nullcontext():
        if asked is None:
            seed_metrics = _seed_scores(case, r, seed_metrics)  # its reference serves both poses
            metrics, overlays = figures(case, r.warped_vertices, r.transform, seed_metrics)
        with cache.recording() as record:  # its tet mesh comes from the patient cache too
            if tetgen is not None:
                tetgen.result()
            if volume is None:
                volume = VolumeDeformation.build(vertices, faces, r.transform, r.displacement_at)
    # at the nodes' registered positions: the first V are the preop vertices, so the surface's
    # maps are the volume's own, in every file
    volume = volume.with_confidence(registration_confidence(case, r, volume.world_nodes(), _gate_mm(settings)))
    surface = volume.at_nodes(slice(0, len(vertices)))  # Δ once: the nodes' own values, no point location
    norm = np.linalg.norm(surface.displacement, axis=1)
    conf = surface.confidence
    with atomic_dir(out_dir, overwrite=True) as tmp:
        write_mesh(tmp / "warped.ply", r.warped_vertices, faces, conf.arrays())
        write_mesh(tmp / "rigid.ply", r.rigid_vertices, faces)
        write_vtp(tmp / "warped.vtp", r.warped_vertices, faces,
                  {"displacement_mm": surface.displacement, "displacement_magnitude_mm": norm, **conf.arrays()})
        volume.save(tmp / "deformation.npz")
        volume.write_vtu(tmp / "deformation.vtu")
        write_transform_txt(tmp / "transform.txt", r.transform)
        write_itk_transform(tmp / "transform.tfm", r.transform)
        if asked is not None:
            metrics, overlays, served = asked.result()
            seed_metrics = _seed_scores(case, r, seed_metrics or served)  # here if the child was gone first
        result = result_dict(case, r, settings, seed, seed_metrics, metrics)
        if asked is not None:
            result["extra"]["outputs_ray_casts"] = "the seed's child" if asked.served == "child" else \
                "here (the seed's child was gone)"
        _volume_entries(result, case, r, volume, surface, record)
        result["distance_to_data"] = {**distance_summary(conf), "files": {
            "warped.ply": "vertex properties distance_to_data_mm, uncertainty_mm",
            "warped.vtp": "point data distance_to_data_mm, uncertainty_mm",
            "deformation.npz": "arrays distance_to_data_mm, uncertainty_mm at the nodes",
            "deformation.vtu": "point data distance_to_data_mm, uncertainty_mm"}}
        # encoded once: the same bytes are the file and report.html's embedded image
        for k, png in enumerate(overlays):
            (tmp / f"overlay_view{k}.png").write_bytes(png)
        curve = fit_summary(r.mode, r.extra).get("loss_curve")
        if curve:
            plot_loss(tmp / "loss.png", curve, f"{case.path or case.name} - pipeline {r.pipeline}",
                      r.extra.get("elastic_icp", {}).get("rms_mm"))
        result["timings_s"]["outputs"] = time.perf_counter() - t
        result = json_safe(result)
        write_report(tmp / "report.html", case, r, result, overlays, norm, result["files"], plotlyjs, conf)
        # again, report.html's own writing included, so that timings_s adds up to the total printed
        result["timings_s"]["outputs"] = time.perf_counter() - t
        write_json(tmp / "result.json", result)
    if progress:
        progress("outputs", result["timings_s"]["outputs"])
    return result


def _seed_scores(case, registration, scored: SeedMetrics | None) -> SeedMetrics | None:
    """The rigid seed's pose scored (``scored`` when it was already) for a mode that deforms;
    None for one that does not (its result is the seed's pose)."""
    r = registration
    if scored is None and get_mode(r.mode).deforms and r.seed_transform is not None:
        return score_seed(case, r.seed_transform)
    return scored


def _gate_mm(settings) -> float:
    """The distance beyond which an observed point was not used: elastic ICP's, the default's
    data term (the outputs of any mode measure the same way)."""
    from ..geometry.confidence import GATE_MM

    return float(getattr(getattr(settings, "elastic_icp", None), "max_distance_mm", GATE_MM))


def _volume_entries(result: dict, case, registration, volume, surface, record: dict) -> None:
    """result.json's entries of the files written from the volume deformation (in place):
    the cache's statuses of its tet mesh, a warning where it disagrees with warped.ply,
    ``deformation``, ``files`` and ``transform_files``."""
    from ..nonrigid.deformation import OUTSIDE_WARN_MM

    if isinstance(result.get("extra", {}).get("cache"), dict):
        result["extra"]["cache"]["items"] = {**result["extra"]["cache"].get("items", {}), **record}
    gap = float(np.linalg.norm(surface.points - registration.warped_vertices, axis=1).max())
    if gap > OUTSIDE_WARN_MM:
        result["warnings"].append(f"deformation.npz maps the preop vertices up to {gap:.3f} mm away from "
                                  "warped.ply (the mode's displacement_at disagrees with its warped vertices)")
    result["deformation"] = {
        "file": "deformation.npz", "format": "v2r-deformation/1", "volume_mesh": "deformation.vtu",
        "convention": "x_world = s R (x + Δ(x)) + t with (s, R, t) = transform; Δ in the preop frame, mm, "
                      "given at the nodes of a tetrahedral mesh of the preop volume (whose nodes include every "
                      "preop vertex), P1 interpolated inside, the nearest surface point's outside",
        "source": registration.deformation_source or ("zero (rigid)" if registration.displacement_at is None
                                                      else f"the {registration.mode} fit's field"),
        "nodes": int(len(volume.nodes)), "tets": int(len(volume.tets)),
        "max_displacement_mm": float(np.linalg.norm(volume.displacement, axis=1).max()),
        "surface_gap_to_warped_mm": gap}
    files = {}
    for n, d in OUTPUT_FILES.items():
        if n == "overlay_viewK.png":
            files |= {f"overlay_view{k}.png": d.replace("view K", f"view {k}") for k in range(len(case.views))}
        elif n != "loss.png" or fit_summary(registration.mode, registration.extra).get("loss_curve"):
            files[n] = d
    result["files"] = files
    result["transform_files"] = {
        "transform.txt": "rows 1-4: preop -> world (x_world = M [x, 1]); rows 5-8: world -> preop; mm",
        "transform.tfm": "ITK AffineTransform_double_3_3 of world -> preop (fixed = world, moving = preop: "
                         "ITK's resampling direction); coordinates as in the files, which ITK and 3D Slicer "
                         "read as LPS"}


# ---------------------------------------------------------------- plots

def plot_loss(path: Path | None, curve: list[dict], title: str, elastic_rms: list | None = None
              ) -> tuple[list[str], float, bytes]:
    """loss.png: the total loss and each term per iteration (log scale), the pose warm-up
    shaded, then elastic ICP's RMS per step (``elastic_rms``, mm) as its own segment; the
    terms and values drawn are :func:`v2r.outputs.plot.loss_series`'. path: where to write it (None:
    not written). Returns the curves drawn, the bottom of the y axis and the PNG's bytes."""
    from .plot import log_chart, loss_series

    ls = loss_series(curve, elastic_rms)
    x_label = "iteration, then elastic ICP step" if elastic_rms else "iteration"
    chart = log_chart(ls.iterations, ls.series, title, x_label, "loss (unweighted terms; mm^2 for distances)",
                      shade=ls.warmup, shade_label="pose warm-up")
    if path is not None:
        Path(path).write_bytes(chart.png)
    return chart.labels, chart.y_min, chart.png


# ---------------------------------------------------------------- overlays

def png_bytes(rgb: np.ndarray) -> bytes:
    """An RGB (H, W, 3) uint8 image as PNG bytes, light compression (overlays are photos,
    level 9 costs seconds and saves little)."""
    import cv2

    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise ValueError("could not encode the image as PNG")
    return buf.tobytes()


def overlay(view, vertices: np.ndarray, faces: np.ndarray, dice: float | None = None, ray=None) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the posed mesh (vertices (V, 3) world mm) over the view. ray: the
    mesh's :func:`v2r.render.raycast.raycast_mesh` in this view, when already cast.

    Background: the view's image, else its mask in grey. The mesh's ray-cast silhouette
    is filled semi-transparently with its visible triangle edges and outline; ignored
    pixels are hatched; the mask's contour is drawn on top; a small legend explains it.
    """
    import cv2

    h, w = view.mask.shape
    if view.image is not None:
        base = view.image.astype(np.float32)
    else:
        base = np.where(view.mask[..., None], 150.0, 40.0) * np.ones(3, np.float32)
    ray = raycast_mesh(vertices, faces, view.camera) if ray is None else ray
    hit = ray.hit
    img = base.copy()
    mesh_c = np.array(MESH_RGB, np.float32)
    img[hit] = 0.68 * img[hit] + 0.32 * mesh_c
    # Visible triangle edges: where the hit triangle changes between neighbouring pixels.
    tri = ray.triangle
    edge = np.zeros_like(hit)
    edge[:, 1:] |= (tri[:, 1:] != tri[:, :-1]) & hit[:, 1:] & hit[:, :-1]
    edge[1:, :] |= (tri[1:, :] != tri[:-1, :]) & hit[1:, :] & hit[:-1, :]
    img[edge] = 0.7 * img[edge] + 0.3 * np.array([235.0, 245.0, 255.0], np.float32)
    if view.ignore is not None and view.ignore.any():
        yy, xx = np.mgrid[0:h, 0:w]
        hatch = view.ignore & (((xx + yy) // 4) % 3 == 0)
        img[hatch] = 0.4 * img[hatch] + 0.6 * np.array(IGNORE_RGB, np.float32)
    img = np.clip(img, 0, 255).astype(np.uint8)
    thick = max(1, round(max(h, w) / 480))
    contours, _ = cv2.findContours(hit.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, contours, -1, MESH_RGB, thick, cv2.LINE_AA)
    contours, _ = cv2.findContours(view.mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, contours, -1, MASK_RGB, thick + 1, cv2.LINE_AA)
    _legend(img, view.name, dice, view.ignore is not None and view.ignore.any())
    return img


def _legend(img: np.ndarray, name: str, dice: float | None, ignored: bool) -> None:
    """A small legend box in the top-left corner (drawn in place)."""
    import cv2

    h, w = img.shape[:2]
    scale = max(0.3, min(0.5, w / 1900))
    line = max(11, int(round(30 * scale)))
    title = name + ("" if dice is None or not math.isfinite(dice) else f"  Dice {dice:.3f}")
    rows = [(title, None), ("registered mesh", MESH_RGB), ("mask contour", MASK_RGB)]
    if ignored:
        rows.append(("ignored (unknown)", IGNORE_RGB))
    font = cv2.FONT_HERSHEY_SIMPLEX
    width = max(cv2.getTextSize(t, font, scale, 1)[0][0] for t, _ in rows) + 2 * line
    box = img[4:4 + line * len(rows) + 6, 4:4 + width]
    box[:] = (0.35 * box).astype(np.uint8)
    for i, (text, colour) in enumerate(rows):
        y = 4 + line * (i + 1) - line // 4
        x = 8
        if colour is not None:
            cv2.rectangle(img, (x, y - line // 2), (x + line // 2, y), colour, -1)
            x += line
        cv2.putText(img, text, (x, y), font, scale, (255, 255, 255), 1, cv2.LINE_AA)


# ---------------------------------------------------------------- summary

def summary_lines(result: dict, out_dir: Path, seconds: float) -> list[str]:
    """The short text ``v2r register`` prints at the end."""
    from scipy.spatial.transform import Rotation

    tf = result["transform"]
    rv = Rotation.from_matrix(np.asarray(tf["rotation"])).as_rotvec()
    ang = float(np.degrees(np.linalg.norm(rv)))
    axis = rv / max(np.linalg.norm(rv), 1e-12)
    t = tf["translation"]
    def num(x, fmt=".3f"):
        return "n/a" if x is None else format(x, fmt)

    def mm(x):
        return "n/a" if x is None else f"{x:.2f} mm"

    dice = " ".join(num(d) for d in result["dice_per_view"])

    c = seed_confidence(result)
    lines = [
        f"registered {result['case']} with pipeline {result['pipeline']} (mode {result['mode']}, "
        f"seed {result['seed']}) in {seconds:.1f} s -> {out_dir}",
        f"  transform: scale {tf['scale']:.4f}, rotation {ang:.2f} deg about ({axis[0]:.3f}, {axis[1]:.3f}, "
        f"{axis[2]:.3f}), translation ({t[0]:.1f}, {t[1]:.1f}, {t[2]:.1f}) mm",
        f"  Dice per view {dice} (mean {num(result['dice'])}); Chamfer obs->surface "
        f"{mm(result['chamfer_obs_to_surface_mm'])}, symmetric visible {mm(result['chamfer_sym_visible_mm'])}",
        f"  rigid seed: inliers {c['inlier_ratio']:.0%}, trimmed RMS {c['rms_mm']:.2f} mm, "
        f"silhouette Dice {num(c['silhouette_dice'])}" + ("  [LOW CONFIDENCE]" if result["low_confidence"] else ""),
    ]
    mode = find_mode(result["mode"])
    t = fit_summary(result["mode"], result.get("extra"))
    if t and mode.summary_line is not None:
        lines.append("  " + mode.summary_line(t))
    e = result.get("extra", {}).get("elastic_icp")
    if e:
        lines.append(f"  elastic ICP: {e['iterations']} steps, max |Δ| {e['max_displacement_mm']:.1f} mm; pose moved "
                     f"{e['pose_moved_deg']:.2f} deg, {e['pose_moved_mm']:.2f} mm")
    if result.get("distance_to_data"):
        lines.append("  " + distance_line(result["distance_to_data"]))
    g = result.get("gt")
    if g:
        lines.append(f"  vs gt: TRE mean {mm(g.get('tre_mean_mm'))} (seen {mm(g.get('tre_seen_mean_mm'))}, "
                     f"unseen {mm(g.get('tre_unseen_mean_mm'))}), RRE {g.get('rre_deg', float('nan')):.3f} deg, "
                     f"RTE {mm(g.get('rte_mm'))} (at the liver centre {mm(g.get('rte_centre_mm'))}), gt Dice {num(g.get('gt_dice'))}")
    return lines
