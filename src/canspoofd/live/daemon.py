"""The live daemon: the pure Engine wired to the CAN bus, the GPS port and the event sinks.

Everything runs on one asyncio loop thread. The sources call back into the
engine as input arrives, and the events the engine returns go straight to the
sinks, none of which can block. Every input is stamped on one ``ReceiveClock``
(clock.py: monotonic, shifted once to read as UNIX seconds), and so are the
start and summary times: a step of the system clock (NTP, an RTC set late)
moves no stamp (a wall-clock stamp would read it as a time push or a CAN clock
going backwards). A CAN frame keeps the precision of its kernel stamp without its
steps (``Daemon.can_stamp``).

``run_daemon(config, stop_event=...)`` is the whole daemon, in-process, so
that tests drive it with a virtual CAN bus and a pty; ``commands/live.py``
adds argument parsing, logging set-up and signal handling.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import math
import signal
import time
from collections import Counter
from collections.abc import Callable, Coroutine, Iterable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

import can

from canspoofd import __version__
from canspoofd.core.decode import FrameDecoder
from canspoofd.core.engine import DEFAULT_DETECTOR, DetectorName, Engine, Method
from canspoofd.core.nmea import format_fix
from canspoofd.core.online_calibration import OnlineCalibrator
from canspoofd.errors import UbxUnavailable
from canspoofd.learn.state_file import (
    StateLoad,
    load_state,
    merge_estimator,
    save_state,
    start_profile,
)
from canspoofd.live.sdnotify import SdNotifier
from canspoofd.log import RejectLogger, get_logger, worth_logging
from canspoofd.model.backoff import DEFAULT_BACKOFF, Backoff
from canspoofd.model.events import Event, Figure, Position, Summary
from canspoofd.model.profile import VehicleProfile
from canspoofd.sinks.alert_socket import (
    DEFAULT_MAX_CLIENTS,
    DEFAULT_QUEUE_SIZE,
    AlertSocketServer,
    descriptor_budget,
)
from canspoofd.sinks.jsonl_file import JsonLinesFile
from canspoofd.sinks.log_sink import LogSink
from canspoofd.sinks.metrics import (
    DEFAULT_HOST,
    DEFAULT_PERIOD_S,
    Gauge,
    MetricsServer,
    MetricsTextfile,
    Reading,
    StateTracker,
    render,
)
from canspoofd.sinks.mqtt import DEFAULT_FLUSH_TIMEOUT_S, MqttConfig, MqttPublisher
from canspoofd.sinks.nmea_out import NmeaOut
from canspoofd.sources.can_bus import BusFactory, CanSource, open_can_source
from canspoofd.sources.clock import Clock, ReceiveClock
from canspoofd.sources.gpsd import GpsdSource, is_gpsd_url, open_gpsd_source
from canspoofd.sources.nmea_source import GpsSource, open_gps_source

DEFAULT_ALERT_SOCKET = Path("/run/canspoofd/alerts.sock")
# How long ago the kernel may have stamped a frame we read only now: the loop drains the socket
# within milliseconds, so more than this is a wall-clock step between its stamp and our read.
MAX_FRAME_AGE_S = 1.0
# Descriptors kept free of alert clients: a state-file save (the temporary file and its
# directory), an events-file reopen, a CAN or GPS re-open, the accept of a client to refuse,
# and what libraries open meanwhile.
FD_RESERVE = 16


@dataclass(frozen=True, slots=True)
class DaemonConfig:
    profile: VehicleProfile
    iface: str
    gps: str
    can_interface: str = "socketcan"
    gps_baud: int = 9600
    alert_socket: Path | None = DEFAULT_ALERT_SOCKET
    events_path: Path | None = None
    method: Method = "kinematic"
    detector: DetectorName = DEFAULT_DETECTOR
    threshold_m: float | None = None
    consecutive: int | None = None
    positions: bool = False  # position events to the JSON sinks
    # A pty (symlinked here) or FIFO carrying the receiver's sentences while trusted,
    # dead-reckoned RMC otherwise; needs the engine's positions whatever `positions` says.
    nmea_out: Path | None = None
    # Where online calibration persists (systemd's StateDirectory); None: no learning.
    state_dir: Path | None = None
    state_save_period_s: float = 300.0
    log_events: bool = True  # events as structlog JSON lines on stdout
    can_backoff: Backoff = DEFAULT_BACKOFF
    gps_backoff: Backoff = DEFAULT_BACKOFF
    status_period_s: float = 5.0
    log_status_period_s: float = 60.0
    # The watchdog is fed only while a CAN frame arrived this recently: a silent
    # bus means the car's data is gone, and a restart is the cure systemd offers.
    watchdog_input_s: float = 5.0
    client_queue_size: int = DEFAULT_QUEUE_SIZE
    max_alert_clients: int = DEFAULT_MAX_CLIENTS  # fewer if RLIMIT_NOFILE leaves less room (logged)
    # Tests inject failures here; None is python-can on iface / can_interface with kernel filters.
    can_bus_factory: BusFactory | None = None
    # What receive stamps are read from (ReceiveClock over it); None is the system's clocks.
    # Tests and the soak pass a clock whose wall() steps.
    clock: Clock | None = None
    # Fleet outputs (sinks/mqtt.py, sinks/metrics.py), each off unless asked for.
    mqtt: MqttConfig | None = None
    mqtt_flush_timeout_s: float = DEFAULT_FLUSH_TIMEOUT_S  # at stop, for what is still queued
    vehicle_id: str = ""  # the metrics' info label; MQTT's topics take it from ``mqtt``
    metrics_file: Path | None = None
    metrics_period_s: float = DEFAULT_PERIOD_S
    metrics_port: int | None = None  # 0: any free port (tests)
    metrics_host: str = DEFAULT_HOST


class Sink(Protocol):
    def publish(self, event: Event) -> None: ...


class Daemon:
    def __init__(self, config: DaemonConfig, notifier: SdNotifier) -> None:
        self.config = config
        self.notifier = notifier
        self.log = get_logger("daemon")
        reject_log = get_logger("input")
        self.decoder = FrameDecoder(config.profile)
        self.receive_clock = ReceiveClock(config.clock)
        self._last_can_stamp = -math.inf
        self.can_stamps_clamped = 0
        self._reject_log = RejectLogger(reject_log)
        self.rejections = 0
        self.learner: OnlineCalibrator | None = None
        self.state_counts: Counter[str] = Counter()  # state_<status> of the state file's load
        profile = config.profile
        # What the state file held: carried into each save until this run learns better.
        self._loaded: StateLoad | None = None
        self._saved_estimator: dict[str, Figure] = {}
        if config.state_dir is not None:
            # What earlier runs learned drives this one; the learner's bounds stay around the
            # configured car.
            loaded = load_state(config.profile, config.state_dir, counts=self.state_counts)
            profile = start_profile(config.profile, loaded)
            self.learner = OnlineCalibrator(config.profile, prior=loaded.calibration)
            self._loaded = loaded
            self._saved_estimator = dict(loaded.estimator)
            if loaded.calibration is not None:
                self.log.info(
                    "calibration_started_from_state",
                    calibrated=sorted(profile.calibrated - config.profile.calibrated),
                    steering_ratio=profile.steering_ratio,
                    steering_offset_deg=profile.steering_offset_deg,
                    speed_scale=profile.speed_scale,
                    gps_latency_s=profile.estimator.gps_latency_s,
                    gps_latency_sigma_s=profile.estimator.gps_latency_sigma_s,
                )
        self._saved_spans = self.learner.current().spans_used if self.learner else 0
        self.engine = Engine(
            profile=profile,
            decoder=self.decoder,
            method=config.method,
            learner=self.learner,
            detector_name=config.detector,
            positions=config.positions or config.nmea_out is not None,
            mode="live",
            threshold_m=config.threshold_m,
            consecutive=config.consecutive,
            on_reject=self._on_reject,
        )
        self.can: CanSource | None = None
        self.gps: GpsSource | GpsdSource | None = None
        self.alerts: AlertSocketServer | None = None
        self.events_file: JsonLinesFile | None = None
        self.nmea_out: NmeaOut | None = None
        self.mqtt: MqttPublisher | None = None
        self.metrics_file: MetricsTextfile | None = None
        self.metrics_server: MetricsServer | None = None
        self.state_tracker = StateTracker()
        # The fleet outputs' tasks: a failure there is logged, never the end of detection.
        self._fleet_tasks: set[asyncio.Task[None]] = set()
        # The last GPS epoch was suspect (a reconstructed position): not trusted for --nmea-out
        # even though the engine has not latched.
        self.sinks: list[Sink] = []  # the JSON-event sinks
        self.internal_errors = 0
        self.ubx_undecoded = 0  # UBX frames left undecoded: pyubx2 is not installed
        self.sink_failures: Counter[str] = (
            Counter()
        )  # per sink class: a broken sink must not flood the log
        self.calibration_save_failed = 0
        self._save_failing = False
        self._started_monotonic = time.monotonic()
        self._watchdog_fed = True
        # While a GPS input catches the CAN queue up: its receive stamp, and the frames read then
        # that were stamped after it.
        self._cut: float | None = None
        self._later: list[tuple[can.Message, float]] = []

    # -- input callbacks (loop thread) ----------------------------------------------------

    def can_stamp(self, kernel_s: float | None) -> float:
        """A frame's receive time: now on the receive clock, less the age of its kernel stamp.

        ``stamp = now + clamp(kernel_s - wall, -MAX_FRAME_AGE_S, 0)``. The kernel stamps frames
        on CLOCK_REALTIME, which steps; only its distance to the wall clock read now is used, so
        frames read in one batch keep their spacing and a step moves a stamp by at most
        MAX_FRAME_AGE_S. A stamp out of that range (a step between the kernel's stamp and our
        read; python-can gives 0 when it has none) is counted in ``can_stamps_clamped``. No
        frame is stamped before the one before it: the kernel queues them in receive order.
        """
        now = self.receive_clock.now()
        stamp = now
        if kernel_s and math.isfinite(kernel_s):
            age_s = kernel_s - self.receive_clock.clock.wall()
            bounded_s = min(max(age_s, -MAX_FRAME_AGE_S), 0.0)
            if bounded_s != age_s:
                self.can_stamps_clamped += 1
            stamp = now + bounded_s
        else:
            self.can_stamps_clamped += 1
        stamp = max(stamp, self._last_can_stamp)
        self._last_can_stamp = stamp
        return stamp

    def _gps_input(self, received: float, take: Callable[[], None]) -> None:
        """A GPS input, after the CAN frames queued before it: a fix is tested against every frame
        stamped before it, and against none stamped after it (those wait in ``_later`` until it
        has been taken)."""
        if self.can is not None:
            self._cut = received
            try:
                self.can.catch_up()
            finally:
                self._cut = None
        try:
            take()
        finally:
            later, self._later = self._later, []
            for msg, stamp in later:
                self._take_frame(msg, stamp)

    def on_frame(self, msg: can.Message) -> None:
        stamp = self.can_stamp(msg.timestamp)
        if self._cut is not None and stamp > self._cut:
            self._later.append((msg, stamp))
            return
        self._take_frame(msg, stamp)

    def _take_frame(self, msg: can.Message, stamp: float) -> None:
        try:
            events = self.engine.feed_frame(
                msg.arbitration_id,
                bytes(msg.data or b""),
                stamp,
                is_error_frame=msg.is_error_frame,
                is_extended=msg.is_extended_id,
            )
        except Exception as exc:  # a core bug on odd input must not end detection
            self._internal_error("can", exc)
            return
        self._update_trust()
        self.publish(events)

    def on_line(self, line: str, received: float) -> None:
        self._gps_input(received, functools.partial(self._take_line, line, received))

    def _take_line(self, line: str, received: float) -> None:
        rejections = self.rejections
        try:
            events = self.engine.feed_sentence(line, received)
        except Exception as exc:
            self._internal_error("nmea", exc)
            return
        self._update_trust()
        if self.nmea_out is not None and self.rejections == rejections:
            try:
                self.nmea_out.forward(line)  # written only while trusted
            except Exception:
                self._sink_failed("NmeaOut")
        self.publish(events)

    def on_report(self, report: dict[str, Any], received: float) -> None:
        """A gpsd TPV report (``gpsd://...?watch=tpv``): a fix with no receiver text, so
        ``--nmea-out`` writes it as NMEA of its own while trusted."""
        self._gps_input(received, functools.partial(self._take_report, report, received))

    def _take_report(self, report: dict[str, Any], received: float) -> None:
        rejections, fixes = self.rejections, self.engine.counts["fixes"]
        try:
            events = self.engine.feed_tpv(report, received)
        except Exception as exc:
            self._internal_error("gpsd", exc)
            return
        self._update_trust()
        fix = self.engine.last_fix
        taken = self.rejections == rejections and self.engine.counts["fixes"] > fixes
        if self.nmea_out is not None and taken and fix is not None:
            lines = format_fix(
                fix.utc_time if fix.utc_time is not None else fix.time,
                fix.lat_deg,
                fix.lon_deg,
                speed_mps=fix.speed_mps,
                course_deg=fix.course_deg,
            )
            try:
                for line in lines:
                    self.nmea_out.forward(line)
            except Exception:
                self._sink_failed("NmeaOut")
        self.publish(events)

    def on_ubx(self, frame: bytes, received: float) -> None:
        self._gps_input(received, functools.partial(self._take_ubx, frame, received))

    def _take_ubx(self, frame: bytes, received: float) -> None:
        try:
            events = self.engine.feed_ubx(frame, received)
        except UbxUnavailable as exc:
            self.ubx_undecoded += 1
            if self.ubx_undecoded == 1:
                self.log.warning("ubx_undecoded", error=str(exc))
            return
        except Exception as exc:
            self._internal_error("ubx", exc)
            return
        self._update_trust()
        self.publish(events)

    def _on_reject(self, source: str, reason: str, detail: str, count: int) -> None:
        self.rejections += 1
        self._reject_log(source, reason, detail, count)

    def _update_trust(self) -> None:
        if self.nmea_out is not None:
            self.nmea_out.trusted = self.engine.gps_usable

    def _internal_error(self, source: str, exc: Exception) -> None:
        self.internal_errors += 1
        self.engine.reject(source, "internal_error", repr(exc))
        if worth_logging(self.internal_errors):
            self.log.exception("engine_failed_on_input", source=source)

    def _sink_failed(self, sink: str) -> None:
        """Called from an ``except``: counted (``sink_failures``), the traceback logged at the
        rate ``worth_logging`` gives."""
        self.sink_failures[sink] += 1
        if worth_logging(self.sink_failures[sink]):
            self.log.exception("sink_failed", sink=sink, count=self.sink_failures[sink])

    def publish(self, events: Iterable[Event]) -> None:
        for event in events:
            if self.nmea_out is not None:
                try:
                    self.nmea_out.publish(event)
                except Exception:
                    self._sink_failed("NmeaOut")
            if isinstance(event, Position) and not self.config.positions:
                continue  # the engine makes them for --nmea-out; JSON consumers did not ask
            for sink in self.sinks:
                try:
                    sink.publish(event)
                except Exception:  # one broken sink must not silence the others
                    self._sink_failed(type(sink).__name__)

    # -- lifecycle ------------------------------------------------------------------------

    async def open(self) -> None:
        """Open every input and output; any failure is a SourceError and nothing stays open."""
        cfg = self.config
        try:
            self.can = open_can_source(
                cfg.iface,
                cfg.can_interface,
                self.on_frame,
                filters=self.decoder.can_filters(),
                backoff=cfg.can_backoff,
                factory=cfg.can_bus_factory,
            )
            self.gps = (
                open_gpsd_source(
                    cfg.gps,
                    self.on_line,
                    backoff=cfg.gps_backoff,
                    stamp=self.receive_clock.now,
                    on_report=self.on_report,
                )
                if is_gpsd_url(cfg.gps)
                else open_gps_source(
                    cfg.gps,
                    cfg.gps_baud,
                    self.on_line,
                    backoff=cfg.gps_backoff,
                    stamp=self.receive_clock.now,
                    on_ubx=self.on_ubx,
                )
            )
            if cfg.log_events:
                self.sinks.append(LogSink())
            if cfg.events_path is not None:
                self.events_file = JsonLinesFile(cfg.events_path)
                self.sinks.append(self.events_file)
            if cfg.alert_socket is not None:
                self.alerts = AlertSocketServer(
                    cfg.alert_socket,
                    queue_size=cfg.client_queue_size,
                    max_clients=self._alert_client_cap(),
                )
                await self.alerts.start()
                self.sinks.append(self.alerts)
            if cfg.nmea_out is not None:
                self.nmea_out = NmeaOut(cfg.nmea_out)
                self.nmea_out.open()
            self.sinks.append(self.state_tracker)
            if cfg.mqtt is not None:
                self.mqtt = MqttPublisher(cfg.mqtt)
                self.sinks.append(self.mqtt)
            if cfg.metrics_file is not None:
                self.metrics_file = MetricsTextfile(cfg.metrics_file)
            if cfg.metrics_port is not None:
                self.metrics_server = MetricsServer(
                    self.render_metrics, cfg.metrics_port, cfg.metrics_host
                )
                await self.metrics_server.start()
        except BaseException:
            await self._close_all()
            raise

    def _alert_client_cap(self) -> int:
        """The configured cap, or what RLIMIT_NOFILE leaves after FD_RESERVE for our own files."""
        budget = descriptor_budget(FD_RESERVE)
        wanted = self.config.max_alert_clients
        cap = wanted if budget.room is None else min(wanted, budget.room)
        log = self.log.warning if cap < wanted else self.log.info
        log(
            "descriptor_budget",
            nofile_soft=budget.nofile_soft,
            open_fds=budget.open_now,
            reserve=budget.reserve,
            max_alert_clients=cap,
            requested=wanted,
        )
        return cap

    async def _close_all(self) -> None:
        for closer in (self.can, self.gps):
            if closer is not None:
                try:
                    await closer.close()
                except Exception:
                    self.log.exception("source_close_failed")
        if self.alerts is not None:
            await self.alerts.close()
        if self.events_file is not None:
            self.events_file.close()
        if self.nmea_out is not None:
            self.nmea_out.close()
        if self.metrics_server is not None:
            await self.metrics_server.close()

    def status(self) -> str:
        engine = self.engine
        if engine.last_fix is None:
            gps = "no fix yet"
        elif engine.gps_lost:
            gps = "GPS lost"
        else:
            gps = "GPS trusted" if engine.gps_trusted else "GPS SPOOFED"
        counts = engine.counts
        parts = [
            gps,
            f"{counts['fixes']} fixes",
            f"{counts['frames']} frames",
            f"can {self.can.state if self.can else '-'}",
            f"gps port {self.gps.state if self.gps else '-'}",
        ]
        if self.can is not None:
            # The controller's fault-confinement state: error-passive or bus-off is worth a glance.
            parts.append(f"can bus {self.can.bus_state.value}")
        if self.alerts is not None:
            parts.append(f"{self.alerts.clients} alert clients")
        if self.mqtt is not None:
            parts.append(
                f"mqtt {'up' if self.mqtt.connected else 'down'}, {self.mqtt.queued} queued"
            )
        return ", ".join(parts)

    def input_flowing(self, now_monotonic: float) -> bool:
        last = self.can.last_frame_monotonic if self.can else None
        # Before the first frame, start-up counts as input: the bus gets its grace period too.
        last = self._started_monotonic if last is None else last
        return now_monotonic - last <= self.config.watchdog_input_s

    async def status_loop(self) -> None:
        last_logged = time.monotonic()
        while True:
            await asyncio.sleep(self.config.status_period_s)
            text = self.status()
            self.notifier.status(text)
            now = time.monotonic()
            if now - last_logged >= self.config.log_status_period_s:
                last_logged = now
                self.log.info("status", status=text, **self._extra_counts())

    def save_learned(self) -> None:
        """Persist what was learned since the last save: the online learner's figures (valid if
        this run or the file found them so: a run that learned no steering reports the file's),
        and the estimator's, merged with the file's (``merge_estimator``).

        A full or read-only disk is counted (``calibration_save_failed``) and logged at the rate
        ``worth_logging`` gives, never fatal; what was learned stays unsaved, so the next period
        (and the stop) tries again."""
        if self.learner is None or self.config.state_dir is None:
            return
        learned = self.learner.current()
        estimator = merge_estimator(
            self._saved_estimator, self.engine.pipeline.learned(), self.config.profile
        )
        if learned.spans_used <= self._saved_spans and estimator == self._saved_estimator:
            return
        loaded = self._loaded
        try:
            save_state(
                learned,
                self.config.profile,
                self.config.state_dir,
                steering_valid=self.learner.steering_valid
                or (loaded is not None and loaded.steering_valid),
                scale_valid=self.learner.scale_valid or (loaded is not None and loaded.scale_valid),
                estimator=estimator,
            )
        except OSError as exc:
            self.calibration_save_failed += 1
            self._save_failing = True
            if worth_logging(self.calibration_save_failed):
                self.log.error(
                    "calibration_save_failed",
                    error=exc.strerror or str(exc),
                    count=self.calibration_save_failed,
                    state_dir=str(self.config.state_dir),
                    retry_s=self.config.state_save_period_s,
                )
            return
        if self._save_failing:
            self._save_failing = False
            self.log.warning("calibration_save_resumed", failures=self.calibration_save_failed)
        self._saved_spans = learned.spans_used
        self._saved_estimator = estimator

    def reopen_files(self) -> None:
        """SIGHUP: after logrotate has moved the events file away, carry on in a new one."""
        if self.events_file is not None:
            self.events_file.reopen()

    async def state_loop(self) -> None:
        while True:
            await asyncio.sleep(self.config.state_save_period_s)
            self.save_learned()

    async def watchdog_loop(self, interval_s: float) -> None:
        # Checked at least every second, not just every interval_s: after a bus outage the
        # first ping must come as soon as frames flow again, before systemd's deadline.
        period_s = min(interval_s, 1.0)
        while True:
            if self.input_flowing(time.monotonic()):
                self.notifier.watchdog()
                if not self._watchdog_fed:
                    self._watchdog_fed = True
                    self.log.warning("watchdog_fed_again")
            elif self._watchdog_fed:
                self._watchdog_fed = False
                self.log.error(
                    "watchdog_starved",
                    silent_for_s=self.config.watchdog_input_s,
                    detail="no CAN frames: not feeding the systemd watchdog, expect a restart",
                )
            await asyncio.sleep(period_s)

    def _extra_counts(self) -> dict[str, int]:
        extra = {
            "internal_errors": self.internal_errors,
            "can_stamps_clamped": self.can_stamps_clamped,
            "sink_failures": sum(self.sink_failures.values()),
            **self.state_counts,
        }
        if self.can is not None:
            extra.update(can_failures=self.can.failures, can_reconnects=self.can.reconnects)
            # Entries into each bus state (can_entered_error_passive, can_entered_bus_off, ...).
            extra.update(
                {
                    f"can_entered_{state.value.replace('-', '_')}": n
                    for state, n in self.can.bus_state_changes.items()
                }
            )
        if self.gps is not None:
            extra.update(self.gps.counters())
        if self.ubx_undecoded:
            extra.update(ubx_undecoded=self.ubx_undecoded)
        if self.alerts is not None:
            extra.update(
                alert_clients_total=self.alerts.connected_total,
                alert_events_dropped=self.alerts.dropped,
                alert_clients_refused=self.alerts.refused,
                alert_accept_failed=self.alerts.accept_failed,
            )
        if self.nmea_out is not None:
            extra.update(
                nmea_out_written=self.nmea_out.written, nmea_out_dropped=self.nmea_out.dropped
            )
        if self.events_file is not None:
            extra.update(
                events_written=self.events_file.written,
                events_write_failed=self.events_file.write_failed,
                events_reopen_failed=self.events_file.reopen_failed,
            )
        if self.learner is not None:
            extra.update(calibration_save_failed=self.calibration_save_failed)
        if self.mqtt is not None:
            extra.update(self.mqtt.stats())
        if self.metrics_file is not None:
            extra.update(metrics_write_failed=self.metrics_file.write_failed)
        return extra

    # -- fleet outputs --------------------------------------------------------------------

    def metrics_reading(self, counters: Mapping[str, int] | None = None) -> Reading:
        """The metrics now: the summary's counts as they stand (or ``counters``, the summary's
        at stop), the engine's state, the latest integrity state."""
        if counters is None:
            engine = self.engine
            # As Engine.finish counts them, without finishing.
            consumed = {f"nmea_consumed_{kind}": n for kind, n in engine.parser.consumed.items()}
            counters = {
                **engine.counts,
                **consumed,
                "bad_inputs": engine.bad_inputs,
                **self._extra_counts(),
            }
        gauges = engine_gauges(self.engine)
        if self.alerts is not None:
            gauges["alert_clients_connected"] = Gauge(
                self.alerts.clients, "alert-socket clients connected"
            )
        if self.mqtt is not None:
            gauges["mqtt_connected"] = Gauge(self.mqtt.connected, "1 while the broker is connected")
            gauges["mqtt_queued"] = Gauge(self.mqtt.queued, "events waiting for the broker")
        return Reading(
            counters=counters,
            gauges=gauges,
            state=self.state_tracker.state,
            info=engine_info(self.engine, self.config.vehicle_id),
        )

    def render_metrics(self) -> str:
        return render(self.metrics_reading())

    async def metrics_loop(self) -> None:
        assert self.metrics_file is not None
        while True:
            self.metrics_file.write(self.render_metrics())
            await asyncio.sleep(self.config.metrics_period_s)

    def _start_fleet_tasks(self) -> None:
        if self.mqtt is not None:
            self._fleet_task(self.mqtt.run(), "mqtt")
        if self.metrics_file is not None:
            self._fleet_task(self.metrics_loop(), "metrics")

    def _fleet_task(self, coroutine: Coroutine[Any, Any, None], name: str) -> None:
        task = asyncio.create_task(coroutine, name=name)
        self._fleet_tasks.add(task)

        def done(task: asyncio.Task[None]) -> None:
            self._fleet_tasks.discard(task)
            if not task.cancelled() and task.exception() is not None:
                self.log.error("fleet_output_failed", task=name, error=repr(task.exception()))

        task.add_done_callback(done)

    async def _stop_fleet_outputs(self, summary: Summary) -> None:
        """Give the broker what is queued (up to the flush timeout), stop the fleet tasks, and
        write the metrics file once more with the summary's counts."""
        if self.mqtt is not None and not await self.mqtt.flush(self.config.mqtt_flush_timeout_s):
            self.log.warning(
                "mqtt_unsent_at_stop",
                unsent=self.mqtt.queued,
                flush_timeout_s=self.config.mqtt_flush_timeout_s,
            )
        tasks = set(self._fleet_tasks)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if self.metrics_file is not None:
            self.metrics_file.write(render(self.metrics_reading(summary.counts)))

    def summary(self) -> Summary:
        summary = self.engine.finish(self.receive_clock.now())
        return replace(summary, counts={**summary.counts, **self._extra_counts()})

    async def serve(self, stop_event: asyncio.Event, *, handle_signals: bool = False) -> Summary:
        """run() with SIGTERM/SIGINT setting ``stop_event`` and SIGHUP reopening the events file;
        the notifier is closed afterwards."""
        loop = asyncio.get_running_loop()
        installed: list[int] = []

        def on_signal(signum: int) -> None:
            self.log.info("signal_received", signal=signal.Signals(signum).name)
            if signum == signal.SIGHUP:
                self.reopen_files()
            else:
                stop_event.set()

        try:
            if handle_signals:
                for signum in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
                    loop.add_signal_handler(signum, on_signal, signum)
                    installed.append(signum)
            return await self.run(stop_event)
        except Exception as exc:
            # `systemctl status` shows the last STATUS=: make it say why we are exiting.
            self.notifier.status(f"failed: {exc}")
            raise
        finally:
            for installed_signum in installed:
                loop.remove_signal_handler(installed_signum)
            self.notifier.close()

    async def run(self, stop_event: asyncio.Event) -> Summary:
        await self.open()
        assert self.can is not None and self.gps is not None
        self._started_monotonic = time.monotonic()
        self.publish(self.engine.start(self.receive_clock.now()))
        self.notifier.ready(self.status())
        self.log.info(
            "ready",
            iface=self.config.iface,
            gps=self.config.gps,
            watchdog_s=self.notifier.watchdog_interval_s,
            notify=self.notifier.enabled,
        )
        tasks = {
            asyncio.create_task(self.can.run(), name="can"),
            asyncio.create_task(self.gps.run(), name="gps"),
            asyncio.create_task(self.status_loop(), name="status"),
            asyncio.create_task(self.state_loop(), name="state"),
        }
        if self.notifier.watchdog_interval_s:
            tasks.add(
                asyncio.create_task(
                    self.watchdog_loop(self.notifier.watchdog_interval_s), name="watchdog"
                )
            )
        self._start_fleet_tasks()
        stopper = asyncio.create_task(stop_event.wait(), name="stop")
        failure: BaseException | None = None
        try:
            pending: set[asyncio.Task[object]] = set(tasks)
            while True:
                done, pending = await asyncio.wait(
                    {stopper, *pending}, return_when=asyncio.FIRST_COMPLETED
                )
                pending.discard(stopper)
                if stopper in done:
                    break
                for task in done:
                    if task.exception() is not None:
                        failure = task.exception()
                        self.log.error("task_failed", task=task.get_name(), error=repr(failure))
                    else:
                        # A GPS file that has run out: keep dead-reckoning on CAN alone.
                        self.log.info("task_finished", task=task.get_name())
                if failure is not None:
                    break
        finally:
            self.notifier.stopping("stopping")
            stopper.cancel()
            for task in tasks:
                task.cancel()
            await asyncio.gather(stopper, *tasks, return_exceptions=True)
            await self.can.close()
            await self.gps.close()
            self.save_learned()
            summary = self.summary()
            self.publish([summary])
            if self.alerts is not None:
                await self.alerts.flush()
            await self._stop_fleet_outputs(summary)
            await self._close_all()
        if failure is not None:
            raise failure
        return summary


