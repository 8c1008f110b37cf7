"""The patient network: trained on simulations of one liver, it corrects the seed's pose and
deforms the liver in that liver's own elastic basis, in one forward pass.

The preop mesh is the same in every case of a patient, so its vertices are a fixed set: the
network reads ``N`` fixed preop samples (farthest points), each with what the observed clouds
say about it at the seed's pose, expressed in the seed-posed preop frame
(:func:`patient_features`), and returns a small rigid correction about the liver's centre and
the coefficients of the ``K`` lowest vibration modes of the linear-elastic volume model
(:mod:`v2r.elastic`, the model elastic ICP solves on), so the deformation is defined inside the
volume too and starts elastic ICP (``amortized+tto``) directly.

Shapes are in the docstrings; lengths in mm, preop frame unless said. No randomness at
inference: the same case, network and seed give the same result.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from ..geometry.transform import Similarity, rotation_from_axis_angle

# Offsets beyond this are clipped: a point that far is not this sample's data, mm.
CLIP_MM = 30.0
# The features' length scale, mm (inputs of order one).
FEATURE_MM = 10.0
FEATURES = 8
# Output scales: the network's raw outputs are of order one.
ROTATION_SCALE = 0.1   # rad
TRANSLATION_SCALE = 10.0  # mm
MODE_SCALE = 10.0      # mm (modes are normalised to a 1 mm largest vertex displacement)


@dataclass(frozen=True)
class PatientNetSettings:
    """The network and its inputs. samples: preop points read (N). modes: elastic modes
    predicted (K). point_hidden / point_out: the shared per-sample encoder's widths. hidden:
    the head's width; dropout: of its input while training (a patient's cases are few)."""

    samples: int = 512
    modes: int = 32
    point_hidden: int = 32
    point_out: int = 8
    hidden: int = 128
    dropout: float = 0.2

    RANGES = {"samples": "[8, 4096]", "modes": "[1, 256]", "point_hidden": "[1, 1024]",
              "point_out": "[1, 256]", "hidden": "[1, 4096]", "dropout": "[0, 1)"}


def forward(weights: dict[str, np.ndarray], features: np.ndarray) -> np.ndarray:
    """:class:`v2r.amortized.patient_net.PatientNet`'s forward pass in numpy (inference needs
    no torch): weights, its state dict as arrays; features (N, FEATURES) -> (6 + K,) raw."""
    relu = lambda a: np.maximum(a, 0.0)  # noqa: E731
    w = weights
    h = relu(features @ w["point.0.weight"].T + w["point.0.bias"])
    h = relu(h @ w["point.2.weight"].T + w["point.2.bias"]).reshape(-1)
    z = relu(h @ w["head.1.weight"].T + w["head.1.bias"])
    z = relu(z @ w["head.3.weight"].T + w["head.3.bias"])
    return z @ w["head.5.weight"].T + w["head.5.bias"]


def physical(raw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(6 + K,) raw outputs -> (ω (3,) rad, τ (3,) mm, α (K,) mm)."""
    raw = np.asarray(raw, dtype=np.float64)
    return raw[:3] * ROTATION_SCALE, raw[3:6] * TRANSLATION_SCALE, raw[6:] * MODE_SCALE


# ---------------------------------------------------------------- the preop's fixed parts

