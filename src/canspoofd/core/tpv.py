"""gpsd's TPV report (``"class":"TPV"``, gpsd's JSON protocol) to a ``GpsFix``.

Every field is the receiver's, so the spoofer's: only a 2D/3D fix (``mode`` 2 or 3) with a time,
a latitude and a longitude is a fix, and each number is held to the range the NMEA parser holds
(core/nmea.py): speed under the COCOM limit, track within [0, 360). A TPV without a fix (mode 0
or 1) is gpsd saying it has none: ``None``, not bad input. Anything else is ``NmeaRejected``
under the same reasons as a sentence's (``out_of_range``), counted by the engine
as ``gpsd_<reason>``.

gpsd's ``status`` says what kind of fix it is; as a GGA quality (what ``receiver_vouches``
reads): 1 GPS, 2 DGPS, 3 RTK fixed (GGA 4), 4 RTK float (GGA 5), 5 dead reckoning (GGA 6),
6 GNSS + DR (GGA 1), 7 surveyed (GGA 7), 8 simulated (GGA 8); a TPV without it is GGA 1.
"""

from __future__ import annotations

import datetime as dt
import math
from typing import Any

from canspoofd.core.nmea import KNOTS_TO_MPS, MAX_SPEED_KNOTS
from canspoofd.errors import NmeaRejected
from canspoofd.model.samples import GpsFix

QUALITY_OF_STATUS = {1: 1, 2: 2, 3: 4, 4: 5, 5: 6, 6: 1, 7: 7, 8: 8}
MAX_SPEED_MPS = MAX_SPEED_KNOTS * KNOTS_TO_MPS


def fix_from_tpv(report: dict[str, Any], received: float) -> GpsFix | None:
    """The fix of one TPV report, received at ``received`` (its time live)."""
    mode = report.get("mode")
    if mode not in (0, 1, 2, 3) or isinstance(mode, bool):
        raise NmeaRejected("out_of_range", f"TPV mode {mode!r}")
    if mode < 2:
        return None
    lat = _number(report, "lat", -90.0, 90.0)
    lon = _number(report, "lon", -180.0, 180.0)
    if lat is None or lon is None:
        raise NmeaRejected("out_of_range", "a TPV fix without lat and lon")
    status = report.get("status", 1)
    if status not in QUALITY_OF_STATUS or isinstance(status, bool):
        raise NmeaRejected("out_of_range", f"TPV status {status!r}")
    return GpsFix(
        time=received,
        lat_deg=lat,
        lon_deg=lon,
        speed_mps=_number(report, "speed", 0.0, MAX_SPEED_MPS),
        course_deg=_number(report, "track", 0.0, 360.0, high_open=True),
        quality=QUALITY_OF_STATUS[status],
        utc_time=_utc(report.get("time")),
    )


def _number(
    report: dict[str, Any], name: str, low: float, high: float, *, high_open: bool = False
) -> float | None:
    value = report.get(name)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise NmeaRejected("out_of_range", f"TPV {name} {value!r}")
    number = float(value)
    if not math.isfinite(number) or number < low or number > high or (high_open and number == high):
        raise NmeaRejected("out_of_range", f"TPV {name} {value!r}")
    return number


def _utc(text: object) -> float:
    """gpsd's ISO 8601 UTC ("2026-01-01T00:00:00.000Z") in UNIX seconds."""
    if not isinstance(text, str) or not text.endswith("Z") or len(text) > 40:
        raise NmeaRejected("out_of_range", f"TPV time {str(text)[:40]!r}")
    try:
        stamp = dt.datetime.fromisoformat(text[:-1] + "+00:00")
    except ValueError:
        raise NmeaRejected("out_of_range", f"TPV time {text!r}") from None
    return stamp.timestamp()
