"""Training the patient network (:mod:`v2r.amortized.patient`) on simulations of one liver, on CPU.

Every case is ``v2r synth``'s (:func:`v2r.synth.synthesize`) of *this* preop: smooth and FEM
deformations (instrument presses, pneumoperitoneum), laparoscope-like views of 10-40 % of
the surface, depth bias and noise, occluders. Each training step draws fresh seed poses
about the truth (a rigid error up to ``max_deg`` / ``max_mm``), so a case serves many steps.
The loss is the squared distance, at fixed preop vertices seen or not, between the network's
linearised correction and the true one in the seed frame (:func:`v2r.amortized.patient.predicted_offsets`).

The budget is a number of cases and steps, derived from ``--minutes`` once
(:func:`budget_for_minutes`), so that a seed gives the same network whatever the load; the
wall clock only stops a run that overruns it (then said in its record). Resumable: the cases
and a checkpoint (weights, optimiser, step, best-so-far) live in the run's folder, written
atomically; a resumed run ends bit-identical to an uninterrupted one (one torch thread).
The validation curve (fresh cases of the same liver, other seeds) is ``curve.csv`` / ``curve.png``
there. Lengths in mm.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from ..geometry.sampling import farthest_samples
from ..geometry.transform import Similarity, rotation_from_axis_angle
from .patient import (ModalPrior, PatientNetSettings, PatientNetwork, Preop, corrected_pose, elastic_modes,
                      modal_prior, patient_features)
from .patient_net import PatientNet, predicted_offsets, split_outputs
from . import patient_settings
from .patient_settings import PatientTrainSettings

# ---------------------------------------------------------------- simulated cases

def _deform(index: int) -> str:
    return ("smooth", "fem")[index % 2]


def simulate_case(vertices: np.ndarray, faces: np.ndarray, seed, deform: str, views: int, obs_points: int,
                  size: tuple[int, int] = (480, 270), lift: tuple | None = None) -> dict:
    """One synthetic case of this preop (:func:`v2r.synth.synthesize`) as what training reads:
    obs (M, 3) float32 world mm (all views, subsampled), view (M,) int8 which view each is
    from, target (V, 3) float32 the deformed preop vertices, world mm. seed: an int or a sequence (numpy SeedSequence entropy).
    lift: (the preop's vertices (V, 3) mm, the (V, C) link) when ``vertices`` / ``faces`` are
    its decimated copy (:func:`v2r.geometry.decimation.coarse_copy`): the copy is simulated
    and its displacement, in the preop frame, carried to the preop's own vertices."""
    import trimesh

    from ..synth.cases import SynthSettings, synthesize

    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces), process=False)
    entropy = int(np.random.SeedSequence(seed).generate_state(1)[0])
    case = synthesize(mesh, entropy, SynthSettings(views=views, deform=deform, write_image=False, targets=0,
                                                   width=size[0], height=size[1]))
    clouds = [v.points_world for v in case.views]
    obs = np.concatenate(clouds)
    view = np.concatenate([np.full(len(c), i, np.int8) for i, c in enumerate(clouds)])
    if len(obs) > obs_points:
        keep = np.sort(np.random.default_rng(entropy).choice(len(obs), obs_points, replace=False))
        obs, view = obs[keep], view[keep]
    target = case.gt.deformed
    if lift is not None:
        x, link = lift
        pose = case.gt.transform
        target = pose.apply(x + link @ (pose.inverse().apply(target) - mesh.vertices))
    return {"obs": obs.astype(np.float32), "view": view, "target": np.asarray(target, np.float32)}


def _save_npz(path: Path, **arrays) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}-", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)


# A draw that the simulation cannot realise (none was seen on 29 awkward and segmented livers,
# benchmarks/results/awkward-livers.md' corpus) is redrawn from a seed of its own, so one bad
# draw among hundreds does not end a training run; the case's index keeps its place.
REDRAWS = 3


