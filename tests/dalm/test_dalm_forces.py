"""Eq. 7's residual term: the edge (Galerkin) integral against vertex samples."""

import numpy as np

from algorithms.dalm.alm import circle_alm
from algorithms.dalm.projection import DetectorModel, sample_residual_sum
from algorithms.dalm.solver import edge_residual_sums, interface_forces
from algorithms.geometry import Parallel2D, VolumeGrid

N = 64


def _setup() -> tuple:
    geometry = Parallel2D(
        angles=tuple(np.linspace(0, np.pi, 12, endpoint=False)),
        det_count=N,
        volume=VolumeGrid(shape=(N, N), voxel_size=(1.0, 1.0)),
    )
    det = DetectorModel.from_geometry(geometry)
    alm = circle_alm((N, N), 4.0, 0.5)
    edges, left, right = alm.interface_edges()
    inner = right >= 0
    return det, alm, (edges[inner], left[inner], right[inner])


def _vertex_samples(alm, edges, residual, det) -> np.ndarray:  # noqa: ANN001
    r_sum = np.zeros(len(alm.vertices))
    ends = np.unique(edges.ravel())
    r_sum[ends] = sample_residual_sum(alm.vertices[ends], residual, det)
    return r_sum


def test_edge_sums_integrate_a_linear_residual_exactly():
    det, alm, (edges, _l, _r) = _setup()
    rng = np.random.default_rng(0)
    offset, slope = rng.normal(size=(det.n_angles, 1)), rng.normal(size=(det.n_angles, 1))
    u = det.u0 + det.du * np.arange(det.n_det)[None, :]
    residual = offset + slope * u  # linear in the detector position at every angle
    ends = edge_residual_sums(alm.vertices, edges, residual, det, points=4)
    r_v = _vertex_samples(alm, edges, residual, det)
    r_a, r_b = r_v[edges[:, 0]], r_v[edges[:, 1]]
    # hat-weighted means of a function linear along the edge: (2 R_a + R_b) / 3, (R_a + 2 R_b) / 3
    np.testing.assert_allclose(ends[:, 0], (2 * r_a + r_b) / 3, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(ends[:, 1], (r_a + 2 * r_b) / 3, rtol=1e-9, atol=1e-9)


def test_edge_and_vertex_forces_agree_on_a_constant_residual():
    det, alm, interface = _setup()
    residual = np.full(det.shape, 0.7)
    r_v = _vertex_samples(alm, interface[0], residual, det)
    ends = edge_residual_sums(alm.vertices, interface[0], residual, det, points=4)
    v_vertex, f_vertex, _ = interface_forces(alm, r_v, 0.2, 0.0, 1.0, interface)
    v_edge, f_edge, _ = interface_forces(alm, r_v, 0.2, 0.0, 1.0, interface, ends)
    np.testing.assert_array_equal(v_vertex, v_edge)
    np.testing.assert_allclose(f_edge, f_vertex, rtol=1e-10, atol=1e-12)


def test_edge_integral_damps_detector_noise_in_the_forces():
    """White noise in the residual (what is left at convergence on noisy data) pushes vertices
    about a third less hard through the edge integral (RMS ratio 1.47 here): it averages every
    bin an edge projects onto, where a vertex sample interpolates two."""
    det, alm, interface = _setup()
    rng = np.random.default_rng(1)
    ratios = []
    for _ in range(5):
        residual = rng.normal(size=det.shape)
        r_v = _vertex_samples(alm, interface[0], residual, det)
        ends = edge_residual_sums(alm.vertices, interface[0], residual, det, points=4)
        _, f_vertex, _ = interface_forces(alm, r_v, 1.0, 0.0, 1.0, interface)
        _, f_edge, _ = interface_forces(alm, r_v, 1.0, 0.0, 1.0, interface, ends)
        ratios.append(np.sqrt(np.mean(f_vertex**2) / np.mean(f_edge**2)))
    assert np.median(ratios) > 1.3
