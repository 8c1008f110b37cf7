"""The issue-12 sweep of elastic ICP's pose prior: each case's seed and TTO run once per
start, then elastic ICP variants on that cache (about 1 s each instead of a whole bench run).

    python -m benchmarks.elastic_pose stage CASES --out CACHE [--tto iters=0] [--limit 20]
    python -m benchmarks.elastic_pose eval CACHE CASES --out sweep.csv 'free:pose=prior,pose_prior_deg=0,pose_prior_mm=0' ...
    python -m benchmarks.elastic_pose summary sweep.csv
    python -m benchmarks.elastic_pose information CACHE CASES [--start seed]
    python -m benchmarks.elastic_pose search CACHE CASES --out search.csv [--deg 3,6] [--rounds 2]
    python -m benchmarks.elastic_pose search-summary search.csv ...

stage: per case and start ("truth": exactly gt/transform.json; "seed": the default pipeline's
rigid seed), the start the default's candidate ranking chooses and the TTO from it (the
default's TTO settings (v2r.tto.TTOSettings) with ``--tto key=value,...`` changed), pickled. eval: a variant is
``NAME:key=value,...`` of ``[elastic_icp]`` settings over the default's, plus ``from=tto|start|seed``
(the pose elastic ICP starts from; default tto), ``anchor=start|tto`` (the prior's centre;
default start) and ``depth=fit|ones|relative|half|oracle`` (:func:`depth_variant`; default
fit); ``iters=0`` scores the pose it would start from, undeformed. The variant
``rigid0:iters=0,from=seed`` is the reference the summary needs (the seed, or the true pose).
information: how well the clouds pin the pose where the default's elastic ICP ends
(:func:`v2r.nonrigid.elastic_icp.pose_information`), per case: the rotations that raise the mean
squared residual by 1 mm², the liver held and re-deformed, beside the pose's true error.
search: whether more of the data than the default uses would move the pose nearer the truth,
from the seed's start: (a) turned starts (±deg about view0's axes through the posed centroid,
no ICP), each given the warm-up and elastic ICP (prior centred on it), and one of them chosen
by a rule (the lowest warm-up loss; the silhouette mismatch of the *deformed* result, mask
pixels it misses plus pixels it covers outside the mask, over the mask's; the clouds' final
RMS; the oracle's lowest TRE); (b) ``--rounds`` alternations from both starts: the warm-up
again on the deformed shape (``fit_tto``'s ``initial_displacement``), then elastic ICP from
its pose and depth. Prints the rules' ratios; the per-start rows go to ``--out``
(search-summary: the same table from such files, e.g. of caches split across processes).
summary: the issue's ratios per variant, as ``benchmarks/accuracy.py`` prints them for bench
runs (sound seed: RRE < 10°). One thread; lengths in mm, angles in degrees.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import pickle
import sys
from pathlib import Path

import numpy as np

from .accuracy import GROSS_DEG, TOLERANCE_MM

REFERENCE = "rigid0"


def _metric_anchor(case, pose, anchor):
    """The prior's centre as the pipeline gives it: for a metric fit (``pose`` at scale 1),
    the similarity ``anchor`` made metric (v2r.rigid.seed.metric_pose), as the TTO's start is."""
    from v2r.rigid.seed import metric_pose

    return metric_pose(case, anchor) if pose.scale == 1.0 else anchor


def _typed(settings, text: str) -> dict:
    """``key=value,...`` -> fields of the dataclass ``settings``, typed as its own."""
    kw = dict(kv.split("=", 1) for kv in text.split(",") if kv)
    return {k: type(getattr(settings, k))(v) for k, v in kw.items()}


