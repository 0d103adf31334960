"""The estimator's pipeline: the EKF and its bank (``Estimator``), the receive-clock test, and the
consistency tests on their innovations (``ConsistencyDetector``)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

from canspoofd.core.estimator.consistency import ConsistencyDetector
from canspoofd.core.estimator.ekf import (
    LAT,
    Assessment,
    B,
    Estimator,
    G,
    GpsMeasurement,
    Innovation,
    K,
    Motion,
)
from canspoofd.core.kinematics import Pose
from canspoofd.core.nmea import is_leap_second, unsqueezed_leap_second
from canspoofd.core.pipeline import FixTest, Verdict, manoeuvre
from canspoofd.model.events import ClearReason, Disagreement, Figure
from canspoofd.model.geo import course_to_heading_rad, heading_to_course_deg, wrap_pi
from canspoofd.model.profile import VehicleProfile
from canspoofd.model.samples import CanSample, GpsFix, SpeedSample, SteeringSample

# GGA fix quality the receiver itself vouches for (1 GPS, 2 DGPS, 4/5 RTK); 6 is its own dead
# reckoning.
GOOD_QUALITY = frozenset({1, 2, 4, 5})
MIN_SATELLITES = 4
# How late a receive stamp may be: a 9600-baud epoch takes ~0.15 s to arrive, and a loaded box
# may schedule the reader late by as much again. The gate (5.3 sigma) is then a 1.3 s clock jump.
CLOCK_SIGMA_S = 0.25
CLOCK_REF_GAIN = 0.05
# A live fix's epoch is before its receive time, by the serial line and the scheduler: never
# after it, nor longer before than this. The clock test sees any larger jump of the receiver's UTC.
MAX_EPOCH_LAG_S = 2.0

# A latency is learned once known to 50 ms: half the default prior (NMEA leaves a receiver
# 0.05-0.15 s after its epoch). Absolute, so that a run started from a learned latency's narrow
# prior judges it by the same bar.
CONVERGED_LATENCY_SIGMA_S = 0.05

# Every fix the estimator tested, with its verdict: what the noise figures are estimated from.
AssessmentHook = Callable[[Assessment, Verdict], None]


def receiver_vouches(fix: GpsFix) -> bool:
    """Whether the receiver's own cues (fix quality, satellites in use) call the fix good."""
    if fix.quality is not None and fix.quality not in GOOD_QUALITY:
        return False
    return fix.satellites is None or fix.satellites >= MIN_SATELLITES


class ReceiverClockTest:
    """The receiver's UTC against the receive time: each fix's epoch, and the clock test.

    Live, a line is stamped when it is read, late by the serial line and the scheduler, and by a
    varying amount; the receiver's own UTC steps exactly. The offset between the two must hold
    still. Its reference is a slow average over trusted fixes, so a time push (the receiver's
    clock jumped) stays visible for as long as it lasts, not only at the step. In replay a fix's
    time is its UTC already, and there is nothing to test.
    """

    def __init__(self) -> None:
        self._ref: float | None = None  # receiver UTC - receive time, over trusted fixes
        self._offset: float | None = None  # the latest fix's
        self._leap_second = False  # the last fix was labelled 23:59:60

    def epoch_time(self, fix: GpsFix) -> float:
        """When the fix's epoch was, on the receive clock: the receiver's UTC less the reference."""
        if fix.utc_time is None or fix.utc_time == fix.time:
            self._offset = None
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
            if self._ref is not None:
                self._ref -= 1.0
        self._offset = utc - fix.time
        if self._ref is None:
            self._ref = self._offset
        # A receiver's UTC pushed or pulled (by a spoofer, by a day) moves the epoch only this far.
        return min(max(utc - self._ref, fix.time - MAX_EPOCH_LAG_S), fix.time)

    def add_test(self, assessment: Assessment) -> None:
        """The latest fix's offset from the reference, as one more innovation (1 dof)."""
        if self._offset is None or self._ref is None:
            return
        jump_s = self._offset - self._ref
        assessment.innovations["clock"] = Innovation(
            (jump_s / CLOCK_SIGMA_S) ** 2, 1, (jump_s,), 2.0 * math.log(CLOCK_SIGMA_S)
        )
        assessment.looks["clock"] = 1

    def trust(self) -> None:
        """The latest fix passed: its offset moves the reference."""
        if self._offset is not None and self._ref is not None:
            self._ref += CLOCK_REF_GAIN * (self._offset - self._ref)
        self._offset = None


