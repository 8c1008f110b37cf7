"""The issue-12 accuracy figures from two ``v2r bench`` runs over the same cases: one with
``--init truth`` (the fit alone, started exactly at the true rigid pose) and one from each
pipeline's own rigid seed (with ``--bounds``).

    v2r bench CASES --init truth --pipeline rigid --pipeline tto ... --out bench-out/truth
    v2r bench CASES --bounds --pipeline rigid --pipeline tto ... --out bench-out/seed
    python -m benchmarks.accuracy bench-out/truth bench-out/seed

Prints, per pipeline: from the truth, the mean surface / target TRE as a ratio of the true
pose's and the cases worse than it by more than 0.5 mm; from the seed, the same against the
seed on the cases whose seed is sound (RRE < 10°), the gross seed failures repaired (final
RRE < 10°) and, of those not repaired, how many are flagged low-confidence; the flag judged on
the results (those ending ≥ 10° off that it misses, those under 10° that it doubts); the cases whose
seen surface ends worse than the true pose fits it by more than 0.5 mm (``tre_seen_mean_mm``
against the ``--init truth`` run's rigid row; from the seed on its sound cases), issue 34's
"do no harm" check; the whole error beside the fit's deformation's alone, carried by the true
pose (the rest is the pose's); and the mean TRE
over all cases against the aim (halfway from the true pose's TRE to the normal-only
information bound), and both from-seed means against the same bound with the pose fitted too
(``bound_posefree_normal``, the floor for a fit that starts from no pose). Lengths in mm.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

GROSS_DEG = 10.0
TOLERANCE_MM = 0.5


def rows(folder: Path) -> list[dict]:
    return json.loads((Path(folder) / "bench.json").read_text())["rows"]


def by(rows_: list[dict], pipeline: str) -> dict[str, dict]:
    return {r["case"]: r for r in rows_ if r["pipeline"] == pipeline and "error" not in r}


def target(r: dict):
    """A row's mean TRE at the subsurface targets (None for a case without them)."""
    return r.get("target_tre_mean_mm")


def _seen_worse(fit: dict, true_pose: dict) -> bool:
    """The fit's seen surface is worse than the true rigid pose's by more than the tolerance
    (False where either row lacks the seen TRE)."""
    a, b = fit.get("tre_seen_mean_mm"), true_pose.get("tre_seen_mean_mm")
    return a is not None and b is not None and a > b + TOLERANCE_MM


def mean(xs) -> float:
    xs = [x for x in xs if x is not None and np.isfinite(x)]
    return float(np.mean(xs)) if xs else float("nan")


