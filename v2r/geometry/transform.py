"""Similarity transforms ``x' = s R x + t`` (mm) and 4x4 rigid poses."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Similarity:
    """``apply(x) = scale * rotation @ x + translation``.

    scale: float (unitless); rotation: (3, 3) proper rotation; translation: (3,) mm.
    JSON schema (``gt/transform.json`` and ``result.json``):
    ``{"scale": s, "rotation": [[...], [...], [...]], "translation": [tx, ty, tz]}``.
    """

    scale: float = 1.0
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        object.__setattr__(self, "scale", float(self.scale))
        object.__setattr__(self, "rotation", np.asarray(self.rotation, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "translation", np.asarray(self.translation, dtype=np.float64).reshape(3))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """points: (N, 3) mm -> (N, 3) mm."""
        return self.scale * np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation

    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous matrix of the transform."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def compose(self, inner: "Similarity") -> "Similarity":
        """``self ∘ inner``: apply ``inner`` first."""
        return Similarity(
            self.scale * inner.scale,
            self.rotation @ inner.rotation,
            self.scale * self.rotation @ inner.translation + self.translation,
        )

    def inverse(self) -> "Similarity":
        rt = self.rotation.T
        return Similarity(1.0 / self.scale, rt, -(rt @ self.translation) / self.scale)

    @staticmethod
    def from_matrix(m: np.ndarray) -> "Similarity":
        """Split a (4, 4) matrix ``[sR | t]`` with s > 0 into scale, rotation, translation."""
        m = np.asarray(m, dtype=np.float64)
        a = m[:3, :3]
        s = float(np.cbrt(np.linalg.det(a)))
        return Similarity(s, a / s, m[:3, 3])

    def to_json(self) -> dict:
        return {
            "scale": self.scale,
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
        }

    @staticmethod
    def from_json(d: dict) -> "Similarity":
        return Similarity(d.get("scale", 1.0), d["rotation"], d["translation"])


def pose_change(before: Similarity, after: Similarity, point: np.ndarray) -> tuple[float, float]:
    """How far ``after`` is from ``before``: (the angle of the rotation between them, degrees;
    how far ``point``, (3,) preop frame mm, moves between its two posed places, mm)."""
    from scipy.spatial.transform import Rotation

    angle = np.degrees(Rotation.from_matrix(before.rotation.T @ after.rotation).magnitude())
    point = np.asarray(point, dtype=np.float64)[None]
    return float(angle), float(np.linalg.norm(after.apply(point) - before.apply(point)))


def rotation_angle_deg(r1: np.ndarray, r2: np.ndarray) -> float:
    """The angle of the rotation between r1 and r2 (3, 3), degrees, from the trace of r1ᵀ r2
    (GeoTransformer's RRE; the seed's distinct-pose tests)."""
    c = (np.trace(np.asarray(r1).T @ np.asarray(r2)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def is_rotation(r: np.ndarray, atol: float = 1e-4) -> bool:
    r = np.asarray(r, dtype=np.float64)
    return r.shape == (3, 3) and np.allclose(r.T @ r, np.eye(3), atol=atol) and np.linalg.det(r) > 0


def rigid_inverse(m: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid pose ``[R | t]``."""
    out = np.eye(4)
    out[:3, :3] = m[:3, :3].T
    out[:3, 3] = -m[:3, :3].T @ m[:3, 3]
    return out


def transform_points(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) pose to points (N, 3) mm."""
    return np.asarray(points, dtype=np.float64) @ m[:3, :3].T + m[:3, 3]


def rotation_from_axis_angle(axis_angle: np.ndarray) -> np.ndarray:
    """Rodrigues: (3,) axis * angle in radians -> (3, 3)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(axis_angle, dtype=np.float64)).as_matrix()


def turned_about(tf: Similarity, axis_angle: np.ndarray, centre: np.ndarray) -> Similarity:
    """``tf`` followed by the rotation ``axis_angle`` (3,) (axis * radians, world frame) about
    the world point ``tf(centre)``: the posed shape turned in place. centre: (3,) in the
    frame ``tf`` maps from (the preop frame), mm."""
    r = rotation_from_axis_angle(axis_angle)
    c = tf.apply(np.asarray(centre, dtype=np.float64)[None])[0]
    return Similarity(tf.scale, r @ tf.rotation, r @ (tf.translation - c) + c)


