"""Cross-drive evaluation: commission on one drive of a car, test on its other drives.

For a car with several drives, each drive in turn commissions the profile
(``learn/commission.py``, the online learner; or ``canspoofd calibrate``'s
``learn/calibration.py``, ``Settings.commissioning``); the other drives are out of sample, the
commissioning drive itself in sample. The spec-sheet profile, tuned on no
drive, is run on every drive once beside it. Per test drive, profile and
detector:

- the clean replay of the whole drive: false alarms, the time in alarm, the
  longest alarm, and how long until GPS was trusted again after each one;
- attacks cut into the recorded fixes (``sim/attacks.py``) at onsets about
  every ``every_s`` where the car moves: jump 30 m, drift 1 m/s, freeze,
  delay 3 s (and the paper's turn at the first real turn of each stretch):
  detected or not, and the delay from the onset to the alarm;
- a 30 s dropout at the same onsets: the fallback error, the distance from the
  last reconstructed position before GPS is back to the recorded track
  (``scoring.dropout_fallback``'s measure).

An attack case replays a window of the drive, ``lead_s`` before its onset to
``after_s`` after (the attack lasts to the window's end), not the whole drive:
what the detector knows at the onset is what 150 s of driving taught it.

Pure apart from the worker processes: no printing, no files (``canspoofd
evaluate --cross-drive`` writes them).
"""

from __future__ import annotations

import bisect
import math
import os
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from itertools import pairwise
from pathlib import Path
from statistics import mean, median
from typing import Any, Literal, get_args

from canspoofd.core.engine import DETECTORS, DetectorName, Engine, Method
from canspoofd.core.estimator.ekf import LAT
from canspoofd.core.estimator.pipeline import EstimatorPipeline
from canspoofd.errors import GpsOffsetError
from canspoofd.evaluation.matrix import number_or_dash
from canspoofd.evaluation.scoring import distance_to_track
from canspoofd.learn.commission import Commissioning, commission_by
from canspoofd.model.events import Event, GpsRestored, Position, SpoofingCleared, SpoofingDetected
from canspoofd.model.geo import geodesic_distance_m
from canspoofd.model.profile import VehicleProfile, load_profile
from canspoofd.model.samples import GpsFix, SpeedSample
from canspoofd.offline.gps_offset import estimate_gps_offset
from canspoofd.offline.replay import Drive, load_drive, replay_drive
from canspoofd.sim.attacks import RealTurn, RecordedAttack, find_turns, spoof_fixes, spoof_turn

# Cut in at the onsets of the grid; the turn at real turns.
GridAttack = Literal["jump", "drift", "freeze", "delay"]
GRID_ATTACKS: tuple[GridAttack, ...] = get_args(GridAttack)
AttackName = GridAttack | Literal["turn"]
ATTACK_NAMES: tuple[AttackName, ...] = (*GRID_ATTACKS, "turn")
# In alarm at onset: a false alarm of the lead-in still latched, so the attack has nothing to raise.
Outcome = Literal["detected", "missed", "in_alarm"]
ProfileKind = Literal["spec", "commissioned"]
# "in": tested on the drive it was commissioned on; "out": on another (the spec sheet: every drive).
Sample = Literal["in", "out"]
DROPOUT_S = 30.0
# Fix intervals around an onset at most this long: no logger gap where the attack begins.
MAX_ONSET_FIX_GAP_S = 2.0
ONSET_STEP_S = 10.0
# A dropout's stretch is urban when the car's mean speed over it is under 50 km/h (the town limit).
URBAN_MPS = 50.0 / 3.6

# The targets (issue 11): the attack, the delay it is to be detected within.
DELAY_TARGETS_S: dict[AttackName, float] = {
    "jump": 3.0,
    "freeze": 3.0,
    "delay": 3.0,
    "turn": 5.0,
    "drift": 15.0,
}
TARGET_CLEAN_HOURS = 5.0
TARGET_TRUSTED_AGAIN_S = 60.0
TARGET_FALLBACK_M = 15.0
# A logger stall (logger_stalls): both logs silent at least this long, the fixes falling silent
# within STALL_FIX_LAG_S of the CAN, and the recorded fixes over the STALL_LEAD_S before it moving
# at under STALL_SPEED_SHARE of the wheels' speed.
STALL_GAP_S = 5.0
STALL_FIX_LAG_S = 1.5
STALL_LEAD_S = 3.0
STALL_SPEED_SHARE = 0.5


@dataclass(frozen=True, slots=True)
class CarDrive:
    name: str
    drive: Drive
    gps_offset_s: float = 0.0  # applied: the GPS log's clock less the CAN log's

    @property
    def hours(self) -> float:
        fixes = self.drive.fixes
        return (fixes[-1].time - fixes[0].time) / 3600.0 if len(fixes) > 1 else 0.0


@dataclass(frozen=True, slots=True)
class Car:
    """A car's spec-sheet profile and its drives."""

    name: str
    profile: VehicleProfile
    drives: tuple[CarDrive, ...]


@dataclass(frozen=True, slots=True)
class Settings:
    method: Method = "kinematic"
    detectors: tuple[DetectorName, ...] = DETECTORS
    every_s: float = 300.0
    lead_s: float = 150.0
    after_s: float = 60.0
    # An onset where the car moves: CAN speed at least this (a freeze or a delay of a car crawling
    # in a queue is a few metres, under any receiver's noise).
    moving_mps: float = 5.0
    # At most this many onsets per drive and attack (None: every ``every_s``).
    max_onsets: int | None = None
    # Commissioning estimates the noise figures too (learn/commission.py); off: the car's only.
    noise: bool = True
    commissioning: Commissioning = "learner"


