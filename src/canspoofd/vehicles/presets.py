"""``--vehicle PLATFORM``: a VehicleProfile from opendbc's DBC and CarSpecs.

opendbc (the optional ``opendbc`` extra) gives each supported platform its
CarSpecs (``wheelbase`` in m, ``steerRatio``) and its powertrain DBC
(``config.dbc_dict``). Which of that DBC's messages carry the vehicle speed and
the steering-wheel angle, and the angle's sign, is what ``MAPPINGS`` says, per
DBC: read from opendbc's ``car/<brand>/carstate.py`` (``vEgoRaw``,
``steeringAngleDeg``, which is positive to the left). Where carstate averages
four wheel speeds, a vehicle-speed signal of the same DBC is used if it has
one, else the rear-left wheel: a profile sums signals but cannot average them,
and one rear wheel reads the axle's speed times (1 -+ track / 2R) in a turn of
radius R (4 % at R = 20 m for a 1.6 m track).

A preset is a spec sheet: ``calibrated`` is empty, so the estimator starts
from the wide spec-sheet priors (model/profile.py ``priors``). With
``--profile`` as well, the file's keys override the preset's one by one (the
file wins; a speed or steering table naming a ``message`` replaces the
preset's table whole, whose other signals belong to its own message).

cantools cannot read every opendbc DBC whole (comments without a signal name,
29-bit ids on standard frames), and some are generated at import time; so the
preset's DBC is the two mapped messages cut out of opendbc's text, written once
to a cache directory (``$CACHE_DIRECTORY``, systemd's, else
``$XDG_CACHE_HOME/canspoofd`` or ``~/.cache/canspoofd``; the temporary
directory if none is writable).
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from canspoofd.errors import DbcError, ProfileError
from canspoofd.model.profile import VehicleProfile, parse_profile

INSTALL_HINT = "pip install 'canspoofd[opendbc]'"
Positive = Literal["left", "right"]


@dataclass(frozen=True, slots=True)
class SignalMap:
    message: str
    signal: str
    unit: str  # the DBC's unit, one of model/profile.py's SPEED_UNITS_TO_MPS / ANGLE_UNITS_TO_RAD
    add: tuple[str, ...] = ()
    positive: Positive = "left"
    sign: str | None = None


@dataclass(frozen=True, slots=True)
class Mapping:
    brand: str
    speed: SignalMap
    steering: SignalMap


def _speed(message: str, signal: str, unit: str = "km/h") -> SignalMap:
    return SignalMap(message, signal, unit)


def _angle(message: str, signal: str, **kw: Any) -> SignalMap:
    return SignalMap(message, signal, "deg", **kw)


_TOYOTA = Mapping(
    "toyota",
    _speed("SPEED", "SPEED"),
    # carstate: STEER_ANGLE + STEER_FRACTION (1.5 deg coarse, 0.1 deg fine).
    _angle("STEER_ANGLE_SENSOR", "STEER_ANGLE", add=("STEER_FRACTION",)),
)
_HONDA = Mapping(
    "honda",
    _speed("ENGINE_DATA", "XMISSION_SPEED"),  # carstate's vEgoRaw, blended with the wheels
    _angle("STEERING_SENSORS", "STEER_ANGLE"),  # the DBC's factor -0.1 makes left positive
)
_VW_MQB = Mapping(
    "volkswagen",
    _speed("ESP_21", "ESP_v_Signal"),
    _angle("LWI_01", "LWI_Lenkradwinkel", sign="LWI_VZ_Lenkradwinkel"),  # sign-magnitude
)
_SUBARU = Mapping(
    "subaru",
    _speed("Brake_Pedal", "Speed"),
    _angle("Steering_Torque", "Steering_Angle"),
)
# Subaru platforms with SubaruFlags.LKAS_ANGLE: Steering_Torque's angle reads zero (carstate).
_SUBARU_LKAS_ANGLE = Mapping("subaru", _SUBARU.speed, _angle("Steering_2", "Steering_Angle"))

# By the platform's powertrain DBC (opendbc's dbc_dict name).
MAPPINGS: dict[str, Mapping] = {
    **dict.fromkeys(
        (
            "toyota_nodsu_pt_generated",
            "toyota_new_mc_pt_generated",
            "toyota_tnga_k_pt_generated",
            "toyota_secoc_pt_generated",
        ),
        _TOYOTA,
    ),
    **dict.fromkeys(
        (
            "acura_ilx_2016_can_generated",
            "acura_rdx_2018_can_generated",
            "acura_rdx_2020_can_generated",
            "honda_bosch_radarless_generated",
            "honda_civic_hatchback_ex_2017_can_generated",
            "honda_civic_touring_2016_can_generated",
            "honda_common_canfd_generated",
            "honda_crv_touring_2016_can_generated",
            "honda_e_advance_2020_can_generated",
            "honda_insight_ex_2019_can_generated",
            "honda_odyssey_exl_2018_generated",
            "honda_odyssey_twn_2018_generated",
        ),
        _HONDA,
    ),
    "hyundai_kia_generic": Mapping(
        "hyundai", _speed("WHL_SPD11", "WHL_SPD_RL"), _angle("SAS11", "SAS_Angle")
    ),
    "hyundai_canfd_generated": Mapping(
        "hyundai",
        _speed("WHEEL_SPEEDS", "WHL_SpdRLVal"),
        _angle("STEERING_SENSORS", "STEERING_ANGLE"),
    ),
    "vw_mqb": _VW_MQB,
    "vw_pq": Mapping(
        "volkswagen",
        _speed("Bremse_1", "BR1_Rad_kmh"),
        _angle("Lenkhilfe_3", "LH3_BLW", sign="LH3_BLWSign"),
    ),
    "ford_lincoln_base_pt": Mapping(
        "ford",
        _speed("BrakeSysFeatures", "Veh_V_ActlBrk"),
        _angle("SteeringPinion_Data", "StePinComp_An_Est"),
    ),
    "gm_global_a_powertrain_generated": Mapping(
        "gm",
        _speed("EBCMWheelSpdRear", "RLWheelSpd"),
        _angle("PSCMSteeringAngle", "SteeringWheelAngle"),
    ),
    **dict.fromkeys(
        ("nissan_x_trail_2017_generated", "nissan_leaf_2018_generated"),
        Mapping(
            "nissan",
            _speed("WHEEL_SPEEDS_REAR", "WHEEL_SPEED_RL"),
            _angle("STEER_ANGLE_SENSOR", "STEER_ANGLE"),  # the DBC's factor -0.1: left positive
        ),
    ),
    "mazda_2017": Mapping("mazda", _speed("ENGINE_DATA", "SPEED"), _angle("STEER", "STEER_ANGLE")),
    **dict.fromkeys(
        (
            "subaru_global_2017_generated",
            "subaru_global_2020_hybrid_generated",
            "subaru_forester_2017_generated",
            "subaru_outback_2015_generated",
            "subaru_outback_2019_generated",
        ),
        _SUBARU,
    ),
    "tesla_model3_party": Mapping(
        "tesla",
        _speed("DI_speed", "DI_vehicleSpeed"),
        # carstate: steeringAngleDeg = -EPAS3S_internalSAS, so a positive reading turns right.
        _angle("EPAS3S_sysStatus", "EPAS3S_internalSAS", positive="right"),
    ),
}
SUBARU_LKAS_ANGLE_FLAG = 64  # opendbc.car.subaru.values.SubaruFlags.LKAS_ANGLE


@dataclass(frozen=True, slots=True)
class Preset:
    platform: str
    brand: str
    wheelbase_m: float
    steering_ratio: float
    dbc: str  # opendbc's name of the powertrain DBC
    mapping: Mapping


def _platforms() -> dict[str, Any]:
    try:
        from opendbc.car.values import PLATFORMS  # type: ignore[import-untyped]
    except ImportError:
        raise ProfileError(
            f"--vehicle needs opendbc, which is not installed: {INSTALL_HINT}"
        ) from None
    return dict(PLATFORMS)


def _preset(name: str, platform: Any) -> Preset | None:
    dbcs = {getattr(bus, "value", bus): dbc for bus, dbc in platform.config.dbc_dict.items()}
    dbc = dbcs.get("pt") or dbcs.get("party")
    mapping = MAPPINGS.get(dbc) if dbc else None
    if dbc is None or mapping is None:
        return None
    if mapping is _SUBARU and int(platform.config.flags) & SUBARU_LKAS_ANGLE_FLAG:
        mapping = _SUBARU_LKAS_ANGLE
    specs = platform.config.specs
    return Preset(
        name, mapping.brand, float(specs.wheelbase), float(specs.steerRatio), dbc, mapping
    )


def presets() -> list[Preset]:
    """Every opendbc platform whose powertrain DBC has a mapping, by name."""
    found = (_preset(name, p) for name, p in sorted(_platforms().items()))
    return [p for p in found if p is not None]


def find_preset(platform: str) -> Preset:
    platforms = _platforms()
    key = platform.upper()
    preset = _preset(key, platforms[key]) if key in platforms else None
    if preset is None:
        import difflib

        names = [p.platform for p in presets()]
        close = difflib.get_close_matches(key, names, n=3)
        hint = f"did you mean {', '.join(close)}?" if close else "canspoofd vehicles lists them"
        raise ProfileError(f"--vehicle {platform}: no preset for this platform ({hint})")
    return preset


def opendbc_text(dbc: str) -> str:
    """A DBC's text as opendbc ships it: a file under opendbc/dbc, or generated at import."""
    from opendbc import DBC_PATH, get_generated_dbcs  # type: ignore[import-untyped]

    generated = get_generated_dbcs().get(dbc)
    if generated is not None:
        return str(generated)
    try:
        return (Path(DBC_PATH) / f"{dbc}.dbc").read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise DbcError(f"opendbc has no DBC {dbc} ({exc.strerror}): {INSTALL_HINT}") from None


