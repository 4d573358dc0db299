"""Surface fitting: regularisers, large-steps solve, single and nested fits, remeshing, the pipeline."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from algorithms.geometry import Parallel3D
from algorithms.shape3d.largesteps import SmoothingSystem
from algorithms.shape3d.losses import (
    MeshStructure,
    edge_term,
    flatten_term,
    laplacian_term,
    nesting_violations,
    smoothed_curvature_normal,
    umbrella,
)
from algorithms.shape3d.mesh import MeshPart, icosphere, is_closed_manifold, mesh_volume, remesh
from algorithms.shape3d.phantoms import core_shell, normalised_parallel3d
from algorithms.shape3d.raycast import raycast_mesh
from algorithms.shape3d.reconstruct import (
    ShapeOptions,
    _tangential,
    _vertex_normals,
    reconstruct_shape,
    relative_volume_error,
)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    # The fits are many small ops: on a shared machine, extra threads only oversubscribe it.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _geometry(n: int, angles_deg: np.ndarray) -> Parallel3D:
    return normalised_parallel3d(n, angles_deg, units="mm")


def _ellipsoid(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """The test ellipsoid (semi-axes 0.6, 0.45, 0.5) as an icosphere mesh."""
    v, f = icosphere(1.0, subdivisions)
    return v * np.array([0.6, 0.45, 0.5]), f


def _small_fit(iterations: int = 40, **overrides: object) -> ShapeOptions:
    """A short fit on a coarse template: no remesh, a larger step, beta = 1 (the paper's 4 was
    tuned for ~20k faces and would shrink a 1280-face template)."""
    kw: dict = {
        "iterations": iterations,
        "remesh_at": (),
        "learning_rate": 0.02,
        "lr_halve_at": iterations - 10,
        "edge": 1.0,
        "laplacian": 0.0,
    }
    return ShapeOptions(**(kw | overrides))


def test_regularisers_measure_what_they_claim():
    v, f = icosphere(0.5, 2)
    x = torch.tensor(v)
    s = MeshStructure.build(torch.tensor(f), len(v))
    lengths = (x[s.edges[:, 0]] - x[s.edges[:, 1]]).norm(dim=1)
    assert float(edge_term(x, s)) == pytest.approx(0.5 * float(lengths.square().mean()))
    spiky = x.clone()
    spiky[0] *= 1.8
    assert float(laplacian_term(spiky, s)) > 2 * float(laplacian_term(x, s))
    assert float(flatten_term(spiky, s)) > 2 * float(flatten_term(x, s))
    with pytest.raises(ValueError, match="closed manifold"):
        MeshStructure.build(torch.tensor(f[1:]), len(v))


def test_tangential_edge_gradient_evens_edges_without_shrinking():
    v, f = icosphere(0.5, 3)
    rng = np.random.default_rng(0)
    x = torch.tensor(v * (1 + 0.02 * rng.standard_normal((len(v), 1))), requires_grad=True)
    faces = torch.tensor(f)
    s = MeshStructure.build(faces, len(v))
    xt = _tangential(x, faces)
    assert torch.equal(xt, x)  # same value
    edge_term(xt, s).backward()
    g = x.grad
    normals = _vertex_normals(x.detach(), faces)
    along_normal = (g * normals).sum(dim=1).abs()
    assert float(along_normal.max()) < 1e-9 * float(g.norm(dim=1).max())
    x_plain = x.detach().clone().requires_grad_(True)
    edge_term(x_plain, s).backward()
    # The plain gradient points inward (mean-curvature flow): a descent step shrinks the sphere.
    assert float((x_plain.grad * normals).sum(dim=1).mean()) > 0.3 * float(
        x_plain.grad.norm(dim=1).mean()
    )
    assert float(g.norm()) > 0.05 * float(x_plain.grad.norm())  # tangential part is kept


def test_curvature_reference_leaves_the_shape_and_penalises_noise():
    v, f = icosphere(0.5, 4)
    faces = torch.tensor(f)
    x = torch.tensor(v)
    s = MeshStructure.build(faces, len(v))
    normals = _vertex_normals(x, faces)
    ref = smoothed_curvature_normal(x, normals, s, passes=4)
    # A smooth sphere's own curvature (the umbrella's normal part) is not penalised once it is
    # the reference; the tangential part (mesh irregularity) still is.
    lap = umbrella(x, s)
    normal_part = (lap * normals).sum(dim=1).square().mean()
    assert float(((lap - ref) * normals).sum(dim=1).square().mean()) < 0.01 * float(normal_part)
    # ... while vertex noise on top of it still is, nearly in full.
    rng = np.random.default_rng(1)
    noise = torch.tensor(0.003 * rng.standard_normal(v.shape))
    noisy_penalty = float(laplacian_term(x + noise, s, ref))
    assert noisy_penalty > 0.5 * float(laplacian_term(x + noise, s) - laplacian_term(x, s))
    assert noisy_penalty > 10 * float(laplacian_term(x, s, ref))


def test_large_steps_solve_inverts_the_smoothing_matrix_and_is_differentiable():
    v, f = icosphere(0.5, 1)
    s = MeshStructure.build(torch.tensor(f), len(v))
    system = SmoothingSystem(s.edges.numpy(), len(v), lam=5.0)
    x = torch.tensor(v)
    torch.testing.assert_close(system.solve(system.to_u(x)), x)
    u = torch.randn(len(v), 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda uu: system.solve(uu).sin().sum(), (u,))


def test_remesh_keeps_a_closed_mesh_and_its_volume():
    v, f = icosphere(0.5, 3)
    nv, nf, ok = remesh(v, f, 3000)
    assert ok and is_closed_manifold(nf)
    assert 2000 < len(nf) < 4000
    assert mesh_volume(nv, nf) == pytest.approx(mesh_volume(v, f), rel=0.03)


def test_a_later_remesh_restores_the_resolution_a_failed_first_one_missed():
    from algorithms.shape3d.reconstruct import _remesh_parts

    v, f = icosphere(0.4, subdivisions=3)  # 1280 faces, as if the first remesh had not taken
    parts = [MeshPart(v, f, inside=1)]
    opt = ShapeOptions(target_faces=4000)
    later, info = _remesh_parts(parts, v, 120, opt, first=False)
    assert info["parts"][0]["ok"] and abs(len(later[0].faces) - 4000) < 100
    kept, _ = _remesh_parts(later, later[0].vertices, 180, opt, first=False)
    assert abs(len(kept[0].faces) - len(later[0].faces)) < 100  # a repair keeps the resolution


def test_sphere_template_fits_an_ellipsoid_and_its_attenuation():
    geo = _geometry(16, np.linspace(0, 180, 10, endpoint=False))
    v, f = _ellipsoid(4)
    data = raycast_mesh(v, f, 1.5, geo, supersample=2)
    res = reconstruct_shape(data, geo, _small_fit(60))
    rec = res.convergence
    assert rec[-1]["residual"] < 0.3 * rec[0]["residual"]
    assert relative_volume_error(res.volumes()[1], mesh_volume(v, f)) < 0.08
    assert res.attenuations[1] == pytest.approx(1.5, rel=0.1)
    assert res.broken_pixels == 0


@pytest.mark.slow
def test_nested_template_recovers_core_and_shell_volumes_at_limited_tilt():
    parts = core_shell(3)
    geo = _geometry(32, np.arange(-72, 73, 6.0))
    data = sum(
        raycast_mesh(
            p.vertices, p.faces, {1: 1.0, 2: 1.5}[p.inside], geo, supersample=2
        )  # jumps: core mu 2.5
        for p in parts
    )
    opt = ShapeOptions(template="nested", iterations=100, remesh_at=(), edge=1.0)
    res = reconstruct_shape(data, geo, opt)
    shell_true = parts[0].volume - parts[1].volume
    vols = res.volumes()
    # a smoke test of the nested machinery at 32^2 and 100 iterations (accuracy: the benchmark)
    assert relative_volume_error(vols[1], shell_true) < 0.3
    assert relative_volume_error(vols[2], parts[1].volume) < 0.3
    checks = [e for e in res.events if e["event"] == "nesting_check"]
    assert checks and checks[-1]["ok"]


def test_nesting_check_flags_an_escaping_inner_part():
    vo, fo = icosphere(0.5, 2)
    vi, fi = icosphere(0.25, 2)
    assert nesting_violations((vi, fi), (vo, fo)) == {
        "inner_vertices_outside": 0,
        "outer_vertices_inside": 0,
    }
    moved = vi + np.array([0.4, 0.0, 0.0])
    assert nesting_violations((moved, fi), (vo, fo))["inner_vertices_outside"] > 0


def test_cli_reconstruct_writes_mesh_volumes_and_convergence(tmp_path):
    from service.cli import main

    data = tmp_path / "blob.h5"
    assert (
        main(
            [
                "simulate", "mesh-blob_a", "--type", "parallel3d", "--angles", "8",
                "--size", "16", "-o", str(data),
            ]
        )
        == 0
    )  # fmt: skip
    out = tmp_path / "out"
    code = main(
        [
            "reconstruct", str(data), "--algorithm", "shape3d", "--param", "iterations=12",
            "--param", "remesh_at=[6]", "--param", "target_faces=600",
            "--param", "voxelize=true", "-o", str(out),
        ]
    )  # fmt: skip
    assert code == 0
    result = json.loads((out / "result.json").read_text())
    assert result["volumes"]["1"] > 0 and result["faces"]["1"] > 100
    assert result["center_offset_used"] == 0.0 and result["center_offset_method"] == "given"
    conv = json.loads((out / "convergence.json").read_text())
    assert len(conv["records"]) == 12 and "broken" in conv["records"][0]
    import trimesh

    scene = trimesh.load(out / "mesh.glb")
    assert len(scene.geometry) == 1
    import h5py

    with h5py.File(out / "segmentation.h5") as h:
        assert h["labels"][()].max() == 1


def test_mesh_part_volume_of_nested_materials():
    from algorithms.shape3d.reconstruct import ShapeResult

    vo, fo = icosphere(0.5, 3)
    vi, fi = icosphere(0.25, 3)
    res = ShapeResult(
        parts=[MeshPart(vo, fo, 1, 0), MeshPart(vi, fi, 2, 1)],
        attenuations={1: 1, 2: 2},
        convergence=[],
    )
    vols = res.volumes()
    assert vols[2] == pytest.approx(mesh_volume(vi, fi))
    assert vols[1] == pytest.approx(mesh_volume(vo, fo) - mesh_volume(vi, fi))


def test_known_attenuations_are_held_fixed():
    geo = _geometry(16, np.linspace(-18, 18, 7))
    v, f = _ellipsoid(4)
    data = raycast_mesh(v, f, 1.5, geo, supersample=2)
    res = reconstruct_shape(data, geo, _small_fit(attenuations=(1.5,), fit_attenuations=False))
    assert res.attenuations[1] == pytest.approx(1.5, rel=1e-6)
    assert all(r["mu_1"] == pytest.approx(1.5, rel=1e-6) for r in res.convergence)
    assert res.convergence[-1]["residual"] < 0.5 * res.convergence[0]["residual"]
    with pytest.raises(ValueError, match="needs the attenuations"):
        reconstruct_shape(data, geo, ShapeOptions(iterations=1, fit_attenuations=False))


def test_params_validate_known_attenuations():
    from pydantic import ValidationError

    from workers.params.shape3d import Shape3DParams

    p = Shape3DParams(template="nested", attenuations=[1.0, 2.5], fit_attenuations=False)
    assert p.fit_attenuations is False
    with pytest.raises(ValidationError, match="needs the attenuations"):
        Shape3DParams(fit_attenuations=False)
    with pytest.raises(ValidationError, match="attenuation"):
        Shape3DParams(template="nested", attenuations=[1.0])


def test_isotropic_attenuation_rule_keeps_the_mass_and_rounds_the_depth():
    from algorithms.shape3d.reconstruct import _isotropic_rescale, _limited_tilt_beam

    narrow = _geometry(16, np.linspace(-18, 18, 7))
    full = _geometry(16, np.linspace(0, 180, 10, endpoint=False))
    opt = ShapeOptions(attenuation_estimate="isotropic")
    assert _limited_tilt_beam(full, opt) is None
    assert _limited_tilt_beam(narrow, ShapeOptions(attenuation_estimate="joint")) is None
    assert _limited_tilt_beam(narrow, ShapeOptions(fit_attenuations=False)) is None
    beam = _limited_tilt_beam(narrow, opt)
    assert beam is not None
    np.testing.assert_allclose(beam[0], [0.0, -1.0, 0.0], atol=1e-12)  # rays along -y at 0 deg
    v, f = icosphere(1.0, 3)
    outer = MeshPart(v * np.array([0.5, 0.25, 0.4]), f, 1, 0)  # thin along the beam
    inner = MeshPart(v * np.array([0.2, 0.1, 0.2]), f, 2, 1)
    parts = [outer, inner]
    x = torch.tensor(np.concatenate([outer.vertices, inner.vertices]))
    vpart = np.repeat([0, 1], len(v))
    mu = torch.tensor([0.0, 2.0, 5.0], dtype=torch.float64)
    xs, mu_new, info = _isotropic_rescale(parts, x, vpart, mu, beam, 60)
    xs = xs.numpy()
    assert np.ptp(xs[: len(v), 1]) == pytest.approx(np.ptp(xs[: len(v), 0]), rel=0.02)
    assert np.ptp(xs[len(v) :, 1]) == pytest.approx(np.ptp(xs[len(v) :, 0]), rel=0.02)
    # jumps divided by the depth scale (2): shell 2 -> 1, core jump 3 -> 1.5
    assert float(mu_new[1]) == pytest.approx(1.0, rel=0.02)
    assert float(mu_new[2]) == pytest.approx(2.5, rel=0.02)
    mass = 2.0 * mesh_volume(outer.vertices, f) + 3.0 * mesh_volume(inner.vertices, f)
    new_mass = float(mu_new[1]) * mesh_volume(xs[: len(v)], f) + float(
        mu_new[2] - mu_new[1]
    ) * mesh_volume(xs[len(v) :], f)
    assert new_mass == pytest.approx(mass, rel=1e-9)
    assert [p["depth_scale"] for p in info["parts"]] == pytest.approx([2.0, 2.0], rel=0.02)


def test_template_radius_from_the_projection_mass_at_known_attenuations():
    from algorithms.shape3d.reconstruct import _mass_radius

    geo = _geometry(24, np.linspace(-18, 18, 5))
    v, f = icosphere(0.55, 4)
    data = raycast_mesh(v, f, 2.0, geo, supersample=2)
    opt = ShapeOptions(attenuations=(2.0,), fit_attenuations=False)
    assert _mass_radius(data, geo, opt, 1.0) == pytest.approx(0.55, rel=0.02)
    assert _mass_radius(data, geo, ShapeOptions(), 1.0) is None


def _noisy_ellipsoid(subdivisions: int, mu: float, eta: float, seed: int):  # noqa: ANN202
    """The test ellipsoid seen at 10 angles on 16^2: geometry, mesh, clean and noisy data
    (relative Gaussian noise eta = ||e|| / ||p||)."""
    geo = _geometry(16, np.linspace(0, 180, 10, endpoint=False))
    v, f = _ellipsoid(subdivisions)
    clean = raycast_mesh(v, f, mu, geo, supersample=2)
    e = np.random.default_rng(seed).standard_normal(clean.shape)
    noisy = (clean + e * eta * np.linalg.norm(clean) / np.linalg.norm(e)).astype(np.float32)
    return geo, v, f, clean, noisy


def test_noisy_data_raise_the_laplacian_weight_and_the_tail_is_averaged():
    geo, v, f, clean, noisy = _noisy_ellipsoid(3, mu=1.5, eta=0.3, seed=1)
    # alpha = 1 (not the paper's 10, tuned for ~20k faces): on this 1280-face template a
    # uniform Laplacian ten times stronger would shrink the surface within 40 iterations
    # (and the noise scaling referred to this detector's measurement count, not 30 x 128^2)
    opt = _small_fit(average_from=30, laplacian=1.0, laplacian_measurements_ref=noisy.size)
    res = reconstruct_shape(noisy, geo, opt)
    estimate = [e for e in res.events if e["event"] == "noise_estimate"][0]
    assert estimate["relative_noise"] == pytest.approx(0.3, rel=0.2)
    assert estimate["measurements"] == noisy.size
    assert estimate["laplacian"] == pytest.approx(
        1 + (estimate["relative_noise"] / opt.laplacian_noise_ref) ** 2
    )
    # the averaged mesh still fits: volume and attenuation of the ellipsoid
    assert relative_volume_error(res.volumes()[1], mesh_volume(v, f)) < 0.15
    assert res.attenuations[1] == pytest.approx(1.5, rel=0.15)
    clean_run = reconstruct_shape(clean, geo, opt)
    assert [e for e in clean_run.events if e["event"] == "noise_estimate"][0]["laplacian"] < 1.05


def test_noise_part_of_the_laplacian_weight_falls_as_one_over_the_measurement_count():
    # MAP weight of a prior against a mean-squared data term: noise variance / M
    geo, _, _, _, noisy = _noisy_ellipsoid(2, mu=1.0, eta=0.2, seed=2)
    weights = []
    for ref in (noisy.size, 4 * noisy.size):
        opt = _small_fit(iterations=1, laplacian=2.0, laplacian_measurements_ref=ref)
        event = reconstruct_shape(noisy, geo, opt).events[0]
        assert event["event"] == "noise_estimate"
        weights.append(event["laplacian"])
    assert weights[1] / 2.0 - 1.0 == pytest.approx(4.0 * (weights[0] / 2.0 - 1.0))


def test_supersampled_detector_model_switches_on_at_the_learning_rate_halving():
    geo = _geometry(16, np.linspace(0, 180, 6, endpoint=False))
    v, f = _ellipsoid(2)
    data = raycast_mesh(v, f, 1.0, geo, supersample=2)
    res = reconstruct_shape(data, geo, _small_fit(iterations=14, detector_supersample=2))
    switches = [e for e in res.events if e["event"] == "detector_supersample"]
    assert switches == [{"event": "detector_supersample", "iteration": 4, "rays": 4}]
    assert res.projections is not None and res.projections.shape == data.shape
    with pytest.raises(ValueError, match="detector_supersample_from"):
        reconstruct_shape(data, geo, _small_fit(iterations=2, detector_supersample_from=-1))


def test_curvature_reference_starts_after_the_remeshes_and_ends_the_flattening_term():
    geo = _geometry(16, np.linspace(0, 180, 6, endpoint=False))
    v, f = _ellipsoid(2)
    data = raycast_mesh(v, f, 1.0, geo, supersample=2)
    opts = _small_fit(iterations=20, flatten=0.01, laplacian=1.0)
    res = reconstruct_shape(data, geo, opts)  # no remesh: the reference starts at 40 % (8)
    flat = [r["flatten"] for r in res.convergence]
    assert all(x > 0 for x in flat[:8]) and all(x == 0 for x in flat[8:])
    lap_with = [r["laplacian"] for r in res.convergence]
    plain = reconstruct_shape(
        data, geo, _small_fit(20, flatten=0.01, laplacian=1.0, curvature_reference=False)
    )
    assert all(r["flatten"] > 0 for r in plain.convergence)
    # Same path until the reference starts; from then on the Laplacian is measured against it.
    lap_plain = [r["laplacian"] for r in plain.convergence]
    assert lap_with[:8] == pytest.approx(lap_plain[:8], rel=1e-5)
    assert abs(lap_with[8] - lap_plain[8]) > 1e-3 * lap_plain[8]


def test_offset_refit_undoes_a_uniform_shrinkage_and_its_attenuation_bias():
    from algorithms.shape3d.projector import MeshProjector, MeshTopology
    from algorithms.shape3d.reconstruct import _refit_normal_offset

    geo = _geometry(24, np.linspace(0, 180, 8, endpoint=False))
    v, f = icosphere(0.5, 3)
    data = torch.as_tensor(raycast_mesh(v, f, 1.3, geo, supersample=1), dtype=torch.float32)
    ft = torch.as_tensor(f)
    projector, topo = MeshProjector(geo), MeshTopology.from_faces(ft)

    def project(x: torch.Tensor, mu: torch.Tensor):  # noqa: ANN202
        return projector(x, ft, mu[1] * torch.ones(len(f)), topo)

    shrunk = torch.as_tensor(v * 0.96, dtype=torch.float32)  # 0.02 inward = 0.24 px
    pixel = geo.det_spacing[0]
    x, mu, info = _refit_normal_offset(
        project, shrunk, ft, data, torch.tensor([0.0, 1.4]), True, pixel, 0.4
    )
    assert info["offset_px"] == pytest.approx(0.24, abs=0.03)
    assert float(mu[1]) == pytest.approx(1.3, rel=0.01)
    assert info["misfit_after"] < 0.05 * info["misfit_before"]
    radii = x.norm(dim=1)
    assert float(radii.mean()) == pytest.approx(0.5, abs=0.003)
    # known attenuations: only the offset moves
    _, mu_known, _ = _refit_normal_offset(
        project, shrunk, ft, data, torch.tensor([0.0, 1.3]), False, pixel, 0.4
    )
    assert float(mu_known[1]) == pytest.approx(1.3)


def test_supersampled_detector_pools_to_the_pixel_mean():
    from algorithms.shape3d.projector import MeshProjector, MeshTopology
    from algorithms.shape3d.reconstruct import pool_detector, supersampled_detector

    geo = _geometry(12, np.array([0.0, 50.0, 110.0]))
    fine = supersampled_detector(geo, 3)
    assert fine.data_shape == (3, 36, 36) and fine.det_spacing[0] == pytest.approx(
        geo.det_spacing[0] / 3
    )
    v, f = icosphere(0.5, 3)
    v = v + np.array([0.1, -0.05, 0.07])
    vt = torch.as_tensor(v, dtype=torch.float32)
    ft = torch.as_tensor(f)
    w = torch.ones(len(f))
    out = pool_detector(MeshProjector(fine)(vt, ft, w, MeshTopology.from_faces(ft)), 3)
    rays = raycast_mesh(v, f, 1.0, geo, supersample=3)  # the same 3 x 3 sub-rays, independently
    assert out.projections.shape == (3, 12, 12) and out.num_broken == 0
    np.testing.assert_allclose(out.projections.numpy(), rays, atol=2e-5)


def test_nested_fits_default_to_the_benchmarked_edge_weight_and_flag_a_diverged_fit():
    from workers.params.shape3d import Shape3DParams
    from workers.pipelines.shape3d import _warnings

    assert Shape3DParams().edge_weight() == 4.0
    assert Shape3DParams(template="nested").edge_weight() == 1.0  # 4 tangled after a remesh
    assert Shape3DParams(template="nested", edge=2.5).edge_weight() == 2.5
    good = {"nesting_ok": True, "volumes": {"1": 0.5, "2": 0.06}}
    assert _warnings(good) == []
    bad = {"nesting_ok": False, "volumes": {"1": 0.5, "2": -0.06}}
    notes = _warnings(bad)
    assert len(notes) == 2 and "intersect" in notes[0] and "label(s) 2" in notes[1]