@dataclass(frozen=True, slots=True)
class ProfileUse:
    """A profile on a test drive: the spec sheet, or commissioned on a drive (maybe this one)."""

    kind: ProfileKind
    commissioned_on: str | None
    sample: Sample


@dataclass(frozen=True, slots=True)
class CleanRow:
    car: str
    drive: str
    profile: ProfileKind
    commissioned_on: str | None
    sample: Sample
    detector: str
    hours: float
    false_alarms: int
    alarm_s: float  # time in alarm; one not cleared lasts to the end of the drive
    longest_alarm_s: float | None
    # After each false alarm, how long until GPS was trusted again; None: not by the drive's end.
    trusted_again_s: tuple[float | None, ...]
    # Of the false alarms, those raised at a logger stall (logger_stalls).
    at_logger_stall: int = 0


@dataclass(frozen=True, slots=True)
class AttackRow:
    car: str
    drive: str
    profile: ProfileKind
    commissioned_on: str | None
    sample: Sample
    detector: str
    attack: AttackName
    onset_s: float  # from the drive's first fix
    outcome: Outcome
    delay_s: float | None


@dataclass(frozen=True, slots=True)
class FallbackRow:
    car: str
    drive: str
    profile: ProfileKind
    commissioned_on: str | None
    sample: Sample
    detector: str
    onset_s: float
    error_m: float | None  # None: no reconstructed position before GPS was back
    mean_speed_mps: float
    urban: bool
    in_alarm_at_onset: bool
    lag_s: float  # the recorded track read this much later (the estimator's learned latency)


@dataclass(frozen=True, slots=True)
class Commissioned:
    car: str
    drive: str
    steering_ratio: float
    steering_offset_deg: float
    speed_scale: float
    calibrated: tuple[str, ...]
    gps_time_sigma_s: float = 0.0  # the drive's fix stamps about the receiver's grid


@dataclass
class CarReport:
    car: str
    spec: VehicleProfile
    drives: list[tuple[str, float]]  # name, hours
    commissioned: list[Commissioned] = field(default_factory=list)
    clean: list[CleanRow] = field(default_factory=list)
    attacks: list[AttackRow] = field(default_factory=list)
    fallback: list[FallbackRow] = field(default_factory=list)


# -- the cars ---------------------------------------------------------------------------------


def drive_folders(folder: Path) -> list[Path]:
    """The drives of a car's folder: sub-folders holding can0.log[.gz] and gps.nmea[.gz]."""

    def has(sub: Path, stem: str) -> bool:
        return (sub / stem).exists() or (sub / f"{stem}.gz").exists()

    return sorted(
        sub
        for sub in folder.iterdir()
        if sub.is_dir() and has(sub, "can0.log") and has(sub, "gps.nmea")
    )


def _file(sub: Path, stem: str) -> Path:
    return sub / stem if (sub / stem).exists() else sub / f"{stem}.gz"


def find_cars(real_data: Path) -> tuple[list[Path], list[str]]:
    """Car folders under ``real_data/real``: one profile (``*.toml``) and at least two drives.

    Returns the folders and, for every other folder there, why it is left out."""
    cars, left_out = [], []
    root = real_data / "real"
    for folder in sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []:
        profiles = sorted(folder.glob("*.toml"))
        drives = drive_folders(folder)
        if len(profiles) == 1 and len(drives) >= 2:
            cars.append(folder)
        else:
            left_out.append(
                f"{folder.name}: one drive or none in drive folders (can0.log, gps.nmea) "
                "with a profile beside them: nothing to test out of sample"
            )
    return cars, left_out


def load_car(folder: Path, *, log: Callable[[str], None] = lambda _: None) -> Car:
    """The car's drives, each with its fixes on its CAN log's clock as ``replay --gps-offset
    auto`` puts them (a third-party logger's two clocks disagree; live, one receive clock stamps
    both). A drive that does not show its offset is kept as stamped, and the log says so."""
    profile = load_profile(next(iter(sorted(folder.glob("*.toml")))))
    drives = []
    for sub in drive_folders(folder):
        log(f"{folder.name}/{sub.name}: decoding")
        drive = load_drive(profile, _file(sub, "can0.log"), _file(sub, "gps.nmea"))
        try:
            offset = estimate_gps_offset(
                drive.samples, drive.fixes, max_can_gap_s=profile.reconstruction.max_can_gap_s
            )
        except GpsOffsetError as exc:
            log(f"{folder.name}/{sub.name}: kept as stamped ({exc})")
            drives.append(CarDrive(sub.name, drive))
            continue
        log(
            f"{folder.name}/{sub.name}: GPS offset {offset.offset_s:+.2f} +- {offset.sigma_s:.2f} s"
        )
        drives.append(CarDrive(sub.name, drive.with_gps_offset(offset.offset_s), offset.offset_s))
    return Car(folder.name, profile, tuple(drives))


# -- onsets -----------------------------------------------------------------------------------


def _speed_at(drive: Drive, time: float, scale: float) -> float:
    i = bisect.bisect_right(drive.samples, time, key=lambda s: s.time)
    for sample in reversed(drive.samples[max(i - 200, 0) : i]):
        if isinstance(sample, SpeedSample):
            return sample.speed_mps * scale
    return 0.0


