"""docs/uncertainty.png: a report.html's 3-D view coloured by uncertainty, in headless Chromium.

    v2r register cases/p2ilf-deformed --out /tmp/reg
    python benchmarks/uncertainty_picture.py /tmp/reg/report.html docs/uncertainty.png

The clouds, frusta and the rigid seed are hidden and the liver is turned to show the seen side
(left, towards view0) and the unseen one (right) together.
"""

import shutil
import sys
from pathlib import Path

from playwright.sync_api import sync_playwright


def main():
    report, out = Path(sys.argv[1]), Path(sys.argv[2])
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                                                         "--no-sandbox"])
        try:
            page = b.new_page(viewport={"width": 1100, "height": 800})
            page.goto(report.resolve().as_uri(), wait_until="load", timeout=120_000)
            page.wait_for_selector("#v2r-scene canvas", timeout=120_000)
            page.locator("#v2r-scene g.updatemenu-button", has_text="colour by uncertainty").click()
            page.evaluate("""() => {
                const g = document.getElementById('v2r-scene');
                const idx = g.data.map((t, i) => (t.type === 'scatter3d' || i === 0) ? i : -1).filter(i => i >= 0);
                Plotly.restyle(g, {visible: 'legendonly'}, idx);
                Plotly.relayout(g, {'scene.camera.eye': {x: 1.9, y: -0.4, z: 0.3}, height: 560});
            }""")
            page.wait_for_timeout(1500)
            page.locator("div#v2r-scene.plotly-graph-div").screenshot(path=str(out))
        finally:
            b.close()


if __name__ == "__main__":
    main()