def umeyama(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None,
            with_scale: bool = True) -> Similarity:
    """Least-squares similarity with ``dst ≈ s R src + t`` (Umeyama 1991).

    src, dst: (N, 3) mm, N >= 3; weights: (N,) >= 0 or None.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / max(w.sum(), 1e-12)
    mu_s = w @ src
    mu_d = w @ dst
    xs = src - mu_s
    xd = dst - mu_d
    cov = (xd * w[:, None]).T @ xs
    u, d, vt = np.linalg.svd(cov)
    e = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        e[2] = -1.0
    r = u @ np.diag(e) @ vt
    if with_scale:
        var_s = float(w @ (xs**2).sum(1))
        s = float((d * e).sum() / max(var_s, 1e-12))
    else:
        s = 1.0
    t = mu_d - s * r @ mu_s
    return Similarity(s, r, t)


# A pose preop -> world: its scale is near 1 (a unit mix-up is 10x or 1000x off), and its
# translation a camera's distance from a liver in the preop file's coordinates (CT frames put
# the liver within a metre of their origin); 10 m is no pose of a laparoscope.
POSE_SCALE = (0.1, 10.0)
POSE_TRANSLATION_MM = 1e4
# A transform file is a few hundred bytes (a result.json a few hundred kB).
MAX_TRANSFORM_BYTES = 16 * 2**20


def checked_similarity(scale, rotation, translation, path=None) -> Similarity:
    """A :class:`Similarity` from raw values, or an InputError naming ``path``: finite,
    a proper rotation (orthonormal, det +1), a scale in ``POSE_SCALE`` and a translation
    within ``POSE_TRANSLATION_MM`` (``--init``, ``deformation.npz``)."""
    from ..errors import InputError

    try:
        if isinstance(scale, bool) or not isinstance(scale, (int, float, np.number, np.ndarray)):
            raise ValueError("scale must be a number")
        s = float(np.asarray(scale, dtype=np.float64).reshape(()))
        r = np.asarray(rotation, dtype=np.float64)
        t = np.asarray(translation, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(path, f"malformed transform ({e})") from None
    if r.shape != (3, 3) or t.shape != (3,) or not (np.isfinite(r).all() and np.isfinite(t).all()):
        raise InputError(path, "rotation must be 3 x 3 and translation 3 finite numbers (mm)")
    if not is_rotation(r, atol=1e-3):
        raise InputError(path, "rotation is not a proper rotation matrix (orthonormal, det +1)")
    if not (np.isfinite(s) and POSE_SCALE[0] <= s <= POSE_SCALE[1]):
        raise InputError(path, f"scale {s:g} is outside {POSE_SCALE[0]:g}-{POSE_SCALE[1]:g} (a pose's scale is "
                               "near 1; lengths are in mm)")
    if np.abs(t).max() > POSE_TRANSLATION_MM:
        raise InputError(path, f"translation {np.abs(t).max():.4g} mm is beyond {POSE_TRANSLATION_MM:g} mm "
                               "(no pose of a laparoscope; lengths are in mm)")
    return Similarity(s, r, t)


def read_transform(path) -> Similarity:
    """A similarity preop → world (mm) from a JSON file: ``gt/transform.json``'s schema
    (``scale``, ``rotation``, ``translation``) or a ``result.json`` (its ``transform``).

    Raises InputError (one line naming the file) for a missing, unreadable, oversized or
    malformed file, one that is not a regular file (a FIFO, /dev/zero), or an implausible
    pose (:func:`checked_similarity`).
    """
    from pathlib import Path

    from ..errors import InputError
    from ..io.jsonio import read_json

    path = Path(path)
    d = read_json(path, MAX_TRANSFORM_BYTES)
    if isinstance(d.get("transform"), dict):
        d = d["transform"]
    if "rotation" not in d or "translation" not in d:
        raise InputError(path, "needs 'rotation' (3 x 3) and 'translation' (3, mm), and optionally 'scale'")
    return checked_similarity(d.get("scale", 1.0), d["rotation"], d["translation"], path)


def without_rigid_motion(x: np.ndarray, disp: np.ndarray, inside: np.ndarray | None = None,
                         inside_disp: np.ndarray | None = None, fit_on: np.ndarray | None = None):
    """(V, 3) mm: the displacement ``disp`` of points ``x`` (V, 3) left after removing its best
    rigid fit (x + disp ≈ R x + t).

    inside, inside_disp: (T, 3) further points (e.g. subsurface targets) and their
    displacement: the same rigid motion (fitted on ``x`` alone) is removed from them too,
    and (disp', inside_disp') is returned. fit_on: indices (or a slice) of the points of
    ``x`` the fit uses (None: all), e.g. a mesh's vertices that some face uses."""
    on = slice(None) if fit_on is None else fit_on
    fit = umeyama(x[on], (x + disp)[on], with_scale=False)
    # x + d' = fit^-1 (x + disp): what remains when the rigid motion is undone.
    out = fit.inverse().apply(x + disp) - x
    if inside is None:
        return out
    return out, fit.inverse().apply(inside + inside_disp) - inside
