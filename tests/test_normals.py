"""v2r.geometry.mesh.smoothed_vertex_normals: the preop's normals at the data's scale.

A segmentation's surface (marching cubes of CT-like voxels, 0.8 × 0.8 × 2 mm, decimated as
exports are) turns with its voxel steps; its normals at a few mm must follow the shape it
samples, and on a smooth surface they must not move.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from benchmarks.awkward_livers import decimate, marching_cubes
from v2r.geometry.mesh import outward_vertex_normals, smoothed_vertex_normals


def _angles_deg(a, b):
    return np.degrees(np.arccos(np.clip((a * b).sum(1), -1.0, 1.0)))


@pytest.fixture(scope="module")
def segmented_ellipsoid():
    """A voxelised ellipsoid (semi-axes 60, 45, 35 mm) exported like a segmentation: the
    surface, and the ellipsoid's own outward normals at its vertices."""
    r = np.array([60.0, 45.0, 35.0])
    voxel = (0.8, 0.8, 2.0)
    axes = [np.arange(-70.0, 70.0, h) for h in voxel]
    x, y, z = np.meshgrid(*axes, indexing="ij")
    labels = (x / r[0]) ** 2 + (y / r[1]) ** 2 + (z / r[2]) ** 2 <= 1.0
    v, f = decimate(*marching_cubes(labels, voxel, [a[0] for a in axes]), 4000)
    true = v / r**2  # the gradient of the ellipsoid's implicit function
    return v, f, true / np.linalg.norm(true, axis=1, keepdims=True)


def test_radius_zero_is_the_vertices_own_normals(segmented_ellipsoid):
    v, f, _ = segmented_ellipsoid
    assert np.array_equal(smoothed_vertex_normals(v, f, 0.0), outward_vertex_normals(v, f))


def test_a_segmentations_steps_are_smoothed_out(segmented_ellipsoid):
    v, f, true = segmented_ellipsoid
    own = _angles_deg(outward_vertex_normals(v, f), true)
    smooth = _angles_deg(smoothed_vertex_normals(v, f, 5.0), true)
    assert np.allclose(np.linalg.norm(smoothed_vertex_normals(v, f, 5.0), axis=1), 1.0)
    # the steps of 2 mm slices tilt the vertices' own normals by several degrees
    assert own.mean() > 4.0
    assert smooth.mean() < 0.4 * own.mean()
    assert np.percentile(smooth, 90) < np.percentile(own, 90)


def test_normals_at_some_vertices_are_those_of_every_vertex(segmented_ellipsoid):
    """``at`` asks for a few vertices (the placement search's anchors): the same normals as
    the whole mesh's, at those vertices, in the order asked; radius 0 too."""
    v, f, _ = segmented_ellipsoid
    at = np.array([17, 3, 900, 41])
    for radius in (5.0, 0.0):
        np.testing.assert_array_equal(smoothed_vertex_normals(v, f, radius, at), smoothed_vertex_normals(v, f, radius)[at])


def test_a_smooth_surface_keeps_its_normals_and_they_point_out():
    m = trimesh.creation.icosphere(subdivisions=4, radius=50.0)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)[:, ::-1]  # wound inward: repaired on a copy
    n = smoothed_vertex_normals(v, f, 5.0)
    radial = v / np.linalg.norm(v, axis=1, keepdims=True)
    assert _angles_deg(n, radial).max() < 1.0


def test_the_pipeline_keys_reach_both_stages():
    from v2r.pipeline import load_pipeline

    p = load_pipeline("tto")
    assert p.tto.normal_radius_mm == 5.0 and p.elastic_icp.normal_radius_mm == 5.0
    before = load_pipeline("research/tto-sharp-normals")
    assert before.tto.normal_radius_mm == 0.0 and before.elastic_icp.normal_radius_mm == 0.0
