"""The paper's pipeline: the integrator's dead reckoning, re-anchored on trusted fixes, tested by
distance (``Reconstructor``, ``PaperDetector``)."""

from __future__ import annotations

import math

from canspoofd.core.kinematics import Pose
from canspoofd.core.paper.detector import Evidence, PaperDetector
from canspoofd.core.paper.integrator import StreamingIntegrator
from canspoofd.core.paper.reconstruction import Epoch, Reconstructor
from canspoofd.core.pipeline import FixTest, Verdict, manoeuvre
from canspoofd.model.events import ClearReason, Disagreement, Figure
from canspoofd.model.profile import Reconstruction as ReconstructionConfig
from canspoofd.model.samples import CanSample, GpsFix


class PaperPipeline:
    """Each fix against the re-anchored track; only fixes that pass anchor it again."""

    reads_integrator_pose = True  # the re-anchored track is the integrator's

    def __init__(
        self,
        integrator: StreamingIntegrator,
        config: ReconstructionConfig,
        detector: PaperDetector,
    ) -> None:
        self.integrator = integrator  # the engine's: it feeds it, this reads its pose
        self.reconstructor = Reconstructor(config)
        self.detector = detector
        self._distance_m: float | None = None  # the latest tested fix's

    def feed_sample(self, sample: CanSample) -> None:
        """Nothing more: the dead reckoning is the integrator, which took the sample already."""

    def test(self, fix: GpsFix, gps_x_m: float, gps_y_m: float, interval_s: float) -> FixTest:
        dr = self.integrator.pose_at(fix.time)
        epoch = Epoch(fix.time, dr.x_m, dr.y_m, self.integrator.odometer_m, gps_x_m, gps_y_m)
        self.reconstructor.align(fix.time)
        predicted = self.reconstructor.predict(dr)
        if predicted is None:  # warming up: nothing to test against yet, every fix anchors
            self.reconstructor.add_trusted(epoch)
            return FixTest(None)
        distance = self._distance_m = math.hypot(predicted.x_m - gps_x_m, predicted.y_m - gps_y_m)
        verdict = self.detector.update(Evidence(fix.time, distance))
        if verdict is Verdict.DETECTED:
            self.reconstructor.freeze(fix.time)
        elif verdict is Verdict.CLEARED:
            if self.detector.clear_reason.cause == "reconstruction_lost":
                self.reconstructor.reset()  # the track was lost: this fix anchors it again
            self.reconstructor.thaw()
        if verdict.trusted:
            self.reconstructor.add_trusted(epoch)
        return FixTest(verdict, predicted)

    def pose_at(self, time: float) -> Pose | None:
        return self.reconstructor.predict(self.integrator.pose_at(time))

    def disagreement(self, fix: GpsFix) -> Disagreement:
        """The distance rule compares positions only: how far, and what the car was doing."""
        integrator = self.integrator
        return Disagreement(
            manoeuvre=manoeuvre(integrator.speed_mps, integrator.yaw_rate_rad_per_s),
            position_offset_m=self._distance_m,
        )

    def clear_reason(self) -> ClearReason:
        return self.detector.clear_reason

    def learned(self) -> dict[str, Figure]:
        """The paper's track learns nothing of the car (the online learner, when run, does)."""
        return {}

    def alarm(self, time: float, test: str, statistic: float, gate: float) -> None:
        self.detector.latch(test, statistic, gate)
        self.reconstructor.freeze(time)

    def can_outage(self, silent_s: float) -> None:
        """CAN fell silent while latched: the next fix starts the track again."""
        self.detector.outage_s = silent_s

    def restart(self) -> None:
        self.reconstructor.reset()
