"""The pure core, glued: frames and sentences in, events out.

The same Engine serves the live daemon and replay; only the sources differ.
It reads no clock, socket or file: every decision is driven by the
timestamps passed in with the inputs.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from canspoofd import __version__
from canspoofd.core.decode import FrameDecoder
from canspoofd.core.estimator.consistency import P_FALSE, ConsistencyDetector
from canspoofd.core.estimator.ekf import Assessment, Estimator, Innovation, Measurement
from canspoofd.core.kinematics import KinematicModel, Pose
from canspoofd.core.nmea import (
    MAX_UNCONFIRMED_TIME_JUMP_S,
    NmeaParser,
    is_leap_second,
    unsqueezed_leap_second,
)
from canspoofd.core.online_calibration import OnlineCalibrator
from canspoofd.core.paper.detector import Evidence, PaperDetector, Verdict
from canspoofd.core.paper.integrator import StepOutcome, StreamingIntegrator
from canspoofd.core.paper.reconstruction import Epoch, Reconstructor
from canspoofd.core.paper.regression import RegressionModel, default_coeffs
from canspoofd.errors import FrameRejected, NmeaRejected
from canspoofd.model.events import (
    Event,
    GpsLost,
    GpsRestored,
    LatLon,
    Position,
    SpoofingCleared,
    SpoofingDetected,
    Started,
    Summary,
)
from canspoofd.model.geo import LocalFrame, heading_to_course_deg
from canspoofd.model.profile import VehicleProfile
from canspoofd.model.samples import CanSample, GpsFix, SpeedSample

METHODS = ("kinematic", "regression")
DETECTORS = ("paper", "consistency")
# What the command line and the daemon run. The core's own default stays the paper's rule, the baseline.
DEFAULT_DETECTOR = "consistency"
POSITION_PERIOD_S = 1.0
# GGA fix quality the receiver itself vouches for (1 GPS, 2 DGPS, 4/5 RTK); 6 is its own dead reckoning.
GOOD_QUALITY = frozenset({1, 2, 4, 5})
MIN_SATELLITES = 4
# How late a receive stamp may be: a 9600-baud epoch takes ~0.15 s to arrive, and a loaded box
# may schedule the reader late by as much again. The gate (5.3 sigma) is then a 1.3 s clock jump.
CLOCK_SIGMA_S = 0.25
CLOCK_REF_GAIN = 0.05
# Rejections that are not wrong input, merely input of no use (other IDs, no-fix epochs, bus
# error frames): every other rejection is a bad input.
NOT_BAD = frozenset(
    {"can_unknown_id", "can_error_frame", "nmea_no_fix", "nmea_empty", "nmea_no_date"}
)
# A fix this far from the latest input has a time no other input vouches for (a receiver dated a
# day ahead, a spoofer's clock, a bus clock gone elsewhere): the NMEA reader's own bound on an
# unconfirmed jump. A real pause of both logs costs one fix; a push of less is tested like any fix.
MAX_FIX_LEAD_S = MAX_UNCONFIRMED_TIME_JUMP_S
# A live fix's epoch is before its receive time, by the serial line and the scheduler: never
# after it, nor longer before than this. The clock test sees any larger jump of the receiver's UTC.
MAX_EPOCH_LAG_S = 2.0
# Samples in a row, each in order, behind the bus's clock that make it the bus's clock: a quarter of a
# second of one 100 Hz signal, and more than a forger's few lines (each alone is time_backwards).
CLOCK_STEP_SAMPLES = 25

# (source, reason, detail, count so far): the shell decides how to log it.
RejectHook = Callable[[str, str, str, int], None]
# Every fix the estimator tested, with its verdict: what the noise figures are estimated from.
AssessmentHook = Callable[[Assessment, Verdict], None]


def build_model(profile: VehicleProfile, method: str) -> KinematicModel | RegressionModel:
    if method == "kinematic":
        return KinematicModel(
            profile.wheelbase_m, profile.steering_ratio, profile.steering_offset_rad
        )
    if method == "regression":
        coeffs = profile.regression_coeffs or default_coeffs(
            profile.wheelbase_m, profile.steering_ratio
        )
        return RegressionModel(coeffs, profile.steering_offset_rad)
    raise ValueError(f"unknown method {method!r}: choose one of {', '.join(METHODS)}")


def build_detector(
    profile: VehicleProfile,
    method: str,
    detector: str = "paper",
    *,
    threshold_m: float | None = None,
    consecutive: int | None = None,
    p_false: float | None = None,
) -> PaperDetector | ConsistencyDetector:
    if detector == "consistency":
        return ConsistencyDetector(
            p_false=P_FALSE if p_false is None else p_false,
            spacing_s=profile.estimator.gps_noise_tau_s,
        )
    if detector != "paper":
        raise ValueError(f"unknown detector {detector!r}: choose one of {', '.join(DETECTORS)}")
    cfg = profile.paper
    default_run = cfg.consecutive_kinematic if method == "kinematic" else cfg.consecutive_regression
    return PaperDetector(
        threshold_m=cfg.threshold_m if threshold_m is None else threshold_m,
        consecutive=default_run if consecutive is None else consecutive,
        clear_consecutive=cfg.clear_consecutive,
    )


@dataclass(frozen=True, slots=True)
class TracePoint:
    """One tested fix, in the local frame: what the plots and the evaluation look at."""

    time: float
    gps_x_m: float
    gps_y_m: float
    rec_x_m: float
    rec_y_m: float
    distance_m: float
    verdict: str


@dataclass(slots=True)
class _ErrorStats:
    n: int = 0
    total_m: float = 0.0
    max_m: float = 0.0

    def add(self, distance_m: float) -> None:
        self.n += 1
        self.total_m += distance_m
        self.max_m = max(self.max_m, distance_m)

    def as_dict(self) -> dict[str, float | None]:
        return {
            "mean": self.total_m / self.n if self.n else None,
            "max": self.max_m if self.n else None,
            "fixes": self.n,
        }


@dataclass
class Engine:
    profile: VehicleProfile
    decoder: FrameDecoder | None = None  # None: samples are fed already decoded (calibration)
    method: str = "kinematic"
    detector_name: str = "paper"
    positions: bool = False
    mode: str = "replay"
    threshold_m: float | None = None
    consecutive: int | None = None
    p_false: float | None = None  # the consistency tests' false-alarm rate; 0 trusts every fix
    on_reject: RejectHook | None = None
    on_assessment: AssessmentHook | None = None
    # Online calibration while GPS is trusted (live); what it learns takes effect at the next start.
    learner: OnlineCalibrator | None = None
    record_trace: bool = False
    counts: Counter[str] = field(default_factory=Counter)
    trace: list[TracePoint] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.integrator = self._new_integrator()
        self.detector = build_detector(
            self.profile,
            self.method,
            self.detector_name,
            threshold_m=self.threshold_m,
            consecutive=self.consecutive,
            p_false=self.p_false,
        )
        self.reconstructor = Reconstructor(self.profile.reconstruction)
        # The statistical detector tests against the EKF; the paper's against the re-anchored track.
        self.estimator = (
            Estimator(self.integrator.model, self.profile.estimator)  # type: ignore[arg-type]
            if isinstance(self.detector, ConsistencyDetector)
            else None
        )
        self.parser = NmeaParser()
        self.frame: LocalFrame | None = None
        self.errors = _ErrorStats()
        self.last_fix: GpsFix | None = None
        self.gps_lost = False
        self.last_fix_suspect = False  # over the threshold, not (yet) an alarm
        self._clock_ref: float | None = None  # receiver UTC - receive time, over trusted fixes
        self._clock_offset: float | None = None
        self._leap_second = False  # the last fix was labelled 23:59:60
        self._last_position_time = -math.inf
        self._latest_input = -math.inf  # the latest time any accepted input carried
        self._held: CanSample | None = None  # a sample far ahead, until the next one confirms it
        self._behind_run, self._behind_last = (
            0,
            -math.inf,
        )  # samples in a row behind the bus's clock
        # Each input's one outcome, by stage, so that unaccounted() can prove none went uncounted.
        self._ledger: Counter[str] = Counter()
        self._rejected_keys: set[str] = set()

    # -- inputs ---------------------------------------------------------------------------

    def start(self, time: float) -> list[Event]:
        return [
            Started(
                time=time,
                vehicle=self.profile.name,
                method=self.method,
                detector=self.detector_name,
                mode=self.mode,
                version=__version__,
            )
        ]

    def feed_frame(
        self,
        frame_id: int,
        data: bytes,
        time: float,
        *,
        is_error_frame: bool = False,
        is_extended: bool = False,
    ) -> list[Event]:
        self.counts["frames"] += 1
        if is_error_frame:
            self._reject_input("frame", "can", "error_frame", f"at {time:.3f}")
            return []
        if self.decoder is None:
            raise RuntimeError("this Engine was built without a FrameDecoder")
        try:
            sample = self.decoder.decode(frame_id, data, time, is_extended=is_extended)
        except FrameRejected as exc:
            self._reject_input("frame", "can", exc.reason, str(exc))
            return []
        self._ledger["frame_decoded"] += 1
        return self.feed_sample(sample)

    def feed_bad_line(self, source: str, reason: str, detail: str) -> None:
        """A log line its reader could not make an input of: one frame or sentence, rejected.

        A CAN line whose stamp was refused (time_invalid, time_jump) is a frame; a malformed line
        is none, and is not counted in ``frames``.
        """
        if source == "can" and reason == "malformed_line":
            self._reject_input("line", source, reason, detail)
        elif source == "can":
            self.counts["frames"] += 1
            self._reject_input("frame", source, reason, detail)
        else:
            self.counts["nmea_sentences"] += 1
            self._reject_input("sentence", source, reason, detail)

    def feed_sample(self, sample: CanSample) -> list[Event]:
        """One decoded sample. A step ahead of every input by more than one CAN gap waits for the
        next sample to confirm it (a bus back after a pause), else it is one ``can_time_jump``."""
        self._ledger["sample_in"] += 1
        value = sample.speed_mps if isinstance(sample, SpeedSample) else sample.steering_wheel_rad
        if not (math.isfinite(sample.time) and math.isfinite(value)):
            self._reject_input("sample", "can", "non_finite", repr(sample))
            return []
        lead_s = self.profile.reconstruction.max_can_gap_s
        held, self._held = self._held, None
        if held is not None:
            if sample.time >= held.time - lead_s:
                return self._take_sample(held) + self._take_sample(sample)
            self._reject_input(
                "sample", "can", "time_jump", f"{held.time:.6f}, then {sample.time:.6f}"
            )
        if self._latest_input > -math.inf and sample.time - self._latest_input > lead_s:
            self._held = sample
            return []
        return self._take_sample(sample)

    def _take_sample(self, sample: CanSample) -> list[Event]:
        if self.integrator.time is not None and sample.time < self.integrator.time:
            if not self._behind_for_good(sample):
                self._reject_input(
                    "sample",
                    "can",
                    "time_backwards",
                    f"{sample.time:.6f} < {self.integrator.time:.6f}",
                )
                return []
            # The bus has gone on, in order, behind the clock it had: that clock was the wrong one
            # (forged or stepped log stamps that confirmed each other). Start again on this one.
            self.counts["can_clock_steps"] += 1
            self._restart_pose()
            self._latest_input = sample.time
        self._behind_run = 0
        self.counts["speed_samples" if isinstance(sample, SpeedSample) else "steering_samples"] += 1
        self._latest_input = max(self._latest_input, sample.time)
        silent_s = sample.time - self.integrator.time if self.integrator.time is not None else 0.0
        if silent_s > self.profile.reconstruction.can_timeout_s and not self.detector.latched:
            # Nobody knows how the car moved meanwhile; while latched, the frozen anchor is all we have.
            self.counts["can_outages"] += 1
            self._restart_pose(keep_integrator=True)
        outcome = self.integrator.feed(sample)
        assert outcome is not StepOutcome.BACKWARDS  # refused above, before anything saw the sample
        if outcome is StepOutcome.GAP:
            self.counts["can_gaps"] += 1
        if self.estimator is not None:
            if isinstance(sample, SpeedSample):
                self.estimator.feed_speed(sample.time, sample.speed_mps * self.profile.speed_scale)
            else:
                self.estimator.feed_steering(sample.time, sample.steering_wheel_rad)
        if self.learner is not None:
            self.learner.feed_sample(sample)
        return self._on_clock(sample.time)

    def _behind_for_good(self, sample: CanSample) -> bool:
        """Whether this sample ends a run of ``CLOCK_STEP_SAMPLES`` behind the bus's clock, each
        following the one before within one CAN gap: the bus itself, not one stray stamp."""
        gap_s = self.profile.reconstruction.max_can_gap_s
        if self._behind_run and self._behind_last <= sample.time <= self._behind_last + gap_s:
            self._behind_run += 1
        else:
            self._behind_run = 1
        self._behind_last = sample.time
        return self._behind_run >= CLOCK_STEP_SAMPLES

    def _restart_pose(self, *, keep_integrator: bool = False) -> None:
        """Nobody knows how the car moved meanwhile: the reconstruction and the filter start again."""
        if not keep_integrator:
            self.integrator = self._new_integrator()
        self._behind_run = 0
        self.reconstructor.reset()
        if self.estimator is not None:
            self.estimator.reset()
            self.detector.reset_windows()  # type: ignore[union-attr]

    def _new_integrator(self) -> StreamingIntegrator:
        return StreamingIntegrator(
            build_model(self.profile, self.method),
            speed_scale=self.profile.speed_scale,
            max_gap_s=self.profile.reconstruction.max_can_gap_s,
        )

    def feed_sentence(self, line: str, time: float | None = None) -> list[Event]:
        """One NMEA line; ``time`` is its receive time live (None: use the receiver's UTC)."""
        self.counts["nmea_sentences"] += 1
        try:
            fix = self.parser.feed(line, received=time)
        except NmeaRejected as exc:
            self._reject_input("sentence", "nmea", exc.reason, f"{exc} in {line.strip()[:80]!r}")
            return []
        if fix is None:
            self._ledger["sentence_consumed"] += 1
            return []
        self._ledger["sentence_fix"] += 1
        return self.feed_fix(fix)

    def feed_fix(self, fix: GpsFix) -> list[Event]:
        self._ledger["fix_in"] += 1
        if not _fix_is_finite(fix):
            self._reject_input("fix", "gps", "non_finite", repr(fix))
            return []
        if self.last_fix is not None and fix.time <= self.last_fix.time:
            self._reject_input(
                "fix", "gps", "time_backwards", f"{fix.time:.3f} <= {self.last_fix.time:.3f}"
            )
            return []
        if self._latest_input > -math.inf and abs(fix.time - self._latest_input) > MAX_FIX_LEAD_S:
            self._reject_input(
                "fix",
                "gps",
                "time_implausible",
                f"{fix.time:.3f} is {fix.time - self._latest_input:.0f} s from the latest input",
            )
            return []
        self._latest_input = max(self._latest_input, fix.time)
        interval_s = fix.time - self.last_fix.time if self.last_fix is not None else 0.0
        self.counts["fixes"] += 1
        events: list[Event] = []
        if self.gps_lost:
            self.gps_lost = False
            events.append(GpsRestored(time=fix.time, outage_s=fix.time - self.last_fix.time))  # type: ignore[union-attr]
        self.last_fix = fix
        if self.frame is None:
            self.frame = LocalFrame(fix.lat_deg, fix.lon_deg)
        gps_x, gps_y = self.frame.to_xy(fix.lat_deg, fix.lon_deg)
        dr = self.integrator.pose_at(fix.time)
        # A pose held past one CAN gap stops moving with the car: testing against it is a false alarm.
        if (
            not self.integrator.ready
            or fix.time - self.integrator.time > self.profile.reconstruction.max_can_gap_s
        ):  # type: ignore[operator]
            self.counts["fixes_without_can"] += 1
            self._learn(fix, None)
            if self.positions and not self.detector.latched:
                events.append(self._gps_position(fix))
            return events
        if self.estimator is not None:
            return events + self._test_against_estimator(fix, gps_x, gps_y, interval_s)
        self.reconstructor.align(fix.time)
        predicted = self.reconstructor.predict(dr)
        if predicted is None:  # warming up: nothing to test against yet
            self.counts["fixes_untested"] += 1
            self.last_fix_suspect = False
            self._learn(fix, None)
            self.reconstructor.add_trusted(
                Epoch(fix.time, dr.x_m, dr.y_m, self.integrator.odometer_m, gps_x, gps_y)
            )
            if self.positions:
                events.append(self._gps_position(fix))
            return events
        distance = math.hypot(predicted.x_m - gps_x, predicted.y_m - gps_y)
        verdict = self.detector.update(Evidence(fix.time, distance))  # type: ignore[arg-type]
        if verdict is Verdict.DETECTED:
            self.reconstructor.freeze(fix.time)
        elif verdict is Verdict.CLEARED:
            self.reconstructor.thaw()
        if verdict.trusted:
            self.reconstructor.add_trusted(
                Epoch(fix.time, dr.x_m, dr.y_m, self.integrator.odometer_m, gps_x, gps_y)
            )
        return events + self._conclude(fix, verdict, predicted, gps_x, gps_y)

    def _test_against_estimator(
        self, fix: GpsFix, gps_x: float, gps_y: float, interval_s: float
    ) -> list[Event]:
        assert self.estimator is not None
        # The receiver saying a fix is poor (quality, satellites) narrows trust: such a fix never
        # teaches. It cannot widen the gates: the spoofer writes those fields, so it is still tested.
        vouched = self._receiver_vouches(fix)
        if not vouched:
            self.counts["fixes_receiver_degraded"] += 1
        assessment = self.estimator.assess(
            Measurement(
                self._epoch_time(fix),
                gps_x,
                gps_y,
                fix.speed_mps,
                fix.course_deg,
                fix.hdop,
                interval_s,
            )
        )
        if assessment is None and not vouched:
            self.last_fix_suspect = True
            return []
        if assessment is None:  # the filter is still starting
            self.counts["fixes_untested"] += 1
            self.last_fix_suspect = False
            self._learn(fix, None)
            return [self._gps_position(fix)] if self.positions and not self.detector.latched else []
        self._add_clock_test(fix, assessment)
        verdict = self.detector.update(assessment)  # type: ignore[arg-type]
        if self.on_assessment is not None:
            self.on_assessment(assessment, verdict)
        if verdict.trusted and vouched:
            self.estimator.accept(fix.time)
            self._trust_clock()
        else:
            self.estimator.reject()
        return self._conclude(
            fix,
            verdict,
            Pose(assessment.x_m, assessment.y_m, assessment.heading_rad),
            gps_x,
            gps_y,
            vouched=vouched,
        )

    def _conclude(
        self,
        fix: GpsFix,
        verdict: Verdict,
        predicted: Pose,
        gps_x: float,
        gps_y: float,
        *,
        vouched: bool = True,
    ) -> list[Event]:
        """What a tested fix leaves behind, for either detector: counts, trace, alert, learning, position.

        A fix its receiver does not vouch for is tested like any other, but teaches nothing and is
        not one to steer by: its epoch's position is the reconstruction.
        """
        distance = math.hypot(predicted.x_m - gps_x, predicted.y_m - gps_y)
        self.counts["fixes_tested"] += 1
        if verdict is Verdict.TRUSTED:  # the error of the backup against GPS that passed
            self.errors.add(distance)
        if self.record_trace:
            self.trace.append(
                TracePoint(
                    fix.time, gps_x, gps_y, predicted.x_m, predicted.y_m, distance, verdict.value
                )
            )
        events = self._alert(verdict, fix, predicted, distance)
        self.last_fix_suspect = verdict is Verdict.SUSPECT or not vouched
        if vouched:
            self._learn(fix, verdict)
        elif self.learner is not None:
            self.learner.feed_fix(fix, trusted=False)
        if self.positions and verdict.trusted and vouched:
            events.append(self._gps_position(fix))
        elif self.positions and (verdict is Verdict.SUSPECT or (verdict.trusted and not vouched)):
            # Not yet an alarm, but not a fix to steer by: this epoch's position is the reconstruction.
            events.append(self._reconstructed_position(fix.time, predicted))
        return events

    def _receiver_vouches(self, fix: GpsFix) -> bool:
        if fix.quality is not None and fix.quality not in GOOD_QUALITY:
            return False
        return fix.satellites is None or fix.satellites >= MIN_SATELLITES

    def _epoch_time(self, fix: GpsFix) -> float:
        """Live, when the epoch was, on the system clock: the receiver's UTC less the smoothed offset.

        A line is stamped when it is read, late by the serial line and the scheduler, and by a
        varying amount; the receiver's own UTC steps exactly. In replay the fix is its UTC already.
        """
        if fix.utc_time is None or fix.utc_time == fix.time:
            self._clock_offset = None
            return fix.time
        utc = fix.utc_time
        if is_leap_second(utc):
            # 23:59:60 on the receive clock, which does not leap: a second past 23:59:59.
            self._leap_second = True
            utc = unsqueezed_leap_second(utc)
        elif self._leap_second:
            # From here the receiver's labels run a second behind the receive clock: the reference
            # takes the second at once (only a 23:59:60 label earns it).
            self._leap_second = False
            if self._clock_ref is not None:
                self._clock_ref -= 1.0
        self._clock_offset = utc - fix.time
        if self._clock_ref is None:
            self._clock_ref = self._clock_offset
        # A receiver's UTC pushed or pulled (by a spoofer, by a day) moves the epoch only this far.
        return min(max(utc - self._clock_ref, fix.time - MAX_EPOCH_LAG_S), fix.time)

    def _add_clock_test(self, fix: GpsFix, assessment: Assessment) -> None:
        """The offset between the receiver's UTC and the receive time must hold still.

        The reference is a slow average of the offset over trusted fixes, so a time push (the
        receiver's clock jumped) stays visible for as long as it lasts, not only at the step.
        """
        if self._clock_offset is None or self._clock_ref is None:
            return
        jump_s = self._clock_offset - self._clock_ref
        assessment.innovations["clock"] = Innovation(
            (jump_s / CLOCK_SIGMA_S) ** 2, 1, (jump_s,), 2.0 * math.log(CLOCK_SIGMA_S)
        )
        assessment.looks["clock"] = 1

    def _trust_clock(self) -> None:
        if self._clock_offset is not None and self._clock_ref is not None:
            self._clock_ref += CLOCK_REF_GAIN * (self._clock_offset - self._clock_ref)
        self._clock_offset = None

    def finish(self, time: float | None = None) -> Summary:
        if self._held is not None:  # nothing came to confirm it
            self._reject_input(
                "sample", "can", "time_jump", f"{self._held.time:.6f}, last of the drive"
            )
            self._held = None
        end = (
            time
            if time is not None
            else max(self.integrator.time or 0.0, self.last_fix.time if self.last_fix else 0.0)
        )
        # The sentences the parser took without a fix (GGA, GSA, GSV ...), by type: counted, not silent.
        consumed = {f"nmea_consumed_{kind}": n for kind, n in self.parser.consumed.items()}
        counts = dict(sorted({**self.counts, **consumed}.items()))
        counts["bad_inputs"] = self.bad_inputs
        return Summary(time=end, counts=counts, reconstruction_error_m=self.errors.as_dict())

    @property
    def bad_inputs(self) -> int:
        return sum(self.counts[key] for key in self._rejected_keys if key not in NOT_BAD)

    def unaccounted(self) -> dict[str, int]:
        """Inputs with no outcome, by stage; all zero when every input was counted exactly once.

        A frame is decoded or rejected; a sample is taken or rejected; a sentence is a fix, consumed
        (the parser's other sentence types) or rejected; a fix is counted in ``fixes`` or rejected.
        """
        led = self._ledger
        taken = self.counts["speed_samples"] + self.counts["steering_samples"]
        return {
            "frames": self.counts["frames"] - led["frame_decoded"] - led["frame_rejected"],
            "samples": led["sample_in"] - taken - led["sample_rejected"] - (self._held is not None),
            "sentences": (
                self.counts["nmea_sentences"]
                - led["sentence_fix"]
                - led["sentence_consumed"]
                - led["sentence_rejected"]
            ),
            "fixes": led["fix_in"] - self.counts["fixes"] - led["fix_rejected"],
        }

    # -- state ----------------------------------------------------------------------------

    @property
    def gps_trusted(self) -> bool:
        return not self.gps_lost and not self.detector.latched

    @property
    def gps_usable(self) -> bool:
        """A fix to steer by: GPS trusted and its latest fix passed (a suspect one is withheld)."""
        return self.gps_trusted and not self.last_fix_suspect

    def _learn(self, fix: GpsFix, verdict: Verdict | None) -> None:
        """Only fixes that passed a test teach; anything suspicious freezes learning (no poisoning)."""
        if self.learner is None:
            return
        passed = verdict is Verdict.TRUSTED and not self.gps_lost
        if passed and self.learner.frozen:
            self.learner.thaw()
        elif not passed and verdict is not None:
            self.learner.freeze(verdict.value)
        self.learner.feed_fix(fix, trusted=passed)

    def _gps_position(self, fix: GpsFix) -> Position:
        return Position(
            time=fix.time,
            lat=fix.lat_deg,
            lon=fix.lon_deg,
            source="gps",
            speed_mps=fix.speed_mps,
            course_deg=fix.course_deg,
        )

    def _reconstructed_position(self, time: float, predicted: Pose) -> Position:
        assert self.frame is not None
        lat, lon = self.frame.to_latlon(predicted.x_m, predicted.y_m)
        return Position(
            time=time,
            lat=lat,
            lon=lon,
            source="reconstructed",
            speed_mps=self.integrator.speed_mps,
            course_deg=heading_to_course_deg(predicted.heading_rad),
        )

    # -- internals ------------------------------------------------------------------------

    def _on_clock(self, time: float) -> list[Event]:
        events: list[Event] = []
        timeout = self.profile.reconstruction.gps_timeout_s
        if self.last_fix is not None and not self.gps_lost and time - self.last_fix.time > timeout:
            self.gps_lost = True
            if self.learner is not None:
                self.learner.freeze("gps_lost")
            self.counts["gps_lost"] += 1
            events.append(GpsLost(time=time, last_fix_time=self.last_fix.time))
        if (
            self.positions
            and not self.gps_trusted
            and time - self._last_position_time >= POSITION_PERIOD_S
        ):
            predicted = self.reconstruction_at(time)
            if predicted is not None and self.frame is not None:
                self._last_position_time = time
                events.append(self._reconstructed_position(time, predicted))
        return events

    def reconstruction_at(self, time: float) -> Pose | None:
        """The backup position: the estimator's, or the re-anchored dead reckoning's."""
        if self.estimator is not None:
            pose = self.estimator.pose(time)
            return None if pose is None else Pose(*pose)
        return self.reconstructor.predict(self.integrator.pose_at(time))

    def _alert(
        self, verdict: Verdict, fix: GpsFix, predicted: Pose, distance: float
    ) -> list[Event]:
        if verdict not in (Verdict.DETECTED, Verdict.CLEARED):
            return []
        assert self.frame is not None
        common = dict(
            time=fix.time,
            gps=LatLon(fix.lat_deg, fix.lon_deg),
            reconstructed=LatLon(*self.frame.to_latlon(predicted.x_m, predicted.y_m)),
            distance_m=distance,
            method=self.method,
            detector=self.detector_name,
        )
        self.counts["alerts"] += 1
        if verdict is Verdict.DETECTED:
            self.counts["spoofing_detected"] += 1
            return [
                SpoofingDetected(
                    **common,
                    test=self.detector.test,
                    statistic=self.detector.statistic,
                    gate=self.detector.gate,
                )
            ]
        self.counts["spoofing_cleared"] += 1
        return [SpoofingCleared(**common)]

    def _reject_input(self, stage: str, source: str, reason: str, detail: str) -> None:
        """An input's outcome is this rejection: counted once, under its stage for the books."""
        self._ledger[f"{stage}_rejected"] += 1
        self.reject(source, reason, detail)

    def reject(self, source: str, reason: str, detail: str) -> None:
        """Count (and hand to the shell) a rejection; the shell's own, such as internal errors, too."""
        key = f"{source}_{reason}"
        self.counts[key] += 1
        self._rejected_keys.add(key)
        if self.on_reject is not None:
            self.on_reject(source, reason, detail, self.counts[key])


def _fix_is_finite(fix: GpsFix) -> bool:
    """Nothing non-finite enters the core: the parsers refuse it, and this holds the door for any caller."""
    values = (
        fix.time,
        fix.lat_deg,
        fix.lon_deg,
        fix.speed_mps,
        fix.course_deg,
        fix.hdop,
        fix.utc_time,
    )
    return all(v is None or math.isfinite(v) for v in values)
