"""NMEA 0183 sentences to GPS fixes, through pynmea2 with checksums enforced.

RMC (status A) gives time, date, position, speed and course; GGA (quality > 0)
gives fix quality, satellites and HDOP, and the position when the receiver
sends no RMC. A no-fix sentence never becomes a position: pynmea2 reports
empty coordinates as 0.0/0.0.

The receiver is not trusted: a spoofer writes every field. pynmea2 checks the
framing and the checksum; the fields are then read here, strictly, because
``float()`` takes ``nan``, ``inf`` and ``1e999`` and pynmea2 hands back the raw
text when its own conversion fails. A sentence with one field outside what the
field can hold is rejected whole (``out_of_range``): the spoofer's sentence is
not a fix, and a rejected fix looks like a dropout, which the engine sees.
"""

from __future__ import annotations

import calendar
import datetime as dt
import math
import re
from collections import Counter
from dataclasses import dataclass, replace

import pynmea2

from canspoofd.errors import NmeaRejected
from canspoofd.model.samples import GpsFix

KNOTS_TO_MPS = 1852.0 / 3600.0
SECONDS_PER_DAY = 86400
# Export rules (the COCOM limits) make a civilian receiver stop reporting at 1000 knots,
# so a larger speed is no receiver's output.
MAX_SPEED_KNOTS = 1000.0
# HDOP is a 2.2-digit field: 99.99 is the most it can say (99.9 is the usual "unknown").
MAX_HDOP = 99.99
# GGA's satellites field is two digits.
MAX_SATELLITES = 99
# GGA quality indicator, NMEA 0183 v4.1: 0 invalid ... 8 simulator.
MAX_QUALITY = 8
# A time-of-day jump back by more than half a day is the next day (no date in GGA, GLL, GNS).
ROLLOVER_S = SECONDS_PER_DAY / 2
# UNIX time has no leap second: 23:59:60.f goes into the last LEAP_SQUEEZE_S of 23:59:59, after any
# 23:59:59.xxx a receiver can write with three decimals, before the next day's 00:00:00, order kept.
LEAP_SQUEEZE_S = 1e-4
# A receiver's time this far from the running time is not taken on its word: five epochs of a 1 Hz
# receiver, while consecutive epochs are at most one apart outside an outage. The file reader waits
# for the next line to confirm such a jump; the engine refuses a fix this far ahead of every input.
MAX_UNCONFIRMED_TIME_JUMP_S = 5.0


def is_leap_second(utc: float) -> bool:
    """Whether a UNIX time is a 23:59:60 label, as ``TimeOfDay`` squeezes it."""
    return utc % SECONDS_PER_DAY >= SECONDS_PER_DAY - LEAP_SQUEEZE_S


def unsqueezed_leap_second(utc: float) -> float:
    """A 23:59:60.f label on a clock that does not leap: the next day's 00:00:00 + f."""
    into = (utc % SECONDS_PER_DAY - (SECONDS_PER_DAY - LEAP_SQUEEZE_S)) / LEAP_SQUEEZE_S
    return utc - utc % SECONDS_PER_DAY + SECONDS_PER_DAY + into


# Matched whole (fullmatch): '$' would also let a trailing newline through.
_DECIMAL = re.compile(r"[0-9]+(?:\.[0-9]*)?|\.[0-9]+")
_TOD = re.compile(r"([0-9]{2})([0-9]{2})([0-9]{2})(?:\.([0-9]*))?")
_DDMMYY = re.compile(r"([0-9]{2})([0-9]{2})([0-9]{2})")
_LAT = re.compile(r"([0-9]{2})([0-9]{2}(?:\.[0-9]*)?)")
_LON = re.compile(r"([0-9]{3})([0-9]{2}(?:\.[0-9]*)?)")


@dataclass(frozen=True, slots=True)
class TimeOfDay:
    """A receiver's UTC time of day, split as NMEA writes it so that no rounding enters."""

    second_of_day: int  # 0 .. 86399; the leap second is 86399 with ``leap`` set
    microsecond: int
    leap: bool = False

    @property
    def seconds(self) -> float:
        return self.second_of_day + self._fraction_s

    @property
    def _fraction_s(self) -> float:
        if self.leap:  # 23:59:60.f -> 23:59:59 + (1 - LEAP_SQUEEZE_S) + f * LEAP_SQUEEZE_S
            return 1.0 - LEAP_SQUEEZE_S + self.microsecond / 1e6 * LEAP_SQUEEZE_S
        return self.microsecond / 1e6


