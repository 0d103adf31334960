"""What a synthetic drive is made of: the scenario, the true car, the receiver and the attack."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, get_args

from canspoofd.sim.roads import SCENARIOS, RoadKind

DEFAULT_START_TIME = 1767225600.0  # 2026-01-01T00:00:00Z
# Dearborn, Michigan: where the paper's Ford (and the OpenXC trace) drove.
DEFAULT_ORIGIN = (42.3000, -83.2300)
AttackKind = Literal["none", "turn", "jump", "drift", "freeze", "delay", "push", "dropout"]
ATTACKS: tuple[AttackKind, ...] = get_args(AttackKind)


@dataclass(frozen=True, slots=True)
class AttackSpec:
    """What the spoofer does to the GPS. ``start_s`` counts from the drive start.

    ``duration_s`` None lasts to the end of the drive; for ``dropout`` the
    window is ``dropout_s`` long unless ``duration_s`` is given. ``delay_s`` is
    the time shift of both ``delay`` (the truth that long ago) and ``push``
    (a time push: the truth that long ahead, where the car will be).
    """

    kind: AttackKind = "none"
    start_s: float = 60.0
    duration_s: float | None = None
    jump_m: float = 50.0
    drift_mps: float = 1.0
    delay_s: float = 3.0
    dropout_s: float = 30.0

    def params(self) -> dict[str, Any]:
        common: dict[str, Any] = {
            "attack_start_s": self.start_s,
            "attack_duration_s": self.duration_s,
        }
        extra: dict[str, dict[str, Any]] = {
            "jump": {"jump_m": self.jump_m, "direction": "left of the true heading at onset"},
            "drift": {
                "drift_mps": self.drift_mps,
                "direction": "left of the true heading at onset",
            },
            "delay": {"delay_s": self.delay_s},
            "push": {"push_s": self.delay_s},
            "dropout": {"dropout_s": self.dropout_s},
            "freeze": {"reports": "the last pre-attack fix repeated, speed 0"},
            "turn": {"mirror": "true future track mirrored about the road line at the first turn"},
        }
        return {**common, **extra.get(self.kind, {})}


# The receiver rates a simulated drive may have: its output (epochs printed), and its solution.
MIN_GPS_RATE_HZ, MAX_GPS_RATE_HZ = 1.0, 20.0


@dataclass(frozen=True, slots=True)
class LoggerGap:
    """The logger records nothing (no frame, no sentence) from ``start_s`` for ``duration_s``,
    while the car drives on: the gaps of a fleet logger's recordings."""

    start_s: float
    duration_s: float

    def covers(self, time_s: float) -> bool:
        return self.start_s <= time_s < self.start_s + self.duration_s


