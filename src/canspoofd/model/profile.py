"""The vehicle profile: a TOML file validated into frozen dataclasses.

Every key is documented in docs/design.md ("The vehicle profile, every key");
a key the loader does not know is an error. Paths inside the profile are
relative to the profile file.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, get_args

from canspoofd.errors import ProfileError

DEFAULT_PROFILE_PATH = Path("/etc/canspoofd/profile.toml")

SPEED_UNITS_TO_MPS = {"km/h": 1 / 3.6, "m/s": 1.0, "mph": 0.44704}
ANGLE_UNITS_TO_RAD = {"deg": math.pi / 180.0, "rad": 1.0}


@dataclass(frozen=True, slots=True)
class SignalSpec:
    message: str
    signal: str
    unit: str
    # Further signals of the same message added to the value (a coarse and a fine part).
    add: tuple[str, ...] = ()
    # Steering only: the way a positive reading turns the car.
    positive: str = "left"
    # Steering only, sign-magnitude buses (VW MQB's LWI_VZ_Lenkradwinkel): a one-bit signal of the
    # same message; where it is 1 the reading's sign flips.
    sign: str | None = None

    @property
    def scale(self) -> float:
        """Factor from the signal's unit to SI (m/s or rad), sign included."""
        if self.unit in SPEED_UNITS_TO_MPS:
            return SPEED_UNITS_TO_MPS[self.unit]
        sign = 1.0 if self.positive == "left" else -1.0
        return sign * ANGLE_UNITS_TO_RAD[self.unit]

    @property
    def signals(self) -> tuple[str, ...]:
        """The signals summed into the reading (the sign signal is not among them)."""
        return (self.signal, *self.add)


@dataclass(frozen=True, slots=True)
class Reconstruction:
    """How the dead-reckoned track is kept aligned to trusted GPS (docs/design.md: re-anchoring).

    The horizon a fix is predicted over is about anchor_lag_s + align_window_s / 2.
    Open-loop error on the urban Ford trace grows to the 15 m threshold within
    about 10 s (bench/lag_sweep.py), so 3 s + 6 s keeps it inside.
    """

    anchor_lag_s: float = 3.0
    align_window_s: float = 6.0
    min_align_travel_m: float = 15.0
    gps_timeout_s: float = 3.0
    max_can_gap_s: float = 0.5
    # CAN silent this long: the pose is unknown, so fixes go untested and the track is re-anchored
    # (during an alarm, once the reconstruction no longer vouches: docs/design.md).
    can_timeout_s: float = 2.0


GPS_MOTION_SOURCES = ("doppler", "derived", "none")
# The car's figures a calibration measures; a profile lists those it was calibrated for.
CalibratedFigure = Literal["steering_ratio", "steering_offset_deg", "speed_scale"]
CALIBRATED_FIGURES: tuple[CalibratedFigure, ...] = get_args(CalibratedFigure)


