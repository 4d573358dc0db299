"""Geometry value objects and the geometry JSON (contract §1): round trips and clear rejections."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from pydantic import ValidationError

from algorithms.geometry import Cone3D, Fan2D, Parallel2D, Parallel3D, VolumeGrid
from algorithms.geometry_schema import geometry_from_json, geometry_to_json, parse_geometry
from algorithms.io.gltf import UNIT_TO_METRES

EXAMPLES = {
    "parallel2d": {
        "version": 1,
        "type": "parallel2d",
        "angles_deg": [0.0, 6.0, 12.0],
        "detector": {"count": 256, "spacing": 1.0},
        "center_offset": 0.0,
        "volume": {"shape": [256, 256], "voxel_size": 1.0},
        "units": "mm",
    },
    "fan2d": {
        "type": "fan2d",
        "angles_deg": {"start": 0, "stop": 360, "count": 90},
        "detector": {"count": 384, "spacing": 0.8},
        "source_origin": 500.0,
        "origin_detector": 250.0,
        "center_offset": -1.25,
    },
    "parallel3d": {
        "type": "parallel3d",
        "angles_deg": {"start": -60, "stop": 60, "count": 61, "endpoint": True},
        "detector": {"rows": 32, "cols": 64, "spacing": [1.0, 1.0]},
        "volume": {"shape": [32, 64, 64], "voxel_size": [1.0, 1.0, 1.0]},
    },
    "cone3d": {
        "type": "cone3d",
        "angles_deg": {"start": 0, "stop": 360, "count": 120},
        "detector": {"rows": 96, "cols": 128, "spacing": 0.2},
        "source_origin": 100.0,
        "origin_detector": 50.0,
        "units": "cm",
    },
}
TYPES = {"parallel2d": Parallel2D, "fan2d": Fan2D, "parallel3d": Parallel3D, "cone3d": Cone3D}


@pytest.mark.parametrize("name", list(EXAMPLES))
def test_geometry_json_round_trip(name: str) -> None:
    geometry = geometry_from_json(EXAMPLES[name])
    assert isinstance(geometry, TYPES[name])
    again = geometry_from_json(geometry_to_json(geometry))
    np.testing.assert_allclose(again.angles_array(), geometry.angles_array(), rtol=0, atol=1e-12)
    same_angles = dataclasses.replace(again, angles=geometry.angles)
    assert same_angles == geometry
    assert hash(same_angles) == hash(geometry)  # frozen values are usable as cache keys
    # the JSON string form parses to the same object
    import json

    assert geometry_from_json(json.dumps(geometry_to_json(geometry))) == again


def test_angle_range_and_degrees_to_radians() -> None:
    geometry = geometry_from_json(EXAMPLES["parallel3d"])
    assert geometry.num_angles == 61
    assert math.isclose(geometry.angles[0], math.radians(-60))
    assert math.isclose(geometry.angles[-1], math.radians(60))
    assert geometry.data_shape == (61, 32, 64)


def test_default_volume_covers_the_detector_at_the_magnification() -> None:
    fan = geometry_from_json(EXAMPLES["fan2d"])
    assert fan.volume.shape == (384, 384)
    assert math.isclose(fan.volume.voxel_size[0], 0.8 / 1.5)
    cone = geometry_from_json(EXAMPLES["cone3d"])
    assert cone.volume.shape == (96, 128, 128)
    assert math.isclose(cone.volume.voxel_size[2], 0.2 / 1.5)
    assert cone.units == "cm"


def test_auto_center_offset_needs_an_estimate() -> None:
    spec = parse_geometry({**EXAMPLES["parallel2d"], "center_offset": "auto"})
    assert spec.needs_center_estimate
    with pytest.raises(ValueError, match="center_offset"):
        spec.to_geometry()
    assert spec.to_geometry(center_offset=1.5).center_offset == 1.5


BAD = [
    ({"type": "parallel2d", "detector": {"rows": 4, "cols": 4}}, "detector"),
    ({"type": "parallel3d", "detector": {"count": 4}}, "detector"),
    ({"type": "fan2d", "source_origin": None}, "source_origin"),
    ({"source_origin": 10.0}, "source_origin"),
    ({"angles_deg": []}, "angles_deg"),
    ({"angles_deg": {"start": 0, "stop": 180, "count": 0}}, "count"),
    ({"detector": {"count": 0}}, "count"),
    ({"detector": {"count": 16, "spacing": -1.0}}, "spacing"),
    ({"volume": {"shape": [4, 4, 4]}}, "volume.shape"),
    ({"volume": {"shape": [4, 4], "voxel_size": [1.0, 1.0, 1.0]}}, "voxel_size"),
    ({"volume": {"shape": [4, 4], "voxel_size": 0.0}}, "voxel_size"),
    ({"center_offset": "middle"}, "center_offset"),
    ({"version": 2}, "version"),
    ({"colour": "red"}, "colour"),
    ({"type": "helical"}, "type"),
    ({"units": "furlong"}, "units"),
    ({"units": ""}, "units"),
]


@pytest.mark.parametrize("change,field", BAD, ids=[f for _, f in BAD])
def test_contradictory_geometry_is_rejected_naming_the_field(change: dict, field: str) -> None:
    data = {**EXAMPLES["parallel2d"], **change}
    with pytest.raises(ValidationError) as info:
        parse_geometry(data)
    assert field.split(".")[-1] in str(info.value)


@pytest.mark.parametrize("units", [*UNIT_TO_METRES, "MM", " cm "])
def test_every_length_unit_of_the_mesh_writer_is_accepted(units: str) -> None:
    spec = parse_geometry({**EXAMPLES["parallel2d"], "units": units})
    assert spec.to_geometry().units == units


def test_unknown_unit_is_rejected_naming_units_and_the_known_ones() -> None:
    with pytest.raises(ValidationError) as info:
        parse_geometry({**EXAMPLES["parallel2d"], "units": "furlong"})
    (error,) = info.value.errors()
    assert error["loc"] == ("units",) and "furlong" in error["msg"] and "mm" in error["msg"]


def test_fan_geometry_needs_both_distances() -> None:
    data = dict(EXAMPLES["fan2d"])
    del data["origin_detector"]
    with pytest.raises(ValidationError, match="origin_detector"):
        parse_geometry(data)


def test_domain_objects_reject_bad_values_with_the_name() -> None:
    grid = VolumeGrid(shape=(8, 8), voxel_size=(1.0, 1.0))
    with pytest.raises(ValueError, match="angle list is empty"):
        Parallel2D(angles=(), det_count=8, volume=grid)
    with pytest.raises(ValueError, match="detector count"):
        Parallel2D(angles=(0.0,), det_count=0, volume=grid)
    with pytest.raises(ValueError, match="source_origin"):
        Fan2D(angles=(0.0,), det_count=8, source_origin=0.0, origin_detector=1.0, volume=grid)
    with pytest.raises(ValueError, match="3D volume"):
        Parallel3D(angles=(0.0,), det_rows=8, det_cols=8, volume=grid)
    with pytest.raises(ValueError, match="voxel_size"):
        VolumeGrid(shape=(8, 8), voxel_size=(1.0,))
    with pytest.raises(ValueError, match="center_offset"):
        Parallel2D(angles=(0.0,), det_count=8, center_offset=float("nan"), volume=grid)
    with pytest.raises(dataclasses.FrozenInstanceError):
        grid.shape = (4, 4)  # type: ignore[misc]


def test_world_frame_conventions() -> None:
    grid = VolumeGrid(shape=(4, 3), voxel_size=(2.0, 1.0))
    np.testing.assert_allclose(grid.x_centers(), [-1.0, 0.0, 1.0])
    np.testing.assert_allclose(grid.y_centers(), [3.0, 1.0, -1.0, -3.0])  # row 0 at +y
    geometry = Parallel2D(angles=(0.0,), det_count=4, det_spacing=0.5, volume=grid)
    np.testing.assert_allclose(geometry.det_centers(), [-0.75, -0.25, 0.25, 0.75])
    assert geometry.with_center_offset(2.0).axis_u() == 1.0
    assert geometry.det_count == 4 and isinstance(geometry.det_count, int)


def test_slice_geometry_of_parallel3d() -> None:
    geometry = geometry_from_json({**EXAMPLES["parallel3d"], "center_offset": 0.5})
    assert isinstance(geometry, Parallel3D)
    sl = geometry.slice_geometry()
    assert sl.volume.shape == (64, 64) and sl.det_count == 64 and sl.center_offset == 0.5


def test_nonsense_geometries_are_refused_with_the_reason() -> None:
    grid = VolumeGrid(shape=(128, 128), voxel_size=(1.0, 1.0))
    # a source inside the object (half width 64): typically mm distances with cm voxels
    with pytest.raises(ValueError, match="lies inside the volume grid"):
        Fan2D(angles=(0.0,), det_count=128, source_origin=50.0, origin_detector=50.0, volume=grid)
    cube = VolumeGrid(shape=(8, 32, 32), voxel_size=(1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="lies inside the volume grid"):
        Cone3D(
            angles=(0.0,),
            det_rows=8,
            det_cols=32,
            source_origin=10.0,
            origin_detector=10.0,
            volume=cube,
        )
    Fan2D(angles=(0.0,), det_count=128, source_origin=80.0, origin_detector=50.0, volume=grid)
    # the rotation axis must project onto the detector
    with pytest.raises(ValueError, match="outside the 128-pixel detector"):
        Parallel2D(angles=(0.0,), det_count=128, center_offset=100.0, volume=grid)
    Parallel2D(angles=(0.0,), det_count=128, center_offset=-60.0, volume=grid)  # offset detector
    with pytest.raises(ValueError, match="outside"):
        geometry_from_json(
            {
                "version": 1,
                "type": "parallel2d",
                "angles_deg": [0.0, 90.0],
                "detector": {"count": 16, "spacing": 1.0},
                "center_offset": 9,
            }
        )


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"center_offset": 70}, "outside the 128-pixel detector"),
        (
            {
                "type": "fan2d",
                "source_origin": 30,
                "origin_detector": 100,
                "volume": {"shape": [128, 128], "voxel_size": [1, 1]},
            },
            "lies inside the volume grid",
        ),
    ],
)
def test_impossible_geometry_json_is_a_validation_error(
    change: dict[str, object], reason: str
) -> None:
    """parse_geometry (uploads, job overrides, the CLI) refuses what to_geometry would refuse."""
    spec = {"type": "parallel2d", "angles_deg": [0.0, 90.0], "detector": {"count": 128}} | change
    with pytest.raises(ValidationError, match=reason):
        parse_geometry(spec)
    parse_geometry(
        {**spec, "center_offset": "auto"}
        if "center_offset" in change
        else spec | {"source_origin": 300}
    )


@pytest.mark.parametrize(
    "change",
    [
        {"detector": {"count": 40, "spacing": 1000}},  # a pitch in µm, voxels in mm
        {"volume": {"shape": [32, 32], "voxel_size": [0.001, 0.001]}},  # voxels in m
        {
            "type": "fan2d",
            "source_origin": 64,
            "origin_detector": 32,
            "detector": {"count": 40, "spacing": 100},  # 66.7 at the axis
        },
    ],
)
def test_a_detector_pixel_wider_than_the_grid_is_refused(change: dict[str, object]) -> None:
    """No ray (or one per angle) would cross the grid: every iterative method returned zeros."""
    spec = {
        "type": "parallel2d",
        "angles_deg": [0.0, 90.0],
        "detector": {"count": 40, "spacing": 1.0},
        "volume": {"shape": [32, 32], "voxel_size": [1, 1]},
    } | change
    with pytest.raises(ValidationError, match="wider than the volume grid"):
        parse_geometry(spec)
    grid = VolumeGrid(shape=(8, 32, 32), voxel_size=(1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="wider than the volume grid"):
        Parallel3D(angles=(0.0,), det_rows=8, det_cols=4, det_spacing=(1.0, 40.0), volume=grid)
    # a coarse detector that still crosses the grid a few times per angle is allowed
    Parallel3D(angles=(0.0,), det_rows=8, det_cols=4, det_spacing=(1.0, 8.0), volume=grid)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"detector": {"count": True}}, "detector.2d.count"),
        ({"volume": {"shape": [8, 8], "voxel_size": "1"}}, "volume.voxel_size"),
        ({"angles_deg": [0, "90"]}, "angles_deg"),
        ({"center_offset": False}, "center_offset"),
        ({"center_offset": "1.5"}, "center_offset"),  # a number, or the word "auto"
    ],
)
def test_a_bool_or_string_where_a_number_belongs_is_refused(
    change: dict[str, object], field: str
) -> None:
    """pydantic's lax mode read ``true`` as a count of 1 (then a confusing shape error)."""
    spec = {"type": "parallel2d", "angles_deg": [0.0, 90.0], "detector": {"count": 16}} | change
    with pytest.raises(
        ValidationError, match="a number (or one of \\['auto'\\] )?is expected"
    ) as err:
        parse_geometry(spec)
    assert field in str(err.value)
    parse_geometry(
        {**spec, **{"center_offset": "auto"}}
        if field == "center_offset"
        else {"type": "parallel2d", "angles_deg": [0.0, 90.0], "detector": {"count": 16}}
    )


def test_a_bad_3d_detector_names_its_own_field() -> None:
    """The detector model is chosen by its keys, so errors do not list the 2D model's fields."""
    spec = {"type": "parallel3d", "angles_deg": [0.0, 1.0]}
    with pytest.raises(ValidationError) as info:
        parse_geometry(spec | {"detector": {"rows": 4, "cols": 8, "offset": [2, 0]}})
    text = str(info.value)
    assert "offset" in text and "count" not in text
