"""Small line charts as PNG, drawn with OpenCV.

The registration already imports OpenCV for its overlays; drawing loss.png with it instead of
matplotlib takes ~10 ms, where matplotlib's import alone took ~0.9 s of every `v2r register`
(its Agg backend, fonts and every artist class are Python). The benchmarks' box plots, which
run once per table, keep matplotlib.
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple, Sequence

import numpy as np

# matplotlib's tab10, so that the curves look as they did (RGB)
PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))
_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX


def agg_figure(rows: int = 1, cols: int = 1, **figure_kw):
    """A matplotlib figure and its (rows, cols) axes on a canvas of their own (Agg), without
    pyplot: nothing global changes (``matplotlib.use`` would switch a Jupyter kernel's backend,
    and its figures would no longer show), and nothing is left open to close."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**figure_kw)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(rows, cols, squeeze=False)


class Series(NamedTuple):
    """One curve: y values (NaN or ≤ 0 leave a gap on the log axis), its legend label, line width (px),
    colour (RGB; None: the next of PALETTE)."""
    y: np.ndarray
    label: str
    width: int = 1
    colour: tuple[int, int, int] | None = None


def series_colours(series: Sequence[Series]) -> list[tuple[int, int, int]]:
    """Each series' RGB colour: its own, else the next of PALETTE (cycling)."""
    palette = itertools.cycle(PALETTE)
    return [s.colour or next(palette) for s in series]


class LossSeries(NamedTuple):
    """A TTO loss curve as drawable series: iterations (N,), the total then each term
    (values not drawn are NaN), and the rigid warm-up's iteration span (None: none)."""
    iterations: np.ndarray
    series: list
    warmup: tuple[float, float] | None


ELASTIC_ICP_SERIES = "elastic ICP: RMS (mm)"


def loss_series(curve: list[dict], elastic_rms: Sequence[float] | None = None) -> LossSeries:
    """The terms of ``extra.tto.loss_curve`` worth drawing on a log axis: the total and every
    term, except a term that is zero throughout or never above 1e-9 of the total (a round-off
    floor, such as the topology term of an undeformed warm-up), and, of each term, the values
    below 1e-6 of its own peak (the exact zeros of the deformation terms during the warm-up,
    round-off floors), which would otherwise stretch the axis down to ~1e-14.

    elastic_rms: elastic ICP's point-to-plane RMS before each of its steps
    (``extra.elastic_icp.rms_mm``), drawn as its own series on the steps after the TTO's last
    iteration: in the default pipeline it makes the whole deformation, and without it the
    chart would show only the pose warm-up."""
    it = np.array([c["iteration"] for c in curve])
    series = [Series(np.array([c["total"] for c in curve], dtype=float), "total", 2, (0, 0, 0))]
    skip = {"iteration", "phase", "total", "max_displacement_mm"}
    total_peak = max(abs(c["total"]) for c in curve)
    for key in [k for k in curve[-1] if k not in skip]:
        vals = np.array([c.get(key, np.nan) for c in curve], dtype=float)
        peak = np.nanmax(np.abs(vals)) if np.isfinite(vals).any() else 0.0
        if peak > 1e-9 * total_peak:
            series.append(Series(np.where(np.abs(vals) > 1e-6 * peak, vals, np.nan), key))
    warm = [c["iteration"] for c in curve if c.get("phase") == "rigid"]
    if elastic_rms:
        n = len(elastic_rms)
        series = [s._replace(y=np.concatenate([s.y, np.full(n, np.nan)])) for s in series]
        series.append(Series(np.concatenate([np.full(len(it), np.nan), np.asarray(elastic_rms, dtype=float)]),
                             ELASTIC_ICP_SERIES, 2, (200, 0, 120)))
        it = np.concatenate([it, it.max() + 1 + np.arange(n)])
    return LossSeries(it, series, (min(warm) - 0.5, max(warm) + 0.5) if warm else None)


class Chart(NamedTuple):
    """png: the encoded image; labels: the series drawn, in order; y_min: the bottom of the log axis."""
    png: bytes
    labels: list[str]
    y_min: float


def _ascii(text: str) -> str:
    # OpenCV's Hershey fonts have ASCII only
    return text.replace("\u2014", "-").replace("\u2013", "-").replace("\u00b2", "^2").encode(
        "ascii", "replace").decode()


def _nice_step(span: float, ticks: int = 8) -> float:
    raw = max(span, 1e-12) / ticks
    mag = 10 ** math.floor(math.log10(raw))
    return next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)