def _fixes_dense(fixes: Sequence[GpsFix], start: float, end: float) -> bool:
    i = bisect.bisect_left(fixes, start, key=lambda f: f.time)
    j = bisect.bisect_right(fixes, end, key=lambda f: f.time)
    inside = [f.time for f in fixes[max(i - 1, 0) : j + 1]]
    return len(inside) >= 2 and max(b - a for a, b in pairwise(inside)) <= MAX_ONSET_FIX_GAP_S


def logger_stalls(drive: Drive, speed_scale: float) -> list[float]:
    """Where the logger stalled: the last CAN sample before both logs fell silent for
    ``STALL_GAP_S`` or more, where the recorded fixes over the ``STALL_LEAD_S`` before it moved at
    under ``STALL_SPEED_SHARE`` of the wheels' speed. The recorded GPS then disagrees with the
    car by itself (the IDF logger's fixes slow to a tenth of the wheels' speed before three of its
    six gaps), which no detector can tell from a freeze: an alarm there is counted, and counted
    apart. Read from the logs alone, never from the detector."""
    times = [f.time for f in drive.fixes]
    out: list[float] = []
    for a, b in pairwise(drive.samples):
        if b.time - a.time < STALL_GAP_S:
            continue
        after = bisect.bisect_right(times, a.time + STALL_FIX_LAG_S)
        if after < len(times) and times[after] < b.time:
            continue  # the fixes went on: a CAN outage, not the logger's
        lead = drive.fixes[bisect.bisect_left(times, a.time - STALL_LEAD_S) : after]
        if len(lead) < 2 or lead[-1].time <= lead[0].time:
            continue
        gps_mps = geodesic_distance_m(
            lead[0].lat_deg, lead[0].lon_deg, lead[-1].lat_deg, lead[-1].lon_deg
        ) / (lead[-1].time - lead[0].time)
        if gps_mps < STALL_SPEED_SHARE * _speed_at(drive, a.time, speed_scale):
            out.append(a.time)
    return out


def _at_stall(raised: float, stalls: Sequence[float]) -> bool:
    return any(s - STALL_LEAD_S <= raised <= s + STALL_FIX_LAG_S for s in stalls)


def onsets(drive: Drive, profile: VehicleProfile, settings: Settings) -> list[float]:
    """One onset in each ``every_s`` stretch from ``lead_s`` in: the first, on a ``ONSET_STEP_S``
    grid, where the car moves and no logger gap is near (10 s before it to 30 s after)."""
    fixes = drive.fixes
    if len(fixes) < 2:
        return []
    out: list[float] = []
    stretch = fixes[0].time + settings.lead_s
    while stretch + settings.after_s <= fixes[-1].time:
        at = stretch
        while at < stretch + settings.every_s and at + settings.after_s <= fixes[-1].time:
            moving = _speed_at(drive, at, profile.speed_scale) >= settings.moving_mps
            if moving and _fixes_dense(fixes, at - 10.0, at + 30.0):
                out.append(at)
                break
            at += ONSET_STEP_S
        stretch += settings.every_s
    return out[: settings.max_onsets]


def turn_onsets(drive: Drive, settings: Settings) -> list[RealTurn]:
    """The first real turn of each ``every_s`` stretch from ``lead_s`` in (``find_turns``)."""
    fixes = drive.fixes
    if len(fixes) < 2:
        return []
    turns = find_turns(fixes, after_s=settings.lead_s, before_end_s=settings.after_s)
    out: list[RealTurn] = []
    stretch = fixes[0].time + settings.lead_s
    for turn in turns:
        while turn.start_time >= stretch + settings.every_s:
            stretch += settings.every_s
        if turn.start_time >= stretch and (not out or out[-1].start_time < stretch):
            out.append(turn)
    return out[: settings.max_onsets]


# -- one replay -------------------------------------------------------------------------------


def window(drive: Drive, start: float, end: float) -> Drive:
    """``drive.between(start, end)`` by bisection: the drives are long and sorted."""
    s0 = bisect.bisect_left(drive.samples, start, key=lambda s: s.time)
    s1 = bisect.bisect_left(drive.samples, end, key=lambda s: s.time)
    f0 = bisect.bisect_left(drive.fixes, start, key=lambda f: f.time)
    f1 = bisect.bisect_left(drive.fixes, end, key=lambda f: f.time)
    return replace(drive, samples=drive.samples[s0:s1], fixes=drive.fixes[f0:f1])


def alarms(events: Iterable[Event], end: float) -> list[tuple[float, float | None]]:
    """Each alarm as (raised, trusted again); None: still latched at ``end``."""
    out: list[tuple[float, float | None]] = []
    for event in events:
        if isinstance(event, SpoofingDetected):
            out.append((event.time, None))
        elif isinstance(event, SpoofingCleared) and out and out[-1][1] is None:
            out[-1] = (out[-1][0], event.time)
    return [(raised, cleared) for raised, cleared in out if raised <= end]


