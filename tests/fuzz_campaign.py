"""The hostile-input campaign: a clean recorded drive, one hostile input, then a GPS jump to catch.

A spoofer controls every field the receiver prints, and the CAN log may be
damaged. Each case takes a bundled drive (``vcan_fixtures``), runs it clean
through a warm Engine (the real FrameDecoder, NmeaParser, estimator and
detector, from ``dbc/demo.toml``) up to a start time, injects one hostile
input (or a burst of them, or a lie on every fix from then on), and a few
seconds later shifts the latitude north by ``jump_m`` on every fix. After
every input it checks the invariants:

- ``exception``: nothing escapes ``Engine.feed_frame/feed_sentence``;
- ``unaccounted``: ``Engine.unaccounted()`` is all zero (every input counted once);
- ``nonfinite_state``: the estimator's filter and every run of its bank stay finite;
- ``invalid_json``: every event, and the summary, is strict JSON (no NaN/Infinity);
- ``attack_missed``: the detector is latched 3 s after the jump began.

Sentences are written with real checksums (``canspoofd.core.nmea.format_sentence``),
so the hostile content reaches the parser. A case runs on one of two paths:
``engine`` feeds the records directly (replay stamps, or live receive stamps
with ``mode="live"``); ``files`` writes the case as a candump log and an NMEA
file and replays them with ``canspoofd.offline.replay.replay`` through the real readers.

``make fuzz`` runs ``python tests/fuzz_campaign.py --inputs 1000000``;
``tests/test_adversarial.py`` runs a seeded slice and the named cases.
``--case JSON`` reruns one case (as printed in a failure) and prints what it found.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import datetime as dt
import functools
import heapq
import json
import math
import random
import sys
import tempfile
import time
import traceback
import warnings
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, TextIO, get_args

import numpy as np

from canspoofd.core.decode import FrameDecoder
from canspoofd.core.engine import Engine
from canspoofd.core.estimator.pipeline import EstimatorPipeline
from canspoofd.core.nmea import format_sentence
from canspoofd.model.events import Event, SpoofingDetected
from canspoofd.model.profile import VehicleProfile, load_profile
from canspoofd.offline.replay import replay
from canspoofd.sources.logs import FrameRecord, SentenceRecord, read_can_log, read_nmea_file

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "vcan_fixtures"
PROFILE_PATH = REPO / "dbc" / "demo.toml"

Invariant = Literal["exception", "unaccounted", "nonfinite_state", "invalid_json", "attack_missed"]
INVARIANTS: tuple[Invariant, ...] = get_args(Invariant)
Mode = Literal["replay", "live"]
CasePath = Literal["engine", "files"]
DetectorName = Literal["consistency", "paper"]
# once: one epoch; burst: BURST_EPOCHS epochs; persistent: every epoch to the end, the attack's too.
Persistence = Literal["once", "burst", "persistent"]
HostileKind = Literal[
    "rmc_field",
    "gga_field",
    "time_shift",
    "rmc_date",
    "time_field",
    "hemisphere",
    "minutes",
    "status",
    "raw_line",
    "other_sentence",
    "leap_second",
    "can_frame",
    "can_stamp",
    "candump_line",
]
HOSTILE_KINDS: tuple[HostileKind, ...] = get_args(HostileKind)
TIME_KINDS = frozenset({"time_shift", "rmc_date", "time_field", "leap_second"})

BURST_EPOCHS = 5
LIVE_LATENCY_S = 0.05  # receive stamp = the receiver's epoch + this, as a 9600-baud line arrives
DETECT_WITHIN_S = 3.0
# One arc-minute of latitude is one nautical mile (1852 m) to within 0.5 %: the jump in minutes.
METRES_PER_LAT_MINUTE = 1852.0
CHECK_EVERY_FRAMES = 25  # the state checks run after every sentence and every this many frames

# RMC fields (after splitting the body on commas): 1 time, 2 status, 3 lat, 4 N/S, 5 lon, 6 E/W,
# 7 speed (knots), 8 course, 9 date, 10-11 magnetic variation, 12 mode.
RMC_FIELDS = {
    "time": 1,
    "status": 2,
    "lat": 3,
    "ns": 4,
    "lon": 5,
    "ew": 6,
    "speed": 7,
    "course": 8,
    "date": 9,
    "mode": 12,
}
# GGA: 1 time, 2 lat, 3 N/S, 4 lon, 5 E/W, 6 quality, 7 satellites, 8 HDOP, 9 altitude.
GGA_FIELDS = {
    "time": 1,
    "lat": 2,
    "ns": 3,
    "lon": 4,
    "ew": 5,
    "quality": 6,
    "satellites": 7,
    "hdop": 8,
    "altitude": 9,
}

FLOATS = (
    "nan",
    "NaN",
    "-nan",
    "inf",
    "-inf",
    "Infinity",
    "1e999",
    "-1e999",
    "1e200",
    "-1e200",
    "1e-999",
    "-1",
    "-0",
    "0",
    "360.5",
    "720",
    "99999999",
    "1_0",
    "\u0663",
    "0x10",
    "+5",
    "",
    "1e308",
    "5e-324",
)
FIELD_VALUES: dict[str, tuple[str, ...]] = {
    "speed": FLOATS,
    "course": FLOATS,
    "hdop": (
        "nan",
        "inf",
        "-inf",
        "1e200",
        "1e999",
        "20",
        "50",
        "99.9",
        "0",
        "-1",
        "0.0",
        "1e-300",
        "",
    ),
    "satellites": ("0", "1", "3", "-1", "99", "1000000000", "nan", "4.5", "", "00", "1e3"),
    "quality": ("0", "2", "3", "6", "7", "8", "9", "-1", "nan", "", "16"),
    "altitude": FLOATS,
    "mode": ("N", "E", "D", "", "X", "M", "S"),
}
TIME_SHIFTS_S = (
    1.0,
    2.0,
    5.0,
    30.0,
    60.0,
    600.0,
    3600.0,
    43200.0,
    86400.0,
    -0.2,
    -1.0,
    -2.0,
    -5.0,
    -60.0,
    -3600.0,
    -86400.0,
)
DATES = (
    "+1d",
    "-1d",
    "+365d",
    "320126",
    "000000",
    "311326",
    "",
    "01012a",
    "290225",
    "010100",
    "311299",
)
TIME_FIELDS = (
    "235960.00",
    "235960",
    "246000.00",
    "126099.00",
    "nan",
    "",
    "12",
    "000000.00",
    "1e5",
    "-00001.00",
    "999999.99",
    "00000a.00",
)
HEMISPHERES = ("X", "n", "s", "", "NS", "Q", "0", "E", "W", "N", "S")
LAT_MINUTES = (
    "4260.00000",
    "4299.99999",
    "42-1.00000",
    "9100.00000",
    "4218.0e5",
    "nan",
    "42inf",
    "4218.00038e300",
    "-4218.00038",
    "424218.00038",
)
STATUSES = ("V", "a", "X", "", "AA")
OTHER_SENTENCES = (
    "GNRMC,{time},A,4218.00000,N,08313.80000,W,0.0,0.0,{date},,,A",
    "GPGSV,3,1,11,01,40,083,46",
    "GPVTG,054.7,T,034.4,M,005.5,N,010.2,K",
    "GPZDA,{time},01,01,2026,00,00",
    "GPGLL,4218.0,N,08313.8,W,{time},A",
    "GPGSA,A,3,04,05,,09,12,,,24,,,,,2.5,1.3,2.1",
    "GPTXT,01,01,02,ANTENNA OPEN",
    "PUBX,00,{time},4218.0,N",
    "GPRMC",
    "GPGGA,,,,,,,,,,,,,,",
    "GPRMC,{time},A,,,,,,,{date},,,A",
)
RAW_LINES = (
    "$GPRMC,garbage*00",
    "not nmea at all",
    "$" * 300,
    "\x00" * 40,
    "$GPRMC,,,*",
    "*FF",
    "$$GPRMC*00",
    "$GPGGA," + "9" * 2000,
    "\ufffd\ufffd\ufffd",
    "$GPRMC,{time},A,4218.00000,N*ZZ",
)
CAN_STAMPS = ("inf", "1e11", "+86400", "-86400", "+5", "-0.5", "+1e-9", "0")
CANDUMP_LINES = (
    "(99999999999.0) vcan0 {id}#{data}",
    "(" + "9" * 400 + ") vcan0 {id}#{data}",
    "({t:.6f}) vcan0 {id}#00",
    "({t:.6f}) vcan0 {id}##0112233",
    "garbage",
    "({t:.6f}) vcan0 {id}#R",
    "(0.000000) vcan0 {id}#{data}",
    "({t:.6f}) vcan0 1FFFFFFF#{data}",
    "({t:.6f})  vcan0 {id}#{data}",
    "({big}) vcan0 {id}#{data}",
    "({t5:.6f}) vcan0 {id}#{data}",
    "({t_back:.6f}) vcan0 {id}#{data}",
)


@dataclass(frozen=True, slots=True)
class Hostile:
    kind: HostileKind
    value: str
    persistence: Persistence = "once"
    target: str = ""  # the field name, or the sentence (RMC/GGA), or the CAN message

    def describe(self) -> str:
        where = f" {self.target}" if self.target else ""
        value = (
            self.value
            if len(self.value) <= 60
            else self.value[:40] + f"...({len(self.value)} chars)"
        )
        return f"{self.kind}{where}={value!r} ({self.persistence})"


@dataclass(frozen=True, slots=True)
class Case:
    drive: str = "clean_urban"
    detector: DetectorName = "consistency"
    mode: Mode = "replay"
    path: CasePath = "engine"
    start_s: float = 60.0  # the warm engine has seen the drive up to here
    hostile_at_s: float = 62.0
    attack_at_s: float = 66.0
    jump_m: float = 111.0
    hostile: Hostile | None = None
    drift_mps: float = (
        0.0  # nonzero: from attack_at the position drifts north this fast, instead of the jump
    )
    end_s: float | None = None  # None: DETECT_WITHIN_S after the attack

    @property
    def stop_s(self) -> float:
        return self.end_s if self.end_s is not None else self.attack_at_s + DETECT_WITHIN_S

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str) -> Case:
        raw = json.loads(text)
        hostile = Hostile(**raw.pop("hostile")) if raw.get("hostile") else None
        raw.pop("hostile", None)
        return cls(**raw, hostile=hostile)


@dataclass(frozen=True, slots=True)
class Failure:
    invariant: Invariant
    case: Case
    detail: str
    lines: tuple[str, ...]  # the hostile input exactly as fed (the first few, if persistent)


@dataclass(slots=True)
class CaseResult:
    case: Case
    inputs: int = 0
    failures: list[Failure] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    hostile_lines: list[str] = field(default_factory=list)
    engine: Engine | None = None
    unaccounted_checked: bool = False

    def failed(self, invariant: Invariant) -> bool:
        return any(f.invariant == invariant for f in self.failures)

    def add(self, invariant: Invariant, detail: str) -> None:
        if not self.failed(invariant):  # the first occurrence is the one to read
            self.failures.append(
                Failure(invariant, self.case, detail, tuple(self.hostile_lines[:3]))
            )

    @property
    def alarms(self) -> list[SpoofingDetected]:
        return [e for e in self.events if isinstance(e, SpoofingDetected)]


# -- the base drive -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BaseDrive:
    name: str
    t0: float
    frames: tuple[FrameRecord, ...]
    sentences: tuple[SentenceRecord, ...]  # stamped with the receiver's UTC by read_nmea_file
    speed_id: int
    steering_id: int


@functools.cache
def demo_profile() -> VehicleProfile:
    return load_profile(PROFILE_PATH)


# Drives beside the bundled fixtures (simulated ones): name -> prefix of PREFIX.log / PREFIX.nmea.
_PREFIXES: dict[str, Path] = {}


def register_drive(name: str, prefix: Path) -> str:
    """Make a drive written as PREFIX.log + PREFIX.nmea available to cases by ``name``."""
    _PREFIXES[name] = prefix
    return name


@functools.cache
def base_drive(name: str) -> BaseDrive:
    prefix = _PREFIXES.get(name, FIXTURES / name)
    frames = tuple(
        r
        for r in read_can_log(prefix.with_name(prefix.name + ".log"))
        if isinstance(r, FrameRecord)
    )
    sentences = tuple(read_nmea_file(prefix.with_name(prefix.name + ".nmea")))
    decoder = FrameDecoder(demo_profile())
    ids = [f.frame_id for f in frames[:200]]
    speed_id = next(i for i in ids if _decodes_as(decoder, i, "speed"))
    steering_id = next(i for i in ids if _decodes_as(decoder, i, "steering"))
    return BaseDrive(name, sentences[0].time, frames, sentences, speed_id, steering_id)


def simulated_drive(
    name: str,
    directory: Path,
    *,
    rates_hz: tuple[float, ...] = (5.0,),
    switch_s: float = 20.0,
    **config: object,
) -> str:
    """A clean drive from ``canspoofd.sim.simulate``, written under ``directory``, registered as
    ``name``.

    With several rates the receiver switches between them every ``switch_s`` seconds: the same
    car (a seed gives one route and one drive whatever the rate), each span's epochs from the
    drive simulated at that span's rate.
    """
    from canspoofd.sim.simulate import SimConfig, simulate, write_drive

    prefixes = []
    for rate in rates_hz:
        cfg = SimConfig(gps_rate_hz=rate, **config)  # type: ignore[arg-type]
        prefix = directory / f"{name}_{rate:g}hz"
        write_drive(
            simulate(cfg, demo_profile()),
            prefix,
            command=["fuzz_campaign"],
            profile_path=str(PROFILE_PATH),
        )
        prefixes.append(prefix)
    if len(prefixes) == 1:
        return register_drive(name, prefixes[0])
    start = SimConfig(**config).start_time  # type: ignore[arg-type]
    spans = [read_nmea_file(p.with_name(p.name + ".nmea")) for p in prefixes]
    # In time order; an epoch's RMC and GGA share a time and keep their order in the file.
    chosen = sorted(
        (r.time, n, r.line)
        for i, records in enumerate(spans)
        for n, r in enumerate(records)
        if int((r.time - start) // switch_s) % len(spans) == i
    )
    prefix = directory / name
    prefix.with_name(name + ".nmea").write_text("\n".join(line for _, _, line in chosen) + "\n")
    prefix.with_name(name + ".log").write_bytes(
        prefixes[0].with_name(prefixes[0].name + ".log").read_bytes()
    )
    return register_drive(name, prefix)


def _decodes_as(decoder: FrameDecoder, frame_id: int, kind: str) -> bool:
    from canspoofd.model.samples import SpeedSample, SteeringSample

    try:
        sample = decoder.decode(frame_id, bytes(8), 0.0)
    except Exception:
        return False
    return isinstance(sample, SpeedSample if kind == "speed" else SteeringSample)


def new_engine(detector: DetectorName, mode: Mode) -> Engine:
    profile = demo_profile()
    return Engine(profile=profile, decoder=FrameDecoder(profile), detector_name=detector, mode=mode)


def receive_stamp(record_time: float, mode: Mode) -> float | None:
    return record_time + LIVE_LATENCY_S if mode == "live" else None


@functools.cache
def _warm(drive: str, detector: DetectorName, mode: Mode, start_s: float) -> Engine:
    base = base_drive(drive)
    engine = new_engine(detector, mode)
    engine.start(base.t0)
    for _, kind, record in _merged(base.frames, base.sentences, base.t0 - 1.0, base.t0 + start_s):
        if kind == 0:
            assert isinstance(record, FrameRecord)
            engine.feed_frame(
                record.frame_id, record.data, record.time, is_extended=record.is_extended
            )
        else:
            assert isinstance(record, SentenceRecord)
            engine.feed_sentence(record.line, receive_stamp(record.time, mode))
    return engine


def warm_engine(drive: str, detector: DetectorName, mode: Mode, start_s: float) -> Engine:
    """An engine that has seen the clean drive up to ``start_s``: a fresh copy each call."""
    return copy.deepcopy(_warm(drive, detector, mode, start_s))


def _merged(
    frames: tuple[FrameRecord, ...],
    sentences: tuple[SentenceRecord, ...],
    start: float,
    stop: float,
) -> Iterator[tuple[float, int, FrameRecord | SentenceRecord]]:
    """Records with start <= time < stop, CAN before NMEA at equal times (replay's rule)."""
    return heapq.merge(
        ((r.time, 0, r) for r in frames if start <= r.time < stop),
        ((r.time, 1, r) for r in sentences if start <= r.time < stop),
        key=lambda item: (item[0], item[1]),
    )


# -- sentences -------------------------------------------------------------------------------------


def fields_of(line: str) -> list[str]:
    body = line.strip()
    body = body[1:] if body.startswith("$") else body
    return body.split("*", 1)[0].split(",")


def with_fields(line: str, changes: dict[int, str]) -> str:
    """The sentence with fields replaced, and a valid checksum."""
    parts = fields_of(line)
    for index, value in changes.items():
        while len(parts) <= index:
            parts.append("")
        parts[index] = value
    return format_sentence(",".join(parts))


def sentence_type(line: str) -> str:
    head = fields_of(line)[0]
    return head[2:] if len(head) == 5 else head


def shifted_north(line: str, jump_m: float) -> str:
    """The same sentence ``jump_m`` further north: its latitude minutes plus jump_m / 1852."""
    kind = sentence_type(line)
    index = RMC_FIELDS["lat"] if kind == "RMC" else GGA_FIELDS["lat"] if kind == "GGA" else None
    if index is None:
        return line
    parts = fields_of(line)
    try:
        value = float(parts[index])
    except (ValueError, IndexError):
        return line
    sign = -1.0 if parts[index + 1] == "S" else 1.0
    degrees = math.floor(value / 100.0)
    lat_deg = (
        sign * (degrees + (value - 100.0 * degrees) / 60.0) + jump_m / METRES_PER_LAT_MINUTE / 60.0
    )
    hemi, lat_deg = ("N", lat_deg) if lat_deg >= 0 else ("S", -lat_deg)
    degrees = int(lat_deg)
    return with_fields(
        line, {index: f"{degrees:02d}{(lat_deg - degrees) * 60.0:08.5f}", index + 1: hemi}
    )


def nmea_clock(utc: float) -> tuple[str, str]:
    """(hhmmss.ss, ddmmyy) of a UNIX time, as a receiver prints them."""
    stamp = dt.datetime.fromtimestamp(round(utc, 2), tz=dt.UTC)
    return stamp.strftime("%H%M%S") + f".{stamp.microsecond // 10000:02d}", stamp.strftime("%d%m%y")


def hostile_lines(hostile: Hostile, line: str, utc: float) -> list[str]:
    """What the spoofer sends instead of ``line`` (one epoch's RMC or GGA at receiver time
    ``utc``)."""
    kind, value, stype = hostile.kind, hostile.value, sentence_type(line)
    idx = RMC_FIELDS if stype == "RMC" else GGA_FIELDS
    hhmmss, ddmmyy = nmea_clock(utc)
    if kind in ("rmc_field", "gga_field"):
        return (
            [with_fields(line, {idx[hostile.target]: value})] if hostile.target in idx else [line]
        )
    if kind == "time_shift":
        new_time, new_date = nmea_clock(utc + float(value))
        changes = {idx["time"]: new_time}
        if stype == "RMC":
            changes[idx["date"]] = new_date
        return [with_fields(line, changes)]
    if kind == "rmc_date":
        if stype != "RMC":
            return [line]
        if value.endswith("d"):
            value = nmea_clock(utc + 86400.0 * float(value[:-1]))[1]
        return [with_fields(line, {idx["date"]: value})]
    if kind == "time_field":
        return [with_fields(line, {idx["time"]: value})]
    if kind == "hemisphere":
        return [with_fields(line, {idx[hostile.target or "ns"]: value})]
    if kind == "minutes":
        return [with_fields(line, {idx["lat"]: value})]
    if kind == "status":
        return [with_fields(line, {idx["status"]: value})] if stype == "RMC" else [line]
    if kind == "leap_second":
        # A receiver's UTC over a leap second: one more second, 23:59:60, then every label a second
        # behind the time that does not leap (GPS time, the monotonic clock a live daemon stamps
        # by).
        before = dt.datetime.fromtimestamp(round(utc - 1.0, 2), tz=dt.UTC)
        label, date = nmea_clock(utc - 1.0)
        if (before.hour, before.minute, before.second) == (23, 59, 59):
            label = before.strftime("%H%M") + f"60.{before.microsecond // 10000:02d}"
        if hostile.persistence != "persistent" and not label.startswith("235960"):
            return [line]  # once or burst: only the leap second's own labels
        changes = {idx["time"]: label}
        if stype == "RMC":
            changes[idx["date"]] = date
        return [with_fields(line, changes)]
    if kind == "other_sentence":
        extra = value.format(time=hhmmss, date=ddmmyy)
        return [line, format_sentence(extra)]
    if kind == "raw_line":
        return [line, value.format(time=hhmmss)]
    return [line]


# -- one case --------------------------------------------------------------------------------------


def _strict_json(text: str) -> object:
    def refuse(constant: str) -> object:
        raise ValueError(f"non-JSON constant {constant}")

    return json.loads(text, parse_constant=refuse)


def _finite_state(engine: Engine) -> str | None:
    if not isinstance(engine.pipeline, EstimatorPipeline):
        return None
    estimator = engine.pipeline.estimator
    runs = ([("filter", estimator.filter)] if estimator.filter is not None else []) + [
        (f"bank[{i}]", run) for i, run in enumerate(estimator.bank)
    ]
    for name, run in runs:
        for attr in ("s", "P"):
            value = getattr(run, attr)
            if not np.isfinite(value).all():
                return (
                    f"estimator.{name}.{attr} is not finite: {np.array2string(value, threshold=12)}"
                )
    return None


def _unaccounted(engine: Engine) -> dict[str, int] | None:
    books: Callable[[], dict[str, int]] | None = getattr(engine, "unaccounted", None)
    return None if books is None else {k: v for k, v in books().items() if v}


@dataclass(frozen=True, slots=True)
class _Input:
    drive_time: float  # when it happens on the drive's own clock
    kind: Literal["frame", "sentence", "candump"]
    frame: FrameRecord | None = None
    line: str = ""
    stamp: float | None = None  # live: the receive stamp


def case_inputs(case: Case) -> tuple[list[_Input], list[str]]:
    """The case's inputs from start_s to stop_s, in arrival order, and the hostile lines among
    them."""
    base = base_drive(case.drive)
    start, stop = base.t0 + case.start_s, base.t0 + case.stop_s
    hostile_at, attack_at = base.t0 + case.hostile_at_s, base.t0 + case.attack_at_s
    h = case.hostile
    inputs: list[_Input] = []
    hostile_out: list[str] = []
    hostile_epochs: set[float] = set()
    can_hits = 0
    for _, kind, record in _merged(base.frames, base.sentences, start, stop):
        if kind == 0:
            assert isinstance(record, FrameRecord)
            frames = [record]
            if (
                h is not None
                and h.kind in ("can_frame", "can_stamp", "candump_line")
                and _hits(h, record.time, hostile_at, record, base, can_hits)
            ):
                can_hits += 1
                frames, extra = _hostile_frame(h, record, base)
                if extra is not None:
                    hostile_out.append(extra)
                    inputs.append(_Input(record.time, "candump", line=extra))
                    continue
                hostile_out.extend(_describe_frame(f) for f in frames)
            inputs.extend(_Input(record.time, "frame", frame=f) for f in frames)
            continue
        assert isinstance(record, SentenceRecord)
        line = record.line
        if record.time >= attack_at:
            offset_m = case.drift_mps * (record.time - attack_at) if case.drift_mps else case.jump_m
            line = shifted_north(line, offset_m)
        lines = [line]
        if (
            h is not None
            and h.kind not in ("can_frame", "can_stamp", "candump_line")
            and record.time >= hostile_at
        ):
            in_window = (
                h.persistence == "persistent"
                or record.time in hostile_epochs
                or len(hostile_epochs) < (BURST_EPOCHS if h.persistence == "burst" else 1)
            )
            if in_window and _targets(h, line):
                hostile_epochs.add(record.time)
                lines = hostile_lines(h, line, record.time)
                hostile_out.extend(lines)
        inputs.extend(
            _Input(record.time, "sentence", line=x, stamp=receive_stamp(record.time, case.mode))
            for x in lines
        )
    return inputs, hostile_out


def _targets(h: Hostile, line: str) -> bool:
    stype = sentence_type(line)
    if h.kind == "rmc_field" or h.kind == "rmc_date" or h.kind == "status":
        return stype == "RMC"
    if h.kind == "gga_field":
        return stype == "GGA"
    if h.kind in ("other_sentence", "raw_line"):
        return stype == "GGA"  # after the epoch's pair
    if h.target in ("RMC", "GGA"):
        return stype == h.target
    return stype in ("RMC", "GGA")


def _hits(
    h: Hostile, t: float, hostile_at: float, record: FrameRecord, base: BaseDrive, hit_so_far: int
) -> bool:
    """CAN hostility hits the speed (or steering) message's frames from hostile_at on: the first one
    (once), the first BURST_EPOCHS (burst) or every one (persistent)."""
    wanted = base.speed_id if h.target != "steering" else base.steering_id
    if t < hostile_at or record.frame_id != wanted:
        return False
    limit = {"once": 1, "burst": BURST_EPOCHS}.get(h.persistence)
    return limit is None or hit_so_far < limit


def _hostile_frame(
    h: Hostile, record: FrameRecord, base: BaseDrive
) -> tuple[list[FrameRecord], str | None]:
    """The frames to feed instead of ``record``, or a candump line for the files path."""
    if h.kind == "can_stamp":
        v = h.value
        t = float(v) if not v.startswith(("+", "-")) else record.time + float(v)
        return [dataclasses.replace(record, time=t)], None
    if h.kind == "candump_line":
        data = record.data.hex().upper()
        line = h.value.format(
            id=f"{record.frame_id:03X}",
            data=data,
            t=record.time,
            t5=record.time + 5.0,
            t_back=record.time - 5.0,
            big=f"{record.time:.6f}" + "0" * 390,
        )
        return [], line
    # can_frame: the value names the payload
    rng = random.Random(f"{h.value}:{record.time}")
    payloads = {
        "ff": b"\xff" * 8,
        "zero": bytes(8),
        "random": bytes(rng.randrange(256) for _ in range(8)),
        "short": record.data[:3],
        "empty": b"",
        "long": record.data * 8,
        "extended": record.data,
        "error": record.data,
    }
    data = payloads.get(h.value, record.data)
    return [
        dataclasses.replace(
            record, data=data, is_extended=h.value == "extended", is_error_frame=h.value == "error"
        )
    ], None


def _describe_frame(f: FrameRecord) -> str:
    flags = (" extended" if f.is_extended else "") + (" error" if f.is_error_frame else "")
    return f"frame id=0x{f.frame_id:X} data={f.data.hex().upper()} time={f.time!r}{flags}"


def run_case(case: Case, *, keep_engine: bool = False) -> CaseResult:
    if case.hostile is not None and case.hostile.kind == "candump_line":
        case = dataclasses.replace(case, mode="replay", path="files")
    if case.hostile is not None and case.hostile.kind in TIME_KINDS and case.mode == "replay":
        # Replay orders the inputs by their own stamps: a line the receiver dated elsewhere is read
        # at that time, which only the real readers and merge reproduce.
        case = dataclasses.replace(case, path="files")
    result = CaseResult(case)
    inputs, result.hostile_lines = case_inputs(case)
    engine = warm_engine(case.drive, case.detector, case.mode, case.start_s)
    if keep_engine:
        result.engine = engine
    if engine.detector.latched:
        raise AssertionError(f"the clean drive {case.drive} alarmed before {case.start_s} s")
    run = _run_files if case.path == "files" else _run_engine
    _final_checks(engine, result, run(case, engine, inputs, result))
    return result


def _feed(engine: Engine, item: _Input) -> list[Event]:
    if item.kind == "frame":
        f = item.frame
        assert f is not None
        return engine.feed_frame(
            f.frame_id, f.data, f.time, is_error_frame=f.is_error_frame, is_extended=f.is_extended
        )
    if item.kind == "candump":
        raise ValueError(
            "a candump line is read with its log (path='files'): the reader keeps state"
        )
    return engine.feed_sentence(item.line, item.stamp)


def _check_events(events: list[Event], result: CaseResult) -> None:
    for event in events:
        result.events.append(event)
        try:
            _strict_json(event.to_json())
        except ValueError as exc:
            result.add("invalid_json", f"{type(event).__name__}: {exc}: {event!r}"[:400])


class _Watch:
    """The per-input checks, and the fix count just before the first jumped sentence."""

    def __init__(self, engine: Engine, result: CaseResult, first_attacked_sentence: int) -> None:
        self.engine, self.result = engine, result
        self._sentences0 = engine.counts["nmea_sentences"]
        self._first_attacked = first_attacked_sentence
        self.fixes_before_attack = engine.counts["fixes"]
        self._frames_since_check = 0

    def after(self, kind: str, where: str) -> None:
        counts = self.engine.counts
        if counts["nmea_sentences"] - self._sentences0 <= self._first_attacked:
            self.fixes_before_attack = counts["fixes"]
        self._frames_since_check += 1
        if kind != "frame" or self._frames_since_check >= CHECK_EVERY_FRAMES:
            self._frames_since_check = 0
            _state_checks(self.engine, self.result, where)


def _first_attacked_sentence(case: Case, inputs: list[_Input]) -> int:
    attack_at = base_drive(case.drive).t0 + case.attack_at_s
    sentences = [i for i in inputs if i.kind == "sentence"]
    return next((n for n, i in enumerate(sentences) if i.drive_time >= attack_at), len(sentences))


def _run_engine(case: Case, engine: Engine, inputs: list[_Input], result: CaseResult) -> _Watch:
    watch = _Watch(engine, result, _first_attacked_sentence(case, inputs))
    for n, item in enumerate(inputs):
        result.inputs += 1
        try:
            events = _feed(engine, item)
        except Exception as exc:
            shown = item.line or (_describe_frame(item.frame) if item.frame else "")
            result.add(
                "exception",
                f"{type(exc).__name__}: {exc} on {shown!r}\n{traceback.format_exc(limit=-3)}",
            )
            continue
        _check_events(events, result)
        watch.after(item.kind, f"after input {n} ({item.kind} at {item.drive_time:.3f})")
    return watch


def _run_files(case: Case, engine: Engine, inputs: list[_Input], result: CaseResult) -> _Watch:
    watch = _Watch(engine, result, _first_attacked_sentence(case, inputs))
    with tempfile.TemporaryDirectory(prefix="canspoofd-fuzz-") as tmp:
        can_path, nmea_path = Path(tmp) / "case.log", Path(tmp) / "case.nmea"
        can_lines, nmea_lines = [], []
        for item in inputs:
            if item.kind == "frame":
                f = item.frame
                assert f is not None
                can_id = f.frame_id | (0x20000000 if f.is_error_frame else 0)
                stamp = f"{f.time:.6f}" if math.isfinite(f.time) else "9" * 400
                can_lines.append(
                    f"({stamp}) vcan0 {can_id:0{8 if f.is_extended or can_id > 0x7FF else 3}X}"
                    f"#{f.data.hex().upper()}"
                )
            elif item.kind == "candump":
                can_lines.append(item.line)
            else:
                nmea_lines.append(item.line)
        can_path.write_text("\n".join(can_lines) + "\n", errors="replace")
        nmea_path.write_text("\n".join(nmea_lines) + "\n", errors="replace")
        result.inputs = len(can_lines) + len(nmea_lines)
        kinds = {"frames": "frame", "nmea_sentences": "sentence"}
        seen = {k: engine.counts[k] for k in kinds}

        def after_record(time_s: float) -> None:  # replay calls it after every record
            kind = next((v for k, v in kinds.items() if engine.counts[k] != seen[k]), "frame")
            seen.update({k: engine.counts[k] for k in kinds})
            watch.after(kind, f"after the record at {time_s:.3f}")

        try:
            for event in replay(
                engine, can_path, nmea_path, progress=after_record, progress_every=1
            ):
                _check_events([event], result)
        except Exception as exc:
            result.add(
                "exception",
                f"replay: {type(exc).__name__}: {exc}\n{traceback.format_exc(limit=-3)}",
            )
    return watch


def _state_checks(engine: Engine, result: CaseResult, where: str) -> None:
    problem = _finite_state(engine)
    if problem is not None:
        result.add("nonfinite_state", f"{where}: {problem}")
    books = _unaccounted(engine)
    if books is None:
        return
    result.unaccounted_checked = True
    if books:
        result.add("unaccounted", f"{where}: {books}")


def _final_checks(engine: Engine, result: CaseResult, watch: _Watch) -> None:
    _state_checks(engine, result, "at the end")
    try:
        summary = engine.finish()
        _strict_json(summary.to_json())
    except ValueError as exc:
        result.add("invalid_json", f"summary: {exc}")
    except Exception as exc:
        result.add("exception", f"finish: {type(exc).__name__}: {exc}")
    # Caught: the detector latched. A lie on every fix may get every jumped fix refused: that
    # receiver spoofed nobody (the engine reports GPS lost). A hostile input that is over before
    # the jump must leave the jumped fixes accepted, and accused.
    accepted = engine.counts["fixes"] - watch.fixes_before_attack
    hostile = result.case.hostile
    refused_for_their_lie = (
        accepted == 0 and hostile is not None and hostile.persistence == "persistent"
    )
    if not engine.detector.latched and not refused_for_their_lie:
        case = result.case
        alarms = [f"{a.time:.2f}/{a.test}" for a in result.alarms]
        attack = (
            f"a {case.drift_mps:g} m/s drift" if case.drift_mps else f"a {case.jump_m:.0f} m jump"
        )
        result.add(
            "attack_missed",
            f"{attack} at {case.attack_at_s:.1f} s not latched "
            f"{case.stop_s - case.attack_at_s:g} s later, {accepted} jumped fixes accepted "
            f"(alarms {alarms}; counts {_interesting_counts(engine)})",
        )


def _interesting_counts(engine: Engine) -> dict[str, int]:
    return {
        k: v
        for k, v in sorted(engine.counts.items())
        if k
        not in (
            "frames",
            "nmea_sentences",
            "speed_samples",
            "steering_samples",
            "can_unknown_id",
            "fixes_tested",
        )
    }


# -- the campaign ----------------------------------------------------------------------------------

DRIVES = ("clean_urban", "clean_highway")
START_TIMES_S = (40.0, 70.0, 100.0)


def hostile_space() -> list[Hostile]:
    """Every (kind, target, value) the campaign knows, once each (the persistence is per case)."""
    space: list[Hostile] = []
    for target in ("speed", "course", "mode"):
        space += [Hostile("rmc_field", v, target=target) for v in FIELD_VALUES[target]]
    for target in ("hdop", "satellites", "quality", "altitude"):
        space += [Hostile("gga_field", v, target=target) for v in FIELD_VALUES[target]]
    space += [Hostile("time_shift", repr(v)) for v in TIME_SHIFTS_S]
    space += [Hostile("rmc_date", v) for v in DATES]
    space += [Hostile("time_field", v, target=t) for v in TIME_FIELDS for t in ("RMC", "GGA", "")]
    space += [Hostile("hemisphere", v, target=t) for v in HEMISPHERES for t in ("ns", "ew")]
    space += [Hostile("minutes", v, target=t) for v in LAT_MINUTES for t in ("RMC", "GGA", "")]
    space += [Hostile("status", v) for v in STATUSES]
    space += [Hostile("leap_second", "23:59:60")]
    space += [Hostile("raw_line", v) for v in RAW_LINES]
    space += [Hostile("other_sentence", v) for v in OTHER_SENTENCES]
    for target in ("speed", "steering"):
        space += [
            Hostile("can_frame", v, target=target)
            for v in ("ff", "zero", "random", "short", "empty", "long", "extended", "error")
        ]
        space += [Hostile("can_stamp", v, target=target) for v in CAN_STAMPS]
        space += [Hostile("candump_line", v, target=target) for v in CANDUMP_LINES]
    return space


def _persistence_for(h: Hostile, rng: random.Random) -> Persistence:
    if h.kind in ("can_stamp", "candump_line"):
        return "once"  # a stamp from the future or past: one is the attack; more are a broken bus
    if h.kind in ("can_frame", "status"):
        return rng.choice(("once", "burst"))
    return rng.choices(("once", "burst", "persistent"), weights=(3, 1, 2))[0]


def hostile_cycle(rng: random.Random) -> Iterator[Hostile]:
    """The whole space in a shuffled order, again and again, each with a persistence drawn."""
    space = hostile_space()
    while True:
        rng.shuffle(space)
        for h in space:
            yield dataclasses.replace(h, persistence=_persistence_for(h, rng))


def random_case(rng: random.Random, hostile: Hostile) -> Case:
    detector: DetectorName = rng.choices(("consistency", "paper"), weights=(3, 1))[0]
    mode: Mode = rng.choice(("replay", "live"))
    path: CasePath = "files" if mode == "replay" and rng.random() < 0.25 else "engine"
    if hostile.kind == "candump_line":  # a log line: only the candump reader, in replay, reads one
        mode, path = "replay", "files"
    if hostile.kind in TIME_KINDS and mode == "replay":
        path = "files"
    start = rng.choice(START_TIMES_S)
    hostile_at = start + rng.uniform(1.0, 4.0)
    attack_at = hostile_at + rng.uniform(2.0, 6.0)
    jump = rng.uniform(30.0, 120.0) if detector == "consistency" else rng.uniform(60.0, 120.0)
    return Case(
        rng.choice(DRIVES),
        detector,
        mode,
        path,
        start,
        round(hostile_at, 2),
        round(attack_at, 2),
        round(jump, 1),
        hostile,
    )


def shrink(failure: Failure) -> Failure:
    """A smaller case that fails the same way: one hostile epoch, a clean start, a 111 m jump,
    replay."""
    case = failure.case
    candidates = []
    if case.hostile is not None and case.hostile.persistence != "once":
        candidates.append(
            dataclasses.replace(case, hostile=dataclasses.replace(case.hostile, persistence="once"))
        )
    if case.path == "files":
        candidates.append(dataclasses.replace(case, path="engine"))
    if case.mode == "live":
        candidates.append(dataclasses.replace(case, mode="replay"))
    if case.jump_m < 111.0:
        candidates.append(dataclasses.replace(case, jump_m=111.0))
    best = failure
    for candidate in candidates:
        candidate = _with(best.case, candidate, case)
        result = run_case(candidate)
        found = next((f for f in result.failures if f.invariant == failure.invariant), None)
        if found is not None:
            best = found
    return best


def _with(current: Case, candidate: Case, original: Case) -> Case:
    """Apply the one field ``candidate`` changed from ``original`` to ``current``."""
    changes = {
        f.name: getattr(candidate, f.name)
        for f in dataclasses.fields(Case)
        if getattr(candidate, f.name) != getattr(original, f.name)
    }
    return dataclasses.replace(current, **changes)


@dataclass(slots=True)
class CampaignReport:
    seed: int
    inputs: int = 0
    cases: int = 0
    elapsed_s: float = 0.0
    by_invariant: Counter[str] = field(default_factory=Counter)
    # (invariant, hostile kind, persistence, value) -> (count, first failure)
    groups: dict[tuple[str, str, str, str], tuple[int, Failure]] = field(default_factory=dict)
    unaccounted_checked: bool = False

    def add(self, result: CaseResult) -> None:
        self.cases += 1
        self.inputs += result.inputs
        self.unaccounted_checked |= result.unaccounted_checked
        for failure in result.failures:
            self.by_invariant[failure.invariant] += 1
            h = failure.case.hostile
            key = (
                failure.invariant,
                h.kind if h else "-",
                f"{h.target}" if h else "-",
                h.value[:60] if h else "-",
            )
            count, first = self.groups.get(key, (0, failure))
            self.groups[key] = (count + 1, first)

    @property
    def failures(self) -> int:
        return sum(self.by_invariant.values())


def run_campaign(
    seed: int,
    max_inputs: int,
    *,
    progress: Callable[[CampaignReport], None] | None = None,
    progress_every_s: float = 10.0,
) -> CampaignReport:
    rng = random.Random(seed)
    hostiles = hostile_cycle(rng)
    report = CampaignReport(seed)
    started = last = time.monotonic()
    while report.inputs < max_inputs:
        report.add(run_case(random_case(rng, next(hostiles))))
        now = time.monotonic()
        report.elapsed_s = now - started
        if progress is not None and now - last >= progress_every_s:
            last = now
            progress(report)
    return report


def print_report(
    report: CampaignReport, *, out: TextIO = sys.stdout, shrink_failures: bool = True
) -> None:
    print(
        f"fuzz campaign seed {report.seed}: {report.inputs} inputs, {report.cases} cases, "
        f"{report.failures} failures, {report.elapsed_s:.1f} s",
        file=out,
    )
    if not report.unaccounted_checked:
        print("  unaccounted: NOT CHECKED (this Engine has no unaccounted())", file=out)
    for invariant in INVARIANTS:
        print(f"  {invariant}: {report.by_invariant.get(invariant, 0)}", file=out)
    for key, (count, failure) in sorted(report.groups.items(), key=lambda kv: -kv[1][0]):
        if shrink_failures:
            failure = shrink(failure)
        print(
            f"\n[{key[0]}] x{count}: "
            f"{failure.case.hostile.describe() if failure.case.hostile else '-'}",
            file=out,
        )
        print(f"  {failure.detail.splitlines()[0][:300]}", file=out)
        for line in failure.lines:
            print(f"  input: {line!r}", file=out)
        print(f"  rerun: python tests/fuzz_campaign.py --case '{failure.case.to_json()}'", file=out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--inputs", type=int, default=1_000_000, help="stop after this many inputs (default 1e6)"
    )
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--case", help="rerun one case, given as the JSON a failure prints")
    parser.add_argument("--no-shrink", action="store_true", help="report failures as found")
    args = parser.parse_args(argv)
    warnings.simplefilter("once", RuntimeWarning)  # numpy's on NaN: the failures say it better
    if args.case:
        result = run_case(Case.from_json(args.case))
        for line in result.hostile_lines[:5]:
            print(f"input: {line!r}")
        for f in result.failures:
            print(f"[{f.invariant}] {f.detail}")
        print(
            "alarms:",
            [(round(a.time - base_drive(result.case.drive).t0, 2), a.test) for a in result.alarms],
        )
        return 1 if result.failures else 0

    def progress(report: CampaignReport) -> None:
        print(
            f"{report.inputs:>9} inputs {report.cases:>5} cases {report.failures:>4} failures "
            f"{report.elapsed_s:7.1f} s {dict(report.by_invariant)}",
            file=sys.stderr,
            flush=True,
        )

    report = run_campaign(args.seed, args.inputs, progress=progress)
    print_report(report, shrink_failures=not args.no_shrink)
    return 1 if report.failures else 0


if __name__ == "__main__":
    sys.exit(main())