@dataclass(frozen=True, slots=True)
class EstimatorConfig:
    """The noise the estimator assumes (docs/design.md: the estimator), by source.

    Receiver: a u-blox-class single-frequency receiver under open sky, as
    the simulator's (a bias wandering over tens of seconds plus white
    noise; Doppler velocity to about 0.1 m/s). ``gps_speed``/``gps_course``
    say where the receiver's speed and course come from: its Doppler
    velocity, the bearing between fixes (``derived``), or nowhere usable
    (``none``: e.g. a speed copied from the car). Calibration priors: how
    wrong a shipped profile typically is (steering offset, ratio as a
    curvature gain, tyre rolling radius). Model: the kinematic model's error
    in turns and a slip term per metre.
    """

    gps_white_sigma_m: float = 0.4
    gps_bias_sigma_m: float = 1.2
    gps_bias_tau_s: float = 45.0
    gps_velocity_sigma_mps: float = 0.1
    gps_latency_s: float = 0.0
    # ... and how well that is known (NMEA leaves a receiver 0.05-0.15 s after its epoch).
    gps_latency_sigma_s: float = 0.1
    # A receiver's output is its navigation filter's: errors stay correlated about this long, so
    # fixes closer together carry less than one fix's worth of news each.
    gps_noise_tau_s: float = 1.0
    # How far a fix's time stamp strays from the receiver's epoch (1-sigma): a receiver's own UTC
    # is its epoch (0); a logger's receive stamps jitter and step by tenths of a second, which at
    # the car's speed is metres along the track. ``calibrate`` measures it (learn/stamp_noise.py).
    gps_time_sigma_s: float = 0.0
    # How long the filter's own innovations stay correlated on real drives, beyond the receiver's
    # (what calibration leaves unexplained: a steering signal's resolution, the model's error in a
    # long bend). The windowed tests' gates hold their rate under it (docs/design.md: correlated
    # innovations). bench/innovation_correlation.py measures it on clean drives, from the NIS
    # autocorrelation at 2-6 s: 1.6-1.9 s on the three IDF drives, whose NIS average 2.2-2.8 (2 is
    # consistent); 5.2 s on the RAV4, whose NIS average 0.02, far from any gate.
    innovation_tau_s: float = 2.0
    gps_speed: str = "doppler"
    gps_course: str = "doppler"
    # Priors of a calibrated figure: what is left after `canspoofd calibrate` ...
    offset_sigma_deg: float = 1.5
    gain_sigma: float = 0.05
    speed_scale_sigma: float = 0.03
    # ... and of one from a spec sheet (docs/design.md: uncalibrated priors, measured on the real
    # drives).
    uncalibrated_offset_sigma_deg: float = 2.5
    uncalibrated_gain_sigma: float = 0.25
    uncalibrated_speed_scale_sigma: float = 0.05
    yaw_model_rel: float = 0.05
    yaw_model_tau_s: float = 1.0
    slip_m2_per_m: float = 0.01
    steering_sigma_deg: float = 0.1
    speed_sigma_mps: float = 0.05
    # How fast a held speed goes stale when CAN is late: a car's acceleration or braking in
    # normal driving.
    accel_sigma_mps2: float = 2.0
    # A wheel speed has no sign: from a standstill until it passes this speed the car may be
    # reversing (a parking manoeuvre, walking pace to 10 km/h), and the dead reckoning may be going
    # the wrong way. On the IDF drives the car reverses at 1-2 m/s. 0 for a bus whose speed is
    # signed.
    reverse_max_mps: float = 3.0
    offset_walk_rad2_per_s: float = 3e-8
    scale_walk_per_s: float = 1e-8
    gain_walk_per_s: float = 1e-8

    def __post_init__(self) -> None:
        for key in ("gps_speed", "gps_course"):
            if getattr(self, key) not in GPS_MOTION_SOURCES:
                raise ValueError(
                    f"[estimator] {key} must be one of {', '.join(GPS_MOTION_SOURCES)}, "
                    f"got {getattr(self, key)!r}"
                )
        if self.gps_speed == "derived":
            raise ValueError("[estimator] gps_speed may be 'doppler' or 'none'")


@dataclass(frozen=True, slots=True)
class PaperDetectorConfig:
    """The paper's rule: distance over ``threshold_m`` for ``consecutive`` fixes in a row."""

    threshold_m: float = 15.0
    consecutive_kinematic: int = 10
    consecutive_regression: int = 1
    # Consecutive fixes back under the threshold before GPS is trusted again.
    clear_consecutive: int = 10


