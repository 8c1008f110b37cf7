"""report.html in a real browser (Debian's headless Chromium driven by playwright), and the
plots of v2r register / bench / compare."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import artifact_dir

CHROMIUM = ("chromium", "chromium-browser")


def _browser():
    """playwright and the system Chromium, or a failure that says what to install (never a skip)."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("playwright is missing: pip install -e '.[test]'")
    exe = next((shutil.which(c) for c in CHROMIUM if shutil.which(c)), None)
    if exe is None:
        pytest.fail("Chromium is missing: apt-get install -y chromium (the report.html test needs a real browser)")
    return sync_playwright, exe


def _open(page_url: str, screenshot: Path, then=None):
    """Load a page offline; returns (console errors, requests leaving the machine, facts, what
    ``then(page)`` returned, in the same browser session)."""
    sync_playwright, exe = _browser()
    errors, remote = [], []
    with sync_playwright() as p:
        # SwiftShader: WebGL in software, as on a machine without a GPU.
        browser = p.chromium.launch(executable_path=exe, args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                                                               "--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 1500})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))

            def route(r):
                if r.request.url.startswith(("file:", "data:", "blob:")):
                    return r.continue_()
                remote.append(r.request.url)
                return r.abort()
            page.route("**/*", route)
            page.goto(page_url, wait_until="load", timeout=120_000)
            page.wait_for_selector("#v2r-scene canvas", timeout=120_000)
            page.wait_for_timeout(1000)
            facts = page.evaluate("""() => {
                const c = document.querySelector('#v2r-scene canvas');
                const gl = c.getContext('webgl') || c.getContext('webgl2');
                return {width: c.width, height: c.height, webgl: !!gl,
                        metrics: document.querySelectorAll('#metrics tr').length,
                        metricsText: document.querySelector('#metrics').innerText,
                        overlays: document.querySelectorAll('.overlays img').length,
                        tre: !!document.querySelector('#v2r-tre canvas'),
                        loss: document.querySelectorAll('#v2r-loss .scatterlayer .trace').length};
            }""")
            page.screenshot(path=str(screenshot))
            page.locator("div#v2r-scene.plotly-graph-div").screenshot(path=str(screenshot.with_name(
                screenshot.stem + "-scene.png")))
            more = then(page) if then is not None else None
        finally:
            browser.close()
    return errors, remote, facts, more


def _colourings(page) -> dict:
    """The scene's colourings switched in turn: what each shows, and a screenshot of one."""
    out = {"first": show_colouring(page, "|Δ|"), "uncertainty": show_colouring(page, "uncertainty")}
    shot = artifact_dir() / "report-uncertainty.png"
    page.locator("div#v2r-scene.plotly-graph-div").screenshot(path=str(shot))
    out["distance"] = show_colouring(page, "distance to data")
    out["shot"] = shot
    return out


@pytest.mark.slow  # headless Chromium: ~18 s on 2 cores; one session for both checks
def test_report_html_loads_offline_draws_webgl_and_colours_by_distance_and_uncertainty(tto_result_dir):
    import cv2

    text = (tto_result_dir / "report.html").read_text()
    assert 'id="distance-to-data"' in text and "within 5 mm" in text
    shot = artifact_dir() / "report.png"
    errors, remote, facts, colours = _open((tto_result_dir / "report.html").resolve().as_uri(), shot, _colourings)
    assert errors == [] and remote == []
    assert facts["webgl"] and facts["width"] > 300 and facts["height"] > 300 and facts["tre"]
    assert facts["metrics"] > 10 and "TRE mean" in facts["metricsText"] and "Dice" in facts["metricsText"]
    assert facts["overlays"] == 3
    from v2r.outputs.plot import loss_series

    curve = json.loads((tto_result_dir / "result.json").read_text())["extra"]["tto"]["loss_curve"]
    assert facts["loss"] == len(loss_series(curve).series) >= 2  # the loss terms, one line each
    # The scene is drawn: the liver's many shades, not a blank canvas.
    scene = cv2.imread(str(shot.with_name("report-scene.png")))
    assert scene is not None and len(np.unique(scene.reshape(-1, 3) // 8, axis=0)) > 200
    # the colourings: |Δ|, then the uncertainty and the distance to data, each with its mm colour bar
    first, shown, distance = colours["first"], colours["uncertainty"], colours["distance"]
    assert first["visible"] == ["registered liver (warped.ply), |Δ|"] and first["bars"] == ["|Δ| (mm)"]
    assert shown["visible"] == ["registered liver (warped.ply), uncertainty"] and shown["bars"] == ["uncertainty (mm)"]
    assert distance["bars"] == ["distance to data (mm)"]
    scene = cv2.imread(str(colours["shot"]))
    assert scene is not None and len(np.unique(scene.reshape(-1, 3) // 8, axis=0)) > 200


def test_report_is_self_contained(tto_result_dir):
    text = (tto_result_dir / "report.html").read_text()
    body = text.split("<body>")[1]
    assert "<script src=" not in text and "<link" not in text and "<iframe" not in body
    assert body.count('src="data:image/png;base64,') == 3
    r = json.loads((tto_result_dir / "result.json").read_text())
    for name in r["files"]:
        assert f'href="{name}"' in text


def test_loss_plot_leaves_out_zero_terms_and_the_floor(tmp_path):
    from v2r.outputs.report import plot_loss

    curve = [{"iteration": i, "phase": "rigid" if i < 5 else "joint", "total": 2.0 - 0.01 * i, "l3d": 1.0,
              "sil": 0.5, "def": 0.0 if i < 5 else 1e-14 if i == 5 else 1e-3 * i, "vis": 0.0, "topo": 4e-14}
             for i in range(30)]
    drawn, low, png = plot_loss(tmp_path / "loss.png", curve, "t")
    assert "vis" not in drawn and "topo" not in drawn and {"total", "l3d", "sil", "def"} <= set(drawn)
    assert low > 1e-5 and (tmp_path / "loss.png").read_bytes() == png and len(png) > 1000


def test_log_chart_draws_the_positive_values_and_omits_empty_series():
    import cv2

    from v2r.outputs.plot import Series, log_chart

    x = np.arange(10)
    y = np.where(x == 4, np.nan, 10.0 ** -x)  # a gap, and eleven decades down to 1e-9
    chart = log_chart(x, [Series(y, "falls", 2), Series(np.zeros(10), "zero"), Series(-np.ones(10), "negative")],
                      "t \u2014 \u00e9", "x", "y", shade=(-0.5, 2.5), shade_label="warm-up", size=(400, 300))
    img = cv2.imdecode(np.frombuffer(chart.png, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (300, 400, 3)
    assert chart.labels == ["falls"] and chart.y_min == 1e-9
    # the curve's colour (tab10 blue, BGR) is on the canvas
    assert (np.abs(img.astype(int) - (180, 119, 31)).sum(-1) < 30).sum() > 50


@pytest.mark.slow
def test_compare_boxes_only_the_metrics_some_case_has(tmp_path):
    from v2r.evaluation.compare import plot_boxes

    rows = [{"method": m, "dice": d, "chamfer_sym_visible_mm": 1.0 + d, "seconds": 2.0, "peak_rss_mb": 500.0}
            for m, d in (("tto", 0.98), ("amortized", 0.95))]
    drawn = plot_boxes(rows, ("tto", "amortized"), tmp_path / "b.png")
    assert drawn == ["dice", "chamfer_sym_visible_mm", "seconds", "peak_rss_mb"]
    rows[0] |= {"tre_mean_mm": 5.0, "rre_deg": 2.0}
    assert "tre_mean_mm" in plot_boxes(rows, ("tto", "amortized"), tmp_path / "c.png")


@pytest.mark.slow
def test_bench_index_links_reports_and_draws_tre_against_seen(small_case_dir, tmp_path):
    from typer.testing import CliRunner

    from v2r.cli.app import app

    out = tmp_path / "b"
    res = CliRunner().invoke(app, ["bench", str(small_case_dir), "--pipeline", "rigid", "--out", str(out)])
    assert res.exit_code == 0, res.output
    index = (out / "index.html").read_text()
    rel = f"cases/{small_case_dir.name}/rigid/report.html"
    assert f'href="{rel}"' in index and (out / rel).is_file() and (out / "plotly.min.js").is_file()
    assert 'src="tre_vs_seen.png"' in index and (out / "tre_vs_seen.png").stat().st_size > 1000
    assert '<script src="../../../plotly.min.js">' in (out / rel).read_text()
    assert json.loads((out / "bench.json").read_text())["rows"][0]["report"] == rel
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging left behind


def show_colouring(page, label: str) -> dict:
    """Click the 3-D view's "colour by LABEL" button; what the scene shows then (visible mesh
    traces' names, colour bar titles)."""
    page.locator("#v2r-scene g.updatemenu-button", has_text=f"colour by {label}").click()
    page.wait_for_timeout(800)
    return page.evaluate("""() => {
        const g = document.getElementById('v2r-scene');
        return {visible: g.data.filter(t => t.type === 'mesh3d' && t.visible !== false && t.intensity)
                               .map(t => t.name),
                bars: Array.from(g.querySelectorAll('.colorbar .cbtitle')).map(e => e.textContent)};
    }""")