def clean_replay(
    car: str,
    drive: CarDrive,
    profile: VehicleProfile,
    use: ProfileUse,
    detector: DetectorName,
    method: Method,
) -> CleanRow:
    events = replay_drive(
        Engine(profile=profile, method=method, detector_name=detector), drive.drive
    )
    end = drive.drive.fixes[-1].time if drive.drive.fixes else 0.0
    spans = alarms(events, end)
    lengths = [(end if cleared is None else cleared) - raised for raised, cleared in spans]
    stalls = logger_stalls(drive.drive, profile.speed_scale)
    return CleanRow(
        car,
        drive.name,
        use.kind,
        use.commissioned_on,
        use.sample,
        detector,
        round(drive.hours, 6),
        len(spans),
        round(sum(lengths), 3),
        round(max(lengths), 3) if lengths else None,
        tuple(None if c is None else round(c - r, 3) for r, c in spans),
        sum(_at_stall(r, stalls) for r, _ in spans),
    )


def _in_alarm_at(spans: list[tuple[float, float | None]], onset: float) -> bool:
    return any(r < onset and (c is None or c >= onset) for r, c in spans)


def attack_replay(
    car: str,
    drive: CarDrive,
    profile: VehicleProfile,
    use: ProfileUse,
    detector: DetectorName,
    attack: GridAttack | RealTurn,
    onset: float,
    settings: Settings,
) -> AttackRow:
    """``attack`` from ``onset`` (a turn: the paper's attack at that real turn)."""
    part = window(drive.drive, onset - settings.lead_s, onset + settings.after_s)
    if isinstance(attack, RealTurn):
        fixes = spoof_turn(part.fixes, attack)
    else:
        fixes = spoof_fixes(attack, part.fixes, onset)
    engine = Engine(profile=profile, method=settings.method, detector_name=detector)
    spans = alarms(replay_drive(engine, replace(part, fixes=fixes)), onset + settings.after_s)
    hits = [r for r, _ in spans if r >= onset]
    outcome: Outcome = (
        "in_alarm" if _in_alarm_at(spans, onset) else "detected" if hits else "missed"
    )
    origin = drive.drive.fixes[0].time
    return AttackRow(
        car,
        drive.name,
        use.kind,
        use.commissioned_on,
        use.sample,
        detector,
        "turn" if isinstance(attack, RealTurn) else attack,
        round(onset - origin, 3),
        outcome,
        round(hits[0] - onset, 3) if outcome == "detected" else None,
    )


def dropout_replay(
    car: str,
    drive: CarDrive,
    profile: VehicleProfile,
    use: ProfileUse,
    detector: DetectorName,
    onset: float,
    settings: Settings,
) -> FallbackRow:
    part = window(drive.drive, onset - settings.lead_s, onset + settings.after_s)
    kind: RecordedAttack = "dropout"
    engine = Engine(profile=profile, method=settings.method, detector_name=detector, positions=True)
    events = replay_drive(engine, replace(part, fixes=spoof_fixes(kind, part.fixes, onset)))
    last: Position | None = None
    for event in events:
        if isinstance(event, Position) and event.source == "reconstructed":
            last = event
        elif isinstance(event, GpsRestored):
            break
    pipeline = engine.pipeline
    lag_s = 0.0
    if isinstance(pipeline, EstimatorPipeline) and pipeline.estimator.filter is not None:
        lag_s = float(pipeline.estimator.filter.s[LAT])
    error = None
    if last is not None and engine.frame is not None:
        error = distance_to_track(engine, last, part.fixes, lag_s)
    speeds = [
        s.speed_mps * profile.speed_scale
        for s in window(part, onset, onset + DROPOUT_S).samples
        if isinstance(s, SpeedSample)
    ]
    speed = mean(speeds) if speeds else 0.0
    return FallbackRow(
        car,
        drive.name,
        use.kind,
        use.commissioned_on,
        use.sample,
        detector,
        round(onset - drive.drive.fixes[0].time, 3),
        None if error is None else round(error, 3),
        round(speed, 3),
        speed < URBAN_MPS,
        _in_alarm_at(alarms(events, onset), onset),
        round(lag_s, 4),
    )


# -- the jobs ---------------------------------------------------------------------------------

JobKind = Literal["commission", "clean", "attack", "dropout"]


@dataclass(frozen=True, slots=True)
class Job:
    kind: JobKind
    car: int
    drive: int
    profile: VehicleProfile | None = None
    use: ProfileUse | None = None
    detector: DetectorName = "consistency"
    attack: AttackName = "jump"
    onset: float = 0.0
    turn: RealTurn | None = None  # the real turn of a ``turn`` attack

    def label(self, cars: Sequence[Car]) -> str:
        car = cars[self.car]
        what = f"{car.name}/{car.drives[self.drive].name}"
        if self.kind == "commission" or self.use is None:
            return f"{what}: commissioning"
        profile = (
            "spec sheet"
            if self.use.kind == "spec"
            else f"commissioned on {self.use.commissioned_on}"
        )
        case = self.kind if self.kind != "attack" else self.attack
        return f"{what}, {profile}, {self.detector}: {case}"


JobResult = VehicleProfile | CleanRow | AttackRow | FallbackRow
_CARS: Sequence[Car] = ()


def _set_cars(cars: Sequence[Car]) -> None:
    global _CARS
    _CARS = cars


def _run_in_worker(job: Job, settings: Settings) -> JobResult:
    return run_job(job, _CARS, settings)