def log_chart(x: np.ndarray, series: Sequence[Series], title: str = "", x_label: str = "", y_label: str = "",
              shade: tuple[float, float] | None = None, shade_label: str = "",
              size: tuple[int, int] = (770, 440)) -> Chart:
    """A line chart with a log-scaled y axis (decades gridded), as PNG bytes.

    x: (N,) shared abscissa. series: curves of N values each; values that are not finite or not
    positive are not drawn (the line breaks there), and a series with none left is omitted.
    shade: an x interval filled light grey (e.g. a warm-up phase), named ``shade_label`` in
    the legend. size: (width, height) pixels.
    """
    import cv2

    w, h = size
    x = np.asarray(x, dtype=float)
    kept = []
    for s in series:
        y = np.asarray(s.y, dtype=float)
        if np.any(np.isfinite(y) & (y > 0)):
            kept.append(s._replace(y=np.where(np.isfinite(y) & (y > 0), y, np.nan)))
    # legend entries (label, BGR or None for the shade, line width), in drawing order
    bgrs = [tuple(int(c) for c in rgb[::-1]) for rgb in series_colours(kept)]
    entries = [(shade_label, None, 0)] if shade is not None and shade_label else []
    entries += [(s.label, bgr, s.width) for s, bgr in zip(kept, bgrs)]
    # the legend sits right of the axes, where it hides no curve
    legend_w = max((cv2.getTextSize(_ascii(e[0]), _FONT, 0.38, 1)[0][0] for e in entries), default=0) + 44
    left, right, top, bottom = 78, legend_w if entries else 14, 30, 46
    img = np.full((h, w, 3), 255, np.uint8)
    values = np.concatenate([s.y for s in kept]) if kept else np.array([1.0])
    lo = math.floor(math.log10(np.nanmin(values)))
    hi = math.ceil(math.log10(np.nanmax(values)))
    hi = max(hi, lo + 1)
    x0, x1 = (float(x.min()) - 0.5, float(x.max()) + 0.5) if len(x) else (0.0, 1.0)

    def px(xv, yv):
        u = left + (np.asarray(xv, float) - x0) / (x1 - x0) * (w - left - right)
        v = top + (hi - np.log10(yv)) / (hi - lo) * (h - top - bottom)
        return u, v

    axis = (60, 60, 60)
    if shade is not None:
        (a, _), (b, _) = px(shade[0], 10.0 ** hi), px(shade[1], 10.0 ** hi)
        cv2.rectangle(img, (int(round(max(a, left))), top), (int(round(min(b, w - right))), h - bottom),
                      (234, 234, 234), -1)
    for k in range(lo, hi + 1):  # decade lines and labels
        _, v = px(x0, 10.0 ** k)
        v = int(round(v))
        cv2.line(img, (left, v), (w - right, v), (215, 215, 215), 1)
        label = f"1e{k}"
        (tw, th), _ = cv2.getTextSize(label, _FONT, 0.4, 1)
        cv2.putText(img, label, (left - 6 - tw, v + th // 2), _FONT, 0.4, axis, 1, cv2.LINE_AA)
    step = _nice_step(x1 - x0)
    for t in np.arange(math.ceil(x0 / step) * step, x1 + 1e-9, step):
        u, _ = px(t, 10.0 ** lo)
        u = int(round(u))
        cv2.line(img, (u, h - bottom), (u, h - bottom + 4), axis, 1)
        label = f"{t:g}"
        (tw, th), _ = cv2.getTextSize(label, _FONT, 0.4, 1)
        cv2.putText(img, label, (u - tw // 2, h - bottom + 8 + th), _FONT, 0.4, axis, 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (w - right, h - bottom), axis, 1)

    for s, bgr in zip(kept, bgrs):
        u, v = px(x, s.y)
        ok = np.isfinite(v)
        # one polyline per run of drawable values; a lone point gets a dot
        runs = np.split(np.arange(len(x)), np.flatnonzero(np.diff(ok.astype(int))) + 1)
        for r in runs:
            if not ok[r[0]]:
                continue
            pts = np.round(np.stack([u[r], v[r]], 1) * 16).astype(np.int32)  # 4 fractional bits
            if len(pts) == 1:
                cv2.circle(img, tuple(pts[0]), 2 * 16, bgr, -1, cv2.LINE_AA, 4)
            else:
                cv2.polylines(img, [pts], False, bgr, s.width, cv2.LINE_AA, 4)
    for i, (label, bgr, lw) in enumerate(entries):
        ex, ey = w - right + 10, top + 10 + 16 * i
        if bgr is None:
            cv2.rectangle(img, (ex, ey - 5), (ex + 22, ey + 4), (234, 234, 234), -1)
        else:
            cv2.line(img, (ex, ey), (ex + 22, ey), bgr, max(lw, 1), cv2.LINE_AA)
        cv2.putText(img, _ascii(label), (ex + 28, ey + 4), _FONT, 0.38, axis, 1, cv2.LINE_AA)

    if title:
        cv2.putText(img, _ascii(title)[:110], (left, top - 10), _FONT, 0.42, (20, 20, 20), 1, cv2.LINE_AA)
    if x_label:
        (tw, _), _ = cv2.getTextSize(_ascii(x_label), _FONT, 0.42, 1)
        cv2.putText(img, _ascii(x_label), ((left + w - right - tw) // 2, h - 8), _FONT, 0.42, axis, 1, cv2.LINE_AA)
    if y_label:  # drawn on its own strip, then turned upright
        (tw, th), _ = cv2.getTextSize(_ascii(y_label), _FONT, 0.4, 1)
        strip = np.full((th + 8, h, 3), 255, np.uint8)
        cv2.putText(strip, _ascii(y_label)[:90], (max((h - tw) // 2, 2), th + 2), _FONT, 0.4, axis, 1, cv2.LINE_AA)
        img[:, 2:2 + strip.shape[0]] = np.minimum(img[:, 2:2 + strip.shape[0]], np.rot90(strip))
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise ValueError("could not encode the chart as PNG")
    return Chart(buf.tobytes(), [s.label for s in kept], 10.0 ** lo)