def converged(figures: Mapping[str, Figure], profile: VehicleProfile) -> frozenset[str]:
    """The figures known as well as a calibrated profile's prior says: sigma at most
    ratio * gain_sigma, offset_sigma_deg, speed_scale * speed_scale_sigma, and for the latency
    CONVERGED_LATENCY_SIGMA_S. The calibration events' ``converged`` and the state file's rule."""
    cfg = profile.estimator
    target = {
        "steering_ratio": profile.steering_ratio * cfg.gain_sigma,
        "steering_offset_deg": cfg.offset_sigma_deg,
        "speed_scale": profile.speed_scale * cfg.speed_scale_sigma,
        "gps_latency_s": CONVERGED_LATENCY_SIGMA_S,
    }
    return frozenset(
        name
        for name, figure in figures.items()
        if figure.sigma is not None and figure.sigma <= target.get(name, 0.0)
    )


class EstimatorPipeline:
    """Each fix against the filter, the bank and the receive clock; only fixes that pass, and
    that the receiver vouches for, update the filter."""

    reads_integrator_pose = False  # the estimator's runs are its dead reckoning

    def __init__(
        self,
        model: Motion,
        profile: VehicleProfile,
        detector: ConsistencyDetector,
        on_assessment: AssessmentHook | None = None,
        *,
        keep_untested_runs: bool = False,
    ) -> None:
        self.estimator = Estimator(model, profile.priors, keep_untested_runs=keep_untested_runs)
        self.detector = detector
        self.clock = ReceiverClockTest()
        self.speed_scale = profile.speed_scale
        self.profile = profile
        self.on_assessment = on_assessment
        self._assessment: Assessment | None = None  # the latest tested fix's

    def feed_sample(self, sample: CanSample) -> None:
        match sample:
            case SpeedSample():
                self.estimator.feed_speed(sample.time, sample.speed_mps * self.speed_scale)
            case SteeringSample():
                self.estimator.feed_steering(sample.time, sample.steering_wheel_rad)

    def test(self, fix: GpsFix, gps_x_m: float, gps_y_m: float, interval_s: float) -> FixTest:
        # The receiver saying a fix is poor (quality, satellites) narrows trust: such a fix never
        # teaches. It cannot widen the gates: the spoofer writes those fields, so it is still
        # tested.
        vouched = receiver_vouches(fix)
        assessment = self.estimator.assess(
            GpsMeasurement(
                self.clock.epoch_time(fix),
                gps_x_m,
                gps_y_m,
                fix.speed_mps,
                fix.course_deg,
                fix.hdop,
                interval_s,
            )
        )
        self._assessment = assessment
        if assessment is None:  # the filter is still starting
            return FixTest(None, vouched=vouched)
        self.clock.add_test(assessment)
        verdict = self.detector.update(assessment)
        if self.on_assessment is not None:
            self.on_assessment(assessment, verdict)
        predicted = Pose(assessment.x_m, assessment.y_m, assessment.heading_rad)
        estimator = self.estimator
        if estimator.probation is not None:
            # What was tested was the probation run; the reconstruction is the filter's.
            pose = self.pose_at(assessment.time)
            predicted = predicted if pose is None else pose
        match verdict:
            case Verdict.DETECTED:
                estimator.begin_probation()
            case Verdict.CLEARED if self.detector.clear_reason.cause == "reconstruction_lost":
                self.restart()
            case Verdict.CLEARED:
                estimator.adopt_probation()
            case Verdict.SPOOFED if not self.detector.vouched:
                estimator.end_probation()
        if self.detector.step is not None:
            estimator.step_probation(*self.detector.step)
            self.detector.step = None
        if verdict.trusted and vouched:
            estimator.accept(fix.time)
            self.clock.trust()
        elif verdict is Verdict.SPOOFED and self.detector.learns and vouched:
            estimator.accept(fix.time)  # the probation run's
        else:
            estimator.reject()
        return FixTest(verdict, predicted, vouched)

    def pose_at(self, time: float) -> Pose | None:
        pose = self.estimator.pose(time)
        return None if pose is None else Pose(*pose)

    def disagreement(self, fix: GpsFix) -> Disagreement:
        """The residual of the test that raised the alarm, in its units: a window's is its test's
        on this fix (None when this fix had none, as a course at a crawl)."""
        run = self.estimator.filter
        doing = manoeuvre(run.speed_mps, run.yaw_rate_rps) if run is not None else None
        test = self.detector.test.removesuffix("_window")
        innovation = None if self._assessment is None else self._assessment.innovations.get(test)
        if innovation is None:
            return Disagreement(manoeuvre=doing)
        residual = innovation.residual
        match test:
            case "position" | "horizon":
                return Disagreement(manoeuvre=doing, position_offset_m=math.hypot(*residual))
            case "speed" if fix.speed_mps is not None:
                return Disagreement(
                    manoeuvre=doing,
                    gps_speed_mps=fix.speed_mps,
                    car_speed_mps=fix.speed_mps - residual[0],
                    speed_difference_mps=residual[0],
                )
            case "course" if fix.course_deg is not None:
                # The residual is a heading's (counter-clockwise): GPS's course less the car's is
                # its opposite.
                car_heading_rad = course_to_heading_rad(fix.course_deg) - residual[0]
                return Disagreement(
                    manoeuvre=doing,
                    gps_course_deg=fix.course_deg,
                    car_course_deg=heading_to_course_deg(car_heading_rad),
                    course_difference_deg=math.degrees(wrap_pi(-residual[0])),
                )
            case "clock":
                return Disagreement(manoeuvre=doing, clock_offset_s=residual[0])
        return Disagreement(manoeuvre=doing)

    def clear_reason(self) -> ClearReason:
        return self.detector.clear_reason

    def learned(self) -> dict[str, Figure]:
        """The filter's calibration states as the profile's figures, each with its 1-sigma.

        ratio = r / g (g scales the curvature, which goes as 1 / r); offset = the profile's + b;
        speed scale = the profile's * k; the receiver's latency L as it is.
        """
        run = self.estimator.filter
        if run is None:
            return {}
        s, P, p = run.s, run.P, self.profile
        gain, sigma = float(s[G]), math.sqrt(float(P[G, G]))
        return {
            "steering_ratio": Figure(p.steering_ratio / gain, p.steering_ratio * sigma / gain**2),
            "steering_offset_deg": Figure(
                p.steering_offset_deg + math.degrees(float(s[B])),
                math.degrees(math.sqrt(float(P[B, B]))),
            ),
            "speed_scale": Figure(
                p.speed_scale * float(s[K]), p.speed_scale * math.sqrt(float(P[K, K]))
            ),
            "gps_latency_s": Figure(float(s[LAT]), math.sqrt(float(P[LAT, LAT]))),
        }

    def alarm(self, time: float, test: str, statistic: float, gate: float) -> None:
        """The filter stops taking fixes as the detector latches (``test`` reads it); a probation
        run takes them from here, as after the tests' own alarm."""
        self.detector.latch(test, statistic, gate)
        if self.estimator.probation is None:
            self.estimator.begin_probation()

    def can_outage(self, silent_s: float) -> None:
        """CAN fell silent while latched: the next fix says whether the run still vouches."""
        self.detector.outage_s = silent_s

    def restart(self) -> None:
        """The filter starts again from the next fixes; its windows' innovations were another's.
        While latched, its first test ends the alarm: the run that judged GPS is gone."""
        self.estimator.reset()
        self.detector.reset_windows()
        if self.detector.latched:
            self.detector.pose_restarted = True
