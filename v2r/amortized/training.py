"""Training the amortized network (``v2r train``): two stages, checkpointed, resumable.

Stage 1 (supervised, synthetic cases with ground truth): the matching encoder and the
matcher learn from ground-truth correspondences (:mod:`.supervision`). The field is off.

Stage 2 (self-supervised, deformed cases *without* gt/): the matcher is frozen; each case
is seeded by the network's own matches + PROSAC + ICP (low-confidence seeds are left
out), then the registration encoder and the field learn from the six visibility-aware
losses exactly as TTO computes them (:mod:`.objective`): first a rigid warm-up (Δ
restricted to its best-fitting rigid motion, as TTO moves the pose before the field),
then the full field. ``stage2_supervised`` > 0 (with ``[data] stage2_gt``) adds a term
beyond the paper: the mean distance of the warped surface to its true position, so the
field learns what the synthetic cases' ground truth says the deformation and the seed's
error are; ``stage2_self_supervised`` weighs the six losses (0: not rendered). The seeds
and the six losses still see no ground truth.

``init`` starts a run from another checkpoint's weights (the same architecture), e.g. the
shipped network's matcher for a new stage 2; with ``stage1_steps = 0`` stage 1 is skipped.

Everything is seeded; with one torch thread a run is bit-reproducible, and a run resumed
from a checkpoint continues exactly where it stopped (data order, optimizer and schedule
state). The output folder holds ``checkpoint.pt`` (the full training state),
``model.pt`` (the final network, what ``v2r register --checkpoint`` takes),
``curves.png``, ``curves.csv`` and ``train.json`` (settings, split, wall times, load, the
validation curve).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..errors import InputError, first_line
from ..runtime.resources import shipped_dir
from ..io.settings_check import read_toml, section_from_dict
from ..tto import TTOSettings
from .checkpoint import read_checkpoint, save_checkpoint
from .correspondences import mutual_matches
from .dataset import (DataSettings, LiverSource, build_cache, cache_key, check_split, load_stage2_case,
                      make_patients, mesh_hash)
from .inputs import NetworkInputs
from .network import NetworkSettings, Vis2RegNet, as_tensors
from .objective import field_loss, jittered, prepare_objective
from .register import network_seed
from .settings import AmortizedSettings
from .supervision import assignment_loss, match_precision

DEFAULT_CONFIG = shipped_dir("training") / "vis2reg-cpu.toml"

# progress(stage, step, total, info): info holds "loss" (and whatever else is known)
Progress = Callable[[str, int, int, dict], None]


def _default_objective() -> TTOSettings:
    return TTOSettings()


@dataclass(frozen=True)
class TrainSettings:
    """A training run (a TOML file: ``[train]`` these keys, ``[data]``, ``[network]``,
    ``[inputs]``, ``[field]``, ``[objective]`` sections, ``[[livers]]`` entries).

    livers: the real livers, each "train" or "test" (test livers are only hashed).
    data: the synthetic cases. network: the architecture. objective: stage 2's rendering
    and loss settings (TTO's own; only its render/loss fields are used).
    stage1_steps, stage1_lr, lr_warmup: stage 1's Adam steps, peak learning rate and linear
    warm-up; the rate then follows a cosine to 0. pos_radius_voxels / neg_radius_voxels:
    ground-truth correspondence radii. stage2_rigid_steps / stage2_steps: stage 2's rigid
    warm-up and joint steps; stage2_lr its peak rate; stage2_skip_doubtful: leave out the
    cases whose seed has low confidence (a wrong pose would teach the field to explain a
    rotation). stage2_supervised / stage2_self_supervised: stage 2's weights of the
    supervised term (mm; needs ``[data] stage2_gt``) and of the six losses (see the module
    doc). stage2_jitter_deg / stage2_jitter_mm: each step's seed pose turned and shifted at
    random by up to that much (:func:`.objective.jittered`; 0: the seed as found). init: a
    checkpoint whose weights start the run ("" none, "shipped" the shipped network, else a
    path, relative to the config's folder). grad_clip: max gradient norm.
    val_every / checkpoint_every: steps between validations / checkpoints.
    """

    livers: tuple[LiverSource, ...] = ()
    data: DataSettings = field(default_factory=DataSettings)
    network: NetworkSettings = field(default_factory=NetworkSettings)
    objective: TTOSettings = field(default_factory=_default_objective)
    seed: int = 0
    stage1_steps: int = 3000
    stage1_lr: float = 1e-3
    lr_warmup: int = 100
    pos_radius_voxels: float = 1.0
    neg_radius_voxels: float = 2.0
    stage2_rigid_steps: int = 150
    stage2_steps: int = 600
    stage2_lr: float = 3e-4
    stage2_skip_doubtful: bool = True
    stage2_supervised: float = 0.0
    stage2_self_supervised: float = 1.0
    stage2_jitter_deg: float = 0.0
    stage2_jitter_mm: float = 0.0
    init: str = ""
    grad_clip: float = 1.0
    val_every: int = 250
    checkpoint_every: int = 250
    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    RANGES = {
        "seed": "[0, 4294967295]", "stage1_steps": "[0, inf)", "stage1_lr": "[0, inf)",
        "lr_warmup": "[0, inf)", "pos_radius_voxels": "(0, inf)", "neg_radius_voxels": "(0, inf)",
        "stage2_rigid_steps": "[0, inf)", "stage2_steps": "[0, inf)", "stage2_lr": "[0, inf)",
        "stage2_supervised": "[0, inf)", "stage2_self_supervised": "[0, inf)",
        "stage2_jitter_deg": "[0, 30]", "stage2_jitter_mm": "[0, inf)", "grad_clip": "(0, inf)",
        "val_every": "[1, inf)", "checkpoint_every": "[1, inf)"
    }

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))


# ---------------------------------------------------------------- config files

def load_train_config(path: str | Path, data_dir: str | Path | None = None) -> TrainSettings:
    """TrainSettings from a TOML file; unknown keys and bad values are InputErrors.

    Sections: ``[train]`` (the scalar keys of TrainSettings), ``[data]``, ``[network]`` (with
    nested ``[network.inputs]`` and ``[network.field]``), ``[objective]`` (TTOSettings),
    and ``[[livers]]`` entries (name, path, scale, role). Relative liver paths are read
    from ``data_dir`` (``v2r train --data-dir``; the shipped config's are relative to
    ``../shared/data`` of the repository), else from the file's folder. Whether the
    files exist is checked by :func:`check_liver_files`, when they are needed.
    """
    path = Path(path)
    data = read_toml(path, "training config")
    known = ("train", "data", "network", "objective", "livers")
    unknown = [k for k in data if k not in known]
    if unknown:
        raise InputError(path, f"unknown section {unknown[0]!r}; valid: {', '.join(known)}")
    livers = []
    for i, d in enumerate(data.get("livers", [])):
        if not isinstance(d, dict) or "name" not in d or "path" not in d:
            raise InputError(path, f"[[livers]] entry {i} needs 'name' and 'path'")
        lv = section_from_dict(LiverSource, d, path, "livers")
        p = Path(lv.path)
        root = Path(data_dir) if data_dir is not None else path.parent
        livers.append(dataclasses.replace(lv, path=str(p if p.is_absolute() else (root / p).resolve())))
    train_table = data.get("train", {})
    for k in ("livers", "data", "network", "objective"):
        if k in train_table:
            raise InputError(path, f"'{k}' belongs in its own section, not in [train]")
    top = section_from_dict(TrainSettings, train_table, path, "train")
    if top.init not in ("", "shipped"):
        top = dataclasses.replace(top, init=str((path.parent / top.init).resolve()))
    s = dataclasses.replace(
        top, livers=tuple(livers), data=section_from_dict(DataSettings, data.get("data", {}), path, "data"),
        network=section_from_dict(NetworkSettings, data.get("network", {}), path, "network"),
        objective=section_from_dict(TTOSettings, data.get("objective", {}), path, "objective"))
    if s.stage2_supervised > 0 and not s.data.stage2_gt:
        raise InputError(path, "[train] stage2_supervised > 0 needs [data] stage2_gt = true (the cases' ground truth)")
    if s.stage2_supervised == 0 and s.stage2_self_supervised == 0 and s.stage2_steps + s.stage2_rigid_steps > 0:
        raise InputError(path, "[train] stage2_supervised and stage2_self_supervised are both 0: stage 2 has no loss")
    return s


# ---------------------------------------------------------------- data

@dataclass(frozen=True, eq=False)
class Stage1Sample:
    inputs: NetworkInputs
    pairs: torch.Tensor
    model_unmatched: torch.Tensor
    obs_unmatched: torch.Tensor
    model_world: np.ndarray


def _stage1_sample(path: Path) -> Stage1Sample:
    with np.load(path) as d:
        x = NetworkInputs.from_npz(d)
        return Stage1Sample(x, torch.from_numpy(d["pairs"]), torch.from_numpy(d["model_unmatched"]),
                            torch.from_numpy(d["obs_unmatched"]), np.asarray(d["model_world"]))


@dataclass(frozen=True, eq=False)
class TrainingData:
    """The cached cases of a run and its split (JSON-ready)."""

    stage1: list
    stage1_val: list
    stage2: list
    stage2_val: list
    split: dict
    cache: Path


def check_training_liver(s: TrainSettings, config: str | Path | None = None) -> None:
    """InputError (naming ``config``, the file ``s`` came from, when known) if ``s`` lists no
    liver to train on. Not part of :func:`load_train_config`: a config without livers is a
    fine start for a caller that adds its own."""
    if not any(lv.role == "train" for lv in s.livers):
        raise InputError(config, "the training config lists no training liver (role = \"train\")")


def load_livers(s: TrainSettings) -> tuple[list, list, list]:
    """The (name, mesh) pairs of the train, val and test livers, read and their split checked:
    InputError for an unreadable liver, none to train on, or a leak between the roles."""
    check_training_liver(s)
    train, val, test = ([(lv.name, lv.load()) for lv in s.livers if lv.role == role]
                        for role in ("train", "val", "test"))
    check_split(train, test + val)
    check_split(val, test)
    return train, val, test


def prepare_data(s: TrainSettings, cache_root: Path, progress: Progress | None = None,
                 livers: tuple[list, list, list] | None = None) -> TrainingData:
    """Check the livers (or take those :func:`load_livers` gave), build (or reuse) the case cache."""
    train, val, test = livers if livers is not None else load_livers(s)
    patients = make_patients(train, s.data, val)
    key = cache_key([(n, mesh_hash(m)) for n, m in train + val], s.data, s.network.inputs,
                    (s.pos_radius_voxels, s.neg_radius_voxels))
    cache = Path(cache_root) / key
    cb = None if progress is None else (lambda done, total, name: progress("cache", done, total, {"case": name}))
    paths = build_cache(cache, patients, s.data, s.network.inputs, s.pos_radius_voxels, s.neg_radius_voxels, cb)
    split = {"train_livers": [{"name": n, "hash": mesh_hash(m)} for n, m in train],
             "validation_livers": [{"name": n, "hash": mesh_hash(m)} for n, m in val],
             "test_livers": [{"name": n, "hash": mesh_hash(m)} for n, m in test],
             "train_patients": [p.name for p in patients if not p.validation],
             "validation_patients": [p.name for p in patients if p.validation],
             "patient_sources": {p.name: list(p.sources) for p in patients}}
    return TrainingData([_stage1_sample(p) for p in paths["stage1"]], paths["stage1-val"], paths["stage2"],
                        paths["stage2-val"], split, cache)


# ---------------------------------------------------------------- schedule and state

def lr_factor(step: int, total: int, warmup: int) -> float:
    """Linear warm-up over ``warmup`` steps, then a cosine from 1 to 0 at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warmup) / max(total - warmup, 1))))


