"""PNG plots: the GPS track against the car's reconstruction, and their distance over time."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

from canspoofd.core.engine import TracePoint
from canspoofd.errors import CanspoofdError
from canspoofd.model.events import Event, SpoofingCleared, SpoofingDetected

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

GPS_LABEL = "GPS fixes: where the receiver said the car was"
CAR_LABEL = "the car's reconstruction: dead reckoning on CAN speed and steering"
START_LABEL = "start"
ARROW_LABEL = "direction of travel"
# Arrows along each track, evenly spaced by distance travelled.
ARROWS_PER_TRACK = 6
# Where an alarm's label may sit, its centre from the marker in points, nearest first: each label
# takes the first place where it covers no other label and no alarm marker.
LABEL_PLACES_PT = tuple(
    (round(r * dx), round(r * dy))
    for r in (1.0, 2.0, 3.0)
    for dx, dy in ((0, 22), (0, -22), (62, 0), (-62, 0), (62, 22), (-62, 22), (62, -22), (-62, -22))
)


def plot_track(
    trace: Sequence[TracePoint],
    events: Sequence[Event],
    out: Path,
    *,
    title: str,
    threshold_m: float | None = None,
    attack_start: float | None = None,
    start_time: float | None = None,
) -> Path:
    """The map (both tracks, start, direction, alarms) and the distance over time, as a PNG."""
    fig = track_figure(
        trace,
        events,
        title=title,
        threshold_m=threshold_m,
        attack_start=attack_start,
        start_time=start_time,
    )
    return _save(fig, out, laid_out=True)


def track_figure(
    trace: Sequence[TracePoint],
    events: Sequence[Event],
    *,
    title: str,
    threshold_m: float | None = None,
    attack_start: float | None = None,
    start_time: float | None = None,
) -> Figure:
    plt = _pyplot()
    if not trace:
        raise CanspoofdError("nothing to plot: no fix was tested against the reconstruction")
    t0 = trace[0].time if start_time is None else start_time
    fig: Figure
    fig, (ax_map, ax_dist) = plt.subplots(
        1, 2, figsize=(13, 7), gridspec_kw={"width_ratios": [1.1, 1]}
    )
    gps = np.array([(p.gps_x_m, p.gps_y_m) for p in trace])
    car = np.array([(p.rec_x_m, p.rec_y_m) for p in trace])
    ax_map.plot(gps[:, 0], gps[:, 1], ".", ms=2.5, color="tab:red", label=GPS_LABEL)
    ax_map.plot(car[:, 0], car[:, 1], "-", lw=1.5, color="tab:blue", label=CAR_LABEL)
    for track, color in ((gps, "tab:red"), (car, "tab:blue")):
        _direction_arrows(ax_map, track, color)
    # The arrows are annotations, which a legend does not list: this empty line is their key.
    ax_map.plot([], [], marker=">", ls="", color="dimgray", ms=7, label=ARROW_LABEL)
    ax_map.plot(
        *car[0], marker="*", ms=16, color="tab:green", mec="black", ls="", label=START_LABEL
    )
    ax_map.annotate("GPS", gps[-1], xytext=(6, -10), textcoords="offset points", color="tab:red")
    ax_map.annotate("car", car[-1], xytext=(6, 4), textcoords="offset points", color="tab:blue")
    alarms = _alarms(trace, events)
    for event, point in alarms:
        detected = isinstance(event, SpoofingDetected)
        name, color = ("spoofing detected", "black") if detected else ("spoofing cleared", "green")
        ax_map.plot(
            [point.gps_x_m, point.rec_x_m], [point.gps_y_m, point.rec_y_m], ":", color=color, lw=1
        )
        ax_map.plot(
            point.gps_x_m,
            point.gps_y_m,
            "x" if detected else "+",
            color=color,
            ms=10,
            mew=2,
            label=f"{name}: GPS",
        )
        ax_map.plot(
            point.rec_x_m,
            point.rec_y_m,
            "o" if detected else "s",
            mfc="none",
            color=color,
            ms=10,
            label=f"{name}: car",
        )
    ax_map.set_aspect("equal", adjustable="datalim")
    ax_map.set_xlabel("east [m]")
    ax_map.set_ylabel("north [m]")
    _legend(ax_map, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2)
    ax_map.grid(alpha=0.3)

    ax_dist.plot(
        [p.time - t0 for p in trace],
        [p.distance_m for p in trace],
        lw=1,
        color="tab:purple",
        label="distance between GPS and the car's reconstruction",
    )
    if threshold_m is not None and threshold_m != float("inf"):
        ax_dist.axhline(
            threshold_m, color="tab:orange", ls="--", label=f"threshold {threshold_m:g} m"
        )
    if attack_start is not None:
        ax_dist.axvline(attack_start - t0, color="tab:red", ls=":", label="attack starts")
    for n, (event, _) in enumerate(alarms, 1):
        detected = isinstance(event, SpoofingDetected)
        color = "black" if detected else "green"
        ax_dist.axvline(
            event.time - t0,
            color=color,
            ls="-" if detected else "--",
            lw=1,
            label="spoofing detected" if detected else "spoofing cleared",
        )
        ax_dist.annotate(
            str(n),
            (event.time - t0, 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(0, 4),
            textcoords="offset points",
            ha="center",
            fontsize=8,
            color=color,
        )
    ax_dist.set_xlabel("time since the drive started [s]")
    ax_dist.set_ylabel("distance [m]")
    top = max(p.distance_m for p in trace)
    ax_dist.set_ylim(0, max(top * 1.05, (threshold_m or 0) * 1.5, 1.0))
    ax_dist.grid(alpha=0.3)
    _legend(ax_dist, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2)
    fig.suptitle(title)
    fig.tight_layout()
    _label_alarms(fig, ax_map, alarms, t0)
    return fig


def _alarms(
    trace: Sequence[TracePoint], events: Sequence[Event]
) -> list[tuple[SpoofingDetected | SpoofingCleared, TracePoint]]:
    """Each detection and clearing with the tested fix it was raised on, in time order."""
    by_time = {p.time: p for p in trace}
    return [
        (e, by_time[e.time])
        for e in sorted(events, key=lambda e: e.time)
        if isinstance(e, (SpoofingDetected, SpoofingCleared)) and e.time in by_time
    ]


def _label_alarms(
    fig: Figure,
    ax: Axes,
    alarms: Sequence[tuple[SpoofingDetected | SpoofingCleared, TracePoint]],
    t0: float,
) -> None:
    """Number and time each alarm beside its car marker, no label over another or a marker.

    Placed on the laid-out figure, in display space, so that the check is what the PNG shows.
    """
    from matplotlib.text import Text
    from matplotlib.transforms import Bbox

    fig.canvas.draw()  # fixes the map's limits (equal aspect) and so where each marker is
    px_per_pt = fig.dpi / 72.0
    taken = [
        Bbox.from_bounds(x - 6 * px_per_pt, y - 6 * px_per_pt, 12 * px_per_pt, 12 * px_per_pt)
        for _, p in alarms
        for x, y in ax.transData.transform([(p.gps_x_m, p.gps_y_m), (p.rec_x_m, p.rec_y_m)])
    ]
    for n, (event, point) in enumerate(alarms, 1):
        detected = isinstance(event, SpoofingDetected)
        color = "black" if detected else "green"
        label = ax.annotate(
            f"{n} {'detected' if detected else 'cleared'} +{event.time - t0:.0f} s",
            (point.rec_x_m, point.rec_y_m),
            xytext=LABEL_PLACES_PT[0],
            textcoords="offset points",
            ha="center",
            va="center",
            fontsize=8,
            color=color,
            bbox={"boxstyle": "round", "fc": "white", "ec": color, "alpha": 0.9},
            arrowprops={"arrowstyle": "-", "color": color, "lw": 0.8},
        )
        for place in LABEL_PLACES_PT:
            label.xyann = place
            box = Text.get_window_extent(label).expanded(1.15, 1.4)
            if not any(box.overlaps(other) for other in taken):
                break
        taken.append(box)


def _direction_arrows(ax: Axes, track: np.ndarray, color: str) -> None:
    """Arrows at even steps of distance along ``track``, each pointing the way it was driven."""
    if len(track) < 3:
        return
    along = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(track, axis=0).T))))
    if along[-1] <= 0.0:
        return
    for k in range(1, ARROWS_PER_TRACK + 1):
        i = int(np.searchsorted(along, along[-1] * k / (ARROWS_PER_TRACK + 1)))
        # The arrow spans 1 % of the track: long enough for its direction to be the track's.
        j = int(np.searchsorted(along, along[i] + along[-1] * 0.01))
        j = min(j, len(track) - 1)
        if j > i:
            ax.annotate(
                "",
                xy=(float(track[j, 0]), float(track[j, 1])),
                xytext=(float(track[i, 0]), float(track[i, 1])),
                arrowprops={"arrowstyle": "-|>", "color": color, "lw": 1.5, "mutation_scale": 16},
            )


def _legend(ax: Axes, **kw: Any) -> None:
    """A legend with each label once (every alarm plots its markers under the same label)."""
    handles, labels = ax.get_legend_handles_labels()
    unique = dict(zip(labels, handles, strict=True))
    ax.legend(unique.values(), unique.keys(), fontsize=8, **kw)


def _pyplot() -> ModuleType:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise CanspoofdError("plots need matplotlib: pip install 'canspoofd[plot]'") from None
    return plt


def _save(fig: Figure, out: Path, *, laid_out: bool = False) -> Path:
    if not laid_out:
        fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return out


def plot_delay_vs_drift(runs: Sequence[dict[str, Any]], out: Path) -> Path:
    """The matrix's drift runs: median detection delay (and how many were seen) per drift rate."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 5))
    drifts = [r for r in runs if r["attack"] == "drift"]
    pairs = list(dict.fromkeys((r["method"], r["detector"]) for r in drifts))
    for method, detector in pairs:
        mine = [r for r in drifts if r["method"] == method and r["detector"] == detector]
        rates = sorted({float(r["label"].split()[1]) for r in mine})
        xs, ys, notes = [], [], []
        for rate in rates:
            these = [r for r in mine if float(r["label"].split()[1]) == rate]
            delays = sorted(r["delay_s"] for r in these if r["detected"])
            if delays:
                xs.append(rate)
                ys.append(float(np.median(delays)))
                notes.append(f"{len(delays)}/{len(these)}")
        (line,) = ax.plot(xs, ys, "o-", label=f"{method}, {detector}")
        for x, y, note in zip(xs, ys, notes, strict=True):
            ax.annotate(
                note,
                (x, y),
                textcoords="offset points",
                xytext=(4, 4),
                fontsize=7,
                color=line.get_color(),
            )
    ax.set_xscale("log")
    ax.set_xlabel("drift rate [m/s]")
    ax.set_ylabel("median detection delay [s] (detected / runs)")
    ax.set_title("detection delay against drift rate; a rate with no detection has no point")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    return _save(fig, out)


