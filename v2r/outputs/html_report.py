"""``report.html``: one registration to look at in a browser, offline, and ``index.html`` for
a set of them (``v2r bench``, ``v2r compare``).

The page is one self-contained file: plotly's JavaScript inline (or, for the many reports of
a benchmark, one shared ``plotly.min.js`` beside them, still local), the overlays as
base64 PNG, no request to any server. It shows an interactive 3-D view in the world frame
(view0's camera, mm): the preop at the rigid seed's pose, the registered liver coloured by
|Δ|, by its distance to data or by the uncertainty band (mm; buttons switch between them,
:mod:`v2r.geometry.confidence`), the observed points and the camera frustum of each view; with ground truth, the
registered surface coloured by TRE (mm); for the TTO modes the loss terms per iteration; then
the overlays, the metrics, the confidence and its reasons, the warnings, the timings per
stage and the files written.
"""

from __future__ import annotations

import base64
import html
import math
from pathlib import Path

import numpy as np

from ..modes import fit_summary

VIEW_COLOURS = ("#e6550d", "#31a354", "#756bb1", "#de2d26", "#3182bd", "#636363")
MAX_POINTS_PER_VIEW = 2500

CSS = """body{font-family:system-ui,sans-serif;margin:1.2em auto;max-width:1200px;color:#222}
h1{font-size:1.35em}h2{font-size:1.1em;margin-top:1.4em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:.9em}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}
th{background:#f3f3f3}.bad{background:#fde0dd;padding:.5em;border-left:4px solid #c51b8a}
.ok{background:#e5f5e0;padding:.5em;border-left:4px solid #31a354}.overlays img{max-width:100%;margin:4px 0}
code{background:#f5f5f5;padding:0 3px}"""


def plotly_script(plotlyjs: str) -> str:
    """The <script> that provides plotly: ``"inline"`` (the whole library in the page) or a
    relative path to a local ``plotly.min.js``."""
    if plotlyjs == "inline":
        from plotly.offline import get_plotlyjs

        return f"<script>{get_plotlyjs()}</script>"
    return f'<script src="{html.escape(plotlyjs)}"></script>'


def write_plotlyjs(path: str | Path) -> None:
    """plotly's JavaScript as a file, for pages that share it."""
    from plotly.offline import get_plotlyjs

    Path(path).write_text(get_plotlyjs())


def _typed(a) -> dict:
    """An array as plotly.js's typed-array spec (base64 ``bdata``): float32 for coordinates and
    colours (display only), the smallest integer type for indices."""
    a = np.asarray(a)
    if not np.issubdtype(a.dtype, np.integer):
        a, code = a.astype(np.float32), "f4"
    elif a.size == 0 or a.max() < 2 ** 15:
        a, code = a.astype(np.int16), "i2"
    else:
        a, code = a.astype(np.int32), "i4"
    return {"dtype": code, "bdata": base64.b64encode(np.ascontiguousarray(a).tobytes()).decode()}


def _mesh_trace(vertices, faces, name, colour=None, intensity=None, cmax=None, bar_title=None, opacity=1.0,
                bar_x=1.0, colorscale="Viridis", visible=True, reversescale=False) -> dict:
    v, f = np.asarray(vertices), np.asarray(faces)
    kw = dict(type="mesh3d", x=_typed(v[:, 0]), y=_typed(v[:, 1]), z=_typed(v[:, 2]), i=_typed(f[:, 0]),
              j=_typed(f[:, 1]), k=_typed(f[:, 2]), name=name, showlegend=True,
              opacity=opacity, flatshading=False, lighting=dict(ambient=0.45, diffuse=0.7, specular=0.15),
              visible=visible)
    if intensity is None:
        kw["color"] = colour
    else:
        # brighter ambient light: a colour map must read on the shaded side too (pale yellow goes olive)
        kw["lighting"] = dict(ambient=0.8, diffuse=0.35, specular=0.05)
        kw.update(intensity=_typed(intensity), colorscale=colorscale, reversescale=reversescale, cmin=0.0, cmax=max(float(cmax), 1e-6),
                  colorbar=dict(title=dict(text=bar_title), x=bar_x, len=0.75),
                  hovertemplate=f"{bar_title}: %{{intensity:.2f}}<extra>{name}</extra>")
    return kw