_MESSAGE = re.compile(r"^BO_ +\d+ +(\w+) *:")


def extract_messages(text: str, names: tuple[str, ...]) -> str:
    """A DBC holding only the BO_ blocks (the message line and its SG_ lines) of ``names``."""
    blocks: dict[str, list[str]] = {}
    current: list[str] | None = None
    for line in text.splitlines():
        match = _MESSAGE.match(line)
        if match is not None:
            current = [line] if match.group(1) in names and match.group(1) not in blocks else None
            if current is not None:
                blocks[match.group(1)] = current
        elif current is not None and line.strip().startswith("SG_"):
            current.append(line)
        elif current is not None and line.strip():
            current = None
    missing = [n for n in names if n not in blocks]
    if missing:
        raise DbcError(f"the DBC has no message {', '.join(missing)}")
    body = "\n\n".join("\n".join(blocks[n]) for n in names)
    return f'VERSION ""\n\nNS_ :\n\nBS_:\n\nBU_: XXX\n\n{body}\n'


def _cache_dirs() -> list[Path]:
    dirs = []
    if systemd := os.environ.get("CACHE_DIRECTORY", "").split(":")[0]:
        dirs.append(Path(systemd))
    xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    dirs.append(Path(xdg) / "canspoofd")
    dirs.append(Path(tempfile.gettempdir()) / f"canspoofd-{os.getuid()}")
    return dirs