def _one_case(args) -> dict:
    vertices, faces, seed, *rest = args
    for attempt in range(REDRAWS + 1):
        try:
            return simulate_case(vertices, faces, seed if attempt == 0 else [*seed, attempt], *rest)
        except (ValueError, RuntimeError, np.linalg.LinAlgError) as e:
            if attempt == REDRAWS:
                from ..errors import InputError

                raise InputError(None, f"the preop could not be simulated for training ({REDRAWS + 1} draws "
                                       f"failed; the last: {e})") from None


def _simulated_mesh(vertices, faces) -> tuple:
    """(vertices, faces, lift) the simulations run on: the preop itself (lift None), or for a
    preop above ``SIMULATION_MAX_VERTICES`` its decimated copy and the link back (one copy
    per preop, made once)."""
    if not patient_settings.simulated_on_copy(len(vertices)):
        return vertices, faces, None
    from ..geometry.decimation import coarse_copy
    from ..io import cache

    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    copy = cache.remember("simulation-copy", (v, f), lambda: coarse_copy(v, f, patient_settings.SIMULATION_MAX_VERTICES))
    return copy.vertices, copy.faces, (v, copy.link)


def simulated_cases(vertices, faces, s: PatientTrainSettings, split: str, count: int, folder: Path | None,
                    workers: int = 1, progress: Callable | None = None) -> list[dict]:
    """``count`` cases of ``split`` ("train" | "val": other seeds), each kept in
    ``folder/cases`` once made (a resumed run makes only the missing ones); ``workers``
    processes simulate side by side (each case from its own seed: the same cases whatever
    the count)."""
    tag = {"train": 1, "val": 2}[split]
    sim_v, sim_f, lift = _simulated_mesh(vertices, faces)
    jobs = [(i, (sim_v, sim_f, [s.seed, tag, i], _deform(i), s.views, s.obs_points, (s.sim_width, s.sim_height), lift))
            for i in range(count)]
    out: dict[int, dict] = {}
    todo = []
    for i, job in jobs:
        path = None if folder is None else folder / "cases" / f"{split}-{i:05d}.npz"
        if path is not None and path.is_file():
            try:
                with np.load(path) as z:
                    out[i] = {k: z[k] for k in ("obs", "view", "target")}
                continue
            except Exception:  # noqa: BLE001 - a torn file is made again
                pass
        todo.append((i, job, path))
    if folder is not None:
        (folder / "cases").mkdir(parents=True, exist_ok=True)

    def keep(i, c, path):
        out[i] = c
        if path is not None:
            _save_npz(path, **c)
        if progress:
            progress(f"simulate {split}", len(out), count, {"case": i})

    if workers > 1 and len(todo) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(workers, mp_context=mp.get_context("fork")) as pool:
            for (i, _, path), c in zip(todo, pool.map(_one_case, [j for _, j, _ in todo])):
                keep(i, c, path)
    else:
        for i, job, path in todo:
            keep(i, _one_case(job), path)
    return [out[i] for i in range(count)]


# ---------------------------------------------------------------- samples