def data_order(seed: int, stage: int, step: int, n: int) -> int:
    """The case index of ``step``: a fresh seeded permutation every epoch (resumable by step)."""
    epoch, k = divmod(step, n)
    return int(np.random.default_rng([seed, stage, epoch]).permutation(n)[k])


@dataclass
class RunState:
    """What a checkpoint restores: stage (1, 2; 3 = done), step within it, history rows,
    seconds spent per stage."""

    stage: int = 1
    step: int = 0
    history: list = field(default_factory=list)
    seconds: dict = field(default_factory=dict)


def _optimizer(net: Vis2RegNet, stage: int, s: TrainSettings, total: int):
    mods = [net.matching_encoder, net.matcher] if stage == 1 else [net.registration_encoder, net.field]
    params = [p for m in mods for p in m.parameters()]
    for p in net.parameters():
        p.requires_grad_(False)
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.Adam(params, lr=s.stage1_lr if stage == 1 else s.stage2_lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: lr_factor(k, total, s.lr_warmup))
    return opt, sched, params


def _save(path: Path, net, s: TrainSettings, state: RunState, split: dict, opt=None, sched=None) -> None:
    extra = {"config": s.to_dict(), "split": split, "stage": state.stage, "step": state.step,
             "history": state.history, "seconds": state.seconds}
    if opt is not None:
        extra["optimizer"] = opt.state_dict()
        extra["scheduler"] = sched.state_dict()
    save_checkpoint(path, net, **extra)