@dataclass(frozen=True, slots=True)
class VehicleProfile:
    name: str
    wheelbase_m: float
    steering_ratio: float
    dbc_path: Path
    speed: SignalSpec
    steering: SignalSpec
    dbc_strict: bool = True
    steering_offset_deg: float = 0.0
    speed_scale: float = 1.0
    # Method II: curvature (1/m) = sum(c[k] * delta**k), delta the corrected wheel angle in rad.
    regression_coeffs: tuple[float, ...] = ()
    reconstruction: Reconstruction = field(default_factory=Reconstruction)
    paper: PaperDetectorConfig = field(default_factory=PaperDetectorConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    source_path: Path | None = None
    # The figures a calibration measured; a profile that does not say is a spec sheet's (safe).
    calibrated: frozenset[CalibratedFigure] = frozenset()

    @property
    def steering_offset_rad(self) -> float:
        return math.radians(self.steering_offset_deg)

    @property
    def priors(self) -> EstimatorConfig:
        """The estimator's figures with each calibration prior the one this profile earns: a
        calibrated figure's, or a spec sheet's where the profile was not calibrated for it."""
        cfg = self.estimator
        return replace(
            cfg,
            offset_sigma_deg=cfg.offset_sigma_deg
            if "steering_offset_deg" in self.calibrated
            else cfg.uncalibrated_offset_sigma_deg,
            gain_sigma=cfg.gain_sigma
            if "steering_ratio" in self.calibrated
            else cfg.uncalibrated_gain_sigma,
            speed_scale_sigma=cfg.speed_scale_sigma
            if "speed_scale" in self.calibrated
            else cfg.uncalibrated_speed_scale_sigma,
        )

    def with_calibration(
        self,
        *,
        steering_ratio: float,
        steering_offset_deg: float,
        regression_coeffs: tuple[float, ...],
    ) -> VehicleProfile:
        return replace(
            self,
            steering_ratio=steering_ratio,
            steering_offset_deg=steering_offset_deg,
            regression_coeffs=tuple(regression_coeffs),
        )


def _field_names(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


_SIGNAL_KEYS = ("message", "signal", "unit", "add")
# Every key a profile may hold, by table ("" is the top level): any other key is a ProfileError, so
# that a typo (wheelbase for wheelbase_m) cannot silently leave a default in force.
PROFILE_KEYS: dict[str, tuple[str, ...]] = {
    "": ("vehicle", "can", "regression", "reconstruction", "detector", "estimator"),
    "vehicle": (
        "name",
        "wheelbase_m",
        "steering_ratio",
        "steering_offset_deg",
        "speed_scale",
        "calibrated",
    ),
    "can": ("dbc", "strict", "speed", "steering"),
    "can.speed": _SIGNAL_KEYS,
    "can.steering": (*_SIGNAL_KEYS, "positive", "sign"),
    "regression": ("curvature_coeffs",),
    "reconstruction": _field_names(Reconstruction),
    "detector": ("paper",),
    "detector.paper": _field_names(PaperDetectorConfig),
    "estimator": _field_names(EstimatorConfig),
}


def load_profile(path: str | Path) -> VehicleProfile:
    """Read and validate a profile; every failure is a ProfileError naming the key."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ProfileError(
            f"profile {path} does not exist: pass --profile PATH "
            f"(examples in dbc/) or install one at {DEFAULT_PROFILE_PATH}"
        ) from None
    except OSError as exc:
        raise ProfileError(f"cannot read profile {path}: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ProfileError(f"profile {path} is not UTF-8 text: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"profile {path} is not valid TOML: {exc}") from None
    return parse_profile(raw, base_dir=path.parent, source=path)


def parse_profile(
    raw: dict[str, Any], *, base_dir: Path, source: Path | None = None
) -> VehicleProfile:
    where = str(source) if source else "profile"
    unknown = _unknown_keys(raw)
    if unknown:
        raise ProfileError(f"{where}: " + "; ".join(unknown))
    vehicle = _table(raw, "vehicle", where)
    can = _table(raw, "can", where)
    dbc = _get(can, "dbc", str, f"{where}: [can]")
    rec_raw = _optional_table(raw, "reconstruction", where)
    paper_raw = _optional_table(
        _optional_table(raw, "detector", where), "paper", f"{where}: [detector]"
    )
    regression = _optional_table(raw, "regression", where)
    estimator_raw = _optional_table(raw, "estimator", where)
    try:
        # A name (gps_speed, gps_course) stays a string; every other figure is a float.
        estimator: dict[str, Any] = {
            k: (v if isinstance(v, str) else float(v)) for k, v in estimator_raw.items()
        }
        profile = VehicleProfile(
            name=_get(vehicle, "name", str, f"{where}: [vehicle]"),
            wheelbase_m=_positive(
                _get(vehicle, "wheelbase_m", (int, float), f"{where}: [vehicle]"),
                "vehicle.wheelbase_m",
                where,
            ),
            steering_ratio=_positive(
                _get(vehicle, "steering_ratio", (int, float), f"{where}: [vehicle]"),
                "vehicle.steering_ratio",
                where,
            ),
            steering_offset_deg=float(vehicle.get("steering_offset_deg", 0.0)),
            speed_scale=_positive(
                float(vehicle.get("speed_scale", 1.0)), "vehicle.speed_scale", where
            ),
            dbc_path=(base_dir / dbc).resolve(),
            dbc_strict=bool(can.get("strict", True)),
            speed=_signal(
                _table(can, "speed", f"{where}: [can]"), "can.speed", where, SPEED_UNITS_TO_MPS
            ),
            steering=_signal(
                _table(can, "steering", f"{where}: [can]"),
                "can.steering",
                where,
                ANGLE_UNITS_TO_RAD,
            ),
            regression_coeffs=tuple(float(c) for c in regression.get("curvature_coeffs", ())),
            reconstruction=Reconstruction(**{k: float(v) for k, v in rec_raw.items()}),
            paper=PaperDetectorConfig(**paper_raw),
            estimator=EstimatorConfig(**estimator),
            source_path=source,
            calibrated=_calibrated(vehicle.get("calibrated", False), where),
        )
    except (TypeError, ValueError, OverflowError) as exc:  # a bad value in [estimator] ...
        raise ProfileError(f"{where}: {exc}") from None
    _require_finite(profile, where)
    return profile


def _unknown_keys(raw: dict[str, Any], table: str = "") -> list[str]:
    """One line per key not in PROFILE_KEYS: the key, its table and the closest valid key."""
    known = PROFILE_KEYS[table]
    out: list[str] = []
    for key, value in raw.items():
        path = f"{table}.{key}" if table else str(key)
        if key not in known:
            close = difflib.get_close_matches(str(key), known, n=1)
            hint = f"did you mean '{close[0]}'?" if close else f"it may hold {', '.join(known)}"
            out.append(
                f"unknown key '{key}' in {f'[{table}]' if table else 'the top level'} ({hint})"
            )
        elif path in PROFILE_KEYS and isinstance(value, dict):
            out += _unknown_keys(value, path)
    return out


def _optional_table(raw: dict[str, Any], key: str, where: str) -> dict[str, Any]:
    value = raw.get(key, {})
    if not isinstance(value, dict):
        raise ProfileError(f"{where}: [{key}] must be a table, got {value!r}")
    return value


def _require_finite(value: Any, where: str, path: str = "") -> None:
    """TOML has nan and inf: no figure of a profile may be either (the core takes finite input)."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ProfileError(f"{where}: {path} must be a finite number, got {value}")
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            _require_finite(getattr(value, f.name), where, f"{path}.{f.name}" if path else f.name)
    elif isinstance(value, tuple):
        for i, item in enumerate(value):
            _require_finite(item, where, f"{path}[{i}]")


def _calibrated(value: Any, where: str) -> frozenset[CalibratedFigure]:
    """``calibrated = true`` (every figure), ``false``, or the list of figures calibrated."""
    if value is True:
        return frozenset(CALIBRATED_FIGURES)
    if value is False:
        return frozenset()
    if isinstance(value, list):
        figures: set[CalibratedFigure] = set()
        for item in value:
            if item not in CALIBRATED_FIGURES:
                raise ProfileError(
                    f"{where}: [vehicle] calibrated lists {item!r}; it may list "
                    f"{', '.join(CALIBRATED_FIGURES)}"
                )
            figures.add(item)
        return frozenset(figures)
    raise ProfileError(
        f"{where}: [vehicle] calibrated must be true, false or a list of figures, got {value!r}"
    )


def render_calibrated(calibrated: frozenset[CalibratedFigure]) -> str:
    if calibrated == frozenset(CALIBRATED_FIGURES):
        return "true"
    if not calibrated:
        return "false"
    return "[" + ", ".join(f'"{f}"' for f in CALIBRATED_FIGURES if f in calibrated) + "]"


def _table(raw: dict[str, Any], key: str, where: str) -> dict[str, Any]:
    value = raw.get(key)
    if not isinstance(value, dict):
        raise ProfileError(f"{where}: missing table [{key}]")
    return value


def _get(table: dict[str, Any], key: str, kind: Any, where: str) -> Any:
    if key not in table:
        raise ProfileError(f"{where}: missing key '{key}'")
    value = table[key]
    if not isinstance(value, kind) or isinstance(value, bool):
        raise ProfileError(f"{where}: key '{key}' has the wrong type ({value!r})")
    return value


def _positive(value: float, key: str, where: str) -> float:
    if not value > 0:
        raise ProfileError(f"{where}: {key} must be positive, got {value}")
    return float(value)


def _signal(table: dict[str, Any], key: str, where: str, units: dict[str, float]) -> SignalSpec:
    unit = _get(table, "unit", str, f"{where}: [{key}]")
    if unit not in units:
        raise ProfileError(f"{where}: [{key}] unit '{unit}' is not one of {', '.join(units)}")
    positive = table.get("positive", "left")
    if positive not in ("left", "right"):
        raise ProfileError(f"{where}: [{key}] positive must be 'left' or 'right', got '{positive}'")
    sign = table.get("sign")
    if sign is not None and not isinstance(sign, str):
        raise ProfileError(f"{where}: [{key}] sign must name a signal, got {sign!r}")
    return SignalSpec(
        message=_get(table, "message", str, f"{where}: [{key}]"),
        signal=_get(table, "signal", str, f"{where}: [{key}]"),
        unit=unit,
        add=tuple(table.get("add", ())),
        positive=positive,
        sign=sign,
    )


def render_profile(profile: VehicleProfile, *, relative_to: Path) -> str:
    """The profile as TOML, the DBC path made relative to the file being written."""
    import os

    dbc = os.path.relpath(profile.dbc_path, relative_to)

    def sig(spec: SignalSpec, steering: bool) -> str:
        lines = [
            f'message = "{spec.message}"',
            f'signal = "{spec.signal}"',
            f'unit = "{spec.unit}"',
        ]
        if spec.add:
            lines.append("add = [" + ", ".join(f'"{s}"' for s in spec.add) + "]")
        if spec.sign is not None:
            lines.append(f'sign = "{spec.sign}"')
        if steering:
            lines.append(f'positive = "{spec.positive}"')
        return "\n".join(lines)

    rec, paper = profile.reconstruction, profile.paper
    coeffs = ", ".join(repr(c) for c in profile.regression_coeffs)
    return f"""[vehicle]
name = "{profile.name}"
wheelbase_m = {profile.wheelbase_m!r}
steering_ratio = {profile.steering_ratio!r}
steering_offset_deg = {profile.steering_offset_deg!r}
speed_scale = {profile.speed_scale!r}
calibrated = {render_calibrated(profile.calibrated)}

[can]
dbc = "{dbc}"
strict = {str(profile.dbc_strict).lower()}

[can.speed]
{sig(profile.speed, False)}

[can.steering]
{sig(profile.steering, True)}

[regression]
curvature_coeffs = [{coeffs}]

[reconstruction]
anchor_lag_s = {rec.anchor_lag_s!r}
align_window_s = {rec.align_window_s!r}
min_align_travel_m = {rec.min_align_travel_m!r}
gps_timeout_s = {rec.gps_timeout_s!r}
max_can_gap_s = {rec.max_can_gap_s!r}
can_timeout_s = {rec.can_timeout_s!r}

[detector.paper]
threshold_m = {paper.threshold_m!r}
consecutive_kinematic = {paper.consecutive_kinematic!r}
consecutive_regression = {paper.consecutive_regression!r}
clear_consecutive = {paper.clear_consecutive!r}
""" + _render_estimator(profile.estimator)


def _render_estimator(cfg: EstimatorConfig) -> str:
    """Only what differs from the defaults, so a calibrated profile keeps its receiver's figures."""
    from dataclasses import fields

    changed = [
        (f.name, getattr(cfg, f.name)) for f in fields(cfg) if getattr(cfg, f.name) != f.default
    ]
    if not changed:
        return ""
    return "\n[estimator]\n" + "".join(
        f"{k} = {v!r}\n" if not isinstance(v, str) else f'{k} = "{v}"\n' for k, v in changed
    )