def _frustum(camera, depth: float):
    """Line segments (with None gaps) of a camera's viewing pyramid to ``depth`` mm, world frame."""
    w, h = camera.width, camera.height
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], float) - 0.5
    cam = np.c_[(corners[:, 0] - camera.cx) / camera.fx * depth, (corners[:, 1] - camera.cy) / camera.fy * depth,
                np.full(4, depth)]
    pose = np.asarray(camera.world_from_camera)
    world = cam @ pose[:3, :3].T + pose[:3, 3]
    c = pose[:3, 3]
    seq = []
    for p in world:
        seq += [c, p, None]
    seq += [world[0], world[1], world[2], world[3], world[0], None]
    return [np.nan * np.ones(3) if p is None else p for p in seq]


# The registered liver's colourings in the 3-D view: (button label, colour bar title, colour
# scale, reversed). plotly's YlOrRd starts at dark red: reversed, the trusted part is pale and
# the extrapolated one dark red.
COLOURINGS = (("|Δ|", "|Δ| (mm)", "Viridis", False), ("distance to data", "distance to data (mm)", "Cividis", False),
              ("uncertainty", "uncertainty (mm)", "YlOrRd", True))


def scene_figure(case, registration, displacement_norm: np.ndarray, rng: np.random.Generator,
                 confidence=None, colour_by: str = "|Δ|") -> dict:
    """The 3-D view: preop at the rigid seed, the registered liver by |Δ| or, with
    ``confidence`` (its vertices' :class:`v2r.geometry.confidence.Confidence`), by distance to data or
    uncertainty (one trace each, buttons show one; ``colour_by`` the one shown first), clouds,
    frusta (world mm). A plotly figure as a plain dict (see :func:`_fig_div`)."""
    faces = np.asarray(case.preop.faces)
    # A rigid registration has Δ = 0: a 0-1 mm scale rather than one to round-off.
    maps = [displacement_norm] + ([] if confidence is None else [confidence.distance_mm, confidence.uncertainty_mm])
    colourings = COLOURINGS[:len(maps)]
    data = [_mesh_trace(registration.rigid_vertices, faces, "preop at the rigid seed (rigid.ply)",
                        colour="#bbbbbb", opacity=0.25)]
    data += [_mesh_trace(registration.warped_vertices, faces, f"registered liver (warped.ply), {label}",
                         intensity=m, cmax=max(float(np.max(m[np.isfinite(m)], initial=0.0)), 1.0), bar_title=bar,
                         colorscale=scale, visible=label == colour_by, reversescale=reverse)
             for m, (label, bar, scale, reverse) in zip(maps, colourings)]
    for k, v in enumerate(case.views):
        colour = VIEW_COLOURS[k % len(VIEW_COLOURS)]
        pts = v.points_world
        if len(pts) > MAX_POINTS_PER_VIEW:
            pts = pts[np.sort(rng.choice(len(pts), MAX_POINTS_PER_VIEW, replace=False))]
        data.append(dict(type="scatter3d", x=_typed(pts[:, 0]), y=_typed(pts[:, 1]), z=_typed(pts[:, 2]), mode="markers",
                         name=f"{v.name} points", marker=dict(size=1.6, color=colour)))
        depth = float(np.median(v.points[:, 2])) if len(v.points) else 100.0
        seg = np.array(_frustum(v.camera, depth))
        data.append(dict(type="scatter3d", x=seg[:, 0], y=seg[:, 1], z=seg[:, 2], mode="lines",
                         name=f"{v.name} camera", line=dict(color=colour, width=3)))
    layout = _layout("world frame = view0's camera (x right, y down, z forward), mm")
    if len(maps) > 1:
        shown = list(range(1, 1 + len(maps)))
        layout["updatemenus"] = [dict(type="buttons", direction="right", x=1.0, xanchor="right", y=1.04,
                                      showactive=True, active=[c[0] for c in colourings].index(colour_by),
                                      buttons=[dict(label=f"colour by {label}", method="restyle",
                                                    args=[{"visible": [j == i for j in range(len(maps))]}, shown])
                                               for i, (label, *_) in enumerate(colourings)])]
    return {"data": data, "layout": layout}