@dataclass(frozen=True, slots=True)
class SimConfig:
    scenario: RoadKind = "urban"
    duration_s: float = 180.0
    seed: int = 1
    gps_rate_hz: float = 5.0
    # How often the receiver computes a new position (None: every epoch); between updates it
    # prints the last one again with the epoch's time, as a 10 Hz output of a 1 Hz engine does.
    gps_update_hz: float | None = None
    # The receiver reports position only: RMC speed and course fields empty.
    gps_position_only: bool = False
    logger_gaps: tuple[LoggerGap, ...] = ()
    start_time: float = DEFAULT_START_TIME
    origin_lat_deg: float = DEFAULT_ORIGIN[0]
    origin_lon_deg: float = DEFAULT_ORIGIN[1]
    # None: the profile's ratio (the car is exactly what the profile claims).
    true_steering_ratio: float | None = None
    true_steering_offset_deg: float = 0.0
    # CAN speed = true speed * (1 + error): a worn tyre or a wrong wheel size.
    speed_scale_error: float = 0.0
    gps_noise_scale: float = 1.0
    sensor_noise_scale: float = 1.0
    interface: str = "vcan0"
    attack: AttackSpec = field(default_factory=AttackSpec)

    def logged(self, time_s: float) -> bool:
        """Whether the logger recorded at ``time_s`` (from the drive start): outside every gap."""
        return not any(gap.covers(time_s) for gap in self.logger_gaps)

    def validate(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ValueError(
                f"scenario must be one of {', '.join(SCENARIOS)}, got {self.scenario!r}"
            )
        if self.attack.kind not in ATTACKS:
            raise ValueError(
                f"attack must be one of {', '.join(ATTACKS)}, got {self.attack.kind!r}"
            )
        lo, hi = MIN_GPS_RATE_HZ, MAX_GPS_RATE_HZ
        if not lo <= self.gps_rate_hz <= hi:
            raise ValueError(f"--gps-rate must be within {lo:g}-{hi:g} Hz, got {self.gps_rate_hz}")
        if self.gps_update_hz is not None and not lo <= self.gps_update_hz <= self.gps_rate_hz:
            raise ValueError(
                f"--gps-update-rate must be within {lo:g} Hz and --gps-rate "
                f"({self.gps_rate_hz:g} Hz), got {self.gps_update_hz}"
            )
        for gap in self.logger_gaps:
            if not (gap.duration_s > 0.0 and 0.0 <= gap.start_s < self.duration_s):
                raise ValueError(
                    f"--logger-gap {gap.start_s:g},{gap.duration_s:g}: the gap must start inside "
                    f"the {self.duration_s:g} s drive and last more than 0 s"
                )
        if not self.duration_s >= 5.0:
            raise ValueError(f"--duration must be at least 5 s, got {self.duration_s}")
        if self.attack.kind != "none" and not 0.0 <= self.attack.start_s < self.duration_s:
            raise ValueError(
                f"--attack-start {self.attack.start_s} s is not inside the "
                f"{self.duration_s} s drive"
            )
        if self.true_steering_ratio is not None and not self.true_steering_ratio > 0:
            raise ValueError("--true-steering-ratio must be positive")
        if not self.speed_scale_error > -1.0:
            raise ValueError("--speed-scale-error must be above -1")


def reproduce_command(cfg: SimConfig, *, profile_path: str, out: str) -> list[str]:
    """Every option spelled out, so a later change of default cannot change the drive."""
    a = cfg.attack
    cmd = [
        "canspoofd",
        "simulate",
        "--out",
        out,
        "--profile",
        profile_path,
        "--scenario",
        cfg.scenario,
        "--duration",
        f"{cfg.duration_s:g}",
        "--seed",
        str(cfg.seed),
        "--gps-rate",
        f"{cfg.gps_rate_hz:g}",
        # Spelled out only when set: off, they change nothing, and the bundled drives' recorded
        # commands stay byte-identical.
        *(["--gps-update-rate", repr(cfg.gps_update_hz)] if cfg.gps_update_hz else []),
        *(["--gps-position-only"] if cfg.gps_position_only else []),
        *(
            arg
            for gap in cfg.logger_gaps
            for arg in ("--logger-gap", f"{gap.start_s!r},{gap.duration_s!r}")
        ),
        "--start-time",
        repr(cfg.start_time),
        "--origin",
        f"{cfg.origin_lat_deg!r},{cfg.origin_lon_deg!r}",
        *(
            ["--true-steering-ratio", repr(cfg.true_steering_ratio)]
            if cfg.true_steering_ratio
            else []
        ),
        "--true-steering-offset-deg",
        repr(cfg.true_steering_offset_deg),
        "--speed-scale-error",
        repr(cfg.speed_scale_error),
        "--gps-noise-scale",
        repr(cfg.gps_noise_scale),
        "--sensor-noise-scale",
        repr(cfg.sensor_noise_scale),
        "--interface",
        cfg.interface,
        "--attack",
        a.kind,
    ]
    if a.kind != "none":
        cmd += ["--attack-start", repr(a.start_s)]
        if a.duration_s is not None:
            cmd += ["--attack-duration", repr(a.duration_s)]
        param = {
            "jump": ("--jump-m", a.jump_m),
            "drift": ("--drift-mps", a.drift_mps),
            "delay": ("--delay-s", a.delay_s),
            "push": ("--delay-s", a.delay_s),
            "dropout": ("--dropout-s", a.dropout_s),
        }.get(a.kind)
        if param:
            cmd += [param[0], repr(param[1])]
    return cmd
