"""Calibrate the uncertainty band of the distance-to-data map (v2r.geometry.confidence) on synthetic
cases with ground truth: per-vertex (and subsurface-target) error of a pipeline against the
distance to the data the fit used.

    python benchmarks/uncertainty.py CASE_DIR... [--pipeline tto] [--held-out N] [--raw DIR] [--md OUT.md]
                                     [--compare F,S,C]

Registers every case (``v2r.pipeline.register``, seed 0), maps its vertices and its
``gt/targets.ply`` through the volume deformation, takes each one's distance to data
(:func:`v2r.geometry.confidence.confidence_at`, world frame) and error (mm, against ``gt/``), then
fits the band, piecewise linear in d through fixed knots and never decreasing, as the 90th
percentile of the error (quantile regression, pinball loss, solved as a linear programme) on
all but the last ``--held-out`` cases, and reports per distance bin the counts, median and
p90 error, and how often the band covers the error, on the fitted and on the held-out cases.
How often the band v2r ships (:data:`v2r.geometry.confidence.CALIBRATION`) covers the error
is reported beside the fitted band's, on the fitted and held-out cases and on each set of
cases (the cases' parent folder); ``--compare F,S,C`` (repeatable) adds the line
``min(F + S · d, C)``.
Prints a markdown table (written to ``--md`` when given).
"""

from __future__ import annotations

import argparse
import datetime
import subprocess
import sys
from pathlib import Path

import numpy as np

BINS_MM = (0.0, 2.0, 5.0, 10.0, 20.0, 30.0, 50.0, np.inf)
QUANTILE = 0.9


def measure(case_dir: Path, pipeline: str) -> dict:
    """{distance, error, target_distance, target_error}: (N,) arrays, mm, of one case."""
    import torch

    torch.set_num_threads(1)
    from v2r.io.case import load_case
    from v2r.geometry.confidence import registration_confidence
    from v2r.nonrigid.deformation import VolumeDeformation
    from v2r.pipeline import load_pipeline, register

    case = load_case(case_dir)
    settings = load_pipeline(pipeline)
    reg = register(case, settings, 0)
    v, f = np.asarray(case.preop.vertices), np.asarray(case.preop.faces)
    gate = settings.elastic_icp.max_distance_mm
    out = {"low_confidence": np.array(reg.low_confidence),
           "distance": registration_confidence(case, reg, reg.warped_vertices, gate).distance_mm,
           "error": np.linalg.norm(reg.warped_vertices - case.gt.deformed, axis=1)}
    if case.gt.targets is not None:
        vd = VolumeDeformation.build(v, f, reg.transform, reg.displacement_at)
        pred = vd.apply(case.gt.targets)
        out["target_distance"] = registration_confidence(case, reg, pred, gate).distance_mm
        out["target_error"] = np.linalg.norm(pred - case.gt.targets_deformed, axis=1)
    return out


# the band's knots, mm (the last one is the 99th percentile of the distances, added per fit)
KNOTS_MM = (0.0, 2.0, 5.0, 10.0, 20.0, 30.0, 50.0, 80.0)


def knot_weights(d: np.ndarray, knots: np.ndarray) -> np.ndarray:
    """(N, K): column j is the band that is 1 at knot j and 0 at the others, read at d the way
    :class:`v2r.geometry.confidence.Calibration` reads every band, so the fitted values give
    the shipped band exactly."""
    from v2r.geometry.confidence import Calibration

    return np.column_stack([Calibration(tuple(knots), tuple(np.eye(len(knots))[j]), "").band(d)
                            for j in range(len(knots))])


