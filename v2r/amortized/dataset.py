"""Training data: livers, the "patients" made from them, and the cached synthetic cases.

With only a few real livers, each training liver is turned into several patients; every
patient is one preop mesh. ``[data] augment`` picks how (:data:`AUGMENTERS`):

- ``"smooth"``: a random anisotropic scaling and a smooth shape change of each training
  liver (:func:`augment_liver`); the last ``val_patients_per_liver`` patients of each are
  validation patients (a patient-level split: validation livers share a source);
- ``"shapes"``: the shape-augmentation generator (:mod:`.shapes`: large smooth and
  biomechanical morphs, interpolations between training livers, anisotropic scaling);
  validation patients are made only from the ``role = "val"`` livers, never interpolated
  with a training liver, so validation is on a liver never seen in any form (a split by
  source liver, checked by :func:`.shapes.check_source_split`).

Patients are split, never cases: a validation patient's cases are all validation cases,
and the test livers are not read at all (only hashed, to prove that no training mesh is
one of them).

The cache (``cache_dir``) holds, per stage, one file or folder per case, written
atomically and skipped when present, so an interrupted build resumes:

- ``stage1/NNNN.npz``: the network inputs of a case with ground truth and its
  ground-truth correspondences (:mod:`.supervision`);
- ``stage1-val/NNNN/``: validation cases of stage 1 (case folders, with gt/);
- ``stage2/NNNN/`` and ``stage2-val/NNNN/``: deformed cases written *without* gt/: stage 2
  is self-supervised and cannot read what is not there. With ``stage2_gt`` (a field
  supervised by the true deformation, ``TrainSettings.stage2_supervised``) they keep gt/,
  and :func:`load_stage2_case` hands it over apart from the case the seed and the losses see.

Lengths in mm.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import trimesh

from ..io.case import Case, GroundTruth, load_mesh, save_case
from ..errors import InputError
from ..synth.cases import SynthSettings, smooth_deformation, synthesize
from ..geometry.transform import rotation_from_axis_angle
from .inputs import InputSettings, prepare_inputs
from .shapes import ShapeSettings, check_source_split, generate_patients
from .supervision import gt_correspondences


@dataclass(frozen=True)
class LiverSource:
    """A real liver mesh: name, path, scale (file units -> mm), role ("train", "val": the
    validation liver of ``augment = "shapes"``, or "test": only hashed)."""

    name: str
    path: str
    scale: float = 1.0
    role: str = "train"

    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    RANGES = {
        "scale": "(0, inf)"
    }

    def __post_init__(self):
        if self.role not in ("train", "val", "test"):
            raise ValueError(f"liver {self.name!r}: role must be 'train', 'val' or 'test', got {self.role!r}")

    def load(self, root: Path | None = None) -> trimesh.Trimesh:
        p = Path(self.path)
        return load_mesh(p if p.is_absolute() or root is None else Path(root) / p, self.scale)


@dataclass(frozen=True)
class DataSettings:
    """What the training cases are drawn from (section ``[data]`` of a training config).

    augment: how patients are made, "smooth" or "shapes" (see the module doc).
    patients_per_liver: augmented patients per training liver, the liver itself included.
    val_patients_per_liver: "smooth": of those, how many are held out for validation (the
    last ones); "shapes": patients per validation liver, the liver itself included.
    anisotropy ("smooth"): scale factors along three random orthogonal axes drawn in
    [1 − a, 1 + a]. shape_mm ("smooth"): (low, high) maximum displacement of a patient's
    smooth shape change. shapes: the generator's settings (``[data.shapes]``).
    stage1_cases / stage2_cases: cases per training patient; val_cases: per validation
    patient and stage. stage1_deformed: fraction of stage-1 cases with a smooth
    deformation (the matcher must cope with one). stage2_fem: fraction of stage-2 cases
    with a biomechanical deformation (``v2r synth --deform fem``), the rest smooth.
    stage2_gt: stage-2 cases keep their ground truth (for a supervised field; see the
    module doc). width, height: image size of the cases.
    seed: the data's own seed.
    """

    augment: str = "smooth"
    patients_per_liver: int = 12
    val_patients_per_liver: int = 2
    anisotropy: float = 0.12
    shape_mm: tuple[float, float] = (8.0, 25.0)
    stage1_cases: int = 8
    stage2_cases: int = 5
    val_cases: int = 3
    stage1_deformed: float = 0.5
    stage2_fem: float = 0.0
    stage2_gt: bool = False
    width: int = 480
    height: int = 270
    seed: int = 0
    shapes: ShapeSettings = field(default_factory=ShapeSettings)
    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    RANGES = {
        "patients_per_liver": "[1, inf)", "val_patients_per_liver": "[0, inf)", "anisotropy": "[0, 1)",
        "shape_mm": "[0, inf)", "stage1_cases": "[0, inf)", "stage2_cases": "[0, inf)",
        "val_cases": "[0, inf)", "stage1_deformed": "[0, 1]", "stage2_fem": "[0, 1]", "width": "[16, 8192]",
        "height": "[16, 8192]", "seed": "[0, 4294967295]"
    }

    def __post_init__(self):
        if self.augment not in AUGMENTERS:
            raise ValueError(f"augment must be one of {', '.join(AUGMENTERS)}, got {self.augment!r}")


@dataclass(frozen=True, eq=False)
class Patient:
    """One training or validation preop mesh. base: the real liver it was made from;
    sources: every real liver it was made from (two for an interpolation)."""

    name: str
    base: str
    mesh: trimesh.Trimesh
    validation: bool
    sources: tuple[str, ...] = ()


def mesh_hash(mesh: trimesh.Trimesh) -> str:
    """sha1 of a mesh's vertices (float64, rounded to µm) and faces: its identity."""
    h = hashlib.sha1()
    h.update(np.round(np.asarray(mesh.vertices, dtype=np.float64), 3).tobytes())
    h.update(np.asarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()


def augment_liver(mesh: trimesh.Trimesh, rng: np.random.Generator, anisotropy: float,
                  shape_mm: tuple[float, float]) -> trimesh.Trimesh:
    """A new liver from ``mesh``: scaled by factors in [1 − a, 1 + a] along random orthogonal
    axes about its centre, then a smooth shape change (:func:`v2r.synth.cases.smooth_deformation`)
    of ``shape_mm`` maximum displacement. Same faces and vertex order."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    c = v.mean(0)
    axis = rng.normal(size=3)
    r = rotation_from_axis_angle(axis / np.linalg.norm(axis) * rng.uniform(0, np.pi))
    s = rng.uniform(1 - anisotropy, 1 + anisotropy, 3)
    v = (v - c) @ r @ np.diag(s) @ r.T + c
    v = v + smooth_deformation(v, rng, float(rng.uniform(*shape_mm)))
    return trimesh.Trimesh(v, np.asarray(mesh.faces), process=False)


def _smooth_patients(livers, val_livers, s: DataSettings) -> list[Patient]:
    """``patients_per_liver`` patients per training liver (the first is the liver itself);
    the last ``val_patients_per_liver`` of each are validation patients."""
    if val_livers:
        raise InputError(None, 'a liver with role = "val" needs [data] augment = "shapes"')
    out = []
    for li, (name, mesh) in enumerate(livers):
        rng = np.random.default_rng([s.seed, li])
        for k in range(s.patients_per_liver):
            m = mesh if k == 0 else augment_liver(mesh, rng, s.anisotropy, s.shape_mm)
            val = k >= s.patients_per_liver - s.val_patients_per_liver
            out.append(Patient(f"{name}-{k:02d}", name, m, val, (name,)))
    return out


def _shape_patients(livers, val_livers, s: DataSettings) -> list[Patient]:
    """Training patients from the training livers (morphs and interpolations), validation
    patients from the validation livers alone (morphs, no interpolation) (:mod:`.shapes`)."""
    if not val_livers:
        raise InputError(None, '[data] augment = "shapes" validates on a liver with role = "val"; none is listed')
    train = generate_patients(livers, s.patients_per_liver, s.shapes, np.random.default_rng([s.seed, 1]))
    val = generate_patients(val_livers, s.val_patients_per_liver, s.shapes, np.random.default_rng([s.seed, 2]),
                            interpolate=False)
    check_source_split(train, {n for n, _ in val_livers})
    return ([Patient(p.name, p.sources[0], p.mesh, False, p.sources) for p in train]
            + [Patient(p.name, p.sources[0], p.mesh, True, p.sources) for p in val])


# [data] augment -> patients(training livers, validation livers, settings)
AUGMENTERS = {"smooth": _smooth_patients, "shapes": _shape_patients}


def make_patients(livers: list[tuple[str, trimesh.Trimesh]], s: DataSettings,
                  val_livers: list[tuple[str, trimesh.Trimesh]] = ()) -> list[Patient]:
    """The patients of a run (``s.augment``; see the module doc). livers / val_livers:
    (name, mesh in mm) of the training / validation livers."""
    return AUGMENTERS[s.augment](list(livers), list(val_livers), s)


def synth_settings(s: DataSettings, deform: str) -> SynthSettings:
    return SynthSettings(deform=deform, width=s.width, height=s.height, write_image=False)


@dataclass(frozen=True)
class CaseSpec:
    """One cached case: which patient, stage, deformation and synth seed."""

    index: int
    patient: int
    stage: str
    deform: str
    seed: int


def case_specs(patients: list[Patient], s: DataSettings) -> dict[str, list[CaseSpec]]:
    """The cases of every stage, fixed by the settings: {'stage1', 'stage1-val', 'stage2', 'stage2-val'}."""
    specs: dict[str, list[CaseSpec]] = {"stage1": [], "stage1-val": [], "stage2": [], "stage2-val": []}
    for pi, p in enumerate(patients):
        for stage in ("stage1", "stage2"):
            key = stage + ("-val" if p.validation else "")
            n = s.val_cases if p.validation else (s.stage1_cases if stage == "stage1" else s.stage2_cases)
            for k in range(n):
                rng = np.random.default_rng([s.seed, pi, 1 if stage == "stage1" else 2, k])
                seed = int(rng.integers(2**31))
                if stage == "stage2":
                    # no draw without fem cases: the smooth-only configs keep their cases
                    deform = "fem" if s.stage2_fem > 0 and rng.random() < s.stage2_fem else "smooth"
                else:
                    deform = "smooth" if rng.random() < s.stage1_deformed else "none"
                specs[key].append(CaseSpec(len(specs[key]), pi, key, deform, seed))
    return specs


def _atomic_npz(path: Path, arrays: dict) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".npz", dir=path.parent)
    os.close(fd)
    try:
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def build_case(spec: CaseSpec, patient: Patient, s: DataSettings, inputs: InputSettings, folder: Path,
               pos_radius_voxels: float, neg_radius_voxels: float) -> Path:
    """Synthesize one cached case (see the module doc) unless it exists; returns its path."""
    name = f"{spec.index:04d}"
    if spec.stage == "stage1":
        out = folder / spec.stage / f"{name}.npz"
        if out.exists():
            return out
        case = synthesize(patient.mesh, spec.seed, synth_settings(s, spec.deform), source=patient.name)
        x = prepare_inputs(case, inputs, spec.seed)
        c = gt_correspondences(x, case.preop.vertices, case.gt, pos_radius_voxels * x.voxel_mm,
                               neg_radius_voxels * x.voxel_mm)
        out.parent.mkdir(parents=True, exist_ok=True)
        _atomic_npz(out, {**x.to_npz(), "pairs": c.pairs, "model_unmatched": c.model_unmatched,
                          "obs_unmatched": c.obs_unmatched, "model_world": c.model_world})
        return out
    out = folder / spec.stage / name
    if (out / "case.json").is_file():
        return out
    case = synthesize(patient.mesh, spec.seed, synth_settings(s, spec.deform), source=patient.name)
    if spec.stage.startswith("stage2"):
        case = replace(case, gt=case.gt if s.stage2_gt else None,
                       extra={"training": {"patient": patient.name, "seed": spec.seed}})
    save_case(case, out, overwrite=True)
    return out


def build_cache(folder: Path, patients: list[Patient], s: DataSettings, inputs: InputSettings,
                pos_radius_voxels: float, neg_radius_voxels: float, progress=None) -> dict[str, list[Path]]:
    """Every cached case of every stage (built where missing). progress(done, total, name)."""
    folder = Path(folder)
    specs = case_specs(patients, s)
    total = sum(len(v) for v in specs.values())
    out: dict[str, list[Path]] = {}
    done = 0
    for stage, lst in specs.items():
        out[stage] = []
        for spec in lst:
            out[stage].append(build_case(spec, patients[spec.patient], s, inputs, folder, pos_radius_voxels,
                                         neg_radius_voxels))
            done += 1
            if progress:
                progress(done, total, f"{stage}/{spec.index:04d}")
    return out


# DataSettings fields newer than the cache format, at the values that make the older cases
LATER_DEFAULTS = {"stage2_fem": 0.0, "stage2_gt": False}


def cache_key(livers: list[tuple[str, str]], s: DataSettings, inputs: InputSettings, radii: tuple[float, float]) -> str:
    """Identity of a cache: the training livers' hashes and every setting the cases depend on.
    Settings added after a cache format was fixed count only away from their defaults, so
    the caches written before them keep their key."""
    data = {k: v for k, v in asdict(s).items() if k not in LATER_DEFAULTS or v != LATER_DEFAULTS[k]}
    d = {"livers": livers, "data": data, "inputs": asdict(inputs), "radii": radii, "format": 1}
    return hashlib.sha1(json.dumps(d, sort_keys=True, default=list).encode()).hexdigest()[:12]


def check_split(train: list[tuple[str, trimesh.Trimesh]], test: list[tuple[str, trimesh.Trimesh]]) -> None:
    """Raise InputError if a training liver is also a test liver (by name or by mesh)."""
    names = {n for n, _ in test}
    hashes = {mesh_hash(m): n for n, m in test}
    for n, m in train:
        if n in names:
            raise InputError(None, f"liver {n!r} is both a training and a test liver")
        if mesh_hash(m) in hashes:
            raise InputError(None, f"training liver {n!r} is the same mesh as test liver {hashes[mesh_hash(m)]!r}")


def load_stage2_case(path: Path, supervised: bool = False) -> tuple[Case, GroundTruth | None]:
    """A cached stage-2 case without its ground truth, and the ground truth apart (None
    unless ``supervised``). Raises if the cache disagrees: gt/ in a self-supervised run's
    case (it must not see any), or none in a supervised one's."""
    from ..io.case import load_case

    case = load_case(path)
    if case.gt is not None and not supervised:
        raise InputError(path, "a stage-2 training case holds gt/; stage 2 is self-supervised")
    if case.gt is None and supervised:
        raise InputError(path, "a stage-2 training case has no gt/ for the supervised field term")
    return replace(case, gt=None), case.gt