def utc_seconds(date: dt.date, tod: TimeOfDay) -> float:
    """UNIX seconds of a UTC date and time of day."""
    whole = calendar.timegm((date.year, date.month, date.day, 0, 0, 0)) + tod.second_of_day
    return whole + tod._fraction_s


def _require(ok: bool, reason: str, detail: str) -> None:
    if not ok:
        raise NmeaRejected(reason, detail)


def parse_time_of_day(text: str) -> TimeOfDay:
    """``hhmmss[.sss]``; 23:59:60 is the leap second (the only second 60 UTC has)."""
    match = _TOD.fullmatch(text)
    _require(match is not None, "parse_error", f"time {text!r}")
    assert match is not None
    hh, mm, ss = int(match.group(1)), int(match.group(2)), int(match.group(3))
    leap = (hh, mm, ss) == (23, 59, 60)
    _require(hh < 24 and mm < 60 and (ss < 60 or leap), "out_of_range", f"time {text!r}")
    microsecond = int(((match.group(4) or "") + "000000")[:6])
    return TimeOfDay(hh * 3600 + mm * 60 + min(ss, 59), microsecond, leap)


def parse_ddmmyy(text: str) -> dt.date:
    """RMC's ``ddmmyy``; the century is 2000 (NMEA 0183 receivers write two digits)."""
    match = _DDMMYY.fullmatch(text)
    _require(match is not None, "parse_error", f"date {text!r}")
    assert match is not None
    try:
        return dt.date(2000 + int(match.group(3)), int(match.group(2)), int(match.group(1)))
    except ValueError:
        raise NmeaRejected("out_of_range", f"date {text!r}") from None


def parse_zda_date(day: str, month: str, year: str) -> dt.date:
    """ZDA's day, month and four-digit year, within what RMC's ``ddmmyy`` writes (2000-2099)."""
    for text, name in ((day, "day"), (month, "month"), (year, "year")):
        _require(text.isascii() and text.isdigit(), "parse_error", f"ZDA {name} {text!r}")
    try:
        date = dt.date(int(year), int(month), int(day))
    except ValueError:
        raise NmeaRejected("out_of_range", f"ZDA date {year}-{month}-{day}") from None
    _require(2000 <= date.year <= 2099, "out_of_range", f"ZDA year {year}")
    return date


def _number(text: str, name: str, low: float, high: float, *, low_open: bool = False) -> float:
    """A plain decimal field within [low, high]; nan, inf and exponents are out of range."""
    if not _DECIMAL.fullmatch(text):
        try:
            float(text)
        except ValueError:
            raise NmeaRejected("parse_error", f"{name} {text!r}") from None
        raise NmeaRejected("out_of_range", f"{name} {text!r}")
    value = float(text)
    _require(
        math.isfinite(value) and (low < value if low_open else low <= value) and value <= high,
        "out_of_range",
        f"{name} {text!r}",
    )
    return value


def _optional(
    text: str, name: str, low: float, high: float, *, low_open: bool = False
) -> float | None:
    return None if text == "" else _number(text, name, low, high, low_open=low_open)


def _integer(text: str, name: str, high: int) -> int:
    value = _number(text, name, 0, high)
    _require(value == int(value), "out_of_range", f"{name} {text!r} is not a whole number")
    return int(value)


def _coordinate(text: str, hemisphere: str, is_lat: bool) -> float:
    """``ddmm.mmmm`` / ``dddmm.mmmm`` and N/S or E/W to signed degrees (deg + min / 60)."""
    name, positive, negative, limit = (
        ("lat", "N", "S", 90.0) if is_lat else ("lon", "E", "W", 180.0)
    )
    match = (_LAT if is_lat else _LON).fullmatch(text)
    _require(match is not None, "parse_error", f"{name} {text!r}")
    assert match is not None
    degrees, minutes = int(match.group(1)), float(match.group(2))
    _require(minutes < 60.0, "out_of_range", f"{name} minutes {text!r}")
    value = degrees + minutes / 60.0
    _require(value <= limit, "out_of_range", f"{name} {text!r}")
    _require(
        hemisphere in (positive, negative), "out_of_range", f"{name} hemisphere {hemisphere!r}"
    )
    return value if hemisphere == positive else -value