def run_job(job: Job, cars: Sequence[Car], settings: Settings) -> JobResult:
    car = cars[job.car]
    drive = car.drives[job.drive]
    if job.kind == "commission":
        return commission_by(
            settings.commissioning,
            car.profile,
            drive.drive,
            method=settings.method,
            noise=settings.noise,
        )
    assert job.profile is not None and job.use is not None
    if job.kind == "clean":
        return clean_replay(car.name, drive, job.profile, job.use, job.detector, settings.method)
    if job.kind == "attack":
        attack: GridAttack | RealTurn
        if job.attack == "turn":
            assert job.turn is not None
            attack = job.turn
        else:
            attack = job.attack
        return attack_replay(
            car.name, drive, job.profile, job.use, job.detector, attack, job.onset, settings
        )
    return dropout_replay(car.name, drive, job.profile, job.use, job.detector, job.onset, settings)


Progress = Callable[[int, int, str], None]


def _run_jobs(
    jobs: Sequence[Job],
    cars: Sequence[Car],
    settings: Settings,
    pool: ProcessPoolExecutor | None,
    on_done: Progress | None,
    done_before: int,
    total: int,
) -> list[JobResult]:
    results: list[JobResult | None] = [None] * len(jobs)
    if pool is None:
        for n, job in enumerate(jobs):
            results[n] = run_job(job, cars, settings)
            if on_done is not None:
                on_done(done_before + n + 1, total, job.label(cars))
    else:
        futures = {pool.submit(_run_in_worker, job, settings): n for n, job in enumerate(jobs)}
        for count, future in enumerate(as_completed(futures), 1):
            n = futures[future]
            results[n] = future.result()
            if on_done is not None:
                on_done(done_before + count, total, jobs[n].label(cars))
    return [r for r in results if r is not None]


Plans = dict[tuple[int, int], tuple[list[float], list[RealTurn]]]


def _evaluation_jobs(
    cars: Sequence[Car],
    commissioned: dict[tuple[int, int], VehicleProfile],
    plans: Plans,
    settings: Settings,
) -> list[Job]:
    """Per test drive, detector and profile (the spec sheet, then commissioned on each drive):
    the clean replay, each attack at each onset, the dropouts."""
    jobs: list[Job] = []
    for ci, car in enumerate(cars):
        for di in range(len(car.drives)):
            uses = [(car.profile, ProfileUse("spec", None, "out"))] + [
                (
                    commissioned[(ci, cj)],
                    ProfileUse("commissioned", other.name, "in" if cj == di else "out"),
                )
                for cj, other in enumerate(car.drives)
            ]
            grid, turns = plans[(ci, di)]
            for detector in settings.detectors:
                for profile, use in uses:
                    base = Job("clean", ci, di, profile, use, detector)
                    jobs.append(base)
                    jobs += [
                        replace(base, kind="attack", attack=a, onset=o)
                        for a in GRID_ATTACKS
                        for o in grid
                    ]
                    jobs += [
                        replace(base, kind="attack", attack="turn", onset=t.start_time, turn=t)
                        for t in turns
                    ]
                    jobs += [replace(base, kind="dropout", onset=o) for o in grid]
    return jobs


def cross_drive(
    cars: Sequence[Car],
    settings: Settings = Settings(),
    *,
    workers: int = 1,
    on_done: Progress | None = None,
) -> list[CarReport]:
    """Every car with at least two drives: commissioned on each, tested on all, both profiles."""
    cars = [c for c in cars if len(c.drives) >= 2]
    commission_jobs = [
        Job("commission", ci, di) for ci, car in enumerate(cars) for di in range(len(car.drives))
    ]
    plans = {
        (ci, di): (
            onsets(d.drive, car.profile, settings),
            turn_onsets(d.drive, settings),
        )
        for ci, car in enumerate(cars)
        for di, d in enumerate(car.drives)
    }
    # Per profile and detector on a drive: the clean replay, the attacks and the dropouts.
    total = len(commission_jobs) + sum(
        len(settings.detectors)
        * (1 + len(cars[ci].drives))
        * (1 + (len(GRID_ATTACKS) + 1) * len(grid) + len(turns))
        for (ci, _), (grid, turns) in plans.items()
    )
    pool = None
    if workers > 1:
        pool = ProcessPoolExecutor(max_workers=workers, initializer=_set_cars, initargs=(cars,))
    try:
        profiles = _run_jobs(commission_jobs, cars, settings, pool, on_done, 0, total)
        commissioned = {
            (job.car, job.drive): p
            for job, p in zip(commission_jobs, profiles, strict=True)
            if isinstance(p, VehicleProfile)
        }
        jobs = _evaluation_jobs(cars, commissioned, plans, settings)
        results = _run_jobs(jobs, cars, settings, pool, on_done, len(commission_jobs), total)
    finally:
        if pool is not None:
            pool.shutdown()
    reports = []
    for ci, car in enumerate(cars):
        report = CarReport(car.name, car.profile, [(d.name, round(d.hours, 6)) for d in car.drives])
        for di, d in enumerate(car.drives):
            p = commissioned[(ci, di)]
            report.commissioned.append(
                Commissioned(
                    car.name,
                    d.name,
                    round(p.steering_ratio, 4),
                    round(p.steering_offset_deg, 4),
                    round(p.speed_scale, 5),
                    tuple(sorted(p.calibrated)),
                    p.estimator.gps_time_sigma_s,
                )
            )
        for job, result in zip(jobs, results, strict=True):
            if job.car != ci:
                continue
            if isinstance(result, CleanRow):
                report.clean.append(result)
            elif isinstance(result, AttackRow):
                report.attacks.append(result)
            elif isinstance(result, FallbackRow):
                report.fallback.append(result)
        reports.append(report)
    return reports


def default_workers() -> int:
    return os.cpu_count() or 2


# -- the summary ------------------------------------------------------------------------------


