"""The pure core, glued: frames and sentences in, events out.

The same Engine serves the live daemon and replay; only the sources differ.
It reads no clock, socket or file: every decision is driven by the
timestamps passed in with the inputs.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Literal

from canspoofd import __version__
from canspoofd.core.decode import FrameDecoder, unknown_id_detail
from canspoofd.core.estimator.consistency import P_FALSE, ConsistencyDetector
from canspoofd.core.estimator.ekf import Assessment
from canspoofd.core.estimator.pipeline import AssessmentHook, EstimatorPipeline, converged
from canspoofd.core.integrity import LATCHED, Condition, IntegrityMonitor
from canspoofd.core.kinematics import KinematicModel, Pose
from canspoofd.core.nmea import MAX_UNCONFIRMED_TIME_JUMP_S, NmeaParser
from canspoofd.core.online_calibration import OnlineCalibrator
from canspoofd.core.paper.detector import PaperDetector
from canspoofd.core.paper.integrator import StepOutcome, StreamingIntegrator
from canspoofd.core.paper.pipeline import PaperPipeline
from canspoofd.core.paper.regression import RegressionModel, default_coeffs
from canspoofd.core.pipeline import (
    DEFAULT_DETECTOR,
    DETECTORS,
    METHODS,
    Detector,
    DetectorName,
    Method,
    Pipeline,
    Verdict,
    manoeuvre,
)
from canspoofd.core.repeats import RepeatFilter
from canspoofd.core.tpv import fix_from_tpv
from canspoofd.core.ubx import JAMMING, SPOOFING, decode_ubx
from canspoofd.errors import FrameRejected, NmeaRejected, UbxRejected
from canspoofd.model.events import (
    Calibration,
    Disagreement,
    Event,
    Figure,
    GpsLost,
    GpsRestored,
    IntegrityReason,
    LatLon,
    Position,
    ReceiverReport,
    SpoofingCleared,
    SpoofingDetected,
    Started,
    Summary,
)
from canspoofd.model.geo import LocalFrame, heading_to_course_deg
from canspoofd.model.profile import VehicleProfile
from canspoofd.model.samples import (
    CanSample,
    GpsFix,
    JammingFlag,
    ReceiverStatus,
    SpeedSample,
    SpoofingFlag,
)

# The methods' and detectors' names are canspoofd.core.pipeline's: offered here too, beside the
# engine that takes them.
__all__ = [
    "DEFAULT_DETECTOR",
    "DETECTORS",
    "METHODS",
    "DetectorName",
    "Engine",
    "Method",
    "Mode",
    "RejectHook",
    "TracePoint",
    "build_model",
    "build_pipeline",
]

# Where the inputs come from, as Started reports it: the live shell (receive-stamped) or a replay.
Mode = Literal["replay", "live"]
POSITION_PERIOD_S = 1.0
# Rejections that are not wrong input, merely input of no use (other IDs, no-fix epochs, bus
# error frames): every other rejection is a bad input.
NOT_BAD = frozenset(
    {
        "can_unknown_id",
        "can_error_frame",
        "nmea_no_fix",
        "nmea_empty",
        "nmea_no_date",
        "gpsd_no_fix",
    }
)
# A fix this far from the latest input has a time no other input vouches for (a receiver dated a
# day ahead, a spoofer's clock, a bus clock gone elsewhere): the NMEA reader's own bound on an
# unconfirmed jump. A real pause of both logs costs one fix; a push of less is tested like any fix.
MAX_FIX_LEAD_S = MAX_UNCONFIRMED_TIME_JUMP_S
# An alarm on the receiver's own word may not clear until it has stopped saying so this long:
# three of its 1 Hz integrity messages missed or calm.
RECEIVER_HOLD_S = 3.0
# The receiver's word that raises an alarm: spoofing indicated (2 of SPOOFING's levels) or worse,
# or critical jamming (3 of JAMMING's).
RECEIVER_GATE = 2
# Samples in a row, each in order, behind the bus's clock that make it the bus's clock: a quarter
# of a second of one 100 Hz signal, and more than a forger's few lines (each alone is
# time_backwards).
CLOCK_STEP_SAMPLES = 25

# A calibration event at least this often while the figures are still being learned; and whenever a
# figure converges.
CALIBRATION_PERIOD_S = 300.0

# (source, reason, detail, count so far): the shell decides how to log it.
RejectHook = Callable[[str, str, str, int], None]


def build_model(profile: VehicleProfile, method: Method) -> KinematicModel | RegressionModel:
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


def build_pipeline(
    profile: VehicleProfile,
    method: Method,
    detector: DetectorName,
    integrator: StreamingIntegrator,
    *,
    threshold_m: float | None = None,
    consecutive: int | None = None,
    p_false: float | None = None,
    on_assessment: AssessmentHook | None = None,
    keep_untested_runs: bool = False,
) -> Pipeline:
    """The pipeline ``detector`` names, on ``method``'s motion model; the paper's reads its dead
    reckoning from ``integrator``, which the engine feeds (``Pipeline.reads_integrator_pose``).

    ``threshold_m`` and ``consecutive`` override the paper's rule, ``p_false`` the consistency
    tests' false-alarm rate (0 trusts every fix); ``on_assessment`` sees every fix the estimator
    tested, and with ``keep_untested_runs`` every run of its bank in it (the noise estimate's).
    """
    if detector == "consistency":
        consistency = ConsistencyDetector(
            p_false=P_FALSE if p_false is None else p_false,
            spacing_s=profile.estimator.gps_noise_tau_s,
            correlation_s=profile.estimator.innovation_tau_s,
        )
        model = build_model(profile, method)
        return EstimatorPipeline(
            model, profile, consistency, on_assessment, keep_untested_runs=keep_untested_runs
        )
    if detector != "paper":
        raise ValueError(f"unknown detector {detector!r}: choose one of {', '.join(DETECTORS)}")
    cfg = profile.paper
    default_run = cfg.consecutive_kinematic if method == "kinematic" else cfg.consecutive_regression
    paper = PaperDetector(
        threshold_m=cfg.threshold_m if threshold_m is None else threshold_m,
        consecutive=default_run if consecutive is None else consecutive,
        clear_consecutive=cfg.clear_consecutive,
    )
    return PaperPipeline(integrator, profile.reconstruction, paper)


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
    """Frames, sentences and samples in, in time order; events out. One pipeline tests the fixes
    (``build_pipeline``); the engine keeps the books, the clocks and the integrity state."""

    profile: VehicleProfile
    decoder: FrameDecoder | None = None  # None: samples are fed already decoded (calibration)
    method: Method = "kinematic"
    detector_name: DetectorName = "paper"
    positions: bool = False
    mode: Mode = "replay"
    threshold_m: float | None = None
    consecutive: int | None = None
    p_false: float | None = None  # the consistency tests' false-alarm rate; 0 trusts every fix
    on_reject: RejectHook | None = None
    on_assessment: AssessmentHook | None = None
    # The estimator's bank keeps the runs it no longer tests (their heading past 5 degrees): the
    # noise estimate scores every run; detection drops them (core/estimator/ekf.py).
    keep_untested_runs: bool = False
    # Online calibration while GPS is trusted: what it learns drives the dead reckoning at once,
    # and persists (the daemon's state file) for the next start.
    learner: OnlineCalibrator | None = None
    record_trace: bool = False
    counts: Counter[str] = field(default_factory=Counter)
    trace: list[TracePoint] = field(default_factory=list)

    def __post_init__(self) -> None:
        # The CAN time base and dead reckoning: every pipeline's clock, the paper's track.
        self.integrator = StreamingIntegrator(
            build_model(self.profile, self.method),
            speed_scale=self.profile.speed_scale,
            max_gap_s=self.profile.reconstruction.max_can_gap_s,
        )
        self.pipeline = build_pipeline(
            self.profile,
            self.method,
            self.detector_name,
            self.integrator,
            threshold_m=self.threshold_m,
            consecutive=self.consecutive,
            p_false=self.p_false,
            on_assessment=self._assessed,
            keep_untested_runs=self.keep_untested_runs,
        )
        self.integrator.track_pose = self.pipeline.reads_integrator_pose
        self.parser = NmeaParser()
        self.frame: LocalFrame | None = None
        self.errors = _ErrorStats()
        self.last_fix: GpsFix | None = None
        self.repeats = RepeatFilter()
        self.gps_lost = False
        self.last_fix_suspect = False  # over the threshold, not (yet) an alarm
        self._suspect_reason: IntegrityReason = "fix_failed_test"
        self.integrity = IntegrityMonitor()
        # The receiver's latest word on spoofing and on jamming (UBX), each with its time.
        self._receiver_spoofing: tuple[SpoofingFlag, float] | None = None
        self._receiver_jamming: tuple[JammingFlag, float] | None = None
        self._jam_indicator: int | None = None
        self._last_tpv_utc: float | None = None  # the epoch of gpsd's latest TPV fix
        self._last_position_time = -math.inf
        self._latest_input = -math.inf  # the latest time any accepted input carried
        # Whether the pipeline has tested a fix since it last started: until it has, no state
        # says GPS agrees with the car.
        self._tested_since_start = False
        self._held: CanSample | None = None  # a sample far ahead, until the next one confirms it
        # Samples in a row behind the bus's clock, and the latest of them.
        self._behind_run, self._behind_last = 0, -math.inf
        # Each input's one outcome, by stage, so that unaccounted() can prove none went uncounted.
        self._ledger: Counter[str] = Counter()
        self._rejected_keys: set[str] = set()
        # Per learner: when its latest calibration event went out, and what had converged then.
        self._calibration_state: dict[str, tuple[float, tuple[str, ...]]] = {}
        self._learned: dict[str, Figure] = {}
        self._applied_online: tuple[float, float, float] | None = None

    @property
    def detector(self) -> Detector:
        """The pipeline's alarm: latched or not, and what raised it."""
        return self.pipeline.detector

    def _assessed(self, assessment: Assessment, verdict: Verdict) -> None:
        """The estimator tested a fix: to the hook, whenever it was set."""
        if self.on_assessment is not None:
            self.on_assessment(assessment, verdict)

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
        if not self.decoder.knows(frame_id, is_extended) and math.isfinite(time):
            # Most of a bus: refused as decode would refuse it, without raising; the detail is
            # the one its FrameRejected says, made only for a shell that reads it.
            detail = (
                ""
                if self.on_reject is None
                else f"unknown_id: {unknown_id_detail(frame_id, is_extended)}"
            )
            self._reject_input("frame", "can", "unknown_id", detail)
            return []
        try:
            sample = self.decoder.decode(frame_id, data, time, is_extended=is_extended)
        except FrameRejected as exc:
            self._reject_input("frame", "can", exc.reason, str(exc))
            return []
        self._ledger["frame_decoded"] += 1
        return self.feed_sample(sample)

    def feed_unknown_frames(self, count: int, detail: str) -> None:
        """``count`` data frames at finite times, of IDs the profile does not decode: what
        ``feed_frame`` makes of each, at once. A log reader sets them aside unparsed (replay)."""
        self.counts["frames"] += count
        self._ledger["frame_rejected"] += count
        key = "can_unknown_id"
        if self.on_reject is None:
            self.counts[key] += count
            self._rejected_keys.add(key)
            return
        for _ in range(count):
            self.reject("can", "unknown_id", detail)

    def feed_bad_line(self, source: str, reason: str, detail: str) -> None:
        """A log line its reader could not make an input of: one frame or sentence, rejected.

        A CAN line whose stamp was refused (time_invalid, time_jump) is a frame; a malformed line
        is none, nor is the end of a compressed log cut short (truncated), and neither is counted
        in ``frames``.
        """
        if source == "can" and reason in ("malformed_line", "truncated"):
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
        time, can_time = sample.time, self.integrator.time
        if time > self._latest_input:  # max() without its call: once per sample
            self._latest_input = time
        silent_s = time - can_time if can_time is not None else 0.0
        outage = silent_s > self.profile.reconstruction.can_timeout_s
        if outage:
            self.counts["can_outages"] += 1
        if outage and not self.detector.latched:
            # Nobody knows how the car moved meanwhile.
            self._restart_pose(keep_integrator=True)
        elif outage:
            # Nor while latched: the next fix says whether the reconstruction still vouches.
            self.pipeline.can_outage(silent_s)
        outcome = self.integrator.feed(sample)
        assert outcome is not StepOutcome.BACKWARDS  # refused above, before anything saw it
        if outcome is StepOutcome.GAP:
            self.counts["can_gaps"] += 1
        self.pipeline.feed_sample(sample)
        if self.learner is not None:
            self.learner.feed_sample(sample)
        return self._on_clock(time)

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
        """Nobody knows how the car moved meanwhile: the pipeline starts again (and the dead
        reckoning too, unless only the bus fell silent)."""
        if not keep_integrator:
            self.integrator.reset()
        self._behind_run = 0
        self.pipeline.restart()
        self._tested_since_start = False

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

    def feed_tpv(self, report: dict[str, Any], time: float) -> list[Event]:
        """One gpsd TPV report (``core/tpv.py``), received at ``time``: a fix, gpsd saying it has
        none (``gpsd_no_fix``), or a counted rejection (``gpsd_<reason>``)."""
        self.counts["gpsd_reports"] += 1
        try:
            fix = fix_from_tpv(report, time)
        except NmeaRejected as exc:
            self._reject_input("report", "gpsd", exc.reason, str(exc))
            return []
        if fix is None:
            self._reject_input("report", "gpsd", "no_fix", f"mode {report.get('mode')}")
            return []
        if fix.utc_time == self._last_tpv_utc:
            # gpsd reports an epoch again as more of its sentences come in: one fix an epoch.
            self._ledger["report_repeat"] += 1
            self.counts["gpsd_epoch_repeated"] += 1
            return []
        self._last_tpv_utc = fix.utc_time
        self._ledger["report_fix"] += 1
        return self.feed_fix(fix)

    def feed_ubx(self, frame: bytes, time: float) -> list[Event]:
        """One whole UBX frame from the GPS port, received at ``time``: an integrity message is
        the receiver's own word (``feed_receiver``), any other is counted and left.

        Raises ``UbxUnavailable`` without pyubx2, for the shell to say once.
        """
        self.counts["ubx_frames"] += 1
        if not math.isfinite(time):
            self._reject_input("ubx", "ubx", "non_finite", repr(time))
            return []
        try:
            status = decode_ubx(frame, time)
        except UbxRejected as exc:
            self._reject_input("ubx", "ubx", exc.reason, str(exc))
            return []
        if status is None:
            self._ledger["ubx_other"] += 1
            return []
        self._ledger["ubx_status"] += 1
        return self.feed_receiver(status)

    def feed_receiver(self, status: ReceiverStatus) -> list[Event]:
        """The receiver's own integrity flags. Spoofing indicated or affirmed, or critical
        jamming, raise an alarm of their own (test ``receiver``) and hold any alarm from
        clearing until ``RECEIVER_HOLD_S`` after the receiver last said so. Its "no spoofing"
        changes nothing: a spoofer can make a receiver say that too."""
        self.counts["receiver_status"] += 1
        if status.spoofing is not None:
            self._receiver_spoofing = (status.spoofing, status.time)
        if status.jamming is not None:
            self._receiver_jamming = (status.jamming, status.time)
        if status.jam_indicator is not None:
            self._jam_indicator = status.jam_indicator
        level = max(
            SPOOFING.index(status.spoofing) if status.spoofing is not None else 0,
            JAMMING.index(status.jamming) if status.jamming == "critical" else 0,
        )
        if level < RECEIVER_GATE:
            return []
        self.counts["receiver_alarming"] += 1
        detector = self.detector
        detector.hold_until = max(detector.hold_until, status.time + RECEIVER_HOLD_S)
        if detector.latched:
            return []
        if self.last_fix is None or self.frame is None:
            self.counts["receiver_alarming_before_a_fix"] += 1
            return []
        fix = self.last_fix
        self.pipeline.alarm(status.time, "receiver", float(level), float(RECEIVER_GATE))
        predicted = self.reconstruction_at(status.time)
        gps_x, gps_y = self.frame.to_xy(fix.lat_deg, fix.lon_deg)
        if predicted is None:
            predicted = Pose(gps_x, gps_y, 0.0)
        distance = math.hypot(predicted.x_m - gps_x, predicted.y_m - gps_y)
        self.counts["alerts"] += 1
        self.counts["spoofing_detected"] += 1
        alarm = SpoofingDetected(
            time=status.time,
            gps=LatLon(fix.lat_deg, fix.lon_deg),
            reconstructed=LatLon(*self.frame.to_latlon(predicted.x_m, predicted.y_m)),
            distance_m=distance,
            method=self.method,
            detector=self.detector_name,
            test="receiver",
            statistic=float(level),
            gate=float(RECEIVER_GATE),
            disagreement=Disagreement(
                manoeuvre=manoeuvre(self.integrator.speed_mps, self.integrator.yaw_rate_rad_per_s)
            ),
            receiver=self._receiver_report(status.time),
        )
        return [alarm, *self._observe_integrity(status.time)]

    def _receiver_report(self, time: float) -> ReceiverReport | None:
        spoofing, jamming = self._receiver_spoofing, self._receiver_jamming
        if spoofing is None and jamming is None:
            return None
        return ReceiverReport(
            spoofing=spoofing[0] if spoofing is not None else "unknown",
            jamming=jamming[0] if jamming is not None else "unknown",
            jam_indicator=self._jam_indicator,
            spoofing_age_s=time - spoofing[1] if spoofing is not None else None,
            jamming_age_s=time - jamming[1] if jamming is not None else None,
        )

    def feed_fix(self, fix: GpsFix) -> list[Event]:
        events = self._feed_fix(fix)
        if self.last_fix is fix:  # taken, not rejected: the integrity state sees what it showed
            events += self._observe_integrity(fix.time)
        return events

    def _feed_fix(self, fix: GpsFix) -> list[Event]:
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
        interval_s = self.repeats.feed(fix, trusted=self.gps_usable)
        self.counts["fixes"] += 1
        if interval_s is None:  # its last solution printed again: no new evidence
            self.counts["fixes_repeated"] += 1
            self.last_fix = fix
            return []
        events: list[Event] = []
        if self.gps_lost and self.last_fix is not None:
            self.gps_lost = False
            events.append(GpsRestored(time=fix.time, outage_s=fix.time - self.last_fix.time))
        self.last_fix = fix
        if self.frame is None:
            self.frame = LocalFrame(fix.lat_deg, fix.lon_deg)
        gps_x, gps_y = self.frame.to_xy(fix.lat_deg, fix.lon_deg)
        # A pose held past one CAN gap stops moving with the car: testing against it is a false
        # alarm.
        can_time = self.integrator.time
        if (
            can_time is None
            or not self.integrator.ready
            or fix.time - can_time > self.profile.reconstruction.max_can_gap_s
        ):
            self.counts["fixes_without_can"] += 1
            self._learn(fix, None)
            if self.positions and not self.detector.latched:
                events.append(self._gps_position(fix))
            return events
        result = self.pipeline.test(fix, gps_x, gps_y, interval_s)
        if not result.vouched:
            self.counts["fixes_receiver_degraded"] += 1
        if result.verdict is None or result.predicted is None:  # nothing to test against yet
            if not result.vouched:
                self.last_fix_suspect = True
                self._suspect_reason = "receiver_not_vouching"
                return events
            self.counts["fixes_untested"] += 1
            self.last_fix_suspect = False
            self._learn(fix, None)
            if self.positions and not self.detector.latched:
                events.append(self._gps_position(fix))
            return events
        return events + self._conclude(
            fix, result.verdict, result.predicted, gps_x, gps_y, vouched=result.vouched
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
        """What a tested fix leaves behind: counts, trace, alert, learning, position.

        A fix its receiver does not vouch for is tested like any other, but teaches nothing and is
        not one to steer by: its epoch's position is the reconstruction.
        """
        distance = math.hypot(predicted.x_m - gps_x, predicted.y_m - gps_y)
        self.counts["fixes_tested"] += 1
        # An alarm ended because the reconstruction was lost starts the estimate again from GPS.
        self._tested_since_start = not (
            verdict is Verdict.CLEARED
            and self.pipeline.clear_reason().cause == "reconstruction_lost"
        )
        if verdict is Verdict.TRUSTED:  # the error of the backup against GPS that passed
            self.errors.add(distance)
        if self.record_trace:
            self.trace.append(
                TracePoint(
                    fix.time, gps_x, gps_y, predicted.x_m, predicted.y_m, distance, verdict.value
                )
            )
        events = self._alert(verdict, fix, predicted, distance) + self._calibration(fix.time)
        self.last_fix_suspect = verdict is Verdict.SUSPECT or not vouched
        self._suspect_reason = (
            "fix_failed_test" if verdict is Verdict.SUSPECT else "receiver_not_vouching"
        )
        if vouched:
            self._learn(fix, verdict)
        elif self.learner is not None:
            self.learner.feed_fix(fix, trusted=False)
        if self.positions and verdict.trusted and vouched:
            events.append(self._gps_position(fix))
        elif self.positions and (verdict is Verdict.SUSPECT or (verdict.trusted and not vouched)):
            # Not yet an alarm, but not a fix to steer by: this epoch's position is the
            # reconstruction.
            events.append(self._reconstructed_position(fix.time, predicted))
        return events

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
        # The sentences the parser took without a fix (GGA, GSA, GSV ...), by type: counted, not
        # silent.
        consumed = {f"nmea_consumed_{kind}": n for kind, n in self.parser.consumed.items()}
        counts = dict(sorted({**self.counts, **consumed}.items()))
        counts["bad_inputs"] = self.bad_inputs
        return Summary(
            time=end,
            counts=counts,
            reconstruction_error_m=self.errors.as_dict(),
            calibration=self._learned,
            state=self.integrity.state,
        )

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
            "reports": (
                self.counts["gpsd_reports"]
                - led["report_fix"]
                - led["report_repeat"]
                - led["report_rejected"]
            ),
            "ubx": (
                self.counts["ubx_frames"]
                - led["ubx_status"]
                - led["ubx_other"]
                - led["ubx_rejected"]
            ),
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
        """Only fixes that passed a test teach; anything suspicious freezes learning (no
        poisoning)."""
        if self.learner is None:
            return
        passed = verdict is Verdict.TRUSTED and not self.gps_lost
        if passed and self.learner.frozen:
            self.learner.thaw()
        elif not passed and verdict is not None:
            self.learner.freeze(verdict.value)
        self.learner.feed_fix(fix, trusted=passed)
        if passed:
            self._apply_online()

    def _calibration(self, time: float) -> list[Event]:
        """``calibration`` events, per learner, when a figure converges and every
        CALIBRATION_PERIOD_S: the estimator's states, and the span learner's when it runs."""
        events: list[Event] = []
        learned = self.pipeline.learned()
        if learned:
            self._learned = learned
            done = converged(learned, self.profile)
            events += self._calibration_event(
                time, "estimator", learned, tuple(k for k in learned if k in done)
            )
        if self.learner is not None:
            current = self.learner.current()
            online = {
                "steering_ratio": Figure(current.steering_ratio),
                "steering_offset_deg": Figure(current.steering_offset_deg),
                "speed_scale": Figure(current.speed_scale),
            }
            valid = (
                ("steering_ratio", "steering_offset_deg") if self.learner.steering_valid else ()
            ) + (("speed_scale",) if self.learner.scale_valid else ())
            events += self._calibration_event(time, "online", online, valid)
        return events

    def _calibration_event(
        self, time: float, source: str, figures: dict[str, Figure], done: tuple[str, ...]
    ) -> list[Event]:
        last_time, last_done = self._calibration_state.get(source, (-math.inf, ()))
        if done == last_done and time - last_time < CALIBRATION_PERIOD_S:
            return []
        self._calibration_state[source] = (time, done)
        self.counts["calibration_events"] += 1
        return [Calibration(time=time, source=source, figures=figures, converged=done)]

    def _apply_online(self) -> None:
        """What the span learner has learned drives the paper's dead reckoning at once (the
        estimator learns the same figures as states of its own); Method II's curvature follows
        the learned ratio unless the profile fitted its own coefficients."""
        if self.learner is None or not (self.learner.steering_valid or self.learner.scale_valid):
            return
        current = self.learner.current()
        figures = (current.steering_ratio, current.steering_offset_deg, current.speed_scale)
        if figures == self._applied_online:
            return
        self._applied_online = figures
        learned = replace(
            self.profile,
            steering_ratio=current.steering_ratio,
            steering_offset_deg=current.steering_offset_deg,
            speed_scale=current.speed_scale,
        )
        self.integrator.model = build_model(learned, self.method)
        self.integrator.speed_scale = current.speed_scale
        self.counts["calibration_applied"] += 1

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
            events += self._observe_integrity(time)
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

    def _observe_integrity(self, time: float) -> list[Event]:
        event = self.integrity.observe(time, self._integrity_condition(time))
        if event is None:
            return []
        self.counts[f"state_{event.state.lower()}"] += 1
        return [replace(event, receiver=self._receiver_report(time))]

    def _integrity_condition(self, time: float) -> Condition:
        """What the inputs so far call for (``core.integrity``)."""
        can_time = self.integrator.time
        fresh_can = (
            can_time is not None
            and self.integrator.ready
            and time - can_time <= self.profile.reconstruction.max_can_gap_s
        )
        if self.detector.latched:
            was_latched = self.integrity.state in LATCHED
            if fresh_can and self.frame is not None:
                return Condition(
                    "MITIGATED", "reconstruction_published" if was_latched else "spoofing_detected"
                )
            return Condition(
                "DETECTED", "no_reconstruction" if was_latched else "spoofing_detected"
            )
        if self.gps_lost:
            return Condition("UNKNOWN", "gps_lost")
        if not fresh_can:
            return Condition("UNKNOWN", "no_can")
        if not self._tested_since_start:
            return Condition("UNKNOWN", "no_fix_tested")
        if self.last_fix_suspect:
            return Condition("SUSPECT", self._suspect_reason)
        return Condition("OK", "consistent")

    def reconstruction_at(self, time: float) -> Pose | None:
        """The backup position: the pipeline's reconstruction."""
        return self.pipeline.pose_at(time)

    def _alert(
        self, verdict: Verdict, fix: GpsFix, predicted: Pose, distance: float
    ) -> list[Event]:
        if verdict not in (Verdict.DETECTED, Verdict.CLEARED):
            return []
        assert self.frame is not None
        gps = LatLon(fix.lat_deg, fix.lon_deg)
        reconstructed = LatLon(*self.frame.to_latlon(predicted.x_m, predicted.y_m))
        self.counts["alerts"] += 1
        if verdict is Verdict.DETECTED:
            self.counts["spoofing_detected"] += 1
            return [
                SpoofingDetected(
                    time=fix.time,
                    gps=gps,
                    reconstructed=reconstructed,
                    distance_m=distance,
                    method=self.method,
                    detector=self.detector_name,
                    test=self.detector.test,
                    statistic=self.detector.statistic,
                    gate=self.detector.gate,
                    disagreement=self.pipeline.disagreement(fix),
                    receiver=self._receiver_report(fix.time),
                )
            ]
        self.counts["spoofing_cleared"] += 1
        return [
            SpoofingCleared(
                time=fix.time,
                gps=gps,
                reconstructed=reconstructed,
                distance_m=distance,
                method=self.method,
                detector=self.detector_name,
                reason=self.pipeline.clear_reason(),
                receiver=self._receiver_report(fix.time),
            )
        ]

    def _reject_input(self, stage: str, source: str, reason: str, detail: str) -> None:
        """An input's outcome is this rejection: counted once, under its stage for the books."""
        self._ledger[f"{stage}_rejected"] += 1
        self.reject(source, reason, detail)

    def reject(self, source: str, reason: str, detail: str) -> None:
        """Count (and hand to the shell) a rejection; the shell's own, such as internal errors,
        too."""
        key = f"{source}_{reason}"
        self.counts[key] += 1
        self._rejected_keys.add(key)
        if self.on_reject is not None:
            self.on_reject(source, reason, detail, self.counts[key])


def _fix_is_finite(fix: GpsFix) -> bool:
    """Nothing non-finite enters the core: the parsers refuse it, and this holds the door for any
    caller."""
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
