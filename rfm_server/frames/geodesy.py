"""Sites on the Earth: WGS 84 geodetic coordinates and topocentric (ENU / NED) frames.

A topocentric frame is fixed in an Earth-fixed frame (``earth/itrf93`` in the shipped network):
its origin at a geodetic latitude, longitude and height on the WGS 84 ellipsoid, its axes east,
north, up (ENU) or north, east, down (NED), "up" along the ellipsoid normal. WGS 84 (NIMA TR8350.2):
a = 6378137 m, 1/f = 298.257223563. ITRF93 and the WGS 84 realisations agree at the centimetre
level, below what a site's coordinates usually carry.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rfm_server.frames import errors
from rfm_server.frames.checks import finite as _finite
from rfm_server.frames.motion import FixedMotion as _FixedMotion
from rfm_server.frames.rotations import matrix_to_quat as _matrix_to_quat
from rfm_server.frames.units import length_unit_m as _length_unit_m

__all__ = ["WGS84_A_M", "WGS84_INV_F", "geodetic_to_ecef", "topocentric_rotation", "topocentric_motion",
           "topocentric_definition"]

WGS84_A_M = 6378137.0
WGS84_INV_F = 298.257223563
_F = 1.0 / WGS84_INV_F
_E2 = _F * (2.0 - _F)


def _site(lat_deg: float, lon_deg: float, height_m: float) -> tuple[float, float, float]:
    lat = _finite(lat_deg, "latitude_deg")
    lon = _finite(lon_deg, "longitude_deg")
    h = _finite(height_m, "height_m")
    if not -90.0 <= lat <= 90.0:
        raise errors.InvalidDefinitionError(f"latitude_deg must be within [-90, 90], got {lat!r}", "latitude_deg")
    if not -180.0 <= lon <= 360.0:
        raise errors.InvalidDefinitionError(f"longitude_deg must be within [-180, 360], got {lon!r}", "longitude_deg")
    if not -1.2e4 <= h <= 1.0e8:
        raise errors.InvalidDefinitionError(f"height_m {h!r} is not a height near the Earth", "height_m")
    return math.radians(lat), math.radians(lon), h


def geodetic_to_ecef(lat_deg: float, lon_deg: float, height_m: float) -> np.ndarray:
    """Earth-fixed position (m) of a WGS 84 geodetic latitude, longitude (degrees, east positive)
    and height above the ellipsoid (m)."""
    lat, lon, h = _site(lat_deg, lon_deg, height_m)
    sl, cl = math.sin(lat), math.cos(lat)
    n = WGS84_A_M / math.sqrt(1.0 - _E2 * sl * sl)
    return np.array([(n + h) * cl * math.cos(lon), (n + h) * cl * math.sin(lon), (n * (1.0 - _E2) + h) * sl])


def topocentric_rotation(lat_deg: float, lon_deg: float, axes: str = "enu") -> np.ndarray:
    """The site frame -> Earth-fixed rotation: columns east, north, up (``enu``) or north, east,
    down (``ned``) in Earth-fixed axes."""
    lat, lon, _ = _site(lat_deg, lon_deg, 0.0)
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    east = np.array([-so, co, 0.0])
    north = np.array([-sl * co, -sl * so, cl])
    up = np.array([cl * co, cl * so, sl])
    if axes == "enu":
        return np.column_stack([east, north, up])
    if axes == "ned":
        return np.column_stack([north, east, -up])
    raise errors.InvalidDefinitionError(f"axes must be 'enu' or 'ned', got {axes!r}", "axes")


def topocentric_motion(lat_deg: float, lon_deg: float, height_m: float = 0.0, axes: str = "enu",
                       length_unit: str = "km") -> _FixedMotion:
    """The fixed motion of a site frame in an Earth-fixed parent whose length unit is ``length_unit``."""
    p = geodetic_to_ecef(lat_deg, lon_deg, height_m) / _length_unit_m(length_unit, "length_unit")
    return _FixedMotion(p, _matrix_to_quat(topocentric_rotation(lat_deg, lon_deg, axes)))


def topocentric_definition(name: str, parent: str, lat_deg: float, lon_deg: float, height_m: float = 0.0,
                           axes: str = "enu", parent_length_unit: str = "km", length_unit: str = "m"
                           ) -> dict[str, Any]:
    """A frame definition (the ``define`` form: name, parent, motion, units, metadata) of a site
    frame under an Earth-fixed ``parent``; its own coordinates in ``length_unit`` (default m)."""
    m = topocentric_motion(lat_deg, lon_deg, height_m, axes, parent_length_unit)
    return {"name": name, "parent": parent, "motion": m.to_dict(), "length_unit": length_unit,
            "metadata": {"site": {"latitude_deg": float(lat_deg), "longitude_deg": float(lon_deg),
                                  "height_m": float(height_m), "ellipsoid": "WGS 84", "axes": axes}}}