def _r(value: float | None, digits: int = 3) -> float | None:
    return None if value is None or math.isnan(value) else round(value, digits)


def summarise(report: CarReport) -> list[dict[str, Any]]:
    """Per profile, detector and sample (in | out): what the tables show."""
    out: list[dict[str, Any]] = []
    keys = sorted(
        {(r.profile, r.detector, r.sample) for r in report.clean},
        key=lambda k: (k[0] != "spec", k[1], k[2]),
    )
    for key in keys:
        profile, detector, sample = key

        def mine(rows: Sequence[Any], key: tuple[str, str, str] = key) -> list[Any]:
            return [r for r in rows if (r.profile, r.detector, r.sample) == key]

        clean = mine(report.clean)
        hours = sum(r.hours for r in clean)
        false_alarms = sum(r.false_alarms for r in clean)
        at_stalls = sum(r.at_logger_stall for r in clean)
        again = [a for r in clean for a in r.trusted_again_s]
        cleared = [a for a in again if a is not None]
        row: dict[str, Any] = {
            "profile": profile,
            "detector": detector,
            "sample": sample,
            "drives": len(clean),
            "hours": round(hours, 4),
            "false_alarms": false_alarms,
            "at_logger_stalls": at_stalls,
            "per_hour": round(false_alarms / hours, 3) if hours > 0 else None,
            "alarm_s": round(sum(r.alarm_s for r in clean), 1),
            "longest_alarm_s": max(
                (r.longest_alarm_s for r in clean if r.longest_alarm_s is not None), default=None
            ),
            "trusted_again_median_s": _r(median(cleared)) if cleared else None,
            "trusted_again_max_s": max(cleared) if cleared else None,
            "never_trusted_again": sum(a is None for a in again),
        }
        attacks = mine(report.attacks)
        for attack in ATTACK_NAMES:
            cases = [a for a in attacks if a.attack == attack]
            delays = [a.delay_s for a in cases if a.outcome == "detected"]
            row[attack] = {
                "cases": len(cases),
                "detected": len(delays),
                "missed": sum(a.outcome == "missed" for a in cases),
                "in_alarm": sum(a.outcome == "in_alarm" for a in cases),
                "median_delay_s": _r(median(delays)) if delays else None,
                "max_delay_s": max(delays) if delays else None,
            }
        # A dropout while a false alarm is latched measures the dead reckoning since that alarm,
        # not the 30 s of the dropout: counted apart.
        fallback = [f for f in mine(report.fallback) if not f.in_alarm_at_onset]
        urban = [f.error_m for f in fallback if f.urban and f.error_m is not None]
        every = [f.error_m for f in fallback if f.error_m is not None]
        row["fallback"] = {
            "dropouts": len(fallback),
            "in_alarm": sum(f.in_alarm_at_onset for f in mine(report.fallback)),
            "urban": len(urban),
            "urban_mean_m": _r(mean(urban)) if urban else None,
            "urban_max_m": max(urban) if urban else None,
            "all_mean_m": _r(mean(every)) if every else None,
            "all_max_m": max(every) if every else None,
            "no_position": sum(f.error_m is None for f in fallback),
        }
        out.append(row)
    return out


