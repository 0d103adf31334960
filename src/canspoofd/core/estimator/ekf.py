"""The estimator: an extended Kalman filter on the CAN-driven kinematic model.

State (10): position x, y [m], heading theta [rad], steering-wheel offset
error b [rad], speed scale k, curvature gain g, the receiver's slowly
wandering position bias ex, ey [m], its latency L [s], and the steering
reading's quantisation error q [rad]. Prediction is the model driven by CAN,
one explicit Euler step per sample, as the paper's Method I (or Method II,
whose curvature it uses instead):

    v = k v_can,  (a, c) = model.motion(delta - b - q)  a: along factor, c: curvature per metre
    x += v a cos(theta) dt,  y += v a sin(theta) dt,  theta += g v c dt
    e  <- e exp(-dt / tau)                              (Gauss-Markov receiver bias)
    q  <- q exp(-dt / 10 s)                             (a level held, then left)

q is a consider state (Schmidt-Kalman): never estimated, but carried in P,
so the heading error it leaves grows as the held error it is (q v t), not as
a random walk, and the fixes that bound the heading also bound its share.

The Jacobian of that map is carried along the nominal trajectory as
sensitivities of (x, y, theta) to (theta, b, k, g) at the last covariance
flush, so P = F P F^T + Q is folded in only when a fix needs it (or every
``FLUSH_S``): exact chain rule, at a fraction of a matrix product per sample.

Q comes from the sensors, not from a tuned knob: the steering and speed
sensors' noise and the error of holding a 3 Hz signal between samples (a
change of curvature dc over a hold of T seconds leaves v T dc / 2 of heading
unexplained), the model's error in turns (``yaw_model_rel`` of the yaw rate)
and a slip term per metre; a speed held while CAN is late goes stale at a
car's acceleration; and from a standstill until ``reverse_max_mps`` the car may
be reversing, which an unsigned wheel speed cannot rule out. The prior on b, k
and g is how wrong a shipped profile typically is. P therefore grows with
distance and time since the last trusted fix, and with calibration uncertainty.

Updates: GPS position (with the receiver's bias), speed and course. The
receiver reports where the car was L before the fix is stamped; the
measurement model walks the state back along the velocity by that much (at
30 m/s, 100 ms is 3 m), and its speed by L times CAN's acceleration. L
starts at the profile's ``gps_latency_s`` and is learned: it shows wherever
the car speeds up, brakes or turns. Only a Doppler course is used: one derived
from the bearing between fixes is a function of positions the filter has
already taken, so using it again would count them twice.

Pure: driven by sample timestamps only.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from canspoofd.core.estimator.resolution import ResolutionMeter
from canspoofd.model.geo import course_to_heading_rad, wrap_pi
from canspoofd.model.profile import EstimatorConfig

X, Y, TH, B, K, G, EX, EY, LAT, QZ = range(10)
N_STATES = 10
CALIBRATION = [B, K, G, LAT]  # what the filter learns of the car and the receiver
FLUSH_S = 0.25
MAX_AHEAD_S = (
    0.5  # the engine tests no fix more than max_can_gap_s (0.5 s) past the last CAN sample
)
ACCEL_TAU_S = 0.5
# The receiver's latency drifts little: (1 ms)^2 per second keeps it learnable, not wandering.
LATENCY_WALK_S2_PER_S = 1e-6
# A course from a crawl is noise: below this the course is not used.
COURSE_MIN_SPEED_MPS = 3.0
_CURVE_H = 1e-4  # rad: step of the numerical derivative of the curvature
# A bound on the memory of a run's motion terms (see DeadReckoner._refresh_motion).
MOTION_CACHE_SIZE = 4096
# Where DeadReckoner.flush writes F's sensitivities and decays, and Q's terms, in the flat arrays.
_EYE = np.eye(N_STATES)
_F_AT = np.ravel_multi_index(
    (
        [X] * 4 + [Y] * 4 + [TH] * 4 + [X, Y, TH, QZ, EX, EY],
        [TH, B, K, G] * 3 + [QZ, QZ, QZ, QZ, EX, EY],
    ),
    (N_STATES, N_STATES),
)
_Q_AT = np.ravel_multi_index(
    (
        [X, Y, X, Y, TH, X, TH, Y, TH, B, K, G, LAT, EX, EY, QZ],
        [X, Y, Y, X, TH, TH, X, TH, Y, B, K, G, LAT, EX, EY, QZ],
    ),
    (N_STATES, N_STATES),
)
# What a CAN input to DeadReckoner.follow is: (time, kind, value, the steering's quantisation
# sigma at that time); the kind is one of these.
NO_INPUT, SPEED_INPUT, STEERING_INPUT = 0, 1, 2
CanInput = tuple[float, int, float, float]
# The runs (the filter, the probation run, the bank) take CAN inputs when something reads them, or
# at this many (a bound on the memory they hold while GPS is away).
BANK_BACKLOG = 1024
# How long a steering reading's quantisation error persists (its level held through a bend or a
# straight): the bank's shortest horizon, 10 s. The error is the state QZ, Gauss-Markov with this
# correlation time and the measured step / sqrt(12) as its sigma.
RESOLUTION_TAU_S = 10.0
# How long going the wrong way persists where the car may be reversing (``reverse_max_mps``): about
# a fix interval, after which the fix has corrected the position (a parking manoeuvre's leg lasts
# seconds, and each fix bounds what the one before left).
REVERSE_TAU_S = 1.0
# A standstill, where a car may change direction: about 1 km/h, under which wheel-speed sensors
# read 0 (stricter than core.pipeline.STOPPED_MPS, which names what a car is doing in an alarm).
STANDSTILL_MPS = 0.3


class Motion(Protocol):
    """What the estimator needs of a model: along factor and curvature per metre of v dt."""

    def motion(self, steering_wheel_rad: float) -> tuple[float, float]: ...


@dataclass(frozen=True, slots=True)
class Innovation:
    """One test's residual against the filter: NIS, its degrees of freedom, and log det S.

    The Gaussian log-likelihood of the residual is -(nis + log_det_s + dof log 2 pi) / 2: what
    the noise figures are estimated by (canspoofd.learn.noise_estimation).
    """

    nis: float
    dof: int
    residual: tuple[float, ...]
    log_det_s: float


@dataclass(frozen=True, slots=True)
class GpsMeasurement:
    """One receiver epoch in the local frame, with what its noise should be."""

    time: float
    x_m: float
    y_m: float
    speed_mps: float | None
    course_deg: float | None
    hdop: float | None
    interval_s: float  # since the previous fix


class DeadReckoner:
    """Nominal state, covariance and the sensitivities since the last flush."""

    def __init__(
        self, model: Motion, cfg: EstimatorConfig, state: np.ndarray, cov: np.ndarray, time: float
    ) -> None:
        self.model, self.cfg = model, cfg
        self.s = state.astype(float).copy()
        self.P = cov.astype(float).copy()
        self.time = time
        self.v_raw = 0.0
        self.accel_mps2 = 0.0
        self.delta = 0.0
        self.speed_interval_s = 0.0
        self.steer_interval_s = 0.0
        self._speed_time: float | None = None
        self._steer_time: float | None = None
        # Whether the car may be reversing (``reverse_max_mps``): from a standstill until it is
        # past that speed. Unknown at the start, so it may.
        self.may_reverse = True
        self._steer_sigma = math.radians(cfg.steering_sigma_deg)
        # The steering signal's quantisation 1-sigma (core/estimator/resolution.py), set by the
        # Estimator as it measures it.
        self.resolution_sigma_rad = 0.0
        # The model's motion terms by wheel angle less offset: a pure function of it, and a
        # steering signal dwells on few levels, so the bank's runs (whose offset is fixed) and the
        # filter between fixes mostly find them here.
        self._motions: dict[float, tuple[float, float, float, float]] = {}
        self._along = self._curv = self._dcurv = self._dalong_db = 0.0
        self._sx: list[float]
        self._sy: list[float]
        self._st: list[float]
        self._q_heading: float
        self._q_along: float
        self._q_slip: float
        self._distance: float
        self._elapsed: float
        self._refresh_motion()
        self._reset_sensitivities()

    def copy(self) -> DeadReckoner:
        self.flush()
        other = DeadReckoner(self.model, self.cfg, self.s, self.P, self.time)
        other.v_raw, other.delta, other.accel_mps2 = self.v_raw, self.delta, self.accel_mps2
        other.speed_interval_s, other.steer_interval_s = (
            self.speed_interval_s,
            self.steer_interval_s,
        )
        other._speed_time, other._steer_time = self._speed_time, self._steer_time
        other.may_reverse = self.may_reverse
        other.resolution_sigma_rad = self.resolution_sigma_rad
        other._motions = self._motions  # the same model: the same terms
        other._refresh_motion()
        return other

    # -- inputs ---------------------------------------------------------------------------

    def set_speed(self, time: float, speed_raw_mps: float) -> None:
        self.follow(((time, SPEED_INPUT, speed_raw_mps, self.resolution_sigma_rad),))

    def set_steering(self, time: float, steering_wheel_rad: float) -> None:
        self.follow(((time, STEERING_INPUT, steering_wheel_rad, self.resolution_sigma_rad),))

    def advance(self, time: float) -> None:
        """Euler from self.time to ``time`` on the held inputs."""
        self.follow(((time, NO_INPUT, 0.0, self.resolution_sigma_rad),))

    def follow(self, inputs: Iterable[CanInput]) -> None:
        """Take CAN inputs in time order: each advances the state to its time on the held inputs
        (explicit Euler), then holds its value; a steering input sets the quantisation's sigma
        first. One loop on local floats: the bank's runs take a fix's worth of samples at a time.
        """
        s, cfg = self.s, self.cfg
        x, y, th, b, k, g = s.tolist()[:6]
        yaw_rel, yaw_tau_s = cfg.yaw_model_rel, cfg.yaw_model_tau_s
        speed_sigma, slip = cfg.speed_sigma_mps, cfg.slip_m2_per_m
        accel_sigma = cfg.accel_sigma_mps2
        reverse_max, may_reverse = cfg.reverse_max_mps, self.may_reverse
        reverse_rate = 4.0 * REVERSE_TAU_S  # (2 v)^2: the other way is twice as far
        steer_sigma = self._steer_sigma
        now, v_raw, accel, delta = self.time, self.v_raw, self.accel_mps2, self.delta
        speed_interval, steer_interval = self.speed_interval_s, self.steer_interval_s
        speed_time, steer_time = self._speed_time, self._steer_time
        along, curv, dcurv, dalong_db = self._along, self._curv, self._dcurv, self._dalong_db
        sx0, sx1, sx2, sx3 = self._sx
        sy0, sy1, sy2, sy3 = self._sy
        st0, st1, st2, st3 = self._st
        q_heading, q_along, q_slip = self._q_heading, self._q_along, self._q_slip
        distance, elapsed = self._distance, self._elapsed
        resolution_sigma = self.resolution_sigma_rad
        motions = self._motions
        cos, sin = math.cos, math.sin
        for time, kind, value, sigma in inputs:
            if kind == STEERING_INPUT:
                resolution_sigma = sigma
            dt = time - now
            if dt > 0.0:
                v = k * v_raw
                ds = v * along * dt
                dth = g * v * curv * dt
                c, sn = cos(th), sin(th)
                ds_sn, ds_c = ds * sn, ds * c
                sx0 -= ds_sn * st0
                sx1 -= ds_sn * st1
                sx2 -= ds_sn * st2
                sx3 -= ds_sn * st3
                sy0 += ds_c * st0
                sy1 += ds_c * st1
                sy2 += ds_c * st2
                sy3 += ds_c * st3
                if k:
                    sx2 += ds_c / k
                    sy2 += ds_sn / k
                    st2 += dth / k
                if g:
                    st3 += dth / g
                yaw_per_wheel_rad = g * v * dcurv
                st1 -= yaw_per_wheel_rad * dt
                dds_db = -v * dalong_db * dt
                sx1 += dds_db * c
                sy1 += dds_db * sn
                x += ds_c
                y += ds_sn
                th += dth
                yaw_rate = dth / dt
                if may_reverse and 0.0 <= v_raw < reverse_max:
                    # Reversing, the car would have gone 2 ds the other way and turned 2 dth
                    # the other way, for as long as the manoeuvre lasts.
                    q_along += (v * along) ** 2 * reverse_rate * dt
                    q_heading += yaw_rate * yaw_rate * reverse_rate * dt
                # max()'s own choice, without its call: the larger, the first of equals.
                q_heading += (
                    (yaw_rel * yaw_rate) ** 2 * yaw_tau_s
                    + (yaw_per_wheel_rad * steer_sigma) ** 2
                    * (dt if dt > steer_interval else steer_interval)
                ) * dt
                q_along += (
                    (k * speed_sigma) ** 2 * (dt if dt > speed_interval else speed_interval) * dt
                )
                length = ds if ds >= 0.0 else -ds  # abs() without its call
                q_slip += slip * length
                distance += length
                elapsed += dt
                now = time
                if elapsed >= FLUSH_S:
                    s[X], s[Y], s[TH] = x, y, th
                    self._sx = [sx0, sx1, sx2, sx3]
                    self._sy = [sy0, sy1, sy2, sy3]
                    self._st = [st0, st1, st2, st3]
                    self._q_heading, self._q_along, self._q_slip = q_heading, q_along, q_slip
                    self._distance, self._elapsed, self.time = distance, elapsed, now
                    self.resolution_sigma_rad = resolution_sigma  # QZ's Q in the flush
                    self.flush()
                    sx0, sx1, sx2, sx3 = self._sx
                    sy0, sy1, sy2, sy3 = self._sy
                    st0, st1, st2, st3 = self._st
                    q_heading = q_along = q_slip = distance = elapsed = 0.0
            if kind == SPEED_INPUT:
                if speed_time is not None:
                    speed_interval = time - speed_time
                    # The held speed was wrong by up to the change over the hold: along-track
                    # error.
                    hold = (value - v_raw) * k * speed_interval / 2.0
                    # ... and by what the two samples cannot show: braking then speeding up again
                    # at the car's acceleration leaves accel T^2 / 4 (nothing at a bus's 20 ms,
                    # 32 m after a logger's 8 s gap).
                    bridge = accel_sigma * speed_interval * speed_interval / 4.0
                    q_along += hold * hold / 3.0 + bridge * bridge
                    if speed_interval > 0.0:
                        # Smoothed over about ACCEL_TAU_S: a wheel-speed signal's quantisation is
                        # noisy per sample.
                        w = speed_interval / ACCEL_TAU_S
                        w = w if w < 1.0 else 1.0
                        accel += w * ((value - v_raw) / speed_interval - accel)
                speed_time = time
                v_raw = value
                # A car changes direction only at a standstill, and reverses slowly.
                if value <= STANDSTILL_MPS:
                    may_reverse = True
                elif value >= reverse_max:
                    may_reverse = False
            elif kind == STEERING_INPUT:
                old_c = curv
                delta = value
                d = delta - b
                motion = motions.get(d)
                if motion is None:
                    motion = self._motion_terms(d)
                along, curv, dcurv, dalong_db = motion
                if steer_time is not None:
                    steer_interval = time - steer_time
                    hold = g * k * v_raw * steer_interval * (curv - old_c) / 2.0
                    q_heading += hold * hold / 3.0
                steer_time = time
        s[X], s[Y], s[TH] = x, y, th
        self._sx = [sx0, sx1, sx2, sx3]
        self._sy = [sy0, sy1, sy2, sy3]
        self._st = [st0, st1, st2, st3]
        self.time, self.v_raw, self.accel_mps2, self.delta = now, v_raw, accel, delta
        self.speed_interval_s, self.steer_interval_s = speed_interval, steer_interval
        self._speed_time, self._steer_time = speed_time, steer_time
        self.may_reverse = may_reverse
        self._along, self._curv, self._dcurv, self._dalong_db = along, curv, dcurv, dalong_db
        self._q_heading, self._q_along, self._q_slip = q_heading, q_along, q_slip
        self._distance, self._elapsed = distance, elapsed
        self.resolution_sigma_rad = resolution_sigma

    # -- covariance ---------------------------------------------------------------------------

    def flush(self) -> None:
        """Fold the sensitivities and the noise gathered since the last flush into P:
        P <- F P F^T + Q, F the identity but for the sensitivities and the decays."""
        if self._elapsed <= 0.0 and not (self._q_along or self._q_heading):
            # Nothing since: but an input's hold terms come at its instant, perhaps right after
            # a flush (the end of a long step), and the next fix must see them.
            return
        cfg, s, elapsed = self.cfg, self.s, self._elapsed
        sx, sy, st = self._sx, self._sy, self._st
        held = math.exp(-elapsed / RESOLUTION_TAU_S)
        decay = math.exp(-elapsed / cfg.gps_bias_tau_s)
        F = _EYE.copy()
        # The reading's quantisation error enters as the offset does (the wheel is delta - b - q).
        F.flat[_F_AT] = (*sx, *sy, *st, sx[1], sy[1], st[1], held, decay, decay)
        s[EX] *= decay
        s[EY] *= decay
        c, sn = math.cos(s[TH]), math.sin(s[TH])
        # Along and across the road: speed error along, slip across.
        along, across = self._q_along + self._q_slip, self._q_slip
        q_heading = self._q_heading
        # Heading noise injected through the interval reaches the position by about half its length.
        half = self._distance / 2.0
        qxx = along * c * c + across * sn * sn
        qyy = along * sn * sn + across * c * c
        qxy = (along - across) * c * sn
        qxx += q_heading * (half * sn) ** 2
        qyy += q_heading * (half * c) ** 2
        qxy -= q_heading * half * half * c * sn
        qxt = -q_heading * half * sn
        qyt = q_heading * half * c
        bias = cfg.gps_bias_sigma_m**2 * (1.0 - decay * decay)
        Q = np.zeros((N_STATES, N_STATES))
        Q.flat[_Q_AT] = (
            qxx,
            qyy,
            qxy,
            qxy,
            q_heading,
            qxt,
            qxt,
            qyt,
            qyt,
            cfg.offset_walk_rad2_per_s * elapsed,
            cfg.scale_walk_per_s * elapsed,
            cfg.gain_walk_per_s * elapsed,
            LATENCY_WALK_S2_PER_S * elapsed,
            bias,
            bias,
            self.resolution_sigma_rad**2 * (1.0 - held * held),
        )
        self.P = F @ self.P @ F.T + Q
        self._reset_sensitivities()

    def _reset_sensitivities(self) -> None:
        self._sx = [0.0, 0.0, 0.0, 0.0]
        self._sy = [0.0, 0.0, 0.0, 0.0]
        self._st = [1.0, 0.0, 0.0, 0.0]
        self._q_heading = self._q_along = self._q_slip = 0.0
        self._distance = self._elapsed = 0.0

    def _refresh_motion(self) -> None:
        d = self.delta - self.s.item(B)
        motion = self._motions.get(d)
        if motion is None:
            motion = self._motion_terms(d)
        self._along, self._curv, self._dcurv, self._dalong_db = motion

    def _motion_terms(self, d: float) -> tuple[float, float, float, float]:
        """(along, curvature, d curvature / d delta, d along / d delta) at wheel angle ``d``,
        kept in the run's cache."""
        along, curv = self.model.motion(d)
        up, down = self.model.motion(d + _CURVE_H), self.model.motion(d - _CURVE_H)
        motion = (
            along,
            curv,
            (up[1] - down[1]) / (2 * _CURVE_H),
            (up[0] - down[0]) / (2 * _CURVE_H),
        )
        if len(self._motions) >= MOTION_CACHE_SIZE:
            self._motions.clear()
        self._motions[d] = motion
        return motion

    # -- what the state says ------------------------------------------------------------------

    @property
    def speed_mps(self) -> float:
        return float(self.s[K] * self.v_raw * self._along)

    @property
    def yaw_rate_rps(self) -> float:
        return float(self.s[G] * self.s[K] * self.v_raw * self._curv)

    def predicted_at(self, time: float) -> tuple[float, float, float]:
        """(x, y, heading) carried on the held inputs to ``time`` (not committed)."""
        dt = time - self.time
        v = self.speed_mps
        th = self.s[TH]
        return (
            self.s[X] + v * math.cos(th) * dt,
            self.s[Y] + v * math.sin(th) * dt,
            th + self.yaw_rate_rps * dt,
        )

    def position_innovation(
        self, m: GpsMeasurement
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Residual, H, R of the position at the fix's epoch (walked back along the velocity),
        and S."""
        # Up to the fix, but never far past the bus: a receiver clock pushed forward must not drag
        # the filter ahead (the clock test sees the push).
        self.advance(min(m.time, self.time + MAX_AHEAD_S))
        self.flush()
        s, cfg = self.s, self.cfg
        lat = self._back_s(m.time)
        v, th = self.speed_mps, s[TH]
        c, sn = math.cos(th), math.sin(th)
        h = np.array([s[X] + s[EX] - lat * v * c, s[Y] + s[EY] - lat * v * sn])
        H = np.zeros((2, N_STATES))
        H[0, X] = H[1, Y] = H[0, EX] = H[1, EY] = 1.0
        H[0, TH], H[1, TH] = lat * v * sn, -lat * v * c
        H[0, LAT], H[1, LAT] = -v * c, -v * sn
        if s[K]:
            H[0, K], H[1, K] = -lat * v / s[K] * c, -lat * v / s[K] * sn
        # The profile's figure, whatever the receiver reports: an HDOP is the spoofer's to write,
        # and may narrow trust (``teaching_noise``) but never widen a gate.
        var = cfg.gps_white_sigma_m**2
        # A speed held since its last sample: the car may have sped up or braked meanwhile.
        along = 0.5 * cfg.accel_sigma_mps2 * self._speed_age(m.time) ** 2
        # ... and a fix stamped off its epoch is where the car was then, along its velocity (the
        # car's speed: nothing the receiver says widens this).
        a2 = along * along + (cfg.gps_time_sigma_s * v) ** 2
        cs = a2 * (c * sn)
        R = np.array([[var + a2 * (c * c), cs], [cs, var + a2 * (sn * sn)]])
        r = np.array([m.x_m, m.y_m]) - h
        return r, H, R, H @ self.P @ H.T + R

    def motion_innovations(self, m: GpsMeasurement) -> list[tuple[str, float, np.ndarray, float]]:
        """(test, residual, H row, R) for the receiver's speed and course, where they mean
        something."""
        s, cfg = self.s, self.cfg
        out: list[tuple[str, float, np.ndarray, float]] = []
        v = self.speed_mps
        if cfg.gps_speed == "doppler" and m.speed_mps is not None:
            H = np.zeros(N_STATES)
            if s[K]:
                H[K] = v / s[K]
            H[B] = H[QZ] = -s[K] * self.v_raw * self._dalong_db
            # The receiver's speed is the car's latency ago: while the car speeds up or brakes,
            # it lags.
            H[LAT] = -self.accel_mps2
            stale = cfg.accel_sigma_mps2 * self._speed_age(m.time)
            out.append(
                (
                    "speed",
                    m.speed_mps - (v - self.accel_mps2 * self._back_s(m.time)),
                    H,
                    cfg.gps_velocity_sigma_mps**2 + stale * stale,
                )
            )
        moving = min(v, m.speed_mps if m.speed_mps is not None else v) > COURSE_MIN_SPEED_MPS
        # A course derived from the bearing between fixes is not a measurement: its positions
        # already are.
        if cfg.gps_course == "doppler" and m.course_deg is not None and moving:
            H = np.zeros(N_STATES)
            H[TH], H[LAT] = 1.0, -self.yaw_rate_rps
            heading = s[TH] - self.yaw_rate_rps * self._back_s(m.time)
            out.append(
                (
                    "course",
                    wrap_pi(course_to_heading_rad(m.course_deg) - heading),
                    H,
                    (cfg.gps_velocity_sigma_mps / v) ** 2,
                )
            )
        return out

    def _speed_age(self, time: float) -> float:
        """How far the held speed's sample is from the epoch it is compared at, either way."""
        return abs(time - self.s[LAT] - self._speed_time) if self._speed_time is not None else 0.0

    def _back_s(self, time: float) -> float:
        """How far the state is ahead of the fix's epoch: the receiver's latency (a state), plus
        any CAN sample already taken after the epoch (a fix stamped by its epoch can be older than
        the bus)."""
        return float(self.s[LAT]) + max(self.time - time, 0.0)

    def update(self, residual: np.ndarray, H: np.ndarray, R: np.ndarray) -> None:
        """The Joseph-form Kalman update, with QZ a consider state (Schmidt): its covariance and
        correlations are carried, its value is never estimated (nominal 0, so the motion terms
        stay cached by reading). The Joseph form is exact for any gain, this one included."""
        S = H @ self.P @ H.T + R
        Kg = np.linalg.solve(S, H @ self.P).T
        Kg[QZ, :] = 0.0
        self.s += Kg @ residual
        self.s[TH] = wrap_pi(self.s[TH])
        I_KH = np.eye(N_STATES) - Kg @ H
        self.P = I_KH @ self.P @ I_KH.T + Kg @ R @ Kg.T
        self._refresh_motion()


def teaching_noise(cfg: EstimatorConfig, hdop: float | None) -> np.ndarray:
    """What a reported HDOP over 1 adds to R for the update only: a poor fix moves the filter less.

    R_update = (sigma * max(HDOP, 1))^2 I, against the test's sigma^2 I."""
    factor = 1.0 if hdop is None else max(hdop, 1.0)  # finite: the engine refuses any other
    return np.eye(2) * cfg.gps_white_sigma_m**2 * (factor * factor - 1.0)


def nis(residual: np.ndarray, S: np.ndarray) -> float:
    """r' S^-1 r; a 2x2 S (a position's) in closed form: (r0^2 d - 2 r0 r1 b + r1^2 a) / det,
    where LAPACK's call costs more than the arithmetic."""
    if S.shape == (2, 2):
        a, b, _, d = S.ravel().tolist()
        r0, r1 = residual.tolist()
        return float((r0 * r0 * d - 2.0 * r0 * r1 * b + r1 * r1 * a) / (a * d - b * b))
    return float(residual @ np.linalg.solve(S, residual))


def log_det(S: np.ndarray) -> float:
    """log det S (S positive definite); a 2x2 one in closed form."""
    if S.shape == (2, 2):
        a, b, _, d = S.ravel().tolist()
        return math.log(a * d - b * b)
    return float(np.linalg.slogdet(S)[1])


def major_sigma(C: np.ndarray) -> float:
    """The 1-sigma along the major axis of a 2x2 covariance: the square root of its larger
    eigenvalue, (a + d) / 2 + sqrt(((a - d) / 2)^2 + b^2)."""
    a, b, _, d = C.ravel().tolist()
    return math.sqrt((a + d) / 2.0 + math.hypot((a - d) / 2.0, b))


def initial_covariance(cfg: EstimatorConfig, heading_sigma_rad: float) -> np.ndarray:
    P = np.zeros((N_STATES, N_STATES))
    P[X, X] = P[Y, Y] = cfg.gps_white_sigma_m**2 + cfg.gps_bias_sigma_m**2
    P[TH, TH] = heading_sigma_rad**2
    P[B, B] = math.radians(cfg.offset_sigma_deg) ** 2
    P[K, K] = cfg.speed_scale_sigma**2
    P[G, G] = cfg.gain_sigma**2
    P[EX, EX] = P[EY, EY] = cfg.gps_bias_sigma_m**2
    P[LAT, LAT] = cfg.gps_latency_sigma_s**2
    # Position and bias start fully correlated: the first fix cannot tell them apart.
    P[X, EX] = P[EX, X] = P[Y, EY] = P[EY, Y] = -(cfg.gps_bias_sigma_m**2)
    return P


def initial_state(x_m: float, y_m: float, heading_rad: float, latency_s: float = 0.0) -> np.ndarray:
    s = np.zeros(N_STATES)
    s[X], s[Y], s[TH], s[K], s[G], s[LAT] = x_m, y_m, heading_rad, 1.0, 1.0, latency_s
    return s


# -- the filter, its start and its long-horizon bank --------------------------------------------

BANK_SPAWN_S = 10.0
BANK_MAX_AGE_S = 60.0
BANK_MIN_AGE_S = 10.0
# Past this heading uncertainty a run's error is an arc, not the line its covariance describes:
# its chi-square no longer means anything, so it is not tested. Nor is it again, but for the noise
# estimate, which scores every run: its heading variance may fall back (a turn and the turn back
# cancel the gain's share), but its position's went through the arc; so it is dropped.
BANK_MAX_HEADING_SIGMA_RAD = math.radians(5.0)
# How far apart, and how close in time, two fixes must be for their bearing to say the heading.
INIT_CHORD_M = 10.0
INIT_CHORD_S = 3.0


@dataclass(frozen=True, slots=True)
class Assessment:
    """One fix against the filter: the tests' innovations and the pose it was tested against."""

    time: float
    x_m: float
    y_m: float
    heading_rad: float
    innovations: dict[str, Innovation]
    looks: dict[str, int]  # how many comparisons a test is the worst of (its gate is corrected)
    # Every run old enough, tested or not: the noise figures are estimated from these too.
    bank: tuple[Innovation, ...] = ()
    # How well the filter itself knows where the car is: the 1-sigma of its position (the major
    # axis) and heading, before this fix. What the car can vouch for when GPS is distrusted.
    position_sigma_m: float = 0.0
    heading_sigma_rad: float = 0.0
    # The position test's own 1-sigma (the major axis of S, the receiver's noise and bias in):
    # an offset of d fails it for sure only when d is past sqrt(gate) times this.
    position_test_sigma_m: float = 0.0


class Estimator:
    """The EKF, started from GPS, plus dead-reckoning runs from anchors up to a minute old.

    Only fixes the detector accepted update it (``accept``); a rejected fix
    leaves it dead-reckoning on CAN with a growing P. The bank's runs are
    copies of the filter taken every ``BANK_SPAWN_S`` after an accepted fix,
    so each one predicts the present from an anchor 10-60 s old: a spoofer
    who pulls the filter along slowly inside its per-fix gate still parts
    from them.

    While an alarm is latched, a probation run (``begin_probation``) is what fixes are tested
    against: a copy of the filter as the alarm found it, which takes the fixes the detector lets
    it learn from (canspoofd.core.estimator.consistency: every test passed, the fix surely within
    30 m of the car). It stays as tight as a trusted filter while GPS agrees with it, so a false
    alarm can be judged for as long as it takes; a fix that fails teaches it nothing, so after a
    jump it only grows, and the detector drops it once it no longer vouches (``end_probation``).
    The filter itself takes no fix meanwhile: it is the reconstruction published in GPS's place.
    A receiver's step moves the probation run and the bank (``step_probation``); a clearing
    adopts the probation run as the filter (``adopt_probation``).
    """

    def __init__(
        self, model: Motion, cfg: EstimatorConfig, *, keep_untested_runs: bool = False
    ) -> None:
        self.model, self.cfg = model, cfg
        # Keep the bank's runs past BANK_MAX_HEADING_SIGMA_RAD to the end of their age, and put
        # them in the assessment: the noise estimate scores them (learn/noise_estimation.py).
        self.keep_untested_runs = keep_untested_runs
        self._filter: DeadReckoner | None = None
        self._probation: DeadReckoner | None = None
        self._bank: list[DeadReckoner] = []
        # CAN inputs no run has taken yet: nothing reads them between fixes, and a batch costs a
        # run one loop (DeadReckoner.follow) where each input alone would cost one each.
        self._backlog: list[CanInput] = []
        self._spawned: list[float] = []
        # When the latest run was spawned, dropped or not: the bank's spawning clock.
        self._last_spawn: float | None = None
        self._first: GpsMeasurement | None = None
        self._pending: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._inputs: tuple[float | None, float | None, float | None, float | None] = (
            None,
            None,
            None,
            None,
        )
        self._learned: tuple[np.ndarray, np.ndarray] | None = None
        self.resolution = ResolutionMeter()

    @property
    def filter(self) -> DeadReckoner | None:
        """The EKF, up to the latest CAN input."""
        self._catch_up()
        return self._filter

    @filter.setter
    def filter(self, run: DeadReckoner | None) -> None:
        self._catch_up()
        self._filter = run

    @property
    def probation(self) -> DeadReckoner | None:
        """The probation run while an alarm is latched, up to the latest CAN input."""
        self._catch_up()
        return self._probation

    @probation.setter
    def probation(self, run: DeadReckoner | None) -> None:
        self._catch_up()
        self._probation = run

    def reset(self) -> None:
        """CAN broke off: the pose is unknown; start again from the next fixes.

        What was learned of the car (offset, scale, gain) is kept: the car did not change while
        its bus was away. The latency is kept too, but as no better known than at the start: it is
        the bus's timing against the receiver's, and a re-created bus (a new socket, a restarted
        gateway or player) may stamp its frames differently.
        """
        if self.filter is not None:
            values = self.filter.s[CALIBRATION].copy()
            cov = self.filter.P[np.ix_(CALIBRATION, CALIBRATION)].copy()
            lat = CALIBRATION.index(LAT)
            cov[lat, :] = cov[:, lat] = 0.0
            cov[lat, lat] = self.cfg.gps_latency_sigma_s**2
            self._learned = (values, cov)
        self.filter, self._bank, self._spawned, self._first, self._pending = (
            None,
            [],
            [],
            None,
            None,
        )
        self._last_spawn = None
        self._backlog = []
        self.probation = None

    def begin_probation(self) -> None:
        """An alarm: fixes are tested against a copy of the filter from here on."""
        if self.filter is not None:
            self.probation = self.filter.copy()
        self._pending = None

    def end_probation(self) -> None:
        """The probation run no longer vouches: fixes are tested against the filter again."""
        self.probation = None
        self._pending = None

    def step_probation(self, dx_m: float, dy_m: float) -> None:
        """The receiver's position stepped by (dx, dy), an offset too small to be a jump the tests
        promise to see: the probation run and the bank's runs move by it, so the fixes after the
        step are judged as fixes of that receiver. The filter (the reconstruction) does not."""
        self._pending = None
        for run in ([] if self.probation is None else [self.probation]) + self.bank:
            run.s[X] += dx_m
            run.s[Y] += dy_m

    def adopt_probation(self) -> None:
        """The alarm cleared: the probation run, which GPS agreed with, is the filter. Its last
        assessed fix is still pending and ``accept`` takes it."""
        if self.probation is not None:
            self.filter, self.probation = self.probation, None

    @property
    def bank(self) -> list[DeadReckoner]:
        """The long-horizon runs, each up to the latest CAN input."""
        self._catch_up()
        return self._bank

    def feed_speed(self, time: float, speed_mps: float) -> None:
        self._inputs = (time, speed_mps, self._inputs[2], self._inputs[3])
        if self._filter is not None:  # the probation run and the bank are the filter's copies
            self._defer((time, SPEED_INPUT, speed_mps, 0.0))

    def feed_steering(self, time: float, steering_wheel_rad: float) -> None:
        self._inputs = (self._inputs[0], self._inputs[1], time, steering_wheel_rad)
        self.resolution.feed(steering_wheel_rad)
        if self._filter is not None:
            self._defer((time, STEERING_INPUT, steering_wheel_rad, self.resolution.sigma_rad))

    def _defer(self, item: CanInput) -> None:
        self._backlog.append(item)
        if len(self._backlog) >= BANK_BACKLOG:
            self._catch_up()

    def _catch_up(self) -> None:
        """Every run takes the CAN inputs deferred since it was last read, in one loop each (the
        same state as one input at a time, to the bit: test_replay_hot_path)."""
        if self._backlog:
            backlog, self._backlog = self._backlog, []
            if self._filter is not None:
                self._filter.follow(backlog)
            if self._probation is not None:
                self._probation.follow(backlog)
            for run in self._bank:
                run.follow(backlog)

    def assess(self, m: GpsMeasurement) -> Assessment | None:
        """Test a fix against the filter and the bank; None while the filter is still starting."""
        if self.filter is None:
            self._try_start(m)
            return None
        if not all(math.isfinite(v) for v in (m.time, m.x_m, m.y_m, m.interval_s)):
            raise ValueError(f"non-finite measurement {m}: the engine refuses such fixes")
        f = self.filter if self.probation is None else self.probation
        r, H, R, S = f.position_innovation(m)
        innovations = {"position": Innovation(nis(r, S), 2, tuple(r), log_det(S))}
        rows, residuals, noise = [H], [r], [R + teaching_noise(self.cfg, m.hdop)]
        for name, res, h, var in f.motion_innovations(m):
            s_var = float(h @ f.P @ h) + var
            innovations[name] = Innovation(res * res / s_var, 1, (res,), math.log(s_var))
            rows.append(h[None, :])
            residuals.append(np.array([res]))
            noise.append(np.array([[var]]))
        bank: list[Innovation] = []
        tested: list[Innovation] = []
        untestable: list[int] = []
        for i, (run, born) in enumerate(zip(self.bank, self._spawned, strict=True)):
            if m.time - born < BANK_MIN_AGE_S:
                continue
            rr, _, _, ss = run.position_innovation(m)
            bank.append(Innovation(nis(rr, ss), 2, tuple(rr), log_det(ss)))
            if run.P[TH, TH] <= BANK_MAX_HEADING_SIGMA_RAD**2:
                tested.append(bank[-1])
            elif not self.keep_untested_runs:
                untestable.append(i)
        for i in reversed(untestable):
            del self._bank[i], self._spawned[i]
        looks_by_test = dict.fromkeys(innovations, 1)
        if tested:
            innovations["horizon"] = max(tested, key=lambda inn: inn.nis)
            looks_by_test["horizon"] = len(tested)
        # Fixes closer than the receiver's correlation time: each teaches only its share.
        share = max(1.0, self.cfg.gps_noise_tau_s / m.interval_s) if m.interval_s > 0.0 else 1.0
        self._pending = (np.concatenate(residuals), np.vstack(rows), _block_diag(noise) * share)
        return Assessment(
            m.time,
            float(f.s[X]),
            float(f.s[Y]),
            float(f.s[TH]),
            innovations,
            looks_by_test,
            tuple(bank),
            position_sigma_m=major_sigma(f.P[:2, :2]),
            heading_sigma_rad=math.sqrt(float(f.P[TH, TH])),
            position_test_sigma_m=major_sigma(S),
        )

    def accept(self, time: float) -> None:
        """The detector trusted the assessed fix: update, and anchor a new bank run when due."""
        if self.filter is None or self._pending is None:
            return
        if self.probation is not None:
            # Not trusted yet: the probation run learns; the filter and the bank do not.
            self.probation.update(*self._pending)
            self._pending = None
            return
        self.filter.update(*self._pending)
        self._pending = None
        keep = [
            (run, born)
            for run, born in zip(self.bank, self._spawned, strict=True)
            if time - born <= BANK_MAX_AGE_S
        ]
        self._bank = [run for run, _ in keep]
        self._spawned = [born for _, born in keep]
        if self._last_spawn is None or time - self._last_spawn >= BANK_SPAWN_S:
            self._bank.append(self.filter.copy())
            self._spawned.append(time)
            self._last_spawn = time

    def reject(self) -> None:
        self._pending = None

    def pose(self, time: float) -> tuple[float, float, float] | None:
        """The reconstruction (receiver bias left out) at ``time``."""
        return None if self.filter is None else self.filter.predicted_at(time)

    def _try_start(self, m: GpsMeasurement) -> None:
        t_speed, v, t_steer, delta = self._inputs
        if v is None or delta is None:
            return
        cfg = self.cfg
        speed_mps = m.speed_mps or 0.0
        if (
            cfg.gps_course == "doppler"
            and m.course_deg is not None
            and speed_mps > COURSE_MIN_SPEED_MPS
        ):
            heading = course_to_heading_rad(m.course_deg)
            sigma = 3.0 * cfg.gps_velocity_sigma_mps / speed_mps
        else:
            # No Doppler course: the bearing between two fixes INIT_CHORD_M apart within
            # INIT_CHORD_S.
            if self._first is None or m.time - self._first.time > INIT_CHORD_S:
                self._first = m
                return
            dx, dy = m.x_m - self._first.x_m, m.y_m - self._first.y_m
            chord = math.hypot(dx, dy)
            if chord < INIT_CHORD_M:
                return
            heading = math.atan2(dy, dx)
            # Two fixes' white noise across the chord (the bias cancels), and 3 deg for a car
            # turning meanwhile.
            sigma = 3.0 * math.sqrt(2.0) * cfg.gps_white_sigma_m / chord + math.radians(3.0)
        P = initial_covariance(cfg, sigma)
        state = initial_state(m.x_m, m.y_m, heading, cfg.gps_latency_s)
        if self._learned is not None:
            state[CALIBRATION], P[np.ix_(CALIBRATION, CALIBRATION)] = self._learned
        # The fix says where the car was a latency ago.
        ahead = state[LAT] * v
        state[X] += ahead * math.cos(heading)
        state[Y] += ahead * math.sin(heading)
        P[QZ, QZ] = self.resolution.sigma_rad**2
        self.filter = DeadReckoner(self.model, cfg, state, P, m.time)
        self.filter.resolution_sigma_rad = self.resolution.sigma_rad
        self.filter.set_speed(t_speed or m.time, v)
        self.filter.set_steering(t_steer or m.time, delta)
        self.filter.time = m.time


def _block_diag(blocks: list[np.ndarray]) -> np.ndarray:
    n = sum(b.shape[0] for b in blocks)
    out = np.zeros((n, n))
    i = 0
    for b in blocks:
        j = i + b.shape[0]
        out[i:j, i:j] = b
        i = j
    return out
