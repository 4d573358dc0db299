"""Topology changes from ``init=circle`` (paper A Fig. 7): splitting, a long non-convex band, a hole."""

import numpy as np
import pytest

from algorithms.dalm import DALMParams, dalm
from algorithms.dalm.alm import label_components
from algorithms.dalm.dsc import check_invariants
from algorithms.geometry import Parallel2D, VolumeGrid
from algorithms.metrics import dice
from algorithms.phantoms.materials import five_disks, ring, spiral
from algorithms.simulate import simulate_dataset


def _geometry(n: int) -> Parallel2D:
    return Parallel2D(
        angles=tuple(np.linspace(0.0, np.pi, 30, endpoint=False)),
        det_count=n,
        volume=VolumeGrid(shape=(n, n), voxel_size=(1.0, 1.0)),
    )


@pytest.mark.parametrize("relabel_every", [0, 10], ids=["dsc-only", "with-label-moves"])
def test_circle_splits_into_five_disks(relabel_every):
    geometry = _geometry(64)
    sim = simulate_dataset(five_disks(), geometry, seed=0)
    result = dalm(sim.data, geometry, DALMParams(init="circle", relabel_every=relabel_every))
    assert not check_invariants(result.alm)
    assert label_components(result.alm, 1) == 5  # one circle became five regions
    labels = result.alm.rasterize((64, 64))
    assert dice(labels, sim.labels, 1) > 0.93
    assert result.convergence[-1]["residual"] < 0.05 * result.convergence[0]["residual"]


@pytest.mark.slow
def test_circle_recovers_the_spiral():
    geometry = _geometry(96)
    sim = simulate_dataset(spiral(), geometry, seed=0)
    result = dalm(sim.data, geometry, DALMParams(init="circle"))
    assert not check_invariants(result.alm)
    assert dice(result.alm.rasterize((96, 96)), sim.labels, 1) >= 0.95
    assert label_components(result.alm, 1) == 1


def test_ring_opens_its_hole():
    geometry = _geometry(64)
    sim = simulate_dataset(ring(), geometry, seed=0)
    # DSC alone cannot open a hole inside a region (paper A §IV): the label moves do
    closed = dalm(sim.data, geometry, DALMParams(init="circle", relabel_every=0))
    assert label_components(closed.alm, 0) == 1
    opened = dalm(sim.data, geometry, DALMParams(init="circle"))
    assert not check_invariants(opened.alm)
    assert label_components(opened.alm, 0) == 2  # outside and the hole
    assert label_components(opened.alm, 1) == 1
    assert dice(opened.alm.rasterize((64, 64)), sim.labels, 1) > 0.97
    mu = float(sim.attenuations[1])
    assert abs(opened.alm.attenuations[1] - mu) < 0.02 * mu