def tre_figure(case, registration) -> dict:
    """The registered surface coloured by per-vertex TRE against gt/ (mm), the true surface faint."""
    faces = np.asarray(case.preop.faces)
    tre = np.linalg.norm(registration.warped_vertices - case.gt.deformed, axis=1)
    data = [_mesh_trace(case.gt.deformed, faces, "true deformed liver (gt/deformed.ply)", colour="#fdae6b",
                        opacity=0.2),
            _mesh_trace(registration.warped_vertices, faces, "registered liver, TRE per vertex",
                        intensity=tre, cmax=np.percentile(tre, 99), bar_title="TRE (mm)")]
    return {"data": data, "layout": _layout("TRE per vertex against gt/ (colour scale to its 99th percentile), mm")}


def loss_figure(curve: list[dict]) -> dict:
    """The TTO's loss terms per iteration on a log axis, the rigid warm-up shaded: the curves
    of loss.png (:func:`v2r.outputs.plot.loss_series`), to hover over and zoom."""
    from .plot import loss_series, series_colours

    ls = loss_series(curve)
    x = ls.iterations.tolist()
    data = []
    for s, rgb in zip(ls.series, series_colours(ls.series)):
        data.append(dict(type="scatter", mode="lines+markers", name=s.label, x=x,
                         y=[v if np.isfinite(v) else None for v in s.y.tolist()],
                         line=dict(color="rgb({},{},{})".format(*rgb), width=s.width + 0.5), marker=dict(size=4)))
    shapes = [] if ls.warmup is None else [dict(type="rect", xref="x", yref="paper", x0=ls.warmup[0], x1=ls.warmup[1],
                                                y0=0, y1=1, fillcolor="#e8e8e8", line=dict(width=0), layer="below")]
    return {"data": data, "layout": dict(
        height=380, margin=dict(l=60, r=10, t=30, b=40), shapes=shapes,
        title=dict(text="loss terms per iteration (unweighted; mm² for distances); grey: rigid warm-up",
                   font=dict(size=13)),
        xaxis=dict(title=dict(text="iteration")), yaxis=dict(type="log", title=dict(text="loss")))}


def _layout(title: str) -> dict:
    axis = {a: dict(title=dict(text=f"{a[0]} (mm)"), backgroundcolor="#e5ecf6", gridcolor="white",
                    showbackground=True) for a in ("xaxis", "yaxis", "zaxis")}
    return dict(title=dict(text=title, font=dict(size=13)), height=620, margin=dict(l=0, r=0, t=40, b=0),
                legend=dict(x=0.0, y=1.0, bgcolor="rgba(255,255,255,0.7)"),
                scene=dict(aspectmode="data", **axis,
                           # Look along +z with y down, as view0's camera does.
                           camera=dict(up=dict(x=0, y=-1, z=0), eye=dict(x=0.0, y=-0.35, z=-1.9))))


def _fig_div(fig: dict, div_id: str) -> str:
    """The figure's <div>. Plain dicts, not validated: plotly.graph_objects' validators cost
    0.3 s of the outputs on first use, and these figures are fixed by this module."""
    import plotly.io as pio

    return pio.to_html(fig, validate=False, full_html=False, include_plotlyjs=False, div_id=div_id,
                       config={"displaylogo": False, "responsive": True, "plotGlPixelRatio": 1})