def targets(summary: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each target against the out-of-sample figures of each profile and detector."""
    out = []
    for row in summary:
        if row["sample"] != "out":
            continue

        def add(target: str, met: bool, figure: str, row: dict[str, Any] = row) -> None:
            out.append(
                {
                    "profile": row["profile"],
                    "detector": row["detector"],
                    "target": target,
                    "met": met,
                    "figure": figure,
                }
            )

        hours, fa, stalled = row["hours"], row["false_alarms"], row["at_logger_stalls"]
        add(
            f"0 false alarms in >= {TARGET_CLEAN_HOURS:g} h",
            fa == 0 and hours >= TARGET_CLEAN_HOURS,
            f"{fa} in {hours:.2f} h" + (f" ({stalled} at logger stalls)" if stalled else ""),
        )
        for attack, within in DELAY_TARGETS_S.items():
            cell = row[attack]
            judged = cell["detected"] + cell["missed"]
            late = cell["max_delay_s"] is not None and cell["max_delay_s"] > within
            add(
                f"{attack} within {within:g} s",
                judged > 0 and cell["missed"] == 0 and not late,
                f"{cell['detected']}/{judged} detected, max "
                + ("—" if cell["max_delay_s"] is None else f"{cell['max_delay_s']:.1f} s")
                + (f"; {cell['in_alarm']} in alarm at onset" if cell["in_alarm"] else ""),
            )
        never, worst = row["never_trusted_again"], row["trusted_again_max_s"]
        add(
            f"trusted again within {TARGET_TRUSTED_AGAIN_S:g} s after a false alarm",
            never == 0 and (worst is None or worst <= TARGET_TRUSTED_AGAIN_S),
            "no false alarm"
            if fa == 0
            else f"max {'—' if worst is None else f'{worst:.0f} s'}, {never} never",
        )
        fb = row["fallback"]
        add(
            f"fallback after a {DROPOUT_S:g} s dropout <= {TARGET_FALLBACK_M:g} m (urban)",
            fb["urban_max_m"] is not None and fb["urban_max_m"] <= TARGET_FALLBACK_M,
            "no urban dropout"
            if fb["urban_max_m"] is None
            else f"max {fb['urban_max_m']:.1f} m over {fb['urban']}",
        )
    return out


# -- the report -------------------------------------------------------------------------------


def _profile_name(profile: str) -> str:
    return "spec sheet" if profile == "spec" else "commissioned"


def markdown_report(
    reports: Sequence[CarReport],
    *,
    command: str,
    settings: Settings,
    left_out: Sequence[str],
    elapsed_s: float | None = None,
) -> str:
    lines = [
        "# Cross-drive evaluation",
        "",
        f"Made by `{command}`"
        + (f" in {elapsed_s / 60.0:.0f} min" if elapsed_s is not None else "")
        + f". Method: {settings.method}.",
        "",
        "Each drive of a car in turn commissions the profile ("
        + (
            "`learn/commission.py`: the online learner on the drive, every fix trusted"
            if settings.commissioning == "learner"
            else "`canspoofd calibrate`, `learn/calibration.py`: least squares on the drive's "
            "turns checked with the paper's sweep, each figure claimed calibrated only if "
            "measured as precisely as the calibrated prior"
        )
        + (
            ", then the fix stamps' timing noise and `calibrate`'s noise figures on the 600 s "
            "of it that turn most"
            if settings.noise
            else ", then the fix stamps' timing noise; the other noise figures kept"
        )
        + "); that drive is then in sample, the car's other "
        "drives out of sample. The spec-sheet profile is tuned on no drive: each drive is out of "
        "sample for it, once. Out-of-sample hours of the commissioned profile are summed over "
        "the rotations: **the same drives reused**, each once per profile commissioned "
        "elsewhere.",
        "",
        "False alarms: the clean replay of each whole drive; those raised at a logger stall "
        f"(both logs silent {STALL_GAP_S:g} s or more, the recorded fixes over the "
        f"{STALL_LEAD_S:g} s before it moving at under {STALL_SPEED_SHARE:g} of the wheels' "
        "speed: the recorded GPS disagreeing with the car, which no detector can tell from a "
        "freeze) are counted, and shown apart too. "
        f"Attacks: cut into the recorded "
        f"fixes at one onset per {settings.every_s:g} s stretch where the car moves "
        f"(CAN >= {settings.moving_mps:g} m/s, no logger gap near), from {settings.lead_s:g} s "
        f"in; each case replays a window, {settings.lead_s:g} s before its onset to "
        f"{settings.after_s:g} s after (not the whole drive), the attack lasting to the window's "
        "end. Jump 30 m and drift 1 m/s left of the heading at onset, freeze (the last fix "
        "repeated), delay 3 s, the paper's turn at the first real turn of each stretch; a "
        f"{DROPOUT_S:g} s dropout at the same onsets for the fallback (the last reconstructed "
        "position before GPS is back against the recorded track; urban: mean speed over the "
        "dropout under 50 km/h). *In alarm at onset*: a false alarm of the lead-in still "
        "latched, so nothing was left to raise: counted apart, neither detected nor missed.",
        "",
    ]
    if left_out:
        lines += ["Left out:", "", *(f"- {why}" for why in left_out), ""]
    for report in reports:
        summary = summarise(report)
        drives = ", ".join(f"{n} ({h:.2f} h)" for n, h in report.drives)
        total_h = sum(h for _, h in report.drives)
        per_rotation = [total_h - h for _, h in report.drives]
        lines += [
            f"## {report.car}",
            "",
            f"Drives: {drives}: {total_h:.2f} h of distinct driving. Out of sample per "
            f"rotation: {', '.join(f'{h:.2f}' for h in per_rotation)} h; summed over the "
            f"rotations {sum(per_rotation):.2f} h (the same drives reused).",
            "",
            "### Commissioning",
            "",
            "| commissioned on | steering ratio | offset | speed scale | fix stamps (rms) "
            "| calibrated |",
            "|---|---|---|---|---|---|",
            f"| (spec sheet) | {report.spec.steering_ratio:g} | "
            f"{report.spec.steering_offset_deg:g}° | {report.spec.speed_scale:g} | "
            f"{report.spec.estimator.gps_time_sigma_s:g} s | "
            f"{', '.join(sorted(report.spec.calibrated)) or '—'} |",
        ]
        lines += [
            f"| {c.drive} | {c.steering_ratio:.2f} | {c.steering_offset_deg:.2f}° | "
            f"{c.speed_scale:.4f} | {c.gps_time_sigma_s:g} s | {', '.join(c.calibrated) or '—'} |"
            for c in report.commissioned
        ]
        lines += ["", *_false_alarm_table(summary), "", *_detection_table(summary), ""]
        lines += [*_fallback_table(summary), "", *_targets_table(targets(summary)), ""]
        lines += [*_per_drive_table(report), ""]
    return "\n".join(lines)


def _pair(
    summary: Sequence[dict[str, Any]],
) -> list[tuple[str, str, dict[str, Any] | None, dict[str, Any] | None]]:
    keys = sorted(
        {(r["profile"], r["detector"]) for r in summary}, key=lambda k: (k[0] != "spec", k)
    )
    out = []
    for profile, detector in keys:
        side = {
            r["sample"]: r for r in summary if (r["profile"], r["detector"]) == (profile, detector)
        }
        out.append((profile, detector, side.get("in"), side.get("out")))
    return out


def _false_alarm_table(summary: Sequence[dict[str, Any]]) -> list[str]:
    lines = [
        "### False alarms (clean replays): in sample | out of sample",
        "",
        "| profile | detector | hours | false alarms | at logger stalls | per hour "
        "| time in alarm | longest | trusted again after (median, max; never) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def side(r: dict[str, Any] | None, key: str) -> str:
        if r is None:
            return "—"
        v = r[key]
        if key == "hours":
            return f"{v:.2f}"
        if key == "per_hour":
            return number_or_dash(v, digits=2)
        if key in ("alarm_s", "longest_alarm_s"):
            return number_or_dash(v, " s", 0)
        return str(v)

    def again(r: dict[str, Any] | None) -> str:
        if r is None:
            return "—"
        if r["false_alarms"] == 0:
            return "no false alarm"
        return (
            f"{number_or_dash(r['trusted_again_median_s'], ' s', 0)}, "
            f"{number_or_dash(r['trusted_again_max_s'], ' s', 0)}"
            f"; {r['never_trusted_again']} never"
        )

    for profile, detector, inn, out in _pair(summary):
        cells = [
            f"{side(inn, k)} \\| {side(out, k)}"
            for k in (
                "hours",
                "false_alarms",
                "at_logger_stalls",
                "per_hour",
                "alarm_s",
                "longest_alarm_s",
            )
        ]
        lines.append(
            f"| {_profile_name(profile)} | {detector} | "
            + " | ".join(cells)
            + f" | {again(inn)} \\| {again(out)} |"
        )
    return lines


def _detection_table(summary: Sequence[dict[str, Any]]) -> list[str]:
    lines = [
        "### Detection: in sample | out of sample",
        "",
        "Per attack: detected/judged, median and max delay from the onset; misses; "
        "in alarm at onset.",
        "",
        "| profile | detector | attack | in sample | out of sample |",
        "|---|---|---|---|---|",
    ]

    def cell(r: dict[str, Any] | None, attack: str) -> str:
        if r is None:
            return "—"
        c = r[attack]
        judged = c["detected"] + c["missed"]
        text = f"{c['detected']}/{judged}"
        if c["detected"]:
            text += f", {c['median_delay_s']:.1f} s / {c['max_delay_s']:.1f} s"
        text += f"; {c['missed']} missed"
        if c["in_alarm"]:
            text += f"; {c['in_alarm']} in alarm"
        return text

    for profile, detector, inn, out in _pair(summary):
        for attack in ATTACK_NAMES:
            lines.append(
                f"| {_profile_name(profile)} | {detector} | {attack} | {cell(inn, attack)} "
                f"| {cell(out, attack)} |"
            )
    return lines


def _fallback_table(summary: Sequence[dict[str, Any]]) -> list[str]:
    lines = [
        f"### Fallback after a {DROPOUT_S:g} s dropout: in sample | out of sample",
        "",
        "Dropouts begun while a false alarm was latched are left out (they measure the dead "
        "reckoning since that alarm): counted under *in alarm*.",
        "",
        "| profile | detector | urban dropouts | urban mean | urban max | all: mean | all: max "
        "| in alarm |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def side(r: dict[str, Any] | None, key: str) -> str:
        if r is None:
            return "—"
        v = r["fallback"][key]
        return str(v) if key in ("urban", "in_alarm") else number_or_dash(v, " m")

    for profile, detector, inn, out in _pair(summary):
        cells = [
            f"{side(inn, k)} \\| {side(out, k)}"
            for k in ("urban", "urban_mean_m", "urban_max_m", "all_mean_m", "all_max_m", "in_alarm")
        ]
        lines.append(f"| {_profile_name(profile)} | {detector} | " + " | ".join(cells) + " |")
    return lines


def _targets_table(rows: Sequence[dict[str, Any]]) -> list[str]:
    lines = [
        "### Against the targets (out of sample)",
        "",
        "| profile | detector | target | met | figure |",
        "|---|---|---|---|---|",
    ]
    lines += [
        f"| {_profile_name(r['profile'])} | {r['detector']} | {r['target']} | "
        f"{'met' if r['met'] else '**not met**'} | {r['figure']} |"
        for r in rows
    ]
    return lines


def _per_drive_table(report: CarReport) -> list[str]:
    lines = [
        "### Per drive (clean replays)",
        "",
        "| drive | profile | sample | detector | false alarms | at logger stalls | time in alarm "
        "| trusted again after |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in report.clean:
        profile = "spec sheet" if r.profile == "spec" else f"commissioned on {r.commissioned_on}"
        again = ", ".join("never" if a is None else f"{a:.0f} s" for a in r.trusted_again_s)
        lines.append(
            f"| {r.drive} | {profile} | {r.sample} | {r.detector} | {r.false_alarms} | "
            f"{r.at_logger_stall} | {r.alarm_s:.0f} s | {again or '—'} |"
        )
    return lines


def report_json(
    reports: Sequence[CarReport], *, command: str, settings: Settings, left_out: Sequence[str]
) -> dict[str, Any]:
    """Everything but the run time, so two runs of one command give the same file."""
    from dataclasses import asdict

    return {
        "command": command,
        "settings": asdict(settings),
        "left_out": list(left_out),
        "cars": [
            {
                "car": r.car,
                "drives": [{"name": n, "hours": h} for n, h in r.drives],
                "commissioned": [asdict(c) for c in r.commissioned],
                "summary": (summary := summarise(r)),
                "targets": targets(summary),
                "clean": [asdict(c) for c in r.clean],
                "attacks": [asdict(a) for a in r.attacks],
                "fallback": [asdict(f) for f in r.fallback],
            }
            for r in reports
        ],
    }