def elastic_modes(model, count: int) -> np.ndarray:
    """(count, n, 3) the lowest non-rigid vibration modes of the elastic model ``model``
    (:class:`v2r.elastic.ElasticModel`; K φ = λ M φ, M the lumped node volumes), node
    displacements scaled so that each mode's largest preop-vertex displacement is 1 mm, sign
    fixed (largest component positive). Deterministic (a fixed start vector)."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import eigsh

    k = sp.csr_matrix(model.stiffness, dtype=np.float64)
    n3 = k.shape[0]
    m = sp.diags(np.repeat(np.asarray(model.node_volumes, dtype=np.float64), 3))
    shift = -1e-6 * float(np.abs(k.diagonal()).mean()) / float(m.diagonal().mean())
    want = min(count + 6, n3 - 1)
    vals, vecs = eigsh(k, k=want, M=m, sigma=shift, which="LM", v0=np.ones(n3))
    order = np.argsort(vals)[6:6 + count]  # the six lowest are the rigid motions
    out = []
    for j in order:
        u = vecs[:, j].reshape(-1, 3)
        at = np.asarray(model.interp @ u)
        u = u / max(float(np.linalg.norm(at, axis=1).max()), 1e-12)
        flat = u.reshape(-1)
        u = u * (1.0 if flat[np.argmax(np.abs(flat))] >= 0 else -1.0)
        out.append(u)
    return np.stack(out)


# ---------------------------------------------------------------- the inputs

@dataclass(frozen=True, eq=False)
class Preop:
    """What the features need of the preop, computed once per patient. vertices: (V, 3);
    samples: (N,) vertex indices the network reads; owner: (V,) the sample each vertex is
    nearest to; tree: a cKDTree of the vertices."""

    vertices: np.ndarray
    samples: np.ndarray
    owner: np.ndarray
    tree: object

    @staticmethod
    def of(vertices: np.ndarray, samples: np.ndarray) -> "Preop":
        from scipy.spatial import cKDTree

        x = np.asarray(vertices, dtype=np.float64)
        owner = cKDTree(x[samples]).query(x)[1]
        return Preop(x, np.asarray(samples, np.int64), owner.astype(np.int64), cKDTree(x))


def patient_features(preop: Preop, observed: np.ndarray, observed_tree, pose: Similarity) -> np.ndarray:
    """(N, FEATURES) float32 what the observed clouds say about each preop sample at ``pose``
    (a metric rigid pose, preop -> world), in the seed-posed preop frame, mm / FEATURE_MM:

    - the offset from the posed sample to its nearest observed point (3) and how near that
      point is (exp(-d / 5 mm)), zero beyond CLIP_MM;
    - the mean offset of the observed points whose nearest preop vertex belongs to this
      sample (3), within CLIP_MM, and how many there are (log1p, scaled).

    observed: (M, 3) world mm; observed_tree: its cKDTree (built once per case).
    """
    r, t = pose.rotation, pose.translation
    xs = preop.vertices[preop.samples] @ r.T * pose.scale + t
    # bounded queries: beyond CLIP_MM a point is no sample's data (and the search prunes)
    d, j = observed_tree.query(xs, distance_upper_bound=CLIP_MM)
    found = np.isfinite(d)
    off = np.zeros_like(xs)
    off[found] = (observed[j[found]] - xs[found]) @ r  # world offsets turned into the preop frame
    near = np.where(found, np.exp(-np.where(found, d, 0.0) / 5.0), 0.0)
    q = (observed - t) @ r / pose.scale
    dv, jv = preop.tree.query(q, distance_upper_bound=CLIP_MM)
    keep = np.isfinite(dv)
    owner = preop.owner[jv[keep]]
    n = len(preop.samples)
    count = np.bincount(owner, minlength=n).astype(np.float64)
    pull = np.zeros((n, 3))
    for axis in range(3):
        pull[:, axis] = np.bincount(owner, weights=(q[keep] - preop.vertices[jv[keep]])[:, axis], minlength=n)
    pull /= np.maximum(count, 1.0)[:, None]
    f = np.concatenate([off / FEATURE_MM, near[:, None], pull / FEATURE_MM,
                        np.log1p(count)[:, None] / 3.0], axis=1)
    return f.astype(np.float32)


def corrected_pose(pose: Similarity, omega: np.ndarray, tau: np.ndarray, centre: np.ndarray) -> Similarity:
    """``pose`` after the network's rigid correction in the seed frame: x -> pose(R_ω (x - c) + c + τ).
    omega: (3,) rad; tau: (3,) mm; centre: (3,) preop mm."""
    rw = rotation_from_axis_angle(np.asarray(omega, dtype=np.float64))
    inner = Similarity(1.0, rw, np.asarray(centre) - rw @ np.asarray(centre) + np.asarray(tau))
    return pose.compose(inner)


# ---------------------------------------------------------------- the data's last word

@dataclass(frozen=True)
class ModalPrior:
    """The deformations this liver's simulations drew, in its modal basis: mean (K,) and
    inverse covariance (K, K) of the modes' coefficients (mm), fitted at training."""

    mean: np.ndarray
    precision: np.ndarray


