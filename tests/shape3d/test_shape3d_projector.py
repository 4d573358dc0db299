"""Exactness and gradients of the differentiable mesh projector (parallel and cone beam)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from algorithms.geometry import Cone3D, Parallel3D, VolumeGrid
from algorithms.shape3d.mesh import icosphere, mesh_volume, torus
from algorithms.shape3d.projector import MeshProjector, MeshTopology
from algorithms.shape3d.raycast import points_inside, raycast_mesh, voxelize


def _grid(n: int, extent: float = 2.0) -> VolumeGrid:
    return VolumeGrid(shape=(n, n, n), voxel_size=(extent / n,) * 3)


def _parallel(n: int, angles: int, offset: float = 0.0) -> Parallel3D:
    return Parallel3D(
        angles=tuple(np.linspace(0, np.pi, angles, endpoint=False) + 0.05),
        volume=_grid(n),
        det_rows=n,
        det_cols=n,
        det_spacing=(2.0 / n, 2.0 / n),
        center_offset=offset,
    )


def _cone(n: int, angles: int) -> Cone3D:
    return Cone3D(
        angles=tuple(np.linspace(0, 2 * np.pi, angles, endpoint=False) + 0.1),
        volume=_grid(n),
        det_rows=n,
        det_cols=n,
        det_spacing=(3.0 / n, 3.0 / n),
        source_origin=4.0,
        origin_detector=2.0,
        center_offset=-0.7,
    )


def _blob(subdivisions: int = 3) -> tuple[np.ndarray, np.ndarray]:
    v, f = icosphere(0.6, subdivisions)
    rot = Rotation.from_euler("xyz", [0.3, 0.7, 1.1]).as_matrix()
    return v @ rot.T * np.array([1.0, 0.7, 0.9]) + np.array([0.05, -0.03, 0.02]), f


def _project(geo, v, f, w=1.0, dtype=torch.float64, **kw):
    proj = MeshProjector(geo, dtype=dtype, **kw)
    weights = torch.full((len(f),), w, dtype=dtype)
    return proj(torch.tensor(v), torch.tensor(f), weights)


@pytest.mark.parametrize("make_geo", [lambda: _parallel(32, 5, 0.3), lambda: _cone(32, 5)])
def test_projector_matches_exact_ray_casting(make_geo):
    geo = make_geo()
    v, f = _blob()
    ref = raycast_mesh(v, f, np.ones(len(f)), geo)
    out = _project(geo, v, f)
    assert ref.max() > 0.5
    np.testing.assert_allclose(out.projections.numpy(), ref, atol=1e-10)
    assert out.num_broken == 0
    out32 = _project(geo, v, f, dtype=torch.float32)
    np.testing.assert_allclose(out32.projections.numpy(), ref, atol=2e-5)


def test_projector_torus_genus_one_matches_ray_casting():
    geo = _parallel(24, 4)
    rot = Rotation.from_euler("xy", [0.9, 0.4]).as_matrix()
    v, f = torus(0.5, 0.2, 24, rotation=rot)
    ref = raycast_mesh(v, f, 2.0, geo)
    out = _project(geo, v, f, w=2.0)
    np.testing.assert_allclose(out.projections.numpy(), ref, atol=1e-10)
    assert out.num_broken == 0


def test_projector_sphere_thickness_is_analytic_chord():
    # An inscribed icosphere lies inside the sphere: 0 <= analytic - mesh <= sagitta bound.
    n, radius = 48, 0.7
    geo = _parallel(n, 3)
    v, f = icosphere(radius, 5)
    out = _project(geo, v, f).projections.numpy()
    u = geo.det_col_centers()
    z = geo.det_row_centers()
    rr = u[None, :] ** 2 + z[:, None] ** 2
    chord = 2 * np.sqrt(np.clip(radius**2 - rr, 0, None))
    diff = chord[None] - out
    inner = rr[None].repeat(3, 0) < (0.95 * radius) ** 2
    assert diff[inner].min() > -1e-9
    assert diff[inner].max() < 2e-3 * 2 * radius * 3


def test_projector_ellipsoid_thickness_under_rotation():
    n = 40
    geo = _parallel(n, 4)
    axes = np.array([0.8, 0.5, 0.35])
    v, f = icosphere(1.0, 5)
    v = v * axes
    out = _project(geo, v, f).projections.numpy()
    # analytic chord of the ellipsoid along each parallel ray
    for a, theta in enumerate(geo.angles):
        d = np.array([np.sin(theta), -np.cos(theta), 0.0])
        eu = np.array([np.cos(theta), np.sin(theta), 0.0])
        uu, zz = np.meshgrid(geo.det_col_centers(), geo.det_row_centers())
        o = uu[..., None] * eu + zz[..., None] * np.array([0, 0, 1.0])
        od, dd = o / axes, d / axes
        qa = (dd**2).sum()
        qb = 2 * (od * dd).sum(-1)
        qc = (od**2).sum(-1) - 1
        disc = qb**2 - 4 * qa * qc
        chord = np.sqrt(np.clip(disc, 0, None)) / qa
        deep = disc > 0.2 * disc.max()
        err = np.abs(chord - out[a])[deep]
        assert err.max() < 0.01 * 2 * axes.max()


def test_projector_gradients_match_finite_differences_parallel_and_cone():
    v, f = _blob(0)
    faces = torch.tensor(f)
    topo = MeshTopology.from_faces(faces)
    for geo in (_parallel(10, 2), _cone(10, 2)):
        proj = MeshProjector(geo, dtype=torch.float64)
        probe = torch.randn(
            geo.data_shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1)
        )

        def fn(vv, mu, proj=proj, probe=probe):
            return (proj(vv, faces, mu.expand(len(f)), topo).projections * probe).sum()

        vv = torch.tensor(v, requires_grad=True)
        mu = torch.tensor([1.3], dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(fn, (vv, mu), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_top_left_rule_counts_shared_edges_once():
    # An axis-aligned cube whose edges and face diagonals run exactly through pixel centres.
    n = 16
    geo = Parallel3D(
        angles=(0.0, np.pi / 2),
        volume=_grid(n),
        det_rows=n,
        det_cols=n,
        det_spacing=(2.0 / n, 2.0 / n),
    )
    import trimesh

    half = 3.5 * 2.0 / n
    box = trimesh.creation.box(extents=(2 * half,) * 3)
    out = _project(geo, np.asarray(box.vertices), np.asarray(box.faces))
    vals = out.projections.numpy()
    assert out.num_broken == 0
    levels = np.unique(np.round(vals, 9))
    assert set(levels.tolist()) <= {0.0, round(2 * half, 9)}
    assert (np.isclose(vals, 2 * half)).sum() >= 2 * 6 * 6


def test_broken_mesh_pixels_are_detected():
    geo = _parallel(24, 3)
    v, f = _blob(2)
    out = _project(geo, v, f[1:])
    assert out.num_broken > 0
    full = _project(geo, v, f)
    assert full.num_broken == 0


def test_chunking_over_angles_does_not_change_the_result():
    geo = _parallel(24, 6)
    v, f = _blob(2)
    a = _project(geo, v, f).projections
    b = _project(geo, v, f, max_candidates=500).projections
    torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


def test_voxelize_and_inside_tests_agree_with_volume():
    v, f = _blob(3)
    grid = _grid(48)
    mask = voxelize(v, f, grid)
    vox_volume = mask.sum() * np.prod(grid.voxel_size)
    assert abs(vox_volume - mesh_volume(v, f)) / mesh_volume(v, f) < 0.02
    pts = np.array([[0.05, -0.03, 0.02], [0.95, 0.9, 0.9], [0.3, 0.0, 0.0]])
    np.testing.assert_array_equal(points_inside(pts, v, f), [True, False, True])


def test_projector_agrees_with_voxel_projector_on_voxelised_mesh():
    projector_mod = pytest.importorskip("algorithms.operators.projector")
    n = 32
    geo = _parallel(n, 4)
    v, f = _blob(3)
    mask = voxelize(v, f, geo.volume).astype(np.float32)
    op = projector_mod.make_projector(geo, device="cpu")
    voxel = op.forward(torch.tensor(mask)).numpy()
    mesh = _project(geo, v, f).projections.numpy()
    rel = np.linalg.norm(voxel - mesh) / np.linalg.norm(mesh)
    assert rel < 0.05
