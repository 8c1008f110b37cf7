# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Amortized Vis2Reg vs test-time optimisation
#
# This notebook (a jupytext percent script, shipped executed beside it as
# `amortized_vs_tto.ipynb`: open either in Jupyter, or run `python notebooks/amortized_vs_tto.py`;
# `pip install -e ".[notebook]"`) registers the shipped example cases with the three methods
# of `v2r compare`:
#
# - **tto**: the default pipeline: the FPFH rigid seed, then the per-case optimisation;
# - **amortized**: the trained network, one forward pass (its matches seed PROSAC + ICP,
#   its field warps the liver);
# - **amortized+tto**: the network's output as the start of the TTO (the tto pipeline's
#   rigid warm-up and elastic ICP, from the network's pose and field).
#
# It shows the comparison table, the box plots, time against accuracy, and the overlays
# of each method on one case. Dice is reported beside TRE/RRE: Dice alone hides gross
# errors. Environment variables (used by the test that keeps this notebook from rotting):
# `V2R_NB_CASES` (a case or a folder of cases, default `cases/`), `V2R_NB_METHODS`
# (comma-separated), `V2R_NB_OUT` (default `notebooks/out/`), `V2R_NB_ISOLATE` (1: one
# process per run, honest timings; 0: all in this process).

# %%
import os
from pathlib import Path

import matplotlib

try:
    get_ipython  # noqa: B018, F821 -- defined inside Jupyter only
except NameError:
    matplotlib.use("Agg")  # run as a script: figures are saved, no windows open
import matplotlib.pyplot as plt

# the repository: this file's folder's parent, or in Jupyter the parent of notebooks/
ROOT = Path(__file__).resolve().parents[1] if "__file__" in globals() else Path.cwd().resolve().parent
CASES = Path(os.environ.get("V2R_NB_CASES", ROOT / "cases"))
METHODS = tuple(os.environ.get("V2R_NB_METHODS", "tto,amortized,amortized+tto").split(","))
OUT = Path(os.environ.get("V2R_NB_OUT", ROOT / "notebooks" / "out"))
ISOLATE = os.environ.get("V2R_NB_ISOLATE", "1") == "1"


def shown(p: Path) -> str:
    """A path as printed: relative to the repository where it lies inside it."""
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)


print(f"cases: {shown(CASES)}\nmethods: {METHODS}\noutputs: {shown(OUT)}")

# %% [markdown]
# ## The comparison
# `v2r compare CASES_DIR`, as a user types it: every method on every case, each run in a fresh
# process (its own seconds and peak memory). A command of its own, not `v2r.evaluation.compare.compare`
# called here: its fresh processes are spawned, and a spawned process imports the script that
# started it, which here would be this notebook, run again in every one of them.

# %%
import subprocess
import sys

command = [sys.executable, "-m", "v2r", "compare", str(CASES), "--out", str(OUT / "compare"), "--overwrite",
           "--methods", ",".join(METHODS), "--threads", "1", "--quiet"] + ([] if ISOLATE else ["--no-isolate"])
run = subprocess.run(command, capture_output=True, text=True)
if run.returncode:
    raise RuntimeError(f"v2r compare failed:\n{run.stderr[-3000:]}")
print((OUT / "compare" / "table.md").read_text())

# %% [markdown]
# ## Box plots and time vs accuracy

# %%
for name in ("boxplots.png", "time_vs_accuracy.png"):
    img = plt.imread(OUT / "compare" / name)
    fig, ax = plt.subplots(figsize=(12, 12 * img.shape[0] / img.shape[1]))
    ax.imshow(img)
    ax.axis("off")
    ax.set_title(name)
    plt.show()

# %% [markdown]
# ## Overlays
# Each method's registered mesh (blue) over the first view of the first case, the mask's
# contour in orange; Dice and TRE in the title.

# %%
from v2r.io.case import load_case
from v2r.evaluation.bench import find_cases
from v2r.evaluation.metrics import evaluate
from v2r.pipeline import load_pipeline, pipeline_for_mode, register
from v2r.outputs.report import overlay, png_bytes

case_dir = find_cases(CASES)[0]
case = load_case(case_dir)
faces = case.preop.faces
panels = []
for method in METHODS:  # each method is its shipped pipeline: tto, amortized, amortized-tto
    reg = register(case, load_pipeline(pipeline_for_mode(method)), 0)
    warped, transform = reg.warped_vertices, reg.transform
    m = evaluate(case, warped, transform)
    img = overlay(case.views[0], warped, faces, m["dice_per_view"][0])
    (OUT / f"overlay_{method}.png").write_bytes(png_bytes(img))
    tre = m.get("tre_mean_mm")
    panels.append((method, img, m["dice"], tre, m.get("rre_deg")))

fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 3.6), squeeze=False)
for ax, (method, img, d, tre, rre) in zip(axes[0], panels):
    ax.imshow(img)
    ax.axis("off")
    gt = "" if tre is None else f", TRE {tre:.1f} mm, RRE {rre:.2f}°"
    ax.set_title(f"{method}: Dice {d:.3f}{gt}", fontsize=9)
fig.tight_layout()
fig.savefig(OUT / "overlays.png", dpi=100)
plt.show()
print(f"overlays: {shown(OUT / 'overlays.png')}")