def engine_gauges(engine: Engine) -> dict[str, Gauge]:
    """The engine's state as metrics gauges: GPS trusted, the alarm latched, an outage."""
    gauges = {
        "gps_trusted": Gauge(engine.gps_trusted, "1 while GPS is trusted (no alarm, no outage)"),
        "alarm_latched": Gauge(engine.detector.latched, "1 while a spoofing alarm is latched"),
        "gps_outage": Gauge(engine.gps_lost, "1 while GPS is lost (no fix for the timeout)"),
    }
    if engine.last_fix is not None:
        gauges["last_fix_time_seconds"] = Gauge(
            engine.last_fix.time, "the latest fix's time, UNIX seconds (log time in replay)"
        )
    return gauges


def engine_info(engine: Engine, vehicle_id: str) -> dict[str, str]:
    """The ``canspoofd_info`` labels: what runs, on which car."""
    return {
        "vehicle": engine.profile.name,
        "vehicle_id": vehicle_id,
        "method": engine.method,
        "detector": engine.detector_name,
        "mode": engine.mode,
        "version": __version__,
    }


class _ToStructlog(logging.Handler):
    """Libraries (python-can, asyncio, pyserial) report through stdlib logging; route it into the
    JSON log so journald gets one format. Each (logger, message) is counted, and logged when
    ``worth_logging`` says, so a library repeating itself cannot flood the journal."""

    def __init__(self) -> None:
        super().__init__(level=logging.WARNING)
        self._log = get_logger("library")
        self.counts: Counter[tuple[str, str]] = Counter()

    def emit(self, record: logging.LogRecord) -> None:
        try:
            key = (record.name, str(record.msg).split("\n", 1)[0])  # asyncio appends context lines
            self.counts[key] += 1
            if not worth_logging(self.counts[key]):
                return
            fields: dict[str, object] = {
                "library": record.name,
                "level_name": record.levelname,
                "message": record.getMessage(),
                "count": self.counts[key],
            }
            if record.exc_info and record.exc_info[1] is not None:
                fields["error"] = repr(record.exc_info[1])
            method = self._log.error if record.levelno >= logging.ERROR else self._log.warning
            method("library_log", **fields)
        except Exception:
            self.handleError(record)


def route_library_logs() -> None:
    """Every stdlib logger's warnings and errors, asyncio's included, as counted structlog JSON."""
    root = logging.getLogger()
    if not any(isinstance(h, _ToStructlog) for h in root.handlers):
        root.addHandler(_ToStructlog())
    if root.level > logging.WARNING or root.level == logging.NOTSET:
        root.setLevel(logging.WARNING)


async def run_daemon(
    config: DaemonConfig,
    *,
    stop_event: asyncio.Event | None = None,
    notifier: SdNotifier | None = None,
    handle_signals: bool = False,
) -> Summary:
    """Run until ``stop_event`` is set (or SIGTERM/SIGINT with ``handle_signals``); the summary.

    Raises SourceError/ProfileError before anything starts if an input cannot
    be opened. Tests that need to look inside use ``Daemon`` directly.
    """
    return await Daemon(config, notifier or SdNotifier.from_env()).serve(
        stop_event or asyncio.Event(), handle_signals=handle_signals
    )