def modal_prior(x: np.ndarray, targets: list[np.ndarray], modes_vertices: np.ndarray, ridge: float = 1e-2) -> ModalPrior:
    """The coefficients' statistics over simulated cases: each case's deformation (its targets
    (V, 3) world mm less their best rigid fit) projected on the modes (K, V, 3) by least squares."""
    from ..geometry.transform import umeyama

    a = modes_vertices.reshape(len(modes_vertices), -1).T  # (3V, K)
    coeffs = []
    for y in targets:
        pose = umeyama(x, y, with_scale=False)
        d = (y - pose.translation) @ pose.rotation - x
        coeffs.append(np.linalg.lstsq(a, d.reshape(-1), rcond=None)[0])
    c = np.asarray(coeffs)
    cov = np.cov(c.T) if len(c) > 1 else np.eye(a.shape[1])
    cov = np.atleast_2d(cov) + ridge * np.trace(np.atleast_2d(cov)) / a.shape[1] * np.eye(a.shape[1])
    return ModalPrior(c.mean(0), np.linalg.inv(cov))


def modal_refine(x: np.ndarray, normals: np.ndarray, modes_vertices: np.ndarray, prior: ModalPrior, centre: np.ndarray,
                 observed: np.ndarray, pose: Similarity, alpha: np.ndarray, iters: int = 4, sigma_mm: float = 1.5,
                 max_mm: float = 10.0, trim: float = 0.8, pose_sigma_deg: float = 3.0,
                 pose_sigma_mm: float = 5.0) -> tuple[Similarity, np.ndarray]:
    """Gauss-Newton on the observed points (point-to-plane, the worst ``1 - trim`` and those
    beyond ``max_mm`` left out) of a small rigid motion about ``centre`` and the modes'
    coefficients, under this liver's prior on the coefficients (:class:`ModalPrior`) and a
    prior on the motion away from ``pose`` (σ ``pose_sigma_deg`` / ``pose_sigma_mm``).
    x, normals: (V, 3) preop vertices and outward normals; modes_vertices: (K, V, 3);
    observed: (M, 3) world mm; alpha: (K,) the start. Returns (pose, alpha)."""
    from scipy.spatial import cKDTree

    k = len(alpha)
    alpha = np.asarray(alpha, dtype=np.float64).copy()
    moved = np.zeros(6)
    p_pose = np.diag(np.r_[np.full(3, 1.0 / np.radians(pose_sigma_deg) ** 2), np.full(3, 1.0 / pose_sigma_mm ** 2)])
    for _ in range(iters):
        shape = x + np.tensordot(alpha, modes_vertices, axes=1)
        q = (observed - pose.translation) @ pose.rotation / pose.scale
        d, j = cKDTree(shape).query(q, distance_upper_bound=max_mm)
        ok = np.isfinite(d)
        if ok.sum() < 10:
            break
        q, j, d = q[ok], j[ok], d[ok]
        keep = d <= np.quantile(d, trim)
        q, j = q[keep], j[keep]
        n = normals[j]
        e = ((q - shape[j]) * n).sum(1)
        jac = np.concatenate([np.cross(shape[j] - centre, n), n, np.einsum("kpd,pd->pk", modes_vertices[:, j], n)], 1)
        h = jac.T @ jac / sigma_mm ** 2
        g = jac.T @ e / sigma_mm ** 2
        h[:6, :6] += p_pose
        g[:6] -= p_pose @ moved
        h[6:, 6:] += prior.precision
        g[6:] -= prior.precision @ (alpha - prior.mean)
        step = np.linalg.solve(h + 1e-9 * np.trace(h) / len(h) * np.eye(len(h)), g)
        pose = corrected_pose(pose, step[:3], step[3:6], centre)
        moved += step[:6]
        alpha += step[6:6 + k]
    return pose, alpha