def stage(cases: list[Path], out: Path, tto_changes: str) -> None:
    import torch

    from v2r.io.case import load_case
    from v2r.pipeline import load_pipeline
    from v2r.rigid import rigid_seed
    from v2r.rigid.seed import seed_from
    from v2r.tto.start import choose_start, fit_from

    torch.set_num_threads(1)
    s = load_pipeline("tto")
    s = dataclasses.replace(s, tto=dataclasses.replace(s.tto, **_typed(s.tto, tto_changes)))
    out.mkdir(parents=True, exist_ok=True)
    for cdir in cases:
        case = load_case(cdir)
        for kind in ("truth", "seed"):
            f = out / f"{cdir.name}-{kind}.pkl"
            if f.exists():
                continue
            s0 = (seed_from(case, case.gt.transform, s.rigid, refine=False, method="truth") if kind == "truth"
                  else rigid_seed(case, s.rigid, 0))
            start = choose_start(case, s0, s.tto, 0, rigid=s.rigid)
            r = fit_from(case, start, s.tto, 0)
            rec = dict(case=cdir.name, start_kind=kind, seed=s0.transform, start=start.pose, tto=r.transform,
                       depth=r.depth_corrections)
            f.write_bytes(pickle.dumps(rec))
            print(cdir.name, kind, flush=True)


