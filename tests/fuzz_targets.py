"""Fuzz targets: every loader of user files, its valid seed files, and what a valid result is.

Each target writes the bytes under test to a file, calls the loader, and checks the
result; the loader may only return a valid object or raise :class:`v2r.errors.InputError`.
Used by tests/test_fuzz.py (a small derandomized budget) and benchmarks/fuzz.py (a long run).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Target:
    """name: what is fuzzed; filename: where its bytes go inside the work folder; seeds:
    valid files (bytes) to mutate; load(path, work): calls the loader and checks its result
    (AssertionError when the result is not valid)."""

    name: str
    filename: str
    seeds: tuple[bytes, ...]
    load: Callable[[Path, Path], None]


def _png(arr: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", arr)
    assert ok
    return buf.tobytes()


def _npy(arr: np.ndarray) -> bytes:
    b = io.BytesIO()
    np.save(b, arr)
    return b.getvalue()


def tiny_case(folder: Path) -> Path:
    """A small valid case (a 100 mm sphere as the preop, two 64 x 48 views) to mutate."""
    import trimesh

    from v2r.geometry.camera import Camera
    from v2r.io.case import Case, View, save_case

    sphere = trimesh.creation.icosphere(subdivisions=2, radius=50.0)
    cam = Camera(64, 48, 60.0, 60.0, 31.5, 23.5)
    mask = np.zeros((48, 64), bool)
    mask[10:38, 16:48] = True
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-20, 20, (200, 2)), rng.uniform(140, 160, 200)]
    views = (View("view0", cam, mask, pts, np.where(mask, 150.0, 0.0).astype(np.float32)),
             View("view1", cam, mask[::-1].copy(), pts + [1.0, 0.0, 0.0], ignore=~mask))
    return save_case(Case(sphere, views, notes="fuzz seed"), folder, overwrite=True)


def _check_mesh(m) -> None:
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    assert np.isfinite(v).all() and f.ndim == 2 and f.shape[1] == 3 and len(f) >= 4
    assert f.min() >= 0 and f.max() < len(v)


def targets(work: Path) -> list[Target]:
    """Every fuzz target, its seeds read from (or written into) ``work``."""
    import trimesh

    from v2r.amortized.training import DEFAULT_CONFIG, load_train_config
    from v2r.io.case import load_case, load_mesh, load_view, read_camera, read_mask, read_points
    from v2r.importers.intrinsics import read_intrinsics
    from v2r.importers.labels import liver_mask
    from v2r.importers.p2ilreg import read_cam_k, read_cam_poses
    from v2r.importers.rgbd import read_depth
    from v2r.pipeline import PipelineSettings, load_pipeline

    work.mkdir(parents=True, exist_ok=True)
    case = tiny_case(work / "seed-case")
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=60.0)

    def export(kind: str, **kw) -> bytes:
        return sphere.export(file_type=kind, **kw) if kind != "ply-ascii" else sphere.export(
            file_type="ply", encoding="ascii")

    def as_bytes(x) -> bytes:
        return x if isinstance(x, bytes) else x.encode()

    def load_case_json(p: Path, w: Path) -> None:
        c = load_case(p.parent)
        assert len(c.views) >= 1 and all(v.mask.shape == v.camera.size for v in c.views)

    def load_camera(p: Path, w: Path) -> None:
        cam = read_camera(p)
        assert cam.fx > 0 and cam.fy > 0 and cam.width > 0 and cam.height > 0
        assert np.isfinite(cam.world_from_camera).all()

    def load_any_mesh(p: Path, w: Path) -> None:
        _check_mesh(load_mesh(p))

    def load_cloud(p: Path, w: Path) -> None:
        pts = read_points(p)
        assert pts.ndim == 2 and pts.shape[1] == 3 and len(pts) and np.isfinite(pts).all()

    def load_mask(p: Path, w: Path) -> None:
        m = read_mask(p, (48, 64))
        assert m.dtype == bool and m.shape == (48, 64)

    def load_depth_view(p: Path, w: Path) -> None:
        v = load_view(p.parent, "view0")
        assert v.depth is None or (v.depth.shape == (48, 64) and np.isfinite(v.depth).all() and (v.depth >= 0).all())

    def load_pipeline_toml(p: Path, w: Path) -> None:
        assert isinstance(load_pipeline(p), PipelineSettings)

    def load_training_toml(p: Path, w: Path) -> None:
        load_train_config(p, w)

    def load_intrinsics(p: Path, w: Path) -> None:
        i = read_intrinsics(p)
        assert i.camera.fx > 0 and np.isfinite(i.distortion).all()

    def load_label(p: Path, w: Path) -> None:
        from v2r.errors import InputError

        try:
            m = liver_mask(p, "nonzero")
        except InputError:
            m = liver_mask(p, "zero")  # the other encoding; its InputError counts as refused
        assert m.dtype == bool and m.ndim == 2

    def load_cam_k(p: Path, w: Path) -> None:
        assert read_cam_k(p).shape == (3, 3)

    def load_cam_poses(p: Path, w: Path) -> None:
        for m in read_cam_poses(p).values():
            assert m.shape == (4, 4) and np.isfinite(m).all()

    def load_rgbd_depth(p: Path, w: Path) -> None:
        d = read_depth(p, 1.0, None)
        assert d.ndim == 2 and np.isfinite(d).all() and (d >= 0).all()

    view0 = case / "view0"
    cam_json = (view0 / "camera.json").read_bytes()
    gray = np.where(np.arange(48 * 64).reshape(48, 64) % 7 < 3, 255, 0).astype(np.uint8)
    from PIL import Image

    pal = io.BytesIO()
    im = Image.fromarray((gray > 0).astype(np.uint8), mode="P")
    im.putpalette([0, 0, 0, 128, 0, 0] + [0] * (3 * 254))
    im.save(pal, format="PNG")
    p2ilf_camera = (ROOT / "tests" / "data" / "p2ilf-patient2" / "camera.json").read_bytes()
    return [
        Target("case.json", "seed-case/case.json", ((case / "case.json").read_bytes(),), load_case_json),
        Target("camera.json", "camera.json", (cam_json, json.dumps(
            {"width": 1920, "height": 1080, "fx": 952.1, "fy": 952.1, "cx": 884.5, "cy": 553.7}).encode()),
            load_camera),
        Target("mesh.ply", "mesh.ply", (export("ply"), export("ply-ascii"), (case / "preop.ply").read_bytes()),
               load_any_mesh),
        Target("mesh.obj", "mesh.obj", (as_bytes(export("obj")),), load_any_mesh),
        Target("mesh.stl", "mesh.stl", (export("stl"), as_bytes(export("stl_ascii"))), load_any_mesh),
        Target("points.ply", "points.ply", ((view0 / "points.ply").read_bytes(),), load_cloud),
        Target("mask.png", "mask.png", ((view0 / "mask.png").read_bytes(), _png(gray)), load_mask),
        Target("depth.npy", "seed-case/view0/depth.npy", ((view0 / "depth.npy").read_bytes(),), load_depth_view),
        Target("pipeline.toml", "pipeline.toml", tuple((ROOT / "pipelines" / f"{n}.toml").read_bytes()
                                                       for n in ("tto", "rigid", "amortized-tto")), load_pipeline_toml),
        Target("training.toml", "training.toml", (DEFAULT_CONFIG.read_bytes(),), load_training_toml),
        Target("intrinsics.json", "intrinsics.json", (p2ilf_camera, json.dumps(
            {"width": 640, "height": 480, "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]],
             "dist": [0.1, -0.05, 0, 0, 0.01]}).encode()), load_intrinsics),
        Target("intrinsics.yml", "intrinsics.yml", (
            b"image_width: 640\nimage_height: 480\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
            b"  data: [500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0]\n"
            b"distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0.1, -0.05, 0.0, 0.0, 0.01]\n",
            b"%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ncamera_matrix: !!opencv-matrix\n"
            b"   rows: 3\n   cols: 3\n   dt: d\n   data: [ 500., 0., 320., 0., 500., 240., 0., 0., 1. ]\n"), load_intrinsics),
        Target("label.png", "label.png", (pal.getvalue(), _png(gray), _png((gray > 0).astype(np.uint8))), load_label),
        Target("CAM_K.yml", "CAM_K.yml", (b"{'00000': [{'cam_K': [500.0, 0.0, 96.0, 0.0, 500.0, 54.0, 0.0, 0.0, 1.0]}]}\n",),
               load_cam_k),
        Target("camPose.yml", "camPose.yml", (
            b"{'00012': [{'cam_R_c2w': [1, 0, 0, 0, 1, 0, 0, 0, 1], 'cam_t_c2w': [0, 0, 500]}],"
            b" '00013': [{'cam_R_c2w': [1, 0, 0, 0, 1, 0, 0, 0, 1], 'cam_t_c2w': [1, 0, 500]}]}\n",
            b"00012:\n- cam_R_c2w: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n  cam_t_c2w: [0, 0, 500]\n"), load_cam_poses),
        Target("rgbd depth .npy", "frame_depth.npy", (_npy(np.full((48, 64), 150.0, np.float32)),
                                                      _npy(np.full((48, 64), 150, np.uint16))), load_rgbd_depth),
        Target("rgbd depth .png", "frame_depth.png", (_png(np.full((48, 64), 150, np.uint16)),), load_rgbd_depth),
    ]


# ---------------------------------------------------------------- mutations

def mutate(seed: bytes, ops: list[tuple[int, int, int]]) -> bytes:
    """Apply ``ops`` (kind, position, value) to ``seed``: flip a bit, set a byte, insert a
    byte, delete a run, duplicate a run, truncate, or write an extreme number as text."""
    b = bytearray(seed)
    for kind, pos, val in ops:
        n = len(b)
        i = pos % (n + 1)
        if kind == 0 and n:
            b[i % n] ^= 1 << (val % 8)
        elif kind == 1 and n:
            b[i % n] = val % 256
        elif kind == 2:
            b[i:i] = bytes([val % 256])
        elif kind == 3:
            del b[i:i + 1 + val % 64]
        elif kind == 4 and n:
            j = i % n
            b[j:j] = b[j:j + 1 + val % 256]
        elif kind == 5:
            del b[i:]
        elif kind == 6:
            b[i:i] = (b"-1", b"0", b"1e308", b"nan", b"true", b"9" * 40, b"[[[[", b"\x00", b"-2147483648",
                      b"4294967295")[val % 10]
    return bytes(b)


@contextlib.contextmanager
def stderr_bytes():
    """Capture file descriptor 2 (C libraries print there directly); yields a list that
    receives what was written."""
    out: list[bytes] = []
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as f:
        os.dup2(f.fileno(), 2)
        try:
            yield out
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            f.seek(0)
            out.append(f.read())


def run_one(target: Target, data: bytes, work: Path) -> bool:
    """Write ``data`` where ``target`` reads it (in a fresh copy of the seed case when the
    target lives there) and load it; anything but InputError or a valid result raises.
    Returns whether the data was refused (InputError)."""
    from v2r.cli.support import quiet_libraries
    from v2r.errors import InputError

    path = work / target.filename
    if target.filename.startswith("seed-case/"):
        fresh = work / "case-under-test"
        if fresh.exists():
            shutil.rmtree(fresh)
        shutil.copytree(work / "seed-case", fresh)
        path = fresh / target.filename[len("seed-case/"):]
    path.write_bytes(data)
    refused = False
    # As under the CLI (which silences Python warnings and library logs): nothing may reach stderr.
    with quiet_libraries(), stderr_bytes() as printed:
        try:
            target.load(path, work)
        except InputError as e:
            text = str(e)
            assert text and "\n" not in text, f"InputError of more than one line: {text!r}"
            refused = True
    assert not printed[0], f"the loader printed to stderr: {printed[0][:300]!r}"
    return refused