# ---------------------------------------------------------------- stage 1

def _stage1_loss(net: Vis2RegNet, sample: Stage1Sample):
    z = net.match(as_tensors(sample.inputs, net.settings.k))
    return assignment_loss(z, sample.pairs, sample.model_unmatched, sample.obs_unmatched), z


def validate_stage1(net: Vis2RegNet, samples: list, radius_voxels: float = 1.5) -> dict:
    """Mean assignment loss, match count and precision (matches within ``radius_voxels``
    under the ground truth) over validation samples."""
    losses, prec, counts = [], [], []
    with torch.no_grad():
        for smp in samples:
            loss, z = _stage1_loss(net, smp)
            m = mutual_matches(z)
            losses.append(float(loss))
            counts.append(len(m))
            prec.append(match_precision(smp.model_world, smp.inputs.obs_points, m.model, m.obs,
                                        radius_voxels * smp.inputs.voxel_mm))
    return {"val_loss": float(np.mean(losses)), "val_matches": float(np.mean(counts)),
            "val_precision": float(np.nanmean(prec)) if np.isfinite(prec).any() else float("nan")}


def _val_samples_stage1(paths: list, s: TrainSettings) -> list:
    """Validation cases of stage 1 as samples (their inputs and gt correspondences)."""
    from ..io.case import load_case
    from .inputs import prepare_inputs
    from .supervision import gt_correspondences

    out = []
    for p in paths:
        case = load_case(p)
        x = prepare_inputs(case, s.network.inputs, s.seed)
        c = gt_correspondences(x, case.preop.vertices, case.gt, s.pos_radius_voxels * x.voxel_mm,
                               s.neg_radius_voxels * x.voxel_mm)
        out.append(Stage1Sample(x, torch.from_numpy(c.pairs), torch.from_numpy(c.model_unmatched),
                                torch.from_numpy(c.obs_unmatched), c.model_world))
    return out


