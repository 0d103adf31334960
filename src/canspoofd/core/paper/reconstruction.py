"""Keeping the dead-reckoned track aligned to trusted GPS (re-anchoring).

The integrator runs open-loop in its own frame from start-up. Its track is
mapped into the GPS frame by a rigid transform (rotation + translation)
fitted, by least squares (2-D Kabsch), to the *trusted* fixes of a window
that ends ``anchor_lag_s`` before the fix under test:

    window = [t - anchor_lag_s - align_window_s, t - anchor_lag_s]

So each fix is compared with dead reckoning that started from GPS some
seconds back: drift cannot pile up, and a fix never vouches for itself. A
spoofer pulling GPS away faster than threshold / anchor_lag_s shows up as
distance. A fix joins the windows only if it passed the detector. When the
detector alarms, the transform freezes on the one that caught the attack, and
the fixes of the last ``anchor_lag_s``, which no lagged window has vetted
yet, are dropped: an attack ramps up under the threshold before it crosses
it, and those fixes must not pull the backup position along. The
reconstruction keeps dead-reckoning from there. While the car is nearly still
(less than ``min_align_travel_m`` in the window) the rotation is unobservable,
so it is kept and only the translation is refitted.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from canspoofd.core.kinematics import Pose
from canspoofd.model.profile import Reconstruction as ReconstructionConfig


@dataclass(frozen=True, slots=True)
class RigidTransform:
    rotation_rad: float
    tx_m: float
    ty_m: float

    def apply(self, x_m: float, y_m: float) -> tuple[float, float]:
        c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        return c * x_m - s * y_m + self.tx_m, s * x_m + c * y_m + self.ty_m

    def apply_pose(self, pose: Pose) -> Pose:
        x, y = self.apply(pose.x_m, pose.y_m)
        return Pose(x, y, pose.heading_rad + self.rotation_rad)


def fit_rigid(
    src: np.ndarray, dst: np.ndarray, rotation_rad: float | None = None
) -> RigidTransform:
    """Least-squares dst ~ R(src) + t for N x 2 arrays; a given rotation fits t only."""
    src_mean, dst_mean = src.mean(axis=0), dst.mean(axis=0)
    if rotation_rad is None:
        a, b = src - src_mean, dst - dst_mean
        rotation_rad = math.atan2(
            float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])),
            float(np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])),
        )
    c, s = math.cos(rotation_rad), math.sin(rotation_rad)
    rotated = np.array([c * src_mean[0] - s * src_mean[1], s * src_mean[0] + c * src_mean[1]])
    t = dst_mean - rotated
    return RigidTransform(rotation_rad, float(t[0]), float(t[1]))


@dataclass(frozen=True, slots=True)
class Epoch:
    time: float
    dr_x_m: float
    dr_y_m: float
    odometer_m: float
    gps_x_m: float
    gps_y_m: float


class Reconstructor:
    """Holds trusted epochs and the transform from the dead-reckoning frame to GPS."""

    def __init__(self, config: ReconstructionConfig) -> None:
        self.config = config
        self.transform: RigidTransform | None = None
        self.frozen = False
        self._trusted: deque[Epoch] = deque()

    def freeze(self, time: float) -> None:
        """Spoofing detected at ``time``: keep the transform, forget the unvetted recent fixes."""
        self.frozen = True
        cutoff = time - self.config.anchor_lag_s
        while self._trusted and self._trusted[-1].time > cutoff:
            self._trusted.pop()

    def thaw(self) -> None:
        self.frozen = False

    def reset(self) -> None:
        """The dead-reckoned track broke (CAN went silent): anchor again from scratch."""
        self.transform = None
        self._trusted.clear()

    def align(self, time: float) -> RigidTransform | None:
        """Refit the transform for a fix at ``time`` from the lagged window, if it has data."""
        if self.frozen:
            return self.transform
        cfg = self.config
        end = time - cfg.anchor_lag_s
        start = end - cfg.align_window_s
        while self._trusted and self._trusted[0].time < start:
            self._trusted.popleft()
        window = [e for e in self._trusted if e.time <= end]
        if not window:
            return self.transform
        src = np.array([(e.dr_x_m, e.dr_y_m) for e in window])
        dst = np.array([(e.gps_x_m, e.gps_y_m) for e in window])
        travel = window[-1].odometer_m - window[0].odometer_m
        if travel >= cfg.min_align_travel_m and len(window) >= 3:
            self.transform = fit_rigid(src, dst)
        elif self.transform is not None:
            self.transform = fit_rigid(src, dst, self.transform.rotation_rad)
        return self.transform

    def add_trusted(self, epoch: Epoch) -> None:
        self._trusted.append(epoch)

    def predict(self, dr_pose: Pose) -> Pose | None:
        return None if self.transform is None else self.transform.apply_pose(dr_pose)
