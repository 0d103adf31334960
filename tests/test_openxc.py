"""canspoofd encode-openxc on the real Ford trace: frame and fix counts, values, malformed lines."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
TRACE = SHARED_DATA / "real" / "openxc_ford_dearborn" / "drivingnew.trace"
if not TRACE.exists():
    pytest.skip(
        f"the OpenXC Ford trace is not at {TRACE} (../shared/data exists only in the development "
        "workspace)",
        allow_module_level=True,
    )

from canspoofd.cli import main  # noqa: E402
from canspoofd.core.decode import FrameDecoder  # noqa: E402
from canspoofd.core.nmea import KNOTS_TO_MPS, NmeaParser  # noqa: E402
from canspoofd.errors import NmeaRejected  # noqa: E402
from canspoofd.model.profile import load_profile  # noqa: E402
from canspoofd.model.samples import SpeedSample, SteeringSample  # noqa: E402
from canspoofd.offline.openxc import encode, parse_trace, read_trace  # noqa: E402
from canspoofd.sources.logs import FrameRecord, read_candump, read_nmea_file  # noqa: E402

pytestmark = pytest.mark.realdata
PROFILE = Path(__file__).resolve().parents[1] / "dbc" / "ford_openxc.toml"


def trace_values(name: str) -> list[tuple[float, float]]:
    import json

    out = []
    for line in TRACE.read_text().splitlines():
        stamp, _, body = line.partition(": ")
        record = json.loads(body)
        if record["name"] == name:
            out.append((float(stamp), float(record["value"])))
    return out


@pytest.fixture(scope="module")
def encoded(tmp_path_factory):
    prefix = tmp_path_factory.mktemp("ford") / "ford"
    assert main(["encode-openxc", str(TRACE), "--out", str(prefix), "--profile", str(PROFILE)]) == 0
    return prefix.with_name("ford.log"), prefix.with_name("ford.nmea")


def test_counts(encoded, capsys):
    log, nmea = encoded
    records = list(read_candump(log))
    assert all(isinstance(r, FrameRecord) for r in records)
    speed, steering = trace_values("vehicle_speed"), trace_values("steering_wheel_angle")
    assert (len(speed), len(steering)) == (640, 661)
    assert len(records) == len(speed) + len(steering)
    assert [r.time for r in records] == sorted(r.time for r in records)
    lines = nmea.read_text().splitlines()
    assert len(lines) == 2 * len(trace_values("latitude")) == 410


def test_frames_decode_to_the_trace_values(encoded):
    log, _ = encoded
    decoder = FrameDecoder(load_profile(PROFILE))
    speeds, wheels = [], []
    for record in read_candump(log):
        sample = decoder.decode(record.frame_id, record.data, record.time)
        (speeds if isinstance(sample, SpeedSample) else wheels).append(sample)
    for sample, (t, kph) in zip(speeds, trace_values("vehicle_speed"), strict=True):
        assert sample.time == pytest.approx(t, abs=1e-6)
        assert sample.speed_mps * 3.6 == pytest.approx(kph, abs=0.005 + 1e-9)  # 0.01 km/h steps
    for sample, (t, deg) in zip(wheels, trace_values("steering_wheel_angle"), strict=True):
        assert isinstance(sample, SteeringSample) and sample.time == pytest.approx(t, abs=1e-6)
        # Ford's positive = right; decoded samples are positive left.
        assert -math.degrees(sample.steering_wheel_rad) == pytest.approx(deg, abs=0.05 + 1e-6)
    # Raw sign on the bus: the first reading (-346.99 deg) is stored as a negative raw value.
    first = next(r for r in read_candump(log) if r.frame_id == 0x186)
    assert int.from_bytes(first.data[:2], "little", signed=True) == round(-346.985229 / 0.1)


def test_nmea_matches_the_trace_positions(encoded):
    _, nmea = encoded
    parser = NmeaParser()
    fixes = []
    for record in read_nmea_file(nmea):
        try:
            fix = parser.feed(record.line)
        except NmeaRejected:
            continue
        if fix is not None:
            fixes.append(fix)
    assert not parser.rejected
    lats, lons = trace_values("latitude"), trace_values("longitude")
    assert len(fixes) == len(lats) == 205
    speed = trace_values("vehicle_speed")
    for fix, (t, lat), (_, lon) in zip(fixes, lats, lons, strict=True):
        assert fix.time == pytest.approx(round(t, 2), abs=1e-6)
        assert (fix.lat_deg, fix.lon_deg) == pytest.approx((lat, lon), abs=2e-7)
        nearest = min(speed, key=lambda s: abs(s[0] - t))[1]
        assert fix.speed_mps == pytest.approx(nearest / 3.6, abs=0.006 * KNOTS_TO_MPS)
    moving = [f for f in fixes if f.speed_mps > 5.0]
    assert moving and all(0.0 <= f.course_deg < 360.0 for f in moving)


def test_malformed_lines_are_counted_not_fatal():
    good = TRACE.read_text().splitlines()[:60]
    bad = [
        "garbage",
        "1332794185.5: {not json}",
        '1332794185.6: {"name":"vehicle_speed"}',
        '1332794185.7: {"name":"vehicle_speed","value":"fast"}',
        '1332794185.8: {"name":"latitude","value":0.0}',
        "",
    ]
    trace = parse_trace(good[:30] + bad + good[30:])
    assert trace.malformed == 5
    assert (
        trace.malformed_reasons["not a trace line"] == 1
        and trace.malformed_reasons["bad JSON"] == 1
    )
    reference = parse_trace(good)
    assert trace.speed_kph == reference.speed_kph and trace.fixes == reference.fixes
    drive = encode(trace, load_profile(PROFILE))
    assert len(drive.can_lines) == len(trace.speed_kph) + len(trace.steering_deg)


def test_whole_trace_has_no_malformed_lines():
    trace = read_trace(TRACE)
    assert trace.malformed == 0 and trace.unpaired_positions == 0
    assert trace.ignored["engine_speed"] == 975