# ---------------------------------------------------------------- stage 2

def stage2_objectives(net: Vis2RegNet, paths: list, s: TrainSettings, progress: Progress | None = None,
                      label: str = "seeds") -> tuple[list, list]:
    """Seed each stage-2 case with the (frozen) matcher and build its objective.

    Returns (objectives, skipped case names): with ``stage2_skip_doubtful`` a low-confidence
    seed is left out.
    """
    from ..rigid import RigidSettings

    objs, skipped = [], []
    for i, p in enumerate(paths):
        case, gt = load_stage2_case(p, s.data.stage2_gt)
        rs = network_seed(case, net, AmortizedSettings(), RigidSettings(), s.seed, s.objective)
        if rs.low_confidence and s.stage2_skip_doubtful:
            skipped.append(Path(p).name)
        else:
            objs.append(prepare_objective(case, rs.inputs, rs.transform, s.network.k, s.objective, s.seed, gt))
        if progress:
            progress(label, i + 1, len(paths), {"kept": len(objs)})
    return objs, skipped


def stage2_loss(net: Vis2RegNet, obj, s: TrainSettings, rigid_only: bool):
    """(total, terms, Δ) of stage 2 on one case objective, with the run's weights."""
    return field_loss(net, obj, s.objective, rigid_only, s.stage2_self_supervised, s.stage2_supervised)


def validate_stage2(net: Vis2RegNet, objs: list, s: TrainSettings, rigid_only: bool) -> dict:
    """val_loss: the mean stage-2 loss; val_truth_mm (cases with ground truth): the mean
    surface TRE, mm, of the warped validation livers."""
    vals, truth = [], []
    with torch.no_grad():
        for o in objs:
            total, terms, _ = stage2_loss(net, o, s, rigid_only)
            vals.append(float(total))
            if "truth_mm" in terms:
                truth.append(float(terms["truth_mm"]))
    out = {"val_loss": float(np.mean(vals)) if vals else float("nan")}
    if truth:
        out["val_truth_mm"] = float(np.mean(truth))
    return out


# ---------------------------------------------------------------- the run

def _descend(loss: torch.Tensor, opt, params, clip: float) -> None:
    """One gradient step on ``loss`` with the gradient norm clipped to ``clip``; a non-finite
    loss (a degenerate render: nothing in view) is skipped so it cannot poison the weights."""
    opt.zero_grad()
    if torch.isfinite(loss):
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, clip)
        opt.step()


