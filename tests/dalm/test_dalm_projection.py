"""ALM forward projection (paper A Algorithm 1) against exact polygon line integrals and an image projector."""

import numpy as np
import pytest

from algorithms.dalm.alm import ALM, circle_alm
from algorithms.dalm.projection import (
    DetectorModel,
    project_alm,
    project_label_sinograms,
    triangle_system_matrix,
)
from algorithms.geometry import Fan2D, Parallel2D, VolumeGrid
from algorithms.phantoms.analytic import Polygon, line_integrals
from algorithms.rays import ray_bundle


def _geometries(n: int = 32) -> list:
    grid = VolumeGrid(shape=(n, n), voxel_size=(0.5, 0.5))
    par = Parallel2D(
        angles=tuple(np.linspace(0, np.pi, 9, endpoint=False)),
        det_count=40,
        det_spacing=0.5,
        center_offset=0.7,
        volume=grid,
    )
    fan = Fan2D(
        angles=tuple(np.linspace(0, 2 * np.pi, 9, endpoint=False)),
        det_count=60,
        det_spacing=0.6,
        center_offset=-1.3,
        source_origin=40.0,
        origin_detector=20.0,
        volume=grid,
    )
    return [par, fan]


def _three_label_alm(rng: np.random.Generator, n: int = 32) -> ALM:
    """A jittered circle mesh with a second material in one half of the disk."""
    alm = circle_alm((n, n), 4.0, 0.6)
    inner = ~alm.boundary_vertices()
    alm.vertices[inner] += rng.uniform(-0.6, 0.6, (int(inner.sum()), 2))
    centroid = alm.vertices[alm.triangles].mean(axis=1)
    alm.labels[(alm.labels == 1) & (centroid[:, 0] > 2.0)] = 2
    alm.attenuations = np.array([0.0, 0.7, 1.3])
    return alm


@pytest.mark.parametrize("kind", [0, 1], ids=["parallel", "fan"])
def test_alm_projection_equals_exact_polygon_integrals(rng, kind):
    geometry = _geometries()[kind]
    alm = _three_label_alm(rng)
    det = DetectorModel.from_geometry(geometry)
    estimate, per_label = project_alm(alm, det)
    # reference: every labelled triangle as an exact polygon in world units
    pixel = geometry.volume.voxel_size[0]
    shapes = [
        Polygon(
            vertices=tuple(map(tuple, alm.vertices[t] * pixel)), value=alm.attenuations[lab] / pixel
        )
        for t, lab in zip(alm.triangles, alm.labels, strict=True)
        if lab > 0
    ]
    origins, directions = ray_bundle(geometry)
    reference = line_integrals(shapes, origins, directions)
    assert reference.max() > 5.0  # the rays do see the object
    np.testing.assert_allclose(estimate, reference, rtol=0, atol=1e-9 * reference.max())
    # the per-label sinograms are the labels' own chord lengths (pixel units)
    assert per_label.shape == (3, *geometry.sinogram_shape)
    # the domain boundary is not projected, so the background sees minus everything else
    np.testing.assert_allclose(per_label[0], -(per_label[1] + per_label[2]), atol=1e-9)
    assert per_label[2].max() > 1.0 and per_label[1].max() > 1.0
    np.testing.assert_allclose(np.tensordot(alm.attenuations, per_label, axes=1), estimate)


def test_triangle_system_matrix_matches_edge_projection(rng):
    geometry = _geometries()[1]
    alm = _three_label_alm(rng)
    det = DetectorModel.from_geometry(geometry)
    system = triangle_system_matrix(alm.vertices, alm.triangles, det)
    edges, left, right = alm.interface_edges()
    per_label = project_label_sinograms(alm.vertices, edges, left, right, 3, det)
    for label in (1, 2):
        indicator = (alm.labels == label).astype(float)
        np.testing.assert_allclose(
            (system @ indicator).reshape(det.shape), per_label[label], atol=1e-9
        )


def test_alm_projection_agrees_with_image_projector_on_fine_raster(rng):
    from algorithms.operators.projector import make_projector

    torch = pytest.importorskip("torch")
    n = 32
    alm = _three_label_alm(rng, n)
    coarse = Parallel2D(
        angles=tuple(np.linspace(0, np.pi, 12, endpoint=False)),
        det_count=48,
        volume=VolumeGrid(shape=(n, n), voxel_size=(1.0, 1.0)),
    )
    fine_grid = VolumeGrid(shape=(2 * n, 2 * n), voxel_size=(0.5, 0.5))
    # the mesh projector samples each pixel's centre ray; a half-pitch detector of 95 pixels has
    # one ray per voxel (no supersampling) and every second one on a coarse pixel's centre
    fine = Parallel2D(angles=coarse.angles, det_count=95, det_spacing=0.5, volume=fine_grid)
    op = make_projector(fine)
    image = torch.as_tensor(alm.image((2 * n, 2 * n), supersample=4))
    by_image = op.forward(image).numpy().astype(np.float64)[:, ::2]
    by_mesh, _ = project_alm(alm, DetectorModel.from_geometry(coarse))
    rel = np.linalg.norm(by_image - by_mesh) / np.linalg.norm(by_mesh)
    assert rel < 0.02