def evaluate(cache: Path, cases_dir: Path, out: Path, variants: list[str]) -> None:
    from v2r.io.case import load_case
    from v2r.nonrigid.elastic_icp import elastic_icp
    from v2r.pipeline import load_pipeline
    from v2r.geometry.transform import rotation_angle_deg

    base = load_pipeline("tto").elastic_icp
    rows = []
    for f in sorted(cache.glob("*.pkl")):
        rec = pickle.loads(f.read_bytes())
        case = load_case(cases_dir / rec["case"])
        x, gt = np.asarray(case.preop.vertices, dtype=np.float64), case.gt
        for v in variants:
            name, _, rest = v.partition(":")
            kw = dict(kv.split("=", 1) for kv in rest.split(",") if kv)
            pose0, anchor = rec[kw.pop("from", "tto")], rec[kw.pop("anchor", "start")]
            depth = depth_variant(kw.pop("depth", "fit"), rec["depth"], case, cases_dir / rec["case"])
            s = dataclasses.replace(base, **_typed(base, ",".join(f"{k}={x_}" for k, x_ in kw.items())))
            if s.iters == 0:
                pose, warped, targets = pose0, pose0.apply(x), pose0.apply(gt.targets)
            else:
                e = elastic_icp(case, pose0, s, depth, 0, anchor=_metric_anchor(case, pose0, anchor))
                pose, warped = e.transform, e.warped
                targets = pose.apply(gt.targets + e.displacement_at(gt.targets))
            c = x.mean(0)
            rows.append(dict(case=rec["case"], start=rec["start_kind"], variant=name,
                             tre=float(np.linalg.norm(warped - gt.deformed, axis=1).mean()),
                             ttre=float(np.linalg.norm(targets - gt.targets_deformed, axis=1).mean()),
                             rre=float(rotation_angle_deg(pose.rotation, gt.transform.rotation)),
                             rte=float(np.linalg.norm(pose.apply(c[None]) - gt.transform.apply(c[None])))))
            print(*list(rows[-1].values()), flush=True)
    with open(out, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def information(cache: Path, cases_dir: Path, start: str) -> None:
    from v2r.io.case import load_case
    from v2r.nonrigid.elastic_icp import elastic_icp, pose_information
    from v2r.pipeline import load_pipeline
    from v2r.geometry.transform import rotation_angle_deg

    s = load_pipeline("tto").elastic_icp
    print("| case | RRE ° | TRE mm | residual RMS mm | held: rotation for +1 mm² (°, loosest first) "
          "| re-deformed: the same |\n|---|---|---|---|---|---|")
    for f in sorted(cache.glob(f"*-{start}.pkl")):
        rec = pickle.loads(f.read_bytes())
        case = load_case(cases_dir / rec["case"])
        e = elastic_icp(case, rec["tto"], s, rec["depth"], 0, anchor=_metric_anchor(case, rec["tto"], rec["start"]))
        info = pose_information(case, e, s, rec["depth"], 0)
        tre = float(np.linalg.norm(e.warped - case.gt.deformed, axis=1).mean())
        rre = float(rotation_angle_deg(e.transform.rotation, case.gt.transform.rotation))
        held, free = info.rotation_tolerance_deg(False), info.rotation_tolerance_deg(True)
        print(f"| {rec['case']} | {rre:.1f} | {tre:.2f} | {e.rms_mm[-1]:.2f} | {' / '.join(f'{x:.1f}' for x in held)} "
              f"| {' / '.join(f'{x:.0f}' for x in free)} |", flush=True)


def _mismatch(case, warped: np.ndarray) -> float:
    """Silhouette mismatch of a world-frame mesh: mask pixels it misses plus pixels it covers
    outside the mask, over the mask's pixels, ignored pixels skipped, all views."""
    from v2r.evaluation.metrics import silhouette

    f = np.asarray(case.preop.faces)
    bad = total = 0
    for v in case.views:
        valid = np.ones_like(v.mask, bool) if v.valid is None else v.valid
        sil, m = silhouette(warped, f, v.camera) & valid, v.mask & valid
        bad += int((sil ^ m).sum())
        total += int(m.sum())
    return bad / max(total, 1)


def search(cache: Path, cases_dir: Path, out: Path, degs: list[float], rounds: int) -> str:
    import torch

    from v2r.io.case import load_case
    from v2r.nonrigid.elastic_icp import elastic_icp
    from v2r.pipeline import load_pipeline
    from v2r.geometry.transform import rotation_angle_deg
    from v2r.geometry.transform import turned_about
    from v2r.tto.fit import fit_tto

    torch.set_num_threads(1)
    s = load_pipeline("tto")
    probe = dataclasses.replace(s.tto, iters=0)
    rows = []
    for f in sorted(cache.glob("*.pkl")):
        rec = pickle.loads(f.read_bytes())
        case = load_case(cases_dir / rec["case"])
        gt, x = case.gt, np.asarray(case.preop.vertices, dtype=np.float64)

        def row(kind, deg, loss, e):
            rows.append(dict(case=rec["case"], start=rec["start_kind"], kind=kind, deg=deg, loss=loss,
                             mismatch=_mismatch(case, e.warped), rms=e.rms_mm[-1],
                             rre=float(rotation_angle_deg(e.transform.rotation, gt.transform.rotation)),
                             tre=float(np.linalg.norm(e.warped - gt.deformed, axis=1).mean())))
            print(*rows[-1].values(), flush=True)

        def fit(pose, anchor, initial_displacement=None):
            """The warm-up from ``pose``, then elastic ICP from its pose and depth (the prior
            centred on ``anchor``): (the warm-up's lowest loss, the elastic ICP result)."""
            w = fit_tto(case, pose, probe, 0, initial_displacement=initial_displacement)
            e = elastic_icp(case, w.transform, s.elastic_icp, w.depth_corrections, 0,
                            anchor=_metric_anchor(case, w.transform, anchor))
            return min(c["total"] for c in w.curve), e

        loss, e = fit(rec["start"], rec["start"])  # the cached warm-up again, for its loss
        row("start", 0.0, loss, e)
        for k in range(rounds):
            _, e = fit(e.transform, rec["start"], e.displacement_at)
            row(f"round{k + 1}", 0.0, float("nan"), e)
        if rec["start_kind"] != "seed":
            continue
        centre = x.mean(0)
        for deg in degs:
            for axis in np.eye(3):
                for sign in (-1.0, 1.0):
                    pose = turned_about(rec["start"], axis * np.radians(deg) * sign, centre)
                    row("turn", deg, *fit(pose, pose))
    with open(out, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return search_summary(rows)


def search_summary(rows: list[dict]) -> str:
    """The search's rules, × the start's TRE (the default), from the seed on the sound seeds."""
    by = {}
    for r in rows:
        by.setdefault((r["case"], r["start"]), []).append({k: (float(v) if k not in ("case", "start", "kind") else v)
                                                           for k, v in r.items()})
    seeds = {c: rs for (c, st), rs in by.items() if st == "seed"}
    sound = [c for c, rs in seeds.items() if rs[0]["rre"] < GROSS_DEG]
    start = {c: rs[0] for c, rs in seeds.items()}
    turns = {c: [start[c]] + [r for r in rs if r["kind"] == "turn"] for c, rs in seeds.items()}
    rules = {"the start alone (the default)": lambda rs: rs[0],
             "the lowest warm-up loss": lambda rs: min(rs, key=lambda r: r["loss"]),
             "the least silhouette mismatch": lambda rs: min(rs, key=lambda r: r["mismatch"]),
             "the lowest cloud RMS": lambda rs: min(rs, key=lambda r: r["rms"]),
             "oracle (the lowest TRE)": lambda rs: min(rs, key=lambda r: r["tre"])}
    ref = np.mean([start[c]["tre"] for c in sound])
    out = ["| rule | from seed (sound): TRE / the start's | worse than the start > 0.5 mm | all from seed: TRE |",
           "|---|---|---|---|"]
    for name, rule in rules.items():
        pick = {c: rule(turns[c]) for c in seeds}
        out.append(f"| {name} | {np.mean([pick[c]['tre'] for c in sound]) / ref:.3f} | "
                   f"{sum(pick[c]['tre'] > start[c]['tre'] + TOLERANCE_MM for c in seeds)}/{len(seeds)} | "
                   f"{np.mean([pick[c]['tre'] for c in seeds]):.2f} |")
    for k in sorted({r["kind"] for r in rows if r["kind"].startswith("round")}):
        for st in ("truth", "seed"):
            cs = [c for (c, s_) in by if s_ == st and (st == "truth" or c in sound)]
            ratio = np.mean([next(r["tre"] for r in by[(c, st)] if r["kind"] == k) for c in cs]) / \
                np.mean([by[(c, st)][0]["tre"] for c in cs])
            out.append(f"| {k} from the {st}{' (sound)' if st == 'seed' else ''} | {ratio:.3f} | | |")
    return "\n".join(out)


def depth_variant(kind: str, fit: list[dict], case, case_dir: Path) -> list[dict]:
    """The per-view depth corrections elastic ICP gets: "fit" (the warm-up's), "ones" (the
    depth as measured), "relative" (the warm-up's scales over their geometric mean), "half"
    (the warm-up's scales halfway to 1) or "oracle" (the synthetic depth error of
    case.json's ``synth.depth_noise`` divided out, to first order in the tilts)."""
    import json

    if kind == "fit":
        return fit
    if kind == "ones":
        return [{"scale": 1.0, "tilt_x": 0.0, "tilt_y": 0.0} for _ in fit]
    if kind == "relative":
        g = float(np.exp(np.mean([np.log(d["scale"]) for d in fit])))
        return [{**d, "scale": d["scale"] / g} for d in fit]
    if kind == "half":
        return [{**d, "scale": 0.5 * (d["scale"] + 1.0)} for d in fit]
    if kind != "oracle":
        raise ValueError(f"depth={kind!r}: one of fit, ones, relative, half, oracle")
    out = []
    noise = json.loads((case_dir / "case.json").read_text())["synth"]["depth_noise"]
    for v, n in zip(case.views, noise):
        c = v.camera
        # the synthetic factor, scale + tilt_u u' + tilt_v v' with u', v' in [-1, 1], written
        # in the slopes x/z, y/z that elastic ICP's corrections use, and inverted
        f0 = n["scale"] + n["tilt_u"] * (2 * c.cx / (c.width - 1) - 1) + n["tilt_v"] * (2 * c.cy / (c.height - 1) - 1)
        bx, by = n["tilt_u"] * 2 * c.fx / (c.width - 1), n["tilt_v"] * 2 * c.fy / (c.height - 1)
        out.append({"scale": 1.0 / f0, "tilt_x": -bx / f0 ** 2, "tilt_y": -by / f0 ** 2})
    return out


def summary(paths: list[Path]) -> str:
    rows = [r for p in paths for r in csv.DictReader(open(p))]
    get = {(r["case"], r["start"], r["variant"]): {k: float(r[k]) for k in ("tre", "ttre", "rre")} for r in rows}
    cases = sorted({r["case"] for r in rows})

    def ratio(v, start, cs, key):
        return np.mean([get[(c, start, v)][key] for c in cs]) / np.mean([get[(c, start, REFERENCE)][key] for c in cs])

    def worse(v, start, cs):
        return sum(get[(c, start, v)]["tre"] > get[(c, start, REFERENCE)]["tre"] + TOLERANCE_MM for c in cs)

    out = ["| variant | from truth: TRE / true pose | targets | worse > 0.5 mm | from seed (sound): TRE / seed "
           "| targets | worse > 0.5 mm | gross repaired | all from seed: TRE |", "|---" * 9 + "|"]
    for v in dict.fromkeys(r["variant"] for r in rows):
        if v == REFERENCE:
            continue
        tc = [c for c in cases if (c, "truth", v) in get]
        sc = [c for c in cases if (c, "seed", v) in get]
        sound = [c for c in sc if get[(c, "seed", REFERENCE)]["rre"] < GROSS_DEG]
        gross = [c for c in sc if c not in sound]
        rep = sum(get[(c, "seed", v)]["rre"] < GROSS_DEG for c in gross)
        out.append(f"| {v} | {ratio(v, 'truth', tc, 'tre'):.3f} | {ratio(v, 'truth', tc, 'ttre'):.3f} | "
                   f"{worse(v, 'truth', tc)}/{len(tc)} | {ratio(v, 'seed', sound, 'tre'):.3f} | "
                   f"{ratio(v, 'seed', sound, 'ttre'):.3f} | {worse(v, 'seed', sound)}/{len(sound)} | "
                   f"{rep}/{len(gross)} | {np.mean([get[(c, 'seed', v)]['tre'] for c in sc]):.2f} |")
    return "\n".join(out)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("stage")
    a.add_argument("cases")
    a.add_argument("--out", required=True)
    a.add_argument("--tto", default="", help="changes to the default's TTO settings (v2r.tto.TTOSettings fields), key=value,...")
    a.add_argument("--limit", type=int, default=20)
    b = sub.add_parser("eval")
    b.add_argument("cache")
    b.add_argument("cases")
    b.add_argument("--out", required=True)
    b.add_argument("variants", nargs="+")
    d = sub.add_parser("information")
    d.add_argument("cache")
    d.add_argument("cases")
    d.add_argument("--start", choices=("seed", "truth"), default="seed")
    e = sub.add_parser("search")
    e.add_argument("cache")
    e.add_argument("cases")
    e.add_argument("--out", required=True)
    e.add_argument("--deg", default="3,6", help="turns of the start, degrees")
    e.add_argument("--rounds", type=int, default=2)
    g = sub.add_parser("search-summary")
    g.add_argument("csv", nargs="+")
    c = sub.add_parser("summary")
    c.add_argument("csv", nargs="+")
    args = ap.parse_args(argv)
    if args.cmd == "stage":
        cases = sorted(p for p in Path(args.cases).iterdir() if (p / "case.json").exists())[: args.limit]
        stage(cases, Path(args.out), args.tto)
    elif args.cmd == "eval":
        evaluate(Path(args.cache), Path(args.cases), Path(args.out), args.variants)
    elif args.cmd == "search":
        print(search(Path(args.cache), Path(args.cases), Path(args.out), [float(x) for x in args.deg.split(",")],
                     args.rounds))
    elif args.cmd == "search-summary":
        print(search_summary([r for p in args.csv for r in csv.DictReader(open(p))]))
    elif args.cmd == "information":
        information(Path(args.cache), Path(args.cases), args.start)
    else:
        print(summary([Path(p) for p in args.csv]))


if __name__ == "__main__":
    main(sys.argv[1:])