# ---------------------------------------------------------------- a trained network

@dataclass(frozen=True, eq=False)
class PatientNetwork:
    """A trained patient network with the preop parts it was trained on. weights: the
    network's state dict as arrays (:func:`forward`). modes_nodes: (K, n, 3) node modes of ``model``; modes_vertices: (K, V, 3) at
    the preop vertices; centre: (3,) the rotation centre (the vertices' mean); preop: the
    inputs' fixed parts; model: the elastic model (:mod:`v2r.elastic`); key: the cache key;
    meta: JSON-ready training record (settings, steps, validation)."""

    weights: dict
    modes_nodes: np.ndarray
    modes_vertices: np.ndarray
    centre: np.ndarray
    preop: Preop
    model: object
    key: str
    meta: dict
    normals: np.ndarray = None
    prior: ModalPrior = None

    def predict(self, case_obs: np.ndarray, obs_tree, pose: Similarity) -> tuple[Similarity, np.ndarray]:
        """One forward pass at ``pose`` (metric). case_obs: (M, 3) world mm. Returns (the
        corrected pose, the modes' coefficients (K,) mm)."""
        omega, tau, alpha = physical(forward(self.weights, patient_features(self.preop, case_obs, obs_tree, pose)))
        return corrected_pose(pose, omega, tau, self.centre), alpha

    def refine(self, case_obs: np.ndarray, pose: Similarity, alpha: np.ndarray, iters: int) -> tuple[Similarity, np.ndarray]:
        """:func:`modal_refine` under this liver's prior from the network's answer."""
        if iters == 0 or self.prior is None:
            return pose, alpha
        return modal_refine(self.preop.vertices, self.normals, self.modes_vertices, self.prior, self.centre,
                            case_obs, pose, alpha, iters)

    def deformation(self, alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(node displacements (n, 3), vertex displacements (V, 3)), mm, of coefficients (K,)."""
        return np.tensordot(alpha, self.modes_nodes, axes=1), np.tensordot(alpha, self.modes_vertices, axes=1)


def network_arrays(p: PatientNetwork) -> dict[str, np.ndarray]:
    """A patient network as arrays (the patient cache's entry): weights, modes, samples, meta."""
    arrays = {f"w/{k}": v for k, v in p.weights.items()}
    arrays.update(modes_nodes=p.modes_nodes, modes_vertices=p.modes_vertices, centre=p.centre,
                  samples=p.preop.samples, vertices=p.preop.vertices, normals=p.normals,
                  prior_mean=p.prior.mean, prior_precision=p.prior.precision,
                  meta=np.array(json.dumps(p.meta)))
    return arrays


def network_from_arrays(d: dict[str, np.ndarray], model=None) -> PatientNetwork:
    """The inverse of :func:`network_arrays` (``model``: the elastic model, for ``displacement_at``)."""
    meta = json.loads(str(d["meta"]))
    weights = {k[2:]: np.array(v) for k, v in d.items() if k.startswith("w/")}
    return PatientNetwork(weights, np.array(d["modes_nodes"]), np.array(d["modes_vertices"]), np.array(d["centre"]),
                          Preop.of(np.array(d["vertices"]), np.array(d["samples"])), model, "", meta,
                          np.array(d["normals"]), ModalPrior(np.array(d["prior_mean"]), np.array(d["prior_precision"])))