@dataclass(slots=True)
class DayClock:
    """The UTC date for sentences that carry only the time of day (GGA, GLL, GNS).

    A dated sentence (RMC, ZDA) sets the date. An undated time more than half a
    day before the last one is the next day: midnight passed before the next
    dated sentence said so (and more than half a day after it, the day before:
    a line of the old day after the new day's first). A dated sentence is never
    rolled over again.
    """

    date: dt.date | None = None
    last_tod_s: float | None = None

    def copy(self) -> DayClock:
        return DayClock(self.date, self.last_tod_s)

    def dated(self, date: dt.date, tod: TimeOfDay) -> float:
        self.date, self.last_tod_s = date, tod.seconds
        return utc_seconds(date, tod)

    def undated(self, tod: TimeOfDay) -> float | None:
        if self.date is None:
            return None
        if self.last_tod_s is not None and tod.seconds < self.last_tod_s - ROLLOVER_S:
            self.date += dt.timedelta(days=1)
        elif self.last_tod_s is not None and tod.seconds > self.last_tod_s + ROLLOVER_S:
            self.date -= dt.timedelta(days=1)
        self.last_tod_s = tod.seconds
        return utc_seconds(self.date, tod)


def _nearest_day(tod: TimeOfDay, received: float) -> float:
    """The UTC of ``tod`` on the day (yesterday, today or tomorrow) nearest ``received``."""
    midnight = math.floor(received / SECONDS_PER_DAY) * SECONDS_PER_DAY
    candidates = (midnight + day * SECONDS_PER_DAY + tod.seconds for day in (-1, 0, 1))
    return min(candidates, key=lambda utc: abs(utc - received))


@dataclass(frozen=True, slots=True)
class _GgaQuality:
    quality: int
    satellites: int | None
    hdop: float | None


