"""GPS latitude/longitude to local metric coordinates, so radius tests run in metres.

A map covers a route of a few tens of kilometres at most, so a local tangent plane about one origin is
enough: equirectangular with the WGS84 radii of curvature at the mean latitude of each point and the
origin. Within 50 km of the origin, distances are off by well under 0.1%.
"""

from __future__ import annotations

import numpy as np

WGS84_A = 6378137.0  # semi-major axis, metres
WGS84_E2 = 6.69437999014e-3  # first eccentricity squared


def latlon_to_local(lat, lon, origin: tuple[float, float]) -> tuple:
    """(x east, y north) in metres of points given in degrees, about `origin` = (lat0, lon0).

    Scalars give floats; arrays give arrays of the broadcast shape.
    """
    lat0, lon0 = origin
    lat_r = np.radians(np.asarray(lat, dtype=np.float64))
    lon_r = np.radians(np.asarray(lon, dtype=np.float64))
    lat0_r, lon0_r = np.radians(lat0), np.radians(lon0)
    mid = 0.5 * (lat_r + lat0_r)
    w = np.sqrt(1.0 - WGS84_E2 * np.sin(mid) ** 2)
    meridional = WGS84_A * (1.0 - WGS84_E2) / w**3  # north-south radius of curvature
    normal = WGS84_A / w  # east-west (prime vertical) radius of curvature
    dlon = (lon_r - lon0_r + np.pi) % (2.0 * np.pi) - np.pi  # across the antimeridian too
    x = dlon * normal * np.cos(mid)
    y = (lat_r - lat0_r) * meridional
    if x.ndim == 0:
        return float(x), float(y)
    return x, y