def fit_band(d: np.ndarray, e: np.ndarray, knots: np.ndarray, q: float = QUANTILE) -> np.ndarray:
    """(K,) the band at ``knots`` (mm): the q-quantile regression of e on d, piecewise linear
    through the knots and never decreasing (the pinball loss, exactly, as a linear programme)."""
    import scipy.sparse as sp
    from scipy.optimize import linprog

    a = sp.csr_matrix(knot_weights(d, knots))
    n, k = a.shape
    cost = np.r_[np.zeros(k), np.full(n, q), np.full(n, 1 - q)] / n
    equal = sp.hstack([a, sp.eye(n), -sp.eye(n)]).tocsr()  # a b + over - under = e
    rising = sp.hstack([sp.diags([np.ones(k - 1), -np.ones(k - 1)], [0, 1], shape=(k - 1, k)),
                        sp.csr_matrix((k - 1, 2 * n))])  # b_j - b_(j+1) <= 0
    res = linprog(cost, A_ub=rising, b_ub=np.zeros(k - 1), A_eq=equal, b_eq=e, bounds=(0, None), method="highs")
    if res.status != 0:
        raise RuntimeError(f"the band's quantile regression did not solve: {res.message}")
    return res.x[:k]


def rows(d, e, band) -> list[str]:
    out = []
    for lo, hi in zip(BINS_MM[:-1], BINS_MM[1:]):
        k = (d >= lo) & (d < hi)
        if not k.any():
            continue
        label = f"{lo:g}-{hi:g}" if np.isfinite(hi) else f"≥ {lo:g}"
        out.append(f"| {label} | {int(k.sum())} | {np.median(e[k]):.2f} | {np.quantile(e[k], QUANTILE):.2f} | "
                   f"{np.median(band[k]):.2f} | {np.mean(e[k] <= band[k]):.0%} |")
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("cases", nargs="+", type=Path)
    ap.add_argument("--pipeline", default="tto")
    ap.add_argument("--held-out", type=int, default=2)
    ap.add_argument("--raw", type=Path, default=None, help="folder of per-case arrays (reused when present)")
    ap.add_argument("--md", type=Path, default=None)
    ap.add_argument("--compare", action="append", default=[], metavar="FLOOR,SLOPE,CAP",
                    help="also report how often this band (mm, mm/mm, mm) covers the error, beside the fitted one "
                         "(the band v2r ships before a recalibration)")
    a = ap.parse_args()
    per = {}
    for c in a.cases:
        cached = a.raw / f"{c.name}.npz" if a.raw else None
        if cached is not None and cached.exists():
            per[c.name] = dict(np.load(cached))
        else:
            per[c.name] = measure(c, a.pipeline)
            if cached is not None:
                cached.parent.mkdir(parents=True, exist_ok=True)
                np.savez(cached, **per[c.name])
        m = per[c.name]
        print(f"{c.name}: TRE mean {m['error'].mean():.2f} mm, distance median {np.median(m['distance']):.1f} mm",
              file=sys.stderr)
    # the band describes a sound pose: a result flagged low-confidence is wrong as a whole
    names = [n for n in per if not per[n]["low_confidence"]]
    flagged = [n for n in per if per[n]["low_confidence"]]
    fit_names, held = names[: len(names) - a.held_out], names[len(names) - a.held_out:]

    def pooled(ns, key):
        return np.concatenate([per[n][key] for n in ns if key in per[n]]) if ns else np.zeros(0)

    d, e = pooled(fit_names, "distance"), pooled(fit_names, "error")
    from scipy.stats import spearmanr

    from v2r.geometry.confidence import CALIBRATION, Calibration

    knots = np.r_[KNOTS_MM, round(float(np.quantile(d, 0.99)), 1)]
    values = fit_band(d, e, knots)
    band = Calibration(tuple(knots), tuple(values), "").band

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    lines = [f"# Uncertainty band of the distance-to-data map ({datetime.date.today().isoformat()}, commit {commit})",
             "", "```", "python benchmarks/uncertainty.py " + " ".join(str(c) for c in a.cases)
             + f" --pipeline {a.pipeline} --held-out {a.held_out}"
             + "".join(f" --compare {c}" for c in a.compare), "```", "",
             f"Pipeline `{a.pipeline}`, seed 0; fitted on {', '.join(fit_names)}; held out: {', '.join(held) or 'none'}; "
             f"left out as low-confidence results: {', '.join(flagged) or 'none'}.",
             "", "Per case: mean TRE, its Spearman correlation with the distance to data, the seen fraction "
             "(distance ≤ 2 mm).", "", "| case | vertices | TRE mean (mm) | Spearman ρ(d, error) | d ≤ 2 mm |",
             "|---|---|---|---|---|"]
    for n in per:
        m = per[n]
        role = " (held out)" if n in held else " (low confidence, left out)" if n in flagged else ""
        lines.append(f"| {n}{role} | {len(m['error'])} | {m['error'].mean():.2f} | "
                     f"{spearmanr(m['distance'], m['error']).statistic:.2f} | {np.mean(m['distance'] <= 2):.0%} |")
    lines += ["", f"Band: **uncertainty_mm through (d, band) = "
              + ", ".join(f"({k:g}, {b:.2f})" for k, b in zip(knots, values))
              + f"** mm, linear between the knots and constant beyond the last (the {QUANTILE:.0%} quantile "
              f"regression of the per-vertex error on d over {len(d)} vertices, never decreasing; the last knot is the "
              f"99th percentile of d, beyond which nothing was measured).", ""]
    head = ["| d (mm) | n | median error (mm) | p90 error (mm) | band (mm) | covered |", "|---|---|---|---|---|---|"]
    for title, ns, key in (("Surface vertices, fitted cases", fit_names, ""),
                           ("Surface vertices, held-out cases", held, ""),
                           ("Subsurface targets (gt/targets.ply), all cases not flagged", names, "target_"),
                           ("Surface vertices, the low-confidence results", flagged, "")):
        dd, ee = pooled(ns, key + "distance"), pooled(ns, key + "error")
        if len(dd):
            lines += [f"### {title}", "", *head, *rows(dd, ee, band(dd)),
                      f"| all | {len(dd)} | {np.median(ee):.2f} | {np.quantile(ee, QUANTILE):.2f} | "
                      f"{np.median(band(dd)):.2f} | {np.mean(ee <= band(dd)):.0%} |", ""]

    compared = [(f"min({c.replace(',', ' + ', 1).replace(',', ' d, ')})",
                 Calibration.from_json(dict(zip(("floor_mm", "slope", "cap_mm"), map(float, c.split(","))))).band)
                for c in a.compare] + [("shipped", CALIBRATION.band), ("fitted", band)]
    sets = {}  # each case folder's parent: one set of cases
    for c in a.cases:
        sets.setdefault(c.resolve().parent.name, []).append(c.name)
    groups = [("fitted", fit_names), ("held out", held)]
    groups += [(f"set {k}", [n for n in v if n in names]) for k, v in sets.items()] if len(sets) > 1 else []
    lines += ["### Covered by the band v2r ships, the lines compared and the fitted band", "",
              "Not flagged low-confidence; a set is the cases' folder.", "",
              "| cases, band | " + " | ".join(f"{lo:g}-{hi:g}" if np.isfinite(hi) else f"≥ {lo:g}"
                                             for lo, hi in zip(BINS_MM[:-1], BINS_MM[1:])) + " | all |",
              "|---|" + "---|" * len(BINS_MM)]
    for title, ns in groups:
        dd, ee = pooled(ns, "distance"), pooled(ns, "error")
        if not len(dd):
            continue
        for label, line in compared:
            bb = line(dd)
            cells = [f"{np.mean(ee[k] <= bb[k]):.0%}" if k.any() else "—"
                     for k in ((dd >= lo) & (dd < hi) for lo, hi in zip(BINS_MM[:-1], BINS_MM[1:]))]
            lines.append(f"| {title}, {label} | " + " | ".join(cells) + f" | {np.mean(ee <= bb):.0%} |")
    lines.append("")
    text = "\n".join(lines)
    print(text)
    if a.md:
        a.md.write_text(text + "\n")


if __name__ == "__main__":
    main()