def dbc_file(preset: Preset) -> Path:
    """The preset's two messages as a DBC file (content-addressed, written once)."""
    names = tuple(dict.fromkeys((preset.mapping.speed.message, preset.mapping.steering.message)))
    try:
        content = extract_messages(opendbc_text(preset.dbc), names)
    except DbcError as exc:
        raise DbcError(f"--vehicle {preset.platform}: opendbc's {preset.dbc}: {exc}") from None
    digest = hashlib.sha256(content.encode()).hexdigest()[:12]
    name = f"{preset.dbc}.{digest}.dbc"
    errors = []
    for folder in _cache_dirs():
        path = folder / "opendbc" / name
        try:
            if path.is_file() and path.read_text() == content:
                return path
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(content)
            os.replace(tmp, path)
            return path
        except OSError as exc:
            errors.append(f"{folder}: {exc.strerror}")
    raise DbcError(
        f"--vehicle {preset.platform}: cannot write its DBC ({'; '.join(errors)}): "
        "set CACHE_DIRECTORY or XDG_CACHE_HOME to a writable directory"
    )


def _signal_table(spec: SignalMap) -> dict[str, Any]:
    table: dict[str, Any] = {"message": spec.message, "signal": spec.signal, "unit": spec.unit}
    if spec.add:
        table["add"] = list(spec.add)
    if spec.sign is not None:
        table["sign"] = spec.sign
    return table


def preset_table(preset: Preset, dbc_path: Path) -> dict[str, Any]:
    """The preset as a profile's TOML tables (what parse_profile reads)."""
    steering = _signal_table(preset.mapping.steering)
    steering["positive"] = preset.mapping.steering.positive
    return {
        "vehicle": {
            "name": f"{preset.platform} (opendbc preset)",
            "wheelbase_m": preset.wheelbase_m,
            "steering_ratio": preset.steering_ratio,
            "calibrated": False,
        },
        # The cut-out messages are opendbc's, which cantools reads only leniently.
        "can": {
            "dbc": str(dbc_path),
            "strict": False,
            "speed": _signal_table(preset.mapping.speed),
            "steering": steering,
        },
    }


def merge(preset: dict[str, Any], profile: dict[str, Any]) -> dict[str, Any]:
    """The profile's keys over the preset's, table by table; a signal table that names a
    message replaces the preset's whole."""
    out = dict(preset)
    for key, value in profile.items():
        base = out.get(key)
        if isinstance(value, dict) and isinstance(base, dict) and "message" not in value:
            out[key] = merge(base, value)
        else:
            out[key] = value
    return out


def vehicle_profile(platform: str, profile_path: str | Path | None = None) -> VehicleProfile:
    """The preset's profile, with ``profile_path``'s keys (if any) overriding it."""
    preset = find_preset(platform)
    raw = preset_table(preset, dbc_file(preset))
    base_dir, source = Path.cwd(), None
    if profile_path is not None:
        source = Path(profile_path)
        base_dir = source.parent
        try:
            overlay = tomllib.loads(source.read_text())
        except FileNotFoundError:
            raise ProfileError(f"profile {source} does not exist") from None
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise ProfileError(f"cannot read profile {source}: {exc}") from None
        raw = merge(raw, overlay)
    return parse_profile(raw, base_dir=base_dir, source=source)
