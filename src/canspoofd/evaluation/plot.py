"""PNG plots: the GPS track against the reconstruction, and their distance over time."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from canspoofd.core.engine import TracePoint
from canspoofd.errors import CanspoofdError
from canspoofd.model.events import Event, SpoofingCleared, SpoofingDetected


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
    plt = _pyplot()
    if not trace:
        raise CanspoofdError("nothing to plot: no fix was tested against the reconstruction")
    t0 = trace[0].time if start_time is None else start_time
    fig, (ax_map, ax_dist) = plt.subplots(
        1, 2, figsize=(13, 5.5), gridspec_kw={"width_ratios": [1.1, 1]}
    )
    ax_map.plot(
        [p.gps_x_m for p in trace],
        [p.gps_y_m for p in trace],
        ".",
        ms=2.5,
        color="tab:red",
        label="GPS fixes",
    )
    ax_map.plot(
        [p.rec_x_m for p in trace],
        [p.rec_y_m for p in trace],
        "-",
        lw=1.5,
        color="tab:blue",
        label="reconstruction (CAN dead reckoning)",
    )
    by_time = {p.time: p for p in trace}
    for event in events:
        point = by_time.get(event.time)
        if isinstance(event, SpoofingDetected) and point:
            ax_map.plot(
                point.gps_x_m, point.gps_y_m, "x", color="black", ms=10, mew=2, label="alarm: GPS"
            )
            ax_map.plot(
                point.rec_x_m,
                point.rec_y_m,
                "o",
                mfc="none",
                color="black",
                ms=10,
                label="alarm: car",
            )
    ax_map.set_aspect("equal", adjustable="datalim")
    ax_map.set_xlabel("east [m]")
    ax_map.set_ylabel("north [m]")
    handles, labels = ax_map.get_legend_handles_labels()
    unique = dict(zip(labels, handles))
    ax_map.legend(unique.values(), unique.keys(), loc="best", fontsize=8)
    ax_map.grid(alpha=0.3)

    ax_dist.plot(
        [p.time - t0 for p in trace],
        [p.distance_m for p in trace],
        lw=1,
        color="tab:purple",
        label="GPS - reconstruction distance",
    )
    if threshold_m is not None and threshold_m != float("inf"):
        ax_dist.axhline(
            threshold_m, color="tab:orange", ls="--", label=f"threshold {threshold_m:g} m"
        )
    if attack_start is not None:
        ax_dist.axvline(attack_start - t0, color="tab:red", ls=":", label="attack starts")
    for event in events:
        if isinstance(event, SpoofingDetected):
            ax_dist.axvline(event.time - t0, color="black", ls="-", lw=1, label="spoofing detected")
        elif isinstance(event, SpoofingCleared):
            ax_dist.axvline(event.time - t0, color="tab:green", ls="-", lw=1, label="cleared")
    ax_dist.set_xlabel("time since the drive started [s]")
    ax_dist.set_ylabel("distance [m]")
    top = max(p.distance_m for p in trace)
    ax_dist.set_ylim(0, max(top * 1.05, (threshold_m or 0) * 1.5, 1.0))
    ax_dist.grid(alpha=0.3)
    handles, labels = ax_dist.get_legend_handles_labels()
    unique = dict(zip(labels, handles))
    ax_dist.legend(unique.values(), unique.keys(), loc="upper left", fontsize=8)
    fig.suptitle(title)
    return _save(fig, out)


def _pyplot():  # type: ignore[no-untyped-def]
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise CanspoofdError("plots need matplotlib: pip install 'canspoofd[plot]'") from None
    return plt


def _save(fig, out: Path) -> Path:  # type: ignore[no-untyped-def]
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return out


def plot_delay_vs_drift(runs: Sequence[dict], out: Path) -> Path:
    """The scenario matrix's drift runs: median detection delay (and how many were seen) per drift rate."""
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
        for x, y, note in zip(xs, ys, notes):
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


def plot_error_vs_outage(open_loop: Sequence[dict], fallback: Sequence[dict], out: Path) -> Path:
    """Open-loop error at each horizon (median, p95) and the dropout fallback errors, against outage length."""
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