def plot_error_vs_outage(
    open_loop: Sequence[dict[str, Any]], fallback: Sequence[dict[str, Any]], out: Path
) -> Path:
    """Open-loop error by horizon (median, p95) and the dropout fallbacks', by outage length."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 5))
    for method in dict.fromkeys(r["method"] for r in open_loop):
        horizons = sorted({r["horizon_s"] for r in open_loop if r["method"] == method})
        errors = [
            [r["error_m"] for r in open_loop if r["method"] == method and r["horizon_s"] == h]
            for h in horizons
        ]
        (line,) = ax.plot(
            horizons, [np.median(e) for e in errors], "o-", label=f"open loop, {method}: median"
        )
        ax.plot(
            horizons,
            [np.percentile(e, 95) for e in errors],
            "--",
            color=line.get_color(),
            label=f"open loop, {method}: p95",
        )
        done = [r for r in fallback if r["method"] == method and r["error_m"] is not None]
        ax.plot(
            [r["outage_s"] for r in done],
            [r["error_m"] for r in done],
            "x",
            color=line.get_color(),
            label=f"dropout fallback, {method}",
        )
    ax.set_xlabel("time without GPS [s]")
    ax.set_ylabel("distance to the truth [m]")
    ax.set_title("reconstruction error against outage length")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, out)