def seed_pose(truth: Similarity, centre: np.ndarray, rng: np.random.Generator, max_deg: float, max_mm: float) -> Similarity:
    """A seed pose: ``truth`` (metric) moved by a random rotation about ``centre`` (angle
    uniform in [0, max_deg]) and a translation (length uniform in [0, max_mm]), preop frame."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    rot = rotation_from_axis_angle(axis * np.radians(rng.uniform(0, max_deg)))
    shift = rng.normal(size=3)
    shift *= rng.uniform(0, max_mm) / np.linalg.norm(shift)
    return truth.compose(Similarity(1.0, rot, centre - rot @ centre + shift))


def truth_pose(x: np.ndarray, target: np.ndarray) -> Similarity:
    """The metric rigid pose preop -> world that best fits the deformed vertices (the pose
    that the deformation's own rigid part is measured from)."""
    from ..geometry.transform import umeyama

    return umeyama(x, target, with_scale=False)


class _Setup:
    """The preop's fixed parts of a run: elastic model and modes, samples, loss vertices."""

    def __init__(self, vertices, faces, s: PatientTrainSettings):
        from ..nonrigid.elastic_icp import ElasticICPSettings, preop_items
        from ..geometry.mesh import outward_vertex_normals

        self.x = np.asarray(vertices, dtype=np.float64)
        self.model = preop_items(self.x, np.asarray(faces), ElasticICPSettings(elastic_vertices=s.elastic_vertices),
                                 s.seed)[0]
        self.modes_nodes = elastic_modes(self.model, s.net.modes)
        self.modes_vertices = np.stack([np.asarray(self.model.interp @ m) for m in self.modes_nodes])
        self.samples = farthest_samples(self.x, s.net.samples)
        self.loss_ids = farthest_samples(self.x, s.loss_vertices)
        self.centre = self.x.mean(0)
        self.preop = Preop.of(self.x, self.samples)
        self.t_points = torch.from_numpy(self.x[self.loss_ids]).float()
        self.t_centre = torch.from_numpy(self.centre).float()
        self.t_modes = torch.from_numpy(self.modes_vertices[:, self.loss_ids]).float()
        self.normals = outward_vertex_normals(self.x, np.asarray(faces))


def _prepared(cases: list[dict], x: np.ndarray) -> list[tuple]:
    from scipy.spatial import cKDTree

    return [(c["obs"].astype(np.float64), cKDTree(c["obs"]), c["target"].astype(np.float64),
             truth_pose(x, c["target"].astype(np.float64)), c["view"]) for c in cases]


def _augmented(obs: np.ndarray, view: np.ndarray, rng: np.random.Generator):
    """A case's clouds as another case might show them: half the time a random non-empty
    subset of its views, and a random 40-100 % of the points (the surface seen and the
    density vary; a case serves more steps before it is learnt by heart)."""
    from scipy.spatial import cKDTree

    keep = rng.uniform(size=len(obs)) < rng.uniform(0.4, 1.0)
    views = np.unique(view)
    if len(views) > 1 and rng.uniform() < 0.5:
        chosen = views[rng.uniform(size=len(views)) < 0.5]
        chosen = chosen if len(chosen) else views[rng.integers(len(views))][None]
        keep &= np.isin(view, chosen)
    if keep.sum() < 16:
        keep[:] = True
    return obs[keep], cKDTree(obs[keep])


def _batch(setup: _Setup, cases: list[tuple], rng: np.random.Generator, size: int, s: PatientTrainSettings,
           which: np.ndarray | None = None):
    """(features (B, N, F), targets (B, L, 3) in the seed frame, seeds, case indices); drawn
    cases (``which`` None) are augmented (:func:`_augmented`), given ones are not (validation)."""
    idx = rng.integers(len(cases), size=size) if which is None else which
    feats, targets, poses = [], [], []
    for i in idx:
        obs, tree, target, truth, view = cases[i]
        if which is None:
            obs, tree = _augmented(obs, view, rng)
        # half of the seeds near the truth (the FPFH seed after its ICP is mostly a few degrees off)
        reach = 1.0 if rng.uniform() < 0.5 else 0.3
        pose = seed_pose(truth, setup.centre, rng, reach * s.max_deg, reach * s.max_mm)
        feats.append(patient_features(setup.preop, obs, tree, pose))
        y = target[setup.loss_ids]
        targets.append((y - pose.translation) @ pose.rotation - setup.x[setup.loss_ids])
        poses.append(pose)
    return (torch.from_numpy(np.stack(feats)), torch.from_numpy(np.stack(targets)).float(), poses, idx)


def _val_error(setup: _Setup, net: PatientNet, val: list[tuple], s: PatientTrainSettings) -> tuple[float, float]:
    """(mean vertex error after the network, at the seed), mm, over every preop vertex of the
    validation cases, each from two fixed seed poses: the deformed liver, seen or not."""
    rng = np.random.default_rng([s.seed, 4])
    which = np.repeat(np.arange(len(val)), 2)
    f, _, poses, idx = _batch(setup, val, rng, len(which), s, which)
    was = net.training
    net.eval()
    with torch.no_grad():
        o = split_outputs(net(f))
    net.train(was)
    after, before = [], []
    for b, (pose, i) in enumerate(zip(poses, idx)):
        target = val[i][2]
        disp = np.tensordot(o.alpha[b].double().numpy(), setup.modes_vertices, axes=1)
        final = corrected_pose(pose, o.omega[b].double().numpy(), o.tau[b].double().numpy(), setup.centre)
        after.append(np.linalg.norm(final.apply(setup.x + disp) - target, axis=1).mean())
        before.append(np.linalg.norm(pose.apply(setup.x) - target, axis=1).mean())
    return float(np.mean(after)), float(np.mean(before))


# ---------------------------------------------------------------- the run

@dataclass
class TrainRecord:
    """What a run did: steps done, whether the clock stopped it, its curve rows
    (step, train loss mm², validation error mm, at the seed mm, seconds), the best
    validation error and its step, the seconds simulating and training."""

    steps_done: int = 0
    stopped_by_clock: bool = False
    curve: list = field(default_factory=list)
    best_val_mm: float = float("inf")
    best_step: int = 0
    simulate_s: float = 0.0
    train_s: float = 0.0
    resumed_from: int = 0


def _atomic_torch_save(obj, path: Path) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}-", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
        os.replace(tmp, path)
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)


