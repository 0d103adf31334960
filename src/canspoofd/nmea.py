"""NMEA 0183 sentences to GPS fixes, through pynmea2 with checksums enforced.

RMC (status A) gives time, date, position, speed and course; GGA (quality > 0)
gives fix quality, satellites and HDOP. A no-fix sentence never becomes a
position: pynmea2 reports empty coordinates as 0.0/0.0.
"""

from __future__ import annotations

import calendar
import datetime as dt
from collections import Counter
from dataclasses import replace

import pynmea2

from canspoofd.errors import NmeaRejected
from canspoofd.samples import GpsFix

KNOTS_TO_MPS = 1852.0 / 3600.0


def utc_seconds(date: dt.date, time: dt.time) -> float:
    whole = calendar.timegm((date.year, date.month, date.day, time.hour, time.minute, time.second))
    return whole + time.microsecond / 1e6


class NmeaParser:
    """Stateful only in pairing GGA with RMC of the same epoch; counts every rejection."""

    def __init__(self) -> None:
        self.rejected: Counter[str] = Counter()
        self.ignored = 0
        self._gga: tuple[dt.time, int, int | None, float | None] | None = None

    def feed(self, line: str, received: float | None = None) -> GpsFix | None:
        """Return a fix for a usable RMC, None for a consumed non-position sentence.

        Raises NmeaRejected for a bad or no-fix sentence; the caller counts and logs it.
        ``received`` is the receive time live; in replay the receiver's UTC is used.
        """
        try:
            self._check(line)
        except NmeaRejected as exc:
            self.rejected[exc.reason] += 1
            raise
        if self._fix is not None and received is not None:
            self._fix = replace(self._fix, time=received)
        return self._fix

    def _check(self, line: str) -> None:
        self._fix: GpsFix | None = None
        text = line.strip()
        if not text:
            raise NmeaRejected("empty")
        try:
            msg = pynmea2.parse(text, check=True)
        except pynmea2.ChecksumError as exc:
            raise NmeaRejected("bad_checksum", str(exc.args[0]) if exc.args else "") from None
        except pynmea2.ParseError as exc:
            raise NmeaRejected("parse_error", str(exc.args[0]) if exc.args else "") from None
        except (ValueError, TypeError, AttributeError) as exc:  # pynmea2 leaks these on odd fields
            raise NmeaRejected("parse_error", str(exc)) from None
        try:
            if isinstance(msg, pynmea2.types.talker.GGA):
                self._on_gga(msg)
            elif isinstance(msg, pynmea2.types.talker.RMC):
                self._fix = self._on_rmc(msg)
            else:
                self.ignored += 1
        except (ValueError, TypeError, AttributeError) as exc:
            raise NmeaRejected("parse_error", f"{msg.sentence_type}: {exc}") from None

    def _on_gga(self, msg: pynmea2.GGA) -> None:
        quality = int(msg.gps_qual or 0)
        if quality <= 0 or not msg.lat or not msg.lon:
            self._gga = None
            raise NmeaRejected("no_fix", "GGA quality 0")
        sats = int(msg.num_sats) if msg.num_sats else None
        hdop = float(msg.horizontal_dil) if msg.horizontal_dil else None
        self._gga = (msg.timestamp, quality, sats, hdop)

    def _on_rmc(self, msg: pynmea2.RMC) -> GpsFix:
        if msg.status != "A":
            raise NmeaRejected("no_fix", "RMC status V")
        if not msg.lat or not msg.lon or msg.datestamp is None or msg.timestamp is None:
            raise NmeaRejected("no_fix", "RMC without position or time")
        # NMEA 2.3+: mode N (not valid) or E (estimated) is not a measured position.
        mode = getattr(msg, "mode_indicator", None) if len(msg.data) > 11 else None
        if mode in ("N",):
            raise NmeaRejected("no_fix", f"RMC mode {mode}")
        utc = utc_seconds(msg.datestamp, msg.timestamp)
        quality = sats = hdop = None
        # The latest good GGA: receivers send it before or after RMC of the same epoch.
        if self._gga is not None:
            _, quality, sats, hdop = self._gga
        speed = float(msg.spd_over_grnd) * KNOTS_TO_MPS if msg.spd_over_grnd not in (None, "") else None
        course = float(msg.true_course) if msg.true_course not in (None, "") else None
        lat, lon = float(msg.latitude), float(msg.longitude)
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise NmeaRejected("parse_error", f"position out of range {lat},{lon}")
        return GpsFix(time=utc, lat_deg=lat, lon_deg=lon, speed_mps=speed, course_deg=course,
                      quality=quality, satellites=sats, hdop=hdop, utc_time=utc)


def format_sentence(body: str) -> str:
    """Wrap a sentence body (no '$', no checksum) with its NMEA checksum."""
    checksum = 0
    for ch in body:
        checksum ^= ord(ch)
    return f"${body}*{checksum:02X}"


def _ddmm(value_deg: float, is_lat: bool) -> tuple[str, str]:
    hemi = ("N" if value_deg >= 0 else "S") if is_lat else ("E" if value_deg >= 0 else "W")
    value = abs(value_deg)
    degrees = int(value)
    minutes = (value - degrees) * 60.0
    if round(minutes, 5) >= 60.0:
        degrees, minutes = degrees + 1, 0.0
    width = 2 if is_lat else 3
    return f"{degrees:0{width}d}{minutes:08.5f}", hemi


def format_fix(utc: float, lat_deg: float, lon_deg: float, *, speed_mps: float, course_deg: float,
               satellites: int = 9, hdop: float = 0.9, mode: str = "A", talker: str = "GP") -> list[str]:
    """One epoch as RMC + GGA lines. Mode 'E' marks dead reckoning (NMEA 2.3)."""
    stamp = dt.datetime.fromtimestamp(utc, tz=dt.timezone.utc)
    hhmmss = stamp.strftime("%H%M%S") + f".{stamp.microsecond // 10000:02d}"
    ddmmyy = stamp.strftime("%d%m%y")
    lat, ns = _ddmm(lat_deg, True)
    lon, ew = _ddmm(lon_deg, False)
    knots = max(speed_mps, 0.0) / KNOTS_TO_MPS
    quality = 6 if mode == "E" else 1
    rmc = (f"{talker}RMC,{hhmmss},A,{lat},{ns},{lon},{ew},{knots:.2f},{course_deg % 360.0:.1f},"
           f"{ddmmyy},,,{mode}")
    gga = f"{talker}GGA,{hhmmss},{lat},{ns},{lon},{ew},{quality},{satellites:02d},{hdop:.1f},0.0,M,0.0,M,,"
    return [format_sentence(rmc), format_sentence(gga)]
