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
        # Explicit PROJ pipelines: the same operation as from_crs("EPSG:4326", aeqd), without
        # opening PROJ's database (its SQLite cache is about 3 MB of the daemon's RSS).
        aeqd = f"+proj=aeqd +lat_0={lat0_deg!r} +lon_0={lon0_deg!r} +ellps=WGS84"
        degrees = "+proj=unitconvert +xy_in=deg +xy_out=rad"
        self._fwd = Transformer.from_pipeline(f"+proj=pipeline +step {degrees} +step {aeqd}")
        self._inv = Transformer.from_pipeline(
            f"+proj=pipeline +step +inv {aeqd} +step +inv {degrees}"
        )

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
