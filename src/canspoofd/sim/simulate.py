"""Synthetic drives: a candump -L log, an NMEA file and the ground truth, from one seed.

The jobs, each in its module: ``roads`` lays out the route, ``driver`` drives
the car along it (the truth), ``can_traffic`` puts the truth on the bus,
``attacks`` changes what the receiver computes and ``receiver`` adds its noise
and prints NMEA; ``files`` writes the drive. Each job draws from its own
stream of one ``SeedSequence``, so the same arguments give byte-identical files.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from canspoofd.core.decode import load_dbc
from canspoofd.core.kinematics import KinematicModel
from canspoofd.model.geo import LocalFrame
from canspoofd.model.profile import VehicleProfile
from canspoofd.offline.candump import CanFrame
from canspoofd.sim.attacks import AttackWindow, attack_window, reported_epochs
from canspoofd.sim.can_traffic import can_frames
from canspoofd.sim.config import (
    ATTACKS,
    DEFAULT_ORIGIN,
    DEFAULT_START_TIME,
    AttackSpec,
    LoggerGap,
    SimConfig,
    reproduce_command,
)
from canspoofd.sim.driver import Truth, drive
from canspoofd.sim.files import write_drive
from canspoofd.sim.receiver import GpsTrack, epochs, receive
from canspoofd.sim.roads import SCENARIOS, Route, build_route

__all__ = [
    "ATTACKS",
    "DEFAULT_ORIGIN",
    "DEFAULT_START_TIME",
    "SCENARIOS",
    "AttackSpec",
    "LoggerGap",
    "SimConfig",
    "SimulatedDrive",
    "StageProgress",
    "reproduce_command",
    "simulate",
    "write_drive",
]

# Told each stage's name ("encoding CAN frames") and the seconds of the drive it has done: 0 as
# it starts, the duration as it ends, and each simulated second between for the driving.
StageProgress = Callable[[str, float], None]
# The route is longer than the car can drive in the time: top speed times duration, plus a margin.
TOP_SPEED_MPS = {"urban": 15.0, "highway": 30.0}
ROUTE_MARGIN_M = 300.0


@dataclass(frozen=True)
class SimulatedDrive:
    config: SimConfig
    profile: VehicleProfile
    route: Route
    truth: Truth
    frame: LocalFrame
    frames: tuple[CanFrame, ...]
    gps: GpsTrack
    attack: AttackWindow | None

    @property
    def true_steering_ratio(self) -> float:
        return self.config.true_steering_ratio or self.profile.steering_ratio


def simulate(
    cfg: SimConfig, profile: VehicleProfile, *, progress: StageProgress | None = None
) -> SimulatedDrive:
    cfg.validate()
    say = progress or (lambda _stage, _done_s: None)
    route_rng, drive_rng, can_rng, gps_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(cfg.seed).spawn(4)
    )
    length_m = cfg.duration_s * TOP_SPEED_MPS[cfg.scenario] + ROUTE_MARGIN_M
    route = build_route(cfg.scenario, route_rng, length_m)
    ratio = cfg.true_steering_ratio or profile.steering_ratio
    model = KinematicModel(profile.wheelbase_m, ratio, math.radians(cfg.true_steering_offset_deg))
    driving = f"driving a {route.s_m[-1] / 1000.0:.1f} km {cfg.scenario} route"
    truth = drive(route, model, cfg.duration_s, drive_rng, on_time=lambda t: say(driving, t))
    say(driving, cfg.duration_s)
    frame = LocalFrame(cfg.origin_lat_deg, cfg.origin_lon_deg)
    window = attack_window(cfg.attack, truth, route, cfg.duration_s)
    say("encoding CAN frames", 0.0)
    db = load_dbc(profile.dbc_path, strict=profile.dbc_strict)
    frames = can_frames(
        truth,
        profile,
        db,
        can_rng,
        duration_s=cfg.duration_s,
        start_us=round(cfg.start_time * 1e6),
        speed_scale_error=cfg.speed_scale_error,
        sensor_noise_scale=cfg.sensor_noise_scale,
    )
    if cfg.logger_gaps:
        frames = [f for f in frames if cfg.logged(f.time_us / 1e6 - cfg.start_time)]
    say("encoding CAN frames", cfg.duration_s)
    say("GPS epochs", 0.0)
    t = epochs(cfg.start_time, cfg.duration_s, cfg.gps_rate_hz)
    gps = receive(
        reported_epochs(t, truth, cfg.attack, window),
        frame,
        gps_rng,
        start_time=cfg.start_time,
        rate_hz=cfg.gps_rate_hz,
        noise_scale=cfg.gps_noise_scale,
        update_hz=cfg.gps_update_hz,
        position_only=cfg.gps_position_only,
        logged=np.array([cfg.logged(float(ti)) for ti in t]) if cfg.logger_gaps else None,
    )
    say("GPS epochs", cfg.duration_s)
    return SimulatedDrive(cfg, profile, route, truth, frame, tuple(frames), gps, window)
