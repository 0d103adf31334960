"""The local metric frame: azimuthal equidistant at the first trusted fix.

Within a few tens of kilometres of the origin, AEQD distances and bearings
match the ellipsoid to centimetres, so the core can work in plain x/y metres
(x east, y north, heading counter-clockwise from east).
"""

from __future__ import annotations

import math

from pyproj import Geod, Transformer

_WGS84 = Geod(ellps="WGS84")


class LocalFrame:
    def __init__(self, lat0_deg: float, lon0_deg: float) -> None:
        self.lat0_deg = lat0_deg
        self.lon0_deg = lon0_deg
        proj = f"+proj=aeqd +lat_0={lat0_deg} +lon_0={lon0_deg} +datum=WGS84 +units=m +no_defs"
        self._fwd = Transformer.from_crs("EPSG:4326", proj, always_xy=True)
        self._inv = Transformer.from_crs(proj, "EPSG:4326", always_xy=True)

    def to_xy(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        x, y = self._fwd.transform(lon_deg, lat_deg)
        return float(x), float(y)

    def to_latlon(self, x_m: float, y_m: float) -> tuple[float, float]:
        lon, lat = self._inv.transform(x_m, y_m)
        return float(lat), float(lon)


def geodesic_distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    return float(_WGS84.inv(lon1, lat1, lon2, lat2)[2])


def course_to_heading_rad(course_deg: float) -> float:
    """Course over ground (clockwise from north) to heading (counter-clockwise from east)."""
    return math.radians(90.0 - course_deg)


def heading_to_course_deg(heading_rad: float) -> float:
    return (90.0 - math.degrees(heading_rad)) % 360.0


def wrap_pi(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi
