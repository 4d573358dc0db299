"""Object moments from parallel projections against exact mesh mass properties; template alignment."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from algorithms.shape3d.mesh import template
from algorithms.shape3d.moments import (
    angular_range_deg,
    projection_moments,
    rotation_to,
    silhouette_radius,
)
from algorithms.shape3d.phantoms import normalised_parallel3d, ring_b
from algorithms.shape3d.raycast import raycast_mesh
from algorithms.shape3d.reconstruct import _aligned_template

SHIFT = np.array([0.1, -0.2, 0.05])


@pytest.fixture(scope="module")
def offset_ring() -> tuple[trimesh.Trimesh, np.ndarray, object]:
    obj = ring_b()
    mesh = trimesh.Trimesh(obj.vertices * 0.7 + SHIFT, obj.faces, process=False)
    geo = normalised_parallel3d(48, np.linspace(0, 180, 24, endpoint=False))
    data = raycast_mesh(mesh.vertices, obj.faces, 1.0, geo, supersample=2)
    return mesh, data, geo


def exact_covariance(mesh: trimesh.Trimesh) -> np.ndarray:
    inertia = mesh.moment_inertia / mesh.mass  # about the centre of mass, unit density
    return np.trace(inertia) / 2 * np.eye(3) - inertia


def test_moments_match_the_mesh_mass_properties(offset_ring) -> None:  # noqa: ANN001
    mesh, data, geo = offset_ring
    m = projection_moments(data, geo)
    assert m is not None
    np.testing.assert_allclose(m.centroid, mesh.center_mass, atol=2e-3)
    np.testing.assert_allclose(m.covariance, exact_covariance(mesh), atol=1e-3)


def test_moments_survive_heavy_noise_and_find_the_ring_normal(offset_ring) -> None:  # noqa: ANN001
    mesh, data, geo = offset_ring
    rng = np.random.default_rng(0)
    noise = rng.standard_normal(data.shape)
    noisy = data + 0.4 * np.linalg.norm(data) / np.linalg.norm(noise) * noise
    m = projection_moments(noisy, geo)
    assert m is not None
    normal = np.linalg.eigh(exact_covariance(mesh))[1][:, 0]
    assert abs(m.least_spread_axis() @ normal) > 0.99
    np.testing.assert_allclose(m.centroid, mesh.center_mass, atol=0.01)


def test_limited_range_gives_no_moments(offset_ring) -> None:  # noqa: ANN001
    _, data, geo = offset_ring
    tilt = geo.with_angles(tuple(np.deg2rad(np.linspace(-30, 30, 24))))
    assert angular_range_deg(tilt) == pytest.approx(60.0, abs=3.0)
    assert projection_moments(data, tilt) is None


def test_rotation_to_takes_z_to_the_axis() -> None:
    for axis in ([0, 0, 1], [0, 0, -1], [1, 2, 3], [0.3, -1, 0]):
        a = np.asarray(axis, float) / np.linalg.norm(axis)
        r = rotation_to(a)
        np.testing.assert_allclose(r @ [0, 0, 1], a, atol=1e-12)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)


def test_torus_template_is_turned_into_the_ring_plane(offset_ring) -> None:  # noqa: ANN001
    mesh, data, geo = offset_ring
    (part,) = _aligned_template(template("torus"), data, geo, 1.0, "torus")
    aligned = trimesh.Trimesh(part.vertices, part.faces, process=False)
    normal = np.linalg.eigh(exact_covariance(mesh))[1][:, 0]
    template_axis = np.linalg.eigh(exact_covariance(aligned))[1][:, 0]
    assert abs(template_axis @ normal) > 0.99
    np.testing.assert_allclose(aligned.center_mass, mesh.center_mass, atol=0.01)


def test_silhouette_radius_of_an_offset_ball() -> None:
    """The size hint of a failed fit: a ball of radius 0.55 shifted off the axis reads 0.55."""
    from algorithms.geometry_schema import geometry_to_json
    from algorithms.shape3d.mesh import icosphere
    from algorithms.shape3d.reconstruct import normalisation_scale

    geo = normalised_parallel3d(48, np.linspace(0, 180, 12, endpoint=False))
    v, f = icosphere(0.55)
    data = raycast_mesh(v + np.array([0.1, 0.0, -0.05]), f, 1.0, geo, supersample=2)
    radius = silhouette_radius(data, geo, normalisation_scale(geo))
    assert radius is not None and abs(radius - 0.55) < 0.05, (radius, geometry_to_json(geo))
    assert silhouette_radius(np.zeros_like(data), geo, 1.0) is None