def _fmt(x, digits=2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.{digits}f}" if isinstance(x, (float, np.floating)) else html.escape(str(x))


def _table(rows, head=None, table_id=None) -> str:
    ident = f' id="{table_id}"' if table_id else ""
    out = [f"<table{ident}>"]
    if head:
        out.append("<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>")
    for r in rows:
        out.append("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>")
    return "\n".join(out + ["</table>"])


METRIC_ROWS = (
    ("dice", "Dice (ray-cast, mean of views)", "", 3),
    ("chamfer_obs_to_surface_mm", "Chamfer observed → surface", "mm", 2),
    ("chamfer_sym_visible_mm", "Chamfer symmetric, visible domain", "mm", 2),
)
GT_ROWS = (
    ("tre_mean_mm", "TRE mean", "mm", 2), ("tre_median_mm", "TRE median", "mm", 2), ("tre_p95_mm", "TRE p95", "mm", 2),
    ("tre_seen_mean_mm", "TRE seen mean", "mm", 2), ("tre_unseen_mean_mm", "TRE unseen mean", "mm", 2),
    ("seen_vertex_fraction", "seen vertex fraction", "", 3), ("rre_deg", "RRE", "°", 3),
    ("rte_centre_mm", "RTE at the liver centre", "mm", 2), ("gt_dice", "Dice of the true deformed mesh", "", 3),
)


def metrics_rows(result: dict) -> list[list[str]]:
    rows = [[html.escape(lab), _fmt(result.get(k), d), u] for k, lab, u, d in METRIC_ROWS]
    rows += [[f"Dice {html.escape(v)}", _fmt(d, 3), ""] for v, d in
             zip([f"view{k}" for k in range(len(result["dice_per_view"]))], result["dice_per_view"])]
    g = result.get("gt") or {}
    rows += [[html.escape(lab), _fmt(g.get(k), d), u] for k, lab, u, d in GT_ROWS if k in g]
    rm = result.get("rigid_metrics") or {}
    if "tre_mean_mm" in rm:
        rows.append(["TRE mean of the rigid seed", _fmt(rm["tre_mean_mm"]), "mm"])
    return rows


