"""The modified Shepp-Logan phantom (Toft's contrast), analytic: 2D ellipses and a 3D ellipsoid version."""

from __future__ import annotations

import numpy as np

from algorithms.geometry import VolumeGrid
from algorithms.phantoms.analytic import Ellipse, Ellipsoid
from algorithms.phantoms.labelled import LabelledPhantom

# value, semi-axes (a, b), centre (x, y), angle of a from x (degrees, CCW); y points up, so the
# image is upright with row 0 at the top as in the usual pictures.
_ELLIPSES_2D = (
    (1.0, 0.69, 0.92, 0.0, 0.0, 0.0),
    (-0.8, 0.6624, 0.8740, 0.0, -0.0184, 0.0),
    (-0.2, 0.1100, 0.3100, 0.22, 0.0, -18.0),
    (-0.2, 0.1600, 0.4100, -0.22, 0.0, 18.0),
    (0.1, 0.2100, 0.2500, 0.0, 0.35, 0.0),
    (0.1, 0.0460, 0.0460, 0.0, 0.1, 0.0),
    (0.1, 0.0460, 0.0460, 0.0, -0.1, 0.0),
    (0.1, 0.0460, 0.0230, -0.08, -0.605, 0.0),
    (0.1, 0.0230, 0.0230, 0.0, -0.606, 0.0),
    (0.1, 0.0230, 0.0460, 0.06, -0.605, 0.0),
)

# value, semi-axes (a, b, c), centre (x, y, z), in-plane angle (degrees): Kak & Slaney's 3D
# modified Shepp-Logan as tabulated by Schabel's phantom3d, keeping only the rotation about z
# (its 10-degree tilts of the ventricles are left out so every slice matches the 2D picture).
_ELLIPSOIDS_3D = (
    (1.0, 0.6900, 0.920, 0.810, 0.0, 0.0, 0.0, 0.0),
    (-0.8, 0.6624, 0.874, 0.780, 0.0, -0.0184, 0.0, 0.0),
    (-0.2, 0.1100, 0.310, 0.220, 0.22, 0.0, 0.0, -18.0),
    (-0.2, 0.1600, 0.410, 0.280, -0.22, 0.0, 0.0, 18.0),
    (0.1, 0.2100, 0.250, 0.410, 0.0, 0.35, -0.15, 0.0),
    (0.1, 0.0460, 0.046, 0.050, 0.0, 0.1, 0.25, 0.0),
    (0.1, 0.0460, 0.046, 0.050, 0.0, -0.1, 0.25, 0.0),
    (0.1, 0.0460, 0.023, 0.050, -0.08, -0.605, 0.0, 0.0),
    (0.1, 0.0230, 0.023, 0.020, 0.0, -0.606, 0.0, 0.0),
    (0.1, 0.0230, 0.046, 0.020, 0.06, -0.605, 0.0, 0.0),
)

# Every value the ellipses produce: 0.1 where ellipse 5 overlaps a ventricle and 0.4 where
# ellipse 6 overlaps ellipse 5 (labels with no voxels in a version are harmless).
_ATTENUATIONS = (0.0, 1.0, 0.2, 0.0, 0.3, 0.1, 0.4)
_MATERIALS = (
    "background",
    "skull",
    "brain",
    "ventricles",
    "features",
    "ventricle_overlap",
    "feature_overlap",
)


def shepp_logan_phantom() -> LabelledPhantom:
    """Modified 2D Shepp-Logan in the normalised frame (fits [-1, 1]^2), labelled by grey level."""
    shapes = tuple(
        Ellipse(center=(x, y), axes=(a, b), angle_deg=t, value=v)
        for v, a, b, x, y, t in _ELLIPSES_2D
    )
    return LabelledPhantom("shepp_logan", shapes, _ATTENUATIONS, _MATERIALS)


def shepp_logan_3d_phantom() -> LabelledPhantom:
    """3D modified Shepp-Logan (ellipsoids) in the normalised frame (fits [-1, 1]^3)."""
    shapes = tuple(
        Ellipsoid(center=(x, y, z), axes=(a, b, c), rotation=(t, 0.0, 0.0), value=v)
        for v, a, b, c, x, y, z, t in _ELLIPSOIDS_3D
    )
    return LabelledPhantom("shepp_logan_3d", shapes, _ATTENUATIONS, _MATERIALS)


def _unit_grid(n: int, ndim: int) -> VolumeGrid:
    return VolumeGrid(shape=(n,) * ndim, voxel_size=(2.0 / n,) * ndim)


def shepp_logan(n: int, supersample: int = 4) -> np.ndarray:
    """(n, n) float32 image of the modified Shepp-Logan on [-1, 1]^2 (values 0..1)."""
    return shepp_logan_phantom().rasterize(_unit_grid(n, 2), supersample=supersample)


def shepp_logan_3d(n: int, supersample: int = 2) -> np.ndarray:
    """(n, n, n) float32 volume of the 3D modified Shepp-Logan on [-1, 1]^3."""
    return shepp_logan_3d_phantom().rasterize(_unit_grid(n, 3), supersample=supersample)
