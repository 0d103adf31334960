"""canspoofd replay: a CAN log and an NMEA file through the live pipeline's core."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

from structlog.typing import FilteringBoundLogger

from canspoofd.commands.common import (
    add_core_options,
    add_fleet_options,
    make_engine,
    mqtt_config_from_args,
    open_output,
    vehicle_id_from_args,
)
from canspoofd.commands.progress import Progress, log_stream, on_terminal
from canspoofd.live.daemon import engine_gauges, engine_info
from canspoofd.log import RejectLogger, configure, get_logger
from canspoofd.model.events import GpsOffset, Summary
from canspoofd.model.profile import VehicleProfile
from canspoofd.offline.gps_offset import estimate_gps_offset_from_logs
from canspoofd.offline.replay import replay
from canspoofd.sinks.metrics import MetricsTextfile, Reading, StateTracker, render
from canspoofd.sinks.mqtt import MqttPublisher, MqttThread
from canspoofd.sources.logs import candump_span

# Exit status of a replay that ran but had nothing to test: no GPS fix, or no speed or steering.
NOTHING_TESTED = 1
# Summary counts under a source's prefix that are not rejections of an input.
NOT_REJECTIONS = frozenset(
    {"nmea_sentences", "gps_lost", "can_clock_steps", "can_gaps", "can_outages"}
)
# Records between two moves of the progress bar (a frame, a sentence, or a run of frames set aside
# unparsed): five to ten a second at replay speed; tqdm draws at most every 0.1 s whatever it is
# told.
PROGRESS_EVERY = 5_000


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = sub.add_parser(
        "replay",
        help="replay a candump log and an NMEA file",
        description="Run a recorded drive through the detector, as fast as the CPU allows. "
        f"Exits {NOTHING_TESTED} when the drive had nothing to test (no GPS fix, or no speed or "
        "steering sample from the CAN log).",
    )
    parser.add_argument(
        "--can",
        required=True,
        help="CAN log: candump -L .log (or .log.gz), or any python-can format",
    )
    parser.add_argument("--gps", required=True, help="NMEA file (RMC + GGA)")
    add_core_options(parser)
    parser.add_argument(
        "--gps-offset",
        type=parse_gps_offset,
        default=None,
        metavar="auto|SECONDS",
        help="the GPS log's clock less the CAN log's, for logs stamped by two clocks: fixes are "
        "moved by minus this onto the CAN clock. Negative where GPS runs ahead of the wheels "
        "(shows a brake before CAN does). 'auto' estimates it from the drive's speeds (a second "
        "decoding pass), robust to an attack on a minority of the drive; a step of the offset "
        "mid-drive is still an alarm. Default 0: the logs as stamped",
    )
    parser.add_argument(
        "--events", default="-", help="where to write JSON-lines events ('-' = stdout)"
    )
    parser.add_argument(
        "--quiet",
        action="store_true",
        help="no progress bar (drawn only on a terminal) or per-input warnings on stderr",
    )
    add_fleet_options(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    configure(json=False, stream=log_stream(sys.stderr))
    log = get_logger("replay")
    # Fleet outputs before the replay: a bad URL or auth file costs no replay time.
    mqtt_config = mqtt_config_from_args(args)
    metrics = MetricsTextfile(Path(args.metrics_file)) if args.metrics_file else None
    engine = make_engine(
        args,
        mode="replay",
        on_reject=None if args.quiet else RejectLogger(log, quiet=("can_unknown_id",)),
    )
    gps_offset = _gps_offset(args.gps_offset, engine.profile, args.can, args.gps)
    if gps_offset is not None and not args.quiet:
        log.info("gps_offset", **_offset_line(gps_offset))
    counts: dict[str, int] = {}
    mqtt = MqttThread(MqttPublisher(mqtt_config)) if mqtt_config is not None else None
    state = StateTracker()
    if mqtt is not None:
        mqtt.start()
    try:
        with open_output(args.events) as out, _drive_bar(args.can, quiet=args.quiet) as bar:
            for event in replay(
                engine,
                args.can,
                args.gps,
                progress=bar.at,
                progress_every=PROGRESS_EVERY,
                gps_offset=gps_offset,
            ):
                if out is not None:
                    out.write(event.to_json() + "\n")
                state.publish(event)
                if mqtt is not None:
                    mqtt.publish(event)  # a queue: the broker never holds the replay up
                if isinstance(event, Summary):
                    counts = event.counts
                    bar.close()  # the drive is read: the summary is the last word
                    if not args.quiet:
                        log.info("summary", **counts)
    finally:
        if mqtt is not None:
            _close_mqtt(mqtt, args.mqtt_flush_timeout, log)
    if metrics is not None:
        reading = Reading(
            counters=counts,
            gauges=engine_gauges(engine),
            state=state.state,
            info=engine_info(engine, vehicle_id_from_args(args)),
        )
        metrics.write(render(reading))
    problems = nothing_tested(counts, can_log=args.can, nmea_file=args.gps)
    for problem in problems:
        log.warning(problem)
    return NOTHING_TESTED if problems else 0


class _DriveBar(Progress):
    """The replay's bar in seconds of drive: from the first stamped input, of the CAN log's span
    when its two ends can be read (an uncompressed candump log), else without a total or ETA."""

    def __init__(self, span: tuple[float, float] | None, *, quiet: bool) -> None:
        figures = "{n:.0f}/{total:.0f} s of drive [{elapsed}<{remaining}, {rate_fmt}]"
        super().__init__(
            "replay",
            total=None if span is None else span[1] - span[0],
            unit="s",
            quiet=quiet,
            bar_format=(
                "{desc}: {n:.0f} s of drive [{elapsed}, {rate_fmt}]"
                if span is None
                else "{desc}: {percentage:3.0f}%|{bar}| " + figures
            ),
        )
        self.origin = None if span is None else span[0]

    def at(self, time: float) -> None:
        if not math.isfinite(time):
            return  # a line without a stamp, sorted first
        if self.origin is None:
            self.origin = time
        self.to(time - self.origin)


def _drive_bar(can_log: str, *, quiet: bool) -> _DriveBar:
    watched = not quiet and on_terminal(sys.stderr)
    return _DriveBar(candump_span(can_log) if watched else None, quiet=quiet)


def _close_mqtt(mqtt: MqttThread, timeout_s: float, log: FilteringBoundLogger) -> None:
    """Wait up to ``timeout_s`` for the broker to take the queue; say what it got."""
    flushed = mqtt.close(timeout_s)
    publisher = mqtt.publisher
    line = {**publisher.stats(), "mqtt_unsent": publisher.queued}
    if flushed and not publisher.dropped:
        log.info("mqtt_done", **line)
    else:
        log.warning("mqtt_incomplete", flush_timeout_s=timeout_s, **line)


def parse_gps_offset(text: str) -> float | Literal["auto"]:
    """``--gps-offset``: 'auto', or a finite number of seconds."""
    if text.strip().lower() == "auto":
        return "auto"
    try:
        seconds = float(text)
    except ValueError:
        seconds = math.nan
    if not math.isfinite(seconds):
        raise argparse.ArgumentTypeError(
            f"{text!r} is neither auto nor a number of seconds (e.g. -0.8: the GPS log's clock "
            "less the CAN log's)"
        )
    return seconds


def _gps_offset(
    choice: float | Literal["auto"] | None, profile: VehicleProfile, can_log: str, nmea_file: str
) -> GpsOffset | None:
    """The offset to apply, as its event (timed at the drive's start by the replay)."""
    if choice is None:
        return None
    if choice != "auto":
        return GpsOffset(time=0.0, offset_s=choice, method="given")
    return estimate_gps_offset_from_logs(profile, can_log, nmea_file).event(0.0)


def _offset_line(offset: GpsOffset) -> dict[str, object]:
    """What the log line says: the offset, how it was found, and which way the fixes move."""
    line: dict[str, object] = {"offset_s": round(offset.offset_s, 3), "method": offset.method}
    if offset.sigma_s is not None:
        line["sigma_s"] = round(offset.sigma_s, 3)
        line["chords"] = offset.samples
    line["fixes_moved_s"] = round(-offset.offset_s, 3)
    return line


def nothing_tested(counts: Mapping[str, int], *, can_log: str, nmea_file: str) -> list[str]:
    """What kept a replay from testing anything, one sentence each, from the summary's counts."""
    problems: list[str] = []
    if not counts.get("fixes"):
        lines = counts.get("nmea_sentences", 0)
        refused = _reasons(counts, "gps_")
        if not lines:
            problems.append(f"no GPS fix in {nmea_file}: it holds no lines")
        elif refused:
            problems.append(
                f"no GPS fix from {nmea_file} was accepted: every fix was refused ({refused}); "
                f"are {nmea_file} and {can_log} from the same drive?"
            )
        else:
            why = _reasons(counts, "nmea_")
            problems.append(
                f"no GPS fix in {nmea_file}: {lines} lines, none a valid RMC/GGA with a fix"
                + (f" ({why})" if why else "")
                + "; is it NMEA at the right baud?"
            )
    missing = [kind for kind in ("speed", "steering") if not counts.get(f"{kind}_samples")]
    if missing:
        frames = counts.get("frames", 0)
        unknown = counts.get("can_unknown_id", 0)
        rejected = _reasons(counts, "can_", skip="can_unknown_id")
        problems.append(
            f"no {' or '.join(missing)} sample from {can_log}: {frames} frames"
            + (f", {unknown} with IDs the profile does not name" if unknown else "")
            + (f" ({rejected})" if rejected else "")
            + (
                "; do the profile's DBC and [can] messages fit this car?"
                if frames
                else "; is it a candump -L log, or a log python-can reads?"
            )
        )
    return problems


def _reasons(counts: Mapping[str, int], prefix: str, *, skip: str = "") -> str:
    """The three commonest rejections under ``prefix``, e.g. '173 parse_error, 2 checksum'."""
    found = sorted(
        (-n, key.removeprefix(prefix))
        for key, n in counts.items()
        if key.startswith(prefix)
        and key != skip
        and n
        and key not in NOT_REJECTIONS
        and not key.startswith("nmea_consumed_")
    )
    return ", ".join(f"{-negative} {reason}" for negative, reason in found[:3])