def write_report(path: str | Path, case, registration, result: dict, overlays: list[bytes],
                 displacement_norm: np.ndarray, files: dict, plotlyjs: str = "inline", confidence=None,
                 colour_by: str = "|Δ|") -> None:
    """``report.html`` of one registration (module doc). result: its result.json content;
    overlays: PNG bytes per view; displacement_norm: (V,) |Δ| at the vertices, mm;
    files: name -> description of the files beside it; plotlyjs: see :func:`plotly_script`;
    confidence: the vertices' distance to data and uncertainty (:class:`v2r.geometry.confidence.Confidence`),
    None: the view colours by |Δ| alone; colour_by: the colouring shown first (:data:`COLOURINGS`)."""
    rng = np.random.default_rng(0)
    title = f"v2r registration — {Path(str(result['case'])).name} — pipeline {result['pipeline']}"
    conf = result["confidence"]
    seed = result.get("rigid_seed_confidence") or conf  # a result.json written before the name
    low = result["low_confidence"]
    parts = [f"<h1>{html.escape(title)}</h1>",
             f"<p>mode <code>{html.escape(result['mode'])}</code>, seed {result['seed']}, "
             f"v2r {html.escape(str(result['versions'].get('v2r', '?')))}. All lengths in mm.</p>"]
    reasons = "; ".join(conf.get("reasons") or []) or "none"
    parts.append(f'<div class="{"bad" if low else "ok"}" id="confidence"><b>Confidence: '
                 f'{"LOW" if low else "ok"}</b> — Dice {_fmt(conf.get("dice"), 3)}, Chamfer obs→surface '
                 f'{_fmt(conf.get("chamfer_obs_to_surface_mm"))} mm; rigid seed: inliers '
                 f'{_fmt(seed.get("inlier_ratio"), 2)}, trimmed RMS {_fmt(seed.get("rms_mm"))} mm, '
                 f'silhouette Dice {_fmt(seed.get("silhouette_dice"), 3)}; '
                 f"reasons: {html.escape(reasons)}</div>")
    parts.append("<h2>Warnings</h2>" + ("<ul>" + "".join(f"<li>{html.escape(w)}</li>" for w in result["warnings"])
                                         + "</ul>" if result["warnings"] else "<p>none</p>"))
    parts.append("<h2>3-D view</h2>" + _distance_note(result)
                 + _fig_div(scene_figure(case, registration, displacement_norm, rng, confidence, colour_by), "v2r-scene"))
    if case.gt is not None:
        parts.append("<h2>Error against the ground truth</h2>" + _fig_div(tre_figure(case, registration), "v2r-tre"))
    curve = fit_summary(result["mode"], result.get("extra")).get("loss_curve")
    if curve:
        parts.append("<h2>Loss</h2>" + _fig_div(loss_figure(curve), "v2r-loss"))
    parts.append("<h2>Metrics</h2>" + _table(metrics_rows(result), ["metric", "value", "unit"], "metrics"))
    parts.append("<h2>Timings</h2>" + _table([[html.escape(k), _fmt(v), "s"] for k, v in result["timings_s"].items()],
                                             ["stage", "seconds", ""], "timings"))
    parts.append('<h2>Overlays</h2><div class="overlays">' + "".join(
        f'<p>{html.escape(v.name)}: Dice {_fmt(d, 3)}<br><img alt="overlay {html.escape(v.name)}" '
        f'src="data:image/png;base64,{base64.b64encode(o).decode()}"></p>'
        for v, o, d in zip(case.views, overlays, result["dice_per_view"])) + "</div>")
    parts.append("<h2>Files</h2>" + _table([[f'<a href="{html.escape(n)}">{html.escape(n)}</a>', html.escape(d)]
                                            for n, d in files.items()], ["file", "frame, units, content"], "files"))
    _write_page(path, title, "\n".join(parts), plotlyjs)


def _distance_note(result: dict) -> str:
    """What the distance-to-data map says, in a sentence (none without one)."""
    s = result.get("distance_to_data")
    if not s:
        return ""
    from ..geometry.confidence import Calibration, summary_line

    band = Calibration.from_json(s["uncertainty"]).describe()
    return (f'<p id="distance-to-data">{html.escape(summary_line(s)[0].upper() + summary_line(s)[1:])}. '
            "Far from the data the surface is the elastic model's extrapolation: the uncertainty band "
            f"({html.escape(band)}; the 90th percentile of the error at that distance on synthetic cases) says "
            "how far to trust it.</p>")


def _write_page(path, title: str, body: str, plotlyjs: str | None) -> None:
    head = (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
            f"<style>{CSS}</style>" + (plotly_script(plotlyjs) if plotlyjs else "") + "</head>")
    Path(path).write_text(head + f"<body>\n{body}\n</body></html>\n", encoding="utf-8")


def write_index(path: str | Path, title: str, intro: str, head: list[str], rows: list[list[str]],
                figures: list[str] = (), links: list[str] = ()) -> None:
    """``index.html`` of a benchmark or comparison: a table whose cells may be links (already
    HTML), the figures (relative PNG paths) and links to the tables."""
    body = [f"<h1>{html.escape(title)}</h1>", f"<p>{intro}</p>"]
    if links:
        body.append("<p>" + " · ".join(f'<a href="{html.escape(x)}">{html.escape(x)}</a>' for x in links) + "</p>")
    body.append(_table(rows, head, "runs"))
    body += [f'<h2>{html.escape(Path(f).stem)}</h2><p><img src="{html.escape(f)}" style="max-width:100%"></p>'
             for f in figures]
    _write_page(path, title, "\n".join(body), None)


def report_link(rel: str, text: str) -> str:
    return f'<a href="{html.escape(rel)}">{html.escape(text)}</a>'