def write_curve(folder: Path, curve: list) -> tuple[Path, Path]:
    """``curve.csv`` and ``curve.png`` (the validation error against steps, log y) in ``folder``."""
    from ..outputs.plot import Series, log_chart

    csv = folder / "curve.csv"
    lines = ["step,train_loss_mm2,val_vertex_error_mm,val_seed_error_mm,seconds"]
    lines += [f"{int(r[0])},{r[1]:.6g},{r[2]:.6g},{r[3]:.6g},{r[4]:.3f}" for r in curve]
    fd, tmp = tempfile.mkstemp(prefix=".curve-", suffix=".tmp", dir=folder)
    with os.fdopen(fd, "w") as f:
        f.write("\n".join(lines) + "\n")
    os.replace(tmp, csv)
    png = folder / "curve.png"
    if curve:
        a = np.asarray(curve, dtype=np.float64)
        chart = log_chart(a[:, 0], [Series(a[:, 2], "validation: vertex error after the network, mm", 2),
                                    Series(a[:, 3], "validation: at the seed, mm"),
                                    Series(a[:, 1], "training loss, mm²")],
                          title="patient network: fresh simulated cases of this liver", x_label="step",
                          y_label="mm")
        fd, tmp = tempfile.mkstemp(prefix=".curve-", suffix=".tmp", dir=folder)
        with os.fdopen(fd, "wb") as f:
            f.write(chart.png)
        os.replace(tmp, png)
    return csv, png


def train_patient(vertices: np.ndarray, faces: np.ndarray, s: PatientTrainSettings, folder: Path | None = None,
                  workers: int = 1, deadline_s: float | None = None,
                  progress: Optional[Callable[[str, int, int, dict], None]] = None) -> tuple[PatientNetwork, TrainRecord]:
    """Train the patient network of one preop (vertices (V, 3) mm, faces (F, 3)).

    folder: the run's folder (cases, checkpoint.pt, curve.csv/.png; resumed from when it
    holds them; None: in memory only). workers: simulation processes. deadline_s: seconds
    after which training stops (keeping the best validation so far; the record says so);
    None: none. progress(stage, step, total, info) (``v2r train``'s bar). Torch runs on one thread here (bit-identical
    from the same seed). Returns the network (its best validation checkpoint) and the record.
    """
    t0 = time.perf_counter()
    setup = _Setup(vertices, faces, s)
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
    train = _prepared(simulated_cases(vertices, faces, s, "train", s.cases, folder, workers, progress), setup.x)
    val = _prepared(simulated_cases(vertices, faces, s, "val", s.val_cases, folder, workers, progress), setup.x)
    rec = TrainRecord(simulate_s=time.perf_counter() - t0)
    # the deformations this liver's simulations drew, as the refinement's prior
    setup.prior = modal_prior(setup.x, [c[2] for c in train], setup.modes_vertices)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    # dropout and the initialisation draw from torch's global generator: seeded here, restored after
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(s.seed)
        return _train(vertices, faces, s, folder, deadline_s, progress, setup, train, val, rec, t0, threads)


