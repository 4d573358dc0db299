"""DSC mesh operations: invariants after every step on random deformations, exact labels, topology changes."""

import numpy as np
import pytest

from algorithms.dalm import dsc
from algorithms.dalm.alm import ALM, circle_alm, label_components, regular_mesh


def _assert_valid(alm: ALM, where: str) -> None:
    problems = dsc.check_invariants(alm)
    assert not problems, f"after {where}: {problems}"


def _interface_geometry(alm: ALM) -> set:
    """The interface as a set of segments (coordinates) with the labels on either side."""
    edges, left, right = alm.interface_edges()
    out = set()
    for (a, b), lab_l, lab_r in zip(edges, left, right, strict=True):
        pa, pb = tuple(np.round(alm.vertices[a], 9)), tuple(np.round(alm.vertices[b], 9))
        out.add((pa, pb, int(lab_l), int(lab_r)) if pa < pb else (pb, pa, int(lab_r), int(lab_l)))
    return out


def test_regular_mesh_covers_domain_with_good_triangles():
    vertices, triangles, half = regular_mesh((40, 48), 4.0)
    alm = ALM(vertices, triangles, np.zeros(len(triangles), dtype=np.int64), np.zeros(1), half)
    _assert_valid(alm, "regular_mesh")
    lengths = dsc._edge_lengths(alm)
    assert 3.0 < np.median(lengths) < 5.0
    assert dsc._min_angles(alm).min() > np.deg2rad(15)


def test_circle_rasterises_to_a_disk():
    alm = circle_alm((64, 64), 4.0, 0.5)
    labels = alm.rasterize((64, 64))
    area = labels.sum()
    assert abs(area - np.pi * 16**2) < 0.1 * np.pi * 16**2
    assert labels[32, 32] == 1 and labels[0, 0] == 0
    assert label_components(alm, 1) == 1


def test_non_interface_operations_keep_labels_exact(rng):
    alm = circle_alm((48, 48), 4.0, 0.5)
    alm.vertices[~alm.boundary_vertices()] += rng.uniform(
        -0.8, 0.8, (int((~alm.boundary_vertices()).sum()), 2)
    )
    raster = alm.rasterize((96, 96))
    interface = _interface_geometry(alm)
    params = dsc.DSCParams(edge_length=1.5)  # makes the 4 px mesh "long": splits everywhere
    dsc.smooth(alm, dsc.build_topology(alm))
    _assert_valid(alm, "smooth")
    assert _interface_geometry(alm) == interface
    flips = dsc.flip_edges(alm)
    _assert_valid(alm, "flip")
    assert _interface_geometry(alm) == interface
    n_before = len(alm.triangles)
    dsc.resize(alm, params)
    _assert_valid(alm, "resize")
    assert len(alm.triangles) > n_before  # long edges were split
    # splits add interface vertices on interface edges but the region boundaries are unchanged
    np.testing.assert_array_equal(alm.rasterize((96, 96)) > 0, raster > 0)
    assert flips >= 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_deformations_keep_every_invariant(seed):
    rng = np.random.default_rng(seed)
    alm = circle_alm((48, 48), 4.0, 0.45)
    # three labels: split the disk in two materials
    centroid = alm.vertices[alm.triangles].mean(axis=1)
    alm.labels[(alm.labels == 1) & (centroid[:, 1] > 0)] = 2
    alm.attenuations = np.array([0.0, 1.0, 2.0])
    params = dsc.DSCParams(edge_length=4.0)
    for step in range(25):
        topo = dsc.build_topology(alm)
        movers = np.nonzero(topo.interface & ~topo.boundary)[0]
        grow = 1.0 if step < 12 else -1.0
        radial = alm.vertices[movers] / np.maximum(
            np.linalg.norm(alm.vertices[movers], axis=1, keepdims=True), 1e-9
        )
        disp = rng.normal(0.0, 1.5, (len(movers), 2)) + grow * radial
        # every sub-step is checked: moves, fix, resize
        remaining = np.ascontiguousarray(disp)
        dsc._move_kernel(
            alm.vertices,
            alm.triangles,
            topo.star_ptr,
            topo.star_idx,
            movers.astype(np.int64),
            remaining,
        )
        _assert_valid(alm, f"move {step}")
        dsc.fix(alm, params)
        _assert_valid(alm, f"fix {step}")
        dsc.resize(alm, params)
        _assert_valid(alm, f"resize {step}")
        assert set(np.unique(alm.labels)) <= {0, 1, 2}


def test_collapse_removes_degenerate_triangles():
    alm = circle_alm((32, 32), 4.0, 0.5)
    # squash one interior vertex almost onto a neighbour
    topo = dsc.build_topology(alm)
    free = np.nonzero(~topo.boundary & ~topo.interface)[0]
    v = free[0]
    tri = alm.triangles[topo.star_idx[topo.star_ptr[v]]]
    other = tri[tri != v][0]
    alm.vertices[v] = alm.vertices[other] + 0.01 * (alm.vertices[v] - alm.vertices[other])
    n_before = len(alm.triangles)
    count, _ = dsc.collapse_degenerate(alm, dsc.DSCParams(edge_length=4.0))
    assert count >= 1 and len(alm.triangles) < n_before
    _assert_valid(alm, "collapse")
    assert dsc._edge_lengths(alm).min() > 0.1 * 4.0


def test_fronts_that_meet_merge_regions():
    """Two disks pushed towards each other: the band between them degenerates and is collapsed."""
    alm = circle_alm((64, 64), 4.0, 0.9)
    centroid = alm.vertices[alm.triangles].mean(axis=1)
    left = np.hypot(centroid[:, 0] + 10, centroid[:, 1]) < 7
    right = np.hypot(centroid[:, 0] - 10, centroid[:, 1]) < 7
    alm.labels[:] = 0
    alm.labels[left | right] = 1
    assert label_components(alm, 1) == 2
    params = dsc.DSCParams(edge_length=4.0)
    for _ in range(30):
        topo = dsc.build_topology(alm)
        movers = np.nonzero(topo.interface & ~topo.boundary)[0]
        x = alm.vertices[movers, 0]
        # inner fronts move towards x = 0
        disp = np.zeros((len(movers), 2))
        near = np.abs(x) < 8
        disp[near, 0] = -np.sign(x[near]) * 1.0
        dsc.deform(alm, movers, disp, params)
        _assert_valid(alm, "deform")
        if label_components(alm, 1) == 1:
            break
    assert label_components(alm, 1) == 1