def check_liver_files(s: TrainSettings) -> None:
    """InputError naming the first liver whose mesh file is missing."""
    for lv in s.livers:
        if not Path(lv.path).is_file():
            raise InputError(lv.path, f"missing (liver {lv.name!r}; relative liver paths are read from "
                                      "--data-dir, else from the config's folder)")


def train(s: TrainSettings, out_dir: str | Path, cache_dir: str | Path | None = None, resume: bool = False,
          progress: Progress | None = None) -> Path:
    """Train (or resume) a run into ``out_dir``; returns the path of ``model.pt``.

    cache_dir: where the synthetic cases are cached (default ``out_dir/cache``; shared
    between runs with the same data settings). resume: continue from ``out_dir/checkpoint.pt``
    (it must have been written with the same settings).
    """
    check_liver_files(s)
    out = Path(out_dir)
    ckpt_path = out / "checkpoint.pt"
    net = Vis2RegNet(s.network, s.seed)
    state = RunState()
    saved = None
    if ckpt_path.exists():
        if not resume:
            raise InputError(out, "holds a training checkpoint; pass --resume to continue it or choose another --out")
        saved = read_checkpoint(ckpt_path)
        if _with_defaults(saved.get("config"), TrainSettings().to_dict()) != s.to_dict():
            raise InputError(ckpt_path, "was written with other training settings; resume with the same config")
        state = _resumed(saved, ckpt_path, net, s)
    elif s.init:
        net.load_state_dict(_initial_weights(s))
    t_data = time.perf_counter()
    livers = load_livers(s)  # bad livers are refused before OUT_DIR exists
    out.mkdir(parents=True, exist_ok=True)
    data = prepare_data(s, Path(cache_dir) if cache_dir else out / "cache", progress, livers)
    state.seconds["cache"] = state.seconds.get("cache", 0.0) + time.perf_counter() - t_data
    load_start = os.getloadavg()

    if state.stage == 1 and s.stage1_steps == 0:
        state.stage = 2
    if state.stage == 1:
        _run_stage1(net, s, data, state, ckpt_path, saved, progress)
        saved = None
    if state.stage == 2:
        _run_stage2(net, s, data, state, ckpt_path, saved, progress)
    model = out / "model.pt"
    _save(model, net, s, state, data.split)
    plot_curves(state.history, out / "curves.png")
    write_curves_csv(state.history, out / "curves.csv")
    summary = {"settings": s.to_dict(), "split": data.split, "seconds": state.seconds,
               "load_average_start": load_start, "load_average_end": os.getloadavg(),
               "torch_threads": torch.get_num_threads(), "cache": str(data.cache),
               "final": {k: v for k, v in (state.history[-1] if state.history else {}).items()},
               "validation": validation_curve(state.history)}
    with open(out / "train.json", "w") as f:
        json.dump(summary, f, indent=2, default=float)
        f.write("\n")
    return model