def _train(vertices, faces, s, folder, deadline_s, progress, setup, train, val, rec, t0, threads):
    """train_patient's optimisation, inside its forked torch generator."""
    try:
        net = PatientNet(s.net)
        opt = torch.optim.AdamW(net.parameters(), lr=s.lr, weight_decay=s.weight_decay)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 0.5 * (1 + np.cos(np.pi * min(k, s.steps) / max(s.steps, 1))))
        best = {k: v.clone() for k, v in net.state_dict().items()}
        ckpt = None if folder is None else folder / "checkpoint.pt"
        start = 0
        if ckpt is not None and ckpt.is_file():
            state = torch.load(ckpt, weights_only=False)
            if state.get("settings") == repr(s):
                net.load_state_dict(state["net"])
                opt.load_state_dict(state["opt"])
                sched.load_state_dict(state["sched"])
                best = state["best"]
                torch.set_rng_state(state["torch_rng"])  # dropout goes on drawing where it stopped
                start = rec.resumed_from = int(state["step"])
                rec.curve, rec.best_val_mm, rec.best_step = state["curve"], state["best_val_mm"], state["best_step"]
        if start == 0:
            v_after, v_before = _val_error(setup, net, val, s)
            rec.curve.append((0, float("nan"), v_after, v_before, time.perf_counter() - t0))
            rec.best_val_mm, rec.best_step = v_after, 0
        t_train = time.perf_counter()
        net.train()
        losses = []
        step = start
        for step in range(start + 1, s.steps + 1):
            rng = np.random.default_rng([s.seed, 3, step])  # per step: a resumed run draws the same
            f, target, _, _ = _batch(setup, train, rng, s.batch, s)
            pred = predicted_offsets(split_outputs(net(f)), setup.t_points, setup.t_centre, setup.t_modes)
            loss = ((pred - target) ** 2).sum(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
            if step % s.val_every == 0 or step == s.steps:
                v_after, v_before = _val_error(setup, net, val, s)
                rec.curve.append((step, float(np.mean(losses)), v_after, v_before, time.perf_counter() - t0))
                losses = []
                if v_after < rec.best_val_mm:
                    rec.best_val_mm, rec.best_step = v_after, step
                    best = {k: v.clone() for k, v in net.state_dict().items()}
            if ckpt is not None and (step % s.checkpoint_every == 0 or step == s.steps):
                _atomic_torch_save({"settings": repr(s), "net": net.state_dict(), "opt": opt.state_dict(),
                                    "sched": sched.state_dict(), "best": best, "step": step, "curve": rec.curve,
                                    "best_val_mm": rec.best_val_mm, "best_step": rec.best_step,
                                    "torch_rng": torch.get_rng_state()}, ckpt)
            if progress:
                info = {"loss": float(loss.detach())}
                if step % s.val_every == 0 or step == s.steps:
                    info["val_truth_mm"] = rec.curve[-1][2]
                progress("train", step, s.steps, info)
            if deadline_s is not None and time.perf_counter() - t0 > deadline_s and step < s.steps:
                rec.stopped_by_clock = True
                break
        rec.steps_done = step
        rec.train_s = time.perf_counter() - t_train
        net.load_state_dict(best)
        net.eval()
    finally:
        torch.set_num_threads(threads)
    if folder is not None:
        write_curve(folder, rec.curve)
    meta = {"settings": dataclasses.asdict(s), "steps_done": rec.steps_done, "stopped_by_clock": rec.stopped_by_clock,
            "best_val_mm": rec.best_val_mm, "best_step": rec.best_step, "seed_val_mm": rec.curve[0][3],
            "simulate_s": rec.simulate_s, "train_s": rec.train_s, "resumed_from": rec.resumed_from}
    weights = {k: v.detach().numpy().copy() for k, v in net.state_dict().items()}
    return PatientNetwork(weights, setup.modes_nodes, setup.modes_vertices, setup.centre, setup.preop, setup.model,
                          "", meta, setup.normals, setup.prior), rec