class NmeaParser:
    """Sentences to fixes; every sentence fed is counted exactly once.

    ``sentences == fixes + sum(rejected.values()) + sum(consumed.values())``:
    ``rejected[reason]`` counts the sentences raised as NmeaRejected, and
    ``consumed[type]`` (the lower-case sentence type: ``"gga"``, ``"gsa"``,
    ``"zda"``, ``"pubx"`` ...) those taken without giving a fix.

    Stateful in three things: the latest good GGA, whose quality goes with the
    next RMC (receivers send GGA before or after the RMC of an epoch); the date
    for GGA (from the last RMC or ZDA); and whether the receiver sends RMC at
    all: a GGA gives a fix (no speed, no course) only when no RMC came since
    the GGA before it, so a receiver that sends both gets its fixes from RMC
    alone, as one that sends GGA only gets them from GGA.
    """

    def __init__(self) -> None:
        self.sentences = 0
        self.fixes = 0
        self.rejected: Counter[str] = Counter()
        self.consumed: Counter[str] = Counter()
        self._gga: _GgaQuality | None = None
        self._ggas_since_rmc = 0
        self._day = DayClock()

    def feed(self, line: str, received: float | None = None) -> GpsFix | None:
        """Return a fix, or None for a consumed sentence that gives none.

        Raises NmeaRejected for a bad or no-fix sentence; the caller counts and logs it.
        ``received`` is the receive time live; in replay the receiver's UTC is used.
        """
        self.sentences += 1
        try:
            fix, kind = self._parse(line, received)
        except NmeaRejected as exc:
            self.rejected[exc.reason] += 1
            raise
        if fix is None:
            self.consumed[kind] += 1
            return None
        self.fixes += 1
        return fix if received is None else replace(fix, time=received)

    def _parse(self, line: str, received: float | None) -> tuple[GpsFix | None, str]:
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
        if isinstance(msg, pynmea2.types.talker.RMC):
            self._ggas_since_rmc = 0
            return self._on_rmc(_Fields(msg)), "rmc"
        if isinstance(msg, pynmea2.types.talker.GGA):
            return self._on_gga(_Fields(msg), received), "gga"
        if isinstance(msg, pynmea2.types.talker.ZDA):
            self._on_zda(_Fields(msg))
            return None, "zda"
        return None, _kind(msg)

    def _on_gga(self, msg: _Fields, received: float | None) -> GpsFix | None:
        self._gga = None  # a rejected GGA vouches for nothing
        quality = _integer(msg["gps_qual"] or "0", "quality", MAX_QUALITY)
        if quality <= 0 or not msg["lat"] or not msg["lon"]:
            raise NmeaRejected("no_fix", "GGA quality 0")
        tod = parse_time_of_day(msg["timestamp"])
        lat = _coordinate(msg["lat"], msg["lat_dir"], True)
        lon = _coordinate(msg["lon"], msg["lon_dir"], False)
        sats = _optional(msg["num_sats"], "satellites", 0, MAX_SATELLITES)
        _require(
            sats is None or sats == int(sats), "out_of_range", f"satellites {msg['num_sats']!r}"
        )
        hdop = _optional(msg["horizontal_dil"], "hdop", 0.0, MAX_HDOP, low_open=True)
        self._gga = _GgaQuality(quality, None if sats is None else int(sats), hdop)
        self._ggas_since_rmc += 1
        utc = self._day.undated(tod)  # also keeps the rollover current while RMC comes too
        if self._ggas_since_rmc < 2:
            return None
        if utc is None and received is not None:
            utc = _nearest_day(tod, received)
        if utc is None:
            raise NmeaRejected("no_date", "GGA without RMC or ZDA to date it")
        return GpsFix(
            time=utc,
            lat_deg=lat,
            lon_deg=lon,
            quality=quality,
            satellites=self._gga.satellites,
            hdop=hdop,
            utc_time=utc,
        )

    def _on_zda(self, msg: _Fields) -> None:
        if not msg["timestamp"] or not msg["year"]:
            return  # a receiver without time yet sends an empty ZDA: nothing to date by
        self._day.dated(
            parse_zda_date(msg["day"], msg["month"], msg["year"]),
            parse_time_of_day(msg["timestamp"]),
        )

    def _on_rmc(self, msg: _Fields) -> GpsFix:
        if msg["status"] != "A":
            raise NmeaRejected("no_fix", "RMC status V")
        if not msg["lat"] or not msg["lon"] or not msg["datestamp"] or not msg["timestamp"]:
            raise NmeaRejected("no_fix", "RMC without position or time")
        # NMEA 2.3+: mode N (not valid) is not a measured position.
        if msg["mode_indicator"] == "N":
            raise NmeaRejected("no_fix", "RMC mode N")
        tod = parse_time_of_day(msg["timestamp"])
        date = parse_ddmmyy(msg["datestamp"])
        lat = _coordinate(msg["lat"], msg["lat_dir"], True)
        lon = _coordinate(msg["lon"], msg["lon_dir"], False)
        knots = _optional(msg["spd_over_grnd"], "speed", 0.0, MAX_SPEED_KNOTS)
        course = _optional(msg["true_course"], "course", 0.0, 360.0)
        utc = self._day.dated(date, tod)
        quality = sats = hdop = None
        # The latest good GGA: receivers send it before or after RMC of the same epoch.
        if self._gga is not None:
            quality, sats, hdop = self._gga.quality, self._gga.satellites, self._gga.hdop
        return GpsFix(
            time=utc,
            lat_deg=lat,
            lon_deg=lon,
            speed_mps=None if knots is None else knots * KNOTS_TO_MPS,
            course_deg=course,
            quality=quality,
            satellites=sats,
            hdop=hdop,
            utc_time=utc,
        )


class _Fields:
    """A sentence's raw field text by pynmea2's field name; '' for a field the sentence omits."""

    def __init__(self, msg: pynmea2.NMEASentence) -> None:
        self._msg = msg

    def __getitem__(self, name: str) -> str:
        index = type(self._msg).name_to_idx[name]
        data = self._msg.data
        return str(data[index]) if index < len(data) else ""