def report(truth_dir: Path, seed_dir: Path) -> str:
    tr, sd = rows(truth_dir), rows(seed_dir)
    pipelines = [p for p in dict.fromkeys(r["pipeline"] for r in sd) if p not in ("rigid", "bound")]
    truth_pose, seed = by(tr, "rigid"), by(sd, "rigid")
    bounds = {r["case"]: r for r in sd if r["pipeline"] == "bound"}
    cases = sorted(set(truth_pose) & set(seed))
    sound = [c for c in cases if seed[c]["rre_deg"] < GROSS_DEG]
    gross = [c for c in cases if c not in sound]
    t_true = mean(truth_pose[c]["tre_mean_mm"] for c in cases)
    b_norm = mean(bounds[c]["bound_normal_tre_mean_mm"] for c in cases if c in bounds)
    aim = 0.5 * (t_true + b_norm)
    # the same bound with the pose fitted too: the floor from no pose (v2r.evaluation.bounds)
    free = {c: bounds[c].get("bound_posefree_normal_tre_mean_mm") for c in cases if c in bounds}
    b_free, b_free_sound = mean(free.get(c) for c in cases), mean(free.get(c) for c in sound)
    out = [f"{len(cases)} cases ({len(sound)} with a sound seed, {len(gross)} gross seed failures: "
           f"{', '.join(gross) or 'none'}). True rigid pose: surface TRE {t_true:.2f} mm, targets "
           f"{mean(target(truth_pose[c]) for c in cases):.2f} mm; seed (sound cases) "
           f"{mean(seed[c]['tre_mean_mm'] for c in sound):.2f} mm; normal-only bound {b_norm:.2f} mm at the true pose, "
           f"{b_free:.2f} mm with the pose free ({b_free_sound:.2f} mm on the sound cases); "
           f"aim (halfway) {aim:.2f} mm.", "",
           "| pipeline | from truth: TRE | / true pose | targets / true pose | worse > 0.5 mm | from seed (sound): TRE "
           "| / seed | targets / seed | worse > 0.5 mm | gross repaired | unrepaired flagged | results ≥ 10° off: unflagged "
           "| results < 10° off: flagged | all cases: TRE | "
           "targets | vs aim | sound vs pose-free bound | all vs pose-free bound | seen > true pose's + 0.5 mm: "
           "from truth | from seed (sound) |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for p in pipelines:
        ft, fs = by(tr, p), by(sd, p)
        ct = [c for c in cases if c in ft]
        cs = [c for c in sound if c in fs]
        tt = mean(ft[c]["tre_mean_mm"] for c in ct)
        ratio_t = tt / mean(truth_pose[c]["tre_mean_mm"] for c in ct)
        tgt_t = mean(target(ft[c]) for c in ct) / mean(target(truth_pose[c]) for c in ct)
        worse_t = sum(ft[c]["tre_mean_mm"] > truth_pose[c]["tre_mean_mm"] + TOLERANCE_MM for c in ct)
        ts = mean(fs[c]["tre_mean_mm"] for c in cs)
        ratio_s = ts / mean(seed[c]["tre_mean_mm"] for c in cs)
        tgt_s = mean(target(fs[c]) for c in cs) / mean(target(seed[c]) for c in cs)
        worse_s = sum(fs[c]["tre_mean_mm"] > seed[c]["tre_mean_mm"] + TOLERANCE_MM for c in cs)
        repaired = [c for c in gross if c in fs and fs[c]["rre_deg"] < GROSS_DEG]
        unrepaired = [c for c in gross if c in fs and c not in repaired]
        flagged = sum(bool(fs[c].get("low_confidence")) for c in unrepaired)
        # the flag judged on the results, whatever the seed was: a wrong result it misses, a right one it doubts
        wrong = [c for c in cases if c in fs and fs[c]["rre_deg"] >= GROSS_DEG]
        right = [c for c in cases if c in fs and c not in wrong]
        missed = sum(not fs[c].get("low_confidence") for c in wrong)
        doubted = sum(bool(fs[c].get("low_confidence")) for c in right)
        seen_t = sum(_seen_worse(ft[c], truth_pose[c]) for c in ct)
        seen_s = sum(_seen_worse(fs[c], truth_pose[c]) for c in cs)
        ta = mean(fs[c]["tre_mean_mm"] for c in cases if c in fs)
        tga = mean(target(fs[c]) for c in cases if c in fs)
        out.append(f"| {p} | {tt:.2f} | {ratio_t:.3f} | {tgt_t:.3f} | {worse_t}/{len(ct)} | {ts:.2f} | {ratio_s:.3f} | "
                   f"{tgt_s:.3f} | {worse_s}/{len(cs)} | {len(repaired)}/{len(gross)} | {flagged}/{len(unrepaired)} | "
                   f"{missed}/{len(wrong)} | {doubted}/{len(right)} | "
                   f"{ta:.2f} | {tga:.2f} | {ta - aim:+.2f} | {ts - b_free_sound:+.2f} | {ta - b_free:+.2f} | {seen_t}/{len(ct)} | {seen_s}/{len(cs)} |")
    out += ["", *pose_and_deformation(tr, sd, truth_pose, pipelines, sound), "", *by_class(tr, truth_pose, pipelines)]
    return "\n".join(out) + "\n"


def pose_and_deformation(tr: list[dict], sd: list[dict], truth_pose: dict, pipelines: list[str],
                         sound: list[str]) -> list[str]:
    """Per pipeline and start, the whole error against the true pose's, and the error of the
    fit's deformation alone carried by the true pose (``tre_at_true_pose_mean_mm``,
    ``target_tre_at_true_pose_mean_mm``): what is left between the two is the pose's. Empty
    for bench runs written before those columns."""
    if not any("tre_at_true_pose_mean_mm" in r for r in tr + sd):
        return []
    out = ["The pose's part and the deformation's (mean over the cases, / the true pose's; from the seed, "
           "sound cases):", "",
           "| pipeline | start | TRE | its deformation at the true pose | targets | its deformation's, at the true pose |",
           "|---|---|---|---|---|---|"]
    for p in pipelines:
        for start, fits, cases in (("truth", by(tr, p), truth_pose), ("seed", by(sd, p), sound)):
            cs = [c for c in cases if c in fits and c in truth_pose]
            ref = mean(truth_pose[c]["tre_mean_mm"] for c in cs)
            ref_t = mean(target(truth_pose[c]) for c in cs)
            cells = [mean(fits[c].get(k) for c in cs) / r for k, r in
                     (("tre_mean_mm", ref), ("tre_at_true_pose_mean_mm", ref),
                      ("target_tre_mean_mm", ref_t), ("target_tre_at_true_pose_mean_mm", ref_t))]
            out.append(f"| {p} | {start} | " + " | ".join(f"{x:.3f}" for x in cells) + " |")
    return out


def by_class(tr: list[dict], truth_pose: dict, pipelines: list[str]) -> list[str]:
    """From the truth, per deformation class (the case's ``deform``): the seen and unseen
    surface TRE of the true pose and of each fit, and the cases whose unseen part ends more
    than 0.5 mm worse than the true pose leaves it: where the elastic extrapolation does harm."""
    out = ["From the truth, by deformation class (seen / unseen surface TRE, mm; unseen worse: "
           "cases whose unseen part ends > 0.5 mm above the true pose's):", "",
           "| pipeline | class | n | true pose: seen | unseen | fit: seen | unseen | unseen worse |",
           "|---|---|---|---|---|---|---|---|"]
    for p in pipelines:
        ft = by(tr, p)
        for klass in sorted({truth_pose[c].get("deform") or "?" for c in ft if c in truth_pose}):
            cs = [c for c in ft if c in truth_pose and (truth_pose[c].get("deform") or "?") == klass]
            worse = [c for c in cs if (ft[c].get("tre_unseen_mean_mm") or 0.0)
                     > (truth_pose[c].get("tre_unseen_mean_mm") or 0.0) + TOLERANCE_MM]
            out.append(f"| {p} | {klass} | {len(cs)} | {mean(truth_pose[c].get('tre_seen_mean_mm') for c in cs):.2f} | "
                       f"{mean(truth_pose[c].get('tre_unseen_mean_mm') for c in cs):.2f} | "
                       f"{mean(ft[c].get('tre_seen_mean_mm') for c in cs):.2f} | "
                       f"{mean(ft[c].get('tre_unseen_mean_mm') for c in cs):.2f} | {len(worse)}/{len(cs)} |")
    return out


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python -m benchmarks.accuracy TRUTH_BENCH_DIR SEED_BENCH_DIR")
    print(report(Path(sys.argv[1]), Path(sys.argv[2])))