def _resumed(saved: dict, path: Path, net: Vis2RegNet, s: TrainSettings) -> RunState:
    """The run state of a checkpoint read for ``--resume``, its weights (and optimizer's)
    loaded: an InputError now for one damaged, or written by something else than a run (a
    model.pt), where it would be a traceback later, after the cases were built."""
    def bad(problem):
        return InputError(path, f"not a resumable training checkpoint: {problem}")

    stage, step = saved.get("stage"), saved.get("step")
    if stage not in (1, 2, 3) or isinstance(stage, bool):
        raise bad(f"stage {stage!r} is not 1, 2 or 3")
    if not isinstance(step, int) or isinstance(step, bool) or step < 0:
        raise bad(f"step {step!r} is not a count")
    for key, kind in (("history", list), ("seconds", dict)):
        if not isinstance(saved.get(key), kind):
            raise bad(f"{key!r} is not a {kind.__name__}")
    try:
        net.load_state_dict(saved["model"])
        if "optimizer" in saved and stage in (1, 2):  # tried on a spare optimizer: the stage makes its own
            opt, sched, _ = _optimizer(net, stage, s, s.stage1_steps if stage == 1
                                       else s.stage2_rigid_steps + s.stage2_steps)
            opt.load_state_dict(saved["optimizer"])
            sched.load_state_dict(saved["scheduler"])
    except (RuntimeError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise bad(first_line(e, typed=True)[:160]) from None
    return RunState(stage, step, list(saved["history"]), dict(saved["seconds"]))


def _with_defaults(saved, defaults):
    """A checkpoint's settings with the keys added since it was written at their defaults
    (which is how it was trained), so that it still resumes under the same config."""
    if not isinstance(saved, dict) or not isinstance(defaults, dict):
        return saved
    return {**defaults, **{k: _with_defaults(v, defaults.get(k)) for k, v in saved.items()}}


def _initial_weights(s: TrainSettings) -> dict:
    """The weights of ``s.init``'s checkpoint (read as ``v2r register --checkpoint`` reads
    one); InputError unless its architecture is the run's."""
    from .checkpoint import default_checkpoint, load_network

    path = default_checkpoint() if s.init == "shipped" else Path(s.init)
    net = load_network(path)
    if net.settings != s.network:
        raise InputError(path, "[train] init: its network settings differ from the run's [network]; "
                               "copy them from the checkpoint")
    return net.state_dict()


def _run_stage1(net, s: TrainSettings, data: TrainingData, state: RunState, ckpt_path: Path, saved, progress):
    opt, sched, params = _optimizer(net, 1, s, s.stage1_steps)
    if saved is not None and saved["stage"] == 1 and "optimizer" in saved:
        opt.load_state_dict(saved["optimizer"])
        sched.load_state_dict(saved["scheduler"])
    val = _val_samples_stage1(data.stage1_val, s)
    net.train()
    t0 = time.perf_counter() - state.seconds.get("stage1", 0.0)
    n = len(data.stage1)
    ema = None
    for step in range(state.step, s.stage1_steps):
        loss, _ = _stage1_loss(net, data.stage1[data_order(s.seed, 1, step, n)])
        _descend(loss, opt, params, s.grad_clip)
        sched.step()
        value = float(loss.detach())
        ema = value if ema is None else 0.98 * ema + 0.02 * value
        row = {"stage": 1, "step": step + 1, "loss": value, "lr": sched.get_last_lr()[0]}
        last = step + 1 == s.stage1_steps
        if (step + 1) % s.val_every == 0 or last:
            row |= validate_stage1(net, val)
        state.history.append(row)
        state.step = step + 1
        state.seconds["stage1"] = time.perf_counter() - t0
        if progress:
            progress("stage 1", step + 1, s.stage1_steps, {"loss": ema, **{k: v for k, v in row.items()
                                                                           if k.startswith("val")}})
        if (step + 1) % s.checkpoint_every == 0 and not last:
            _save(ckpt_path, net, s, state, data.split, opt, sched)
            plot_curves(state.history, ckpt_path.parent / "curves.png")
    state.stage, state.step = 2, 0
    _save(ckpt_path, net, s, state, data.split)


def _run_stage2(net, s: TrainSettings, data: TrainingData, state: RunState, ckpt_path: Path, saved, progress):
    net.eval()  # no dropout or batch statistics anywhere; eval keeps the matcher frozen in spirit too
    t_seed = time.perf_counter()
    objs, skipped = stage2_objectives(net, data.stage2, s, progress, "seeds")
    vobjs, vskipped = stage2_objectives(net, data.stage2_val, s, progress, "seeds (val)")
    state.seconds["stage2_seeds"] = time.perf_counter() - t_seed
    if not objs:
        raise InputError(data.cache, "no stage-2 case got a confident seed; stage 1 has not learned to match")
    total = s.stage2_rigid_steps + s.stage2_steps
    opt, sched, params = _optimizer(net, 2, s, total)
    if saved is not None and saved["stage"] == 2 and "optimizer" in saved:
        opt.load_state_dict(saved["optimizer"])
        sched.load_state_dict(saved["scheduler"])
    if state.step == 0:
        base = validate_stage2(_ZeroField(net), vobjs, s, False)
        state.history.append({"stage": 2, "step": 0, **{"seed_" + k: v for k, v in base.items()},
                              "skipped": len(skipped), "skipped_val": len(vskipped), "cases": len(objs)})
    t0 = time.perf_counter() - state.seconds.get("stage2", 0.0)
    ema = None
    for step in range(state.step, total):
        rigid_only = step < s.stage2_rigid_steps
        obj = objs[data_order(s.seed, 2, step, len(objs))]
        if s.stage2_jitter_deg > 0 or s.stage2_jitter_mm > 0:
            obj = jittered(obj, np.random.default_rng([s.seed, 2, step]), s.stage2_jitter_deg, s.stage2_jitter_mm)
        loss, terms, _ = stage2_loss(net, obj, s, rigid_only)
        _descend(loss, opt, params, s.grad_clip)
        sched.step()
        value = float(loss.detach())
        ema = value if ema is None else 0.95 * ema + 0.05 * value
        row = {"stage": 2, "step": step + 1, "loss": value, "lr": sched.get_last_lr()[0],
               "phase": "rigid" if rigid_only else "joint", **{k: float(v.detach()) for k, v in terms.items()}}
        last = step + 1 == total
        if (step + 1) % s.val_every == 0 or last or step + 1 == s.stage2_rigid_steps:
            row |= validate_stage2(net, vobjs, s, rigid_only)
        state.history.append(row)
        state.step = step + 1
        state.seconds["stage2"] = time.perf_counter() - t0
        if progress:
            progress("stage 2", step + 1, total, {"loss": ema, "phase": row["phase"],
                                                  **{k: v for k, v in row.items() if k.startswith("val")}})
        if (step + 1) % s.checkpoint_every == 0 and not last:
            _save(ckpt_path, net, s, state, data.split, opt, sched)
            plot_curves(state.history, ckpt_path.parent / "curves.png")
    state.stage, state.step = 3, 0
    _save(ckpt_path, net, s, state, data.split)


class _ZeroField:
    """The network with Δ ≡ 0: the seed alone, the baseline of stage 2's validation."""

    def __init__(self, net: Vis2RegNet):
        self.net = net

    def registration_features(self, t, pose):
        return torch.zeros(len(t.model_points), self.net.settings.field.feature_dim)

    def displacement(self, t, f, queries, interp, pose):
        return torch.zeros_like(queries)


# ---------------------------------------------------------------- curves

def validation_curve(history: list) -> list[dict]:
    """The validation rows of a run's history (stage, step and the ``val_*`` / ``seed_val_*``
    figures): on the validation patients, with ``augment = "shapes"`` a liver never seen in
    training in any form."""
    return [{k: v for k, v in r.items() if k in ("stage", "step") or k.startswith(("val_", "seed_val_"))}
            for r in history if any(k.startswith(("val_", "seed_val_")) for k in r)]


def write_curves_csv(history: list, path: Path) -> None:
    keys = sorted({k for row in history for k in row}, key=lambda k: (k not in ("stage", "step"), k))
    with open(path, "w") as f:
        f.write(",".join(keys) + "\n")
        for row in history:
            f.write(",".join("" if row.get(k) is None else str(row.get(k)) for k in keys) + "\n")


def plot_curves(history: list, path: Path) -> None:
    """curves.png: per stage, the training loss (raw and smoothed) and the validation figures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    for ax, stage, title in ((axes[0], 1, "stage 1: assignment loss (nats)"),
                             (axes[2], 2, "stage 2: six-term loss")):
        rows = [r for r in history if r.get("stage") == stage and "loss" in r]
        if rows:
            x = np.array([r["step"] for r in rows])
            y = np.array([r["loss"] for r in rows])
            ax.plot(x, y, color="0.8", lw=0.6, label="train (per step)")
            k = max(1, len(y) // 50)
            # A trailing mean over complete windows only: no artefacts at the ends.
            smooth = np.convolve(y, np.ones(k) / k, mode="valid")
            ax.plot(x[k - 1:], smooth, color="C0", label=f"train (mean of the last {k})")
            v = [(r["step"], r["val_loss"]) for r in rows if "val_loss" in r]
            if v:
                ax.plot(*zip(*v), "o-", color="C1", label="validation")
            base = [r["seed_val_loss"] for r in history if r.get("stage") == stage and "seed_val_loss" in r]
            if base:
                ax.axhline(base[0], color="C2", ls="--", label="validation at the seed (Δ = 0)")
            ax.set_yscale("log")
        ax.set_title(title)
        ax.set_xlabel("step")
        if rows:
            ax.legend(fontsize=7)
    p = [(r["step"], r["val_precision"]) for r in history if r.get("stage") == 1 and "val_precision" in r]
    if p:
        axes[1].plot(*zip(*p), "o-", color="C3")
    axes[1].set_ylim(0, 1)
    axes[1].set_title("stage 1: validation match precision (< 1.5 voxel)")
    axes[1].set_xlabel("step")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