def _kind(msg: pynmea2.NMEASentence) -> str:
    """The counter key of a sentence taken without a fix: ``gsa``, ``pubx``, ``query``."""
    if isinstance(msg, pynmea2.TalkerSentence):
        return str(msg.sentence_type).lower()
    if isinstance(msg, pynmea2.ProprietarySentence):
        return "p" + str(msg.manufacturer).lower()
    return "query"


def format_sentence(body: str) -> str:
    """A sentence body (no '$', no checksum) framed as ``$body*hh``, hh pynmea2's XOR checksum."""
    return f"${body}*{pynmea2.NMEASentence.checksum(body):02X}"


def format_time_of_day(utc: float) -> str:
    """``hhmmss.ss`` of a UNIX time, the centiseconds truncated (``parse_time_of_day`` reads it)."""
    stamp = dt.datetime.fromtimestamp(utc, tz=dt.UTC)
    return stamp.strftime("%H%M%S") + f".{stamp.microsecond // 10000:02d}"


def format_ddmmyy(utc: float) -> str:
    """RMC's ``ddmmyy`` of a UNIX time (``parse_ddmmyy`` reads it)."""
    return dt.datetime.fromtimestamp(utc, tz=dt.UTC).strftime("%d%m%y")


def format_coordinate(value_deg: float, is_lat: bool) -> tuple[str, str]:
    """Signed degrees to ``ddmm.mmmmm`` / ``dddmm.mmmmm`` and N/S or E/W (minutes = fraction * 60).

    Five decimals of a minute are 2 cm of latitude; minutes that round to 60 carry to the degree.
    """
    hemi = ("N" if value_deg >= 0 else "S") if is_lat else ("E" if value_deg >= 0 else "W")
    value = abs(value_deg)
    degrees = int(value)
    minutes = (value - degrees) * 60.0
    if round(minutes, 5) >= 60.0:
        degrees, minutes = degrees + 1, 0.0
    width = 2 if is_lat else 3
    return f"{degrees:0{width}d}{minutes:08.5f}", hemi


def format_fix(
    utc: float,
    lat_deg: float,
    lon_deg: float,
    *,
    speed_mps: float | None,
    course_deg: float | None,
    satellites: int = 9,
    hdop: float = 0.9,
    mode: str = "A",
    talker: str = "GP",
) -> list[str]:
    """One epoch as RMC + GGA lines. Mode 'E' marks dead reckoning (NMEA 2.3), GGA quality 6.
    A speed or course of None leaves its RMC field empty (a receiver reporting position only)."""
    hhmmss = format_time_of_day(utc)
    lat, ns = format_coordinate(lat_deg, True)
    lon, ew = format_coordinate(lon_deg, False)
    knots = "" if speed_mps is None else f"{max(speed_mps, 0.0) / KNOTS_TO_MPS:.2f}"
    course = "" if course_deg is None else f"{course_deg % 360.0:.1f}"
    quality = 6 if mode == "E" else 1
    rmc = [hhmmss, "A", lat, ns, lon, ew, knots, course]
    rmc += [format_ddmmyy(utc), "", "", mode]
    gga = [hhmmss, lat, ns, lon, ew, str(quality), f"{satellites:02d}", f"{hdop:.1f}"]
    gga += ["0.0", "M", "0.0", "M", "", ""]
    return _render(talker, rmc, gga)


def format_no_fix(utc: float, talker: str = "GP") -> list[str]:
    """What a receiver without a fix keeps sending: RMC status V, GGA quality 0 (u-blox style)."""
    hhmmss = format_time_of_day(utc)
    rmc = [hhmmss, "V", "", "", "", "", "", "", format_ddmmyy(utc), "", "", "N"]
    gga = [hhmmss, "", "", "", "", "0", "00", "99.9", "", "", "", "", "", ""]
    return _render(talker, rmc, gga)


def _render(talker: str, rmc: list[str], gga: list[str]) -> list[str]:
    """An epoch's RMC and GGA fields rendered by pynmea2, checksum included."""
    return [
        str(pynmea2.RMC(talker, "RMC", rmc).render()),
        str(pynmea2.GGA(talker, "GGA", gga).render()),
    ]
