"""The demo's plot: which line is which, where the drive starts and goes, alarms kept apart.

The figure's artists are checked, not its pixels.
"""

from __future__ import annotations

import itertools

import pytest

pytest.importorskip("matplotlib")

from matplotlib.text import Annotation, Text

from canspoofd.core.engine import TracePoint
from canspoofd.evaluation.plot import (
    ARROW_LABEL,
    ARROWS_PER_TRACK,
    CAR_LABEL,
    GPS_LABEL,
    START_LABEL,
    plot_track,
    track_figure,
)
from canspoofd.model.events import SpoofingCleared, SpoofingDetected

T0 = 1767225600.0


def _trace() -> list[TracePoint]:
    """Driving east at 10 m/s for 100 s; from 40 s on, GPS walks north off the road."""
    points = []
    for i in range(500):
        t = i * 0.2
        north = max(0.0, t - 40.0) * 0.5
        points.append(TracePoint(T0 + t, 10 * t, north, 10 * t, 0.0, north, "trusted"))
    return points


def _events(trace: list[TracePoint]) -> list:
    # Two detections and a clearing a few metres apart: their markers and labels crowd together.
    at = {round(p.time - T0, 1): p for p in trace}
    return [
        SpoofingDetected(time=at[50.0].time, distance_m=5.0, test="position"),
        SpoofingCleared(time=at[50.6].time, distance_m=5.3),
        SpoofingDetected(time=at[51.0].time, distance_m=5.5, test="course"),
    ]


def test_the_map_names_both_tracks_the_start_and_the_way_travelled():
    trace = _trace()
    fig = track_figure(trace, _events(trace), title="t", threshold_m=15.0)
    ax_map, ax_dist = fig.axes
    legend = [t.get_text() for t in ax_map.get_legend().get_texts()]
    assert legend[:4] == [GPS_LABEL, CAR_LABEL, ARROW_LABEL, START_LABEL]
    assert {"spoofing detected: GPS", "spoofing detected: car", "spoofing cleared: GPS"} <= set(
        legend
    )
    (start,) = [line for line in ax_map.get_lines() if line.get_label() == START_LABEL]
    assert (start.get_xdata()[0], start.get_ydata()[0]) == (0.0, 0.0)
    arrows = [
        a for a in ax_map.texts if isinstance(a, Annotation) and a.arrow_patch and not a.get_text()
    ]
    assert len(arrows) == 2 * ARROWS_PER_TRACK
    assert all(a.xy[0] > a.xyann[0] for a in arrows)  # every arrow points east, as the car went
    ends = {a.get_text() for a in ax_map.texts if a.get_text() in ("GPS", "car")}
    assert ends == {"GPS", "car"}
    distance = [t.get_text() for t in ax_dist.get_legend().get_texts()]
    assert "spoofing detected" in distance and "spoofing cleared" in distance


def test_alarms_close_together_keep_their_labels_apart():
    trace = _trace()
    fig = track_figure(trace, _events(trace), title="t")
    ax_map = fig.axes[0]
    labels = [a for a in ax_map.texts if a.get_text()[:1].isdigit()]
    assert [a.get_text() for a in labels] == [
        "1 detected +50 s",
        "2 cleared +51 s",
        "3 detected +51 s",
    ]
    renderer = fig.canvas.get_renderer()
    boxes = [Text.get_window_extent(a, renderer) for a in labels]
    assert not any(a.overlaps(b) for a, b in itertools.combinations(boxes, 2))
    # The same numbers mark the alarms' times in the distance panel.
    assert [t.get_text() for t in fig.axes[1].texts] == ["1", "2", "3"]


def test_plot_track_writes_a_png(tmp_path):
    trace = _trace()
    out = plot_track(trace, _events(trace), tmp_path / "sub" / "p.png", title="t")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
