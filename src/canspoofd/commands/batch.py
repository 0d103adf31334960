"""canspoofd batch: many drives, each through ``canspoofd replay``, on every local core or Dask."""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from canspoofd.commands import replay as replay_command
from canspoofd.commands.common import add_core_options
from canspoofd.commands.progress import Progress
from canspoofd.errors import CanspoofdError
from canspoofd.offline.batch import (
    DaskRunner,
    DriveRow,
    DriveSpec,
    LocalPool,
    Runner,
    RunnerFailure,
    discover,
    drive_row,
    read_events,
    read_manifest,
    summary_csv,
    summary_markdown,
)

# --profile's default: each drive's own profile, found beside it.
BESIDE = "beside each drive"
# Exit status when a drive failed or had nothing to test (as a replay with nothing tested exits).
NOT_ALL_RAN = 1
EVENTS_SUFFIX = ".jsonl"
# One drive at a time per process: the replay points the process's log at a buffer while it runs
# (and is pure Python, so a Dask worker's threads would only take turns at the GIL anyway).
_ONE_AT_A_TIME = threading.Lock()


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = sub.add_parser(
        "batch",
        help="replay many drives: a folder or a manifest, on every core or a Dask cluster",
        description="Replay many recorded drives, each as `canspoofd replay` would, and write "
        "one events file per drive (OUT/NAME.jsonl) and one summary table (OUT/summary.csv and "
        "OUT/summary.md). A drive that fails is a row with its error. Exits "
        f"{NOT_ALL_RAN} unless every drive ran and had something to test.",
    )
    parser.add_argument(
        "drives",
        metavar="FOLDER|MANIFEST",
        help="a folder, where each drive is NAME.log (or .log.gz, .asc, .blf, ...) beside "
        "NAME.nmea, in any subfolder; or a manifest: a CSV with a header, or a TOML file of "
        "[[drive]] tables, with can, nmea and optionally profile, gps_offset, name",
    )
    parser.add_argument(
        "--out", required=True, help="folder for the events files and the summary table"
    )
    add_core_options(parser, profile_default=BESIDE)
    parser.add_argument(
        "--gps-offset",
        type=replay_command.parse_gps_offset,
        default=None,
        metavar="auto|SECONDS",
        help="every drive's --gps-offset, as replay takes it (a manifest's gps_offset wins)",
    )
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--jobs",
        type=_positive_int,
        default=None,
        help="drives replayed at once on this machine (default: every core, os.cpu_count())",
    )
    where.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        default=None,
        help="run on this Dask distributed scheduler's workers (pip install 'canspoofd[fleet]'); "
        "they need canspoofd and the same paths to the drives and to --out",
    )
    parser.add_argument(
        "--quiet", action="store_true", help="no progress bar, no closing line on stderr"
    )
    parser.set_defaults(func=run)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of jobs, 1 or more")
    return value


@dataclass(frozen=True, slots=True)
class ReplayTask:
    """One drive for a worker: the replay command's arguments, and what its row needs."""

    name: str
    argv: tuple[str, ...]
    events: Path
    events_name: str  # as the summary table names it: under --out
    can_log: str
    nmea: str
    truth: Path | None
    input_bytes: int


def run(args: argparse.Namespace) -> int:
    out = Path(args.out).resolve()
    source = Path(args.drives)
    profile = None if args.profile in (None, BESIDE) else Path(args.profile)
    # --vehicle (an opendbc preset, where the core options offer it) is every drive's profile.
    need_profile = not getattr(args, "vehicle", None)
    if source.is_file():
        specs = read_manifest(source, profile=profile, need_profile=need_profile)
    else:
        specs = discover(source, profile=profile, need_profile=need_profile, skip=out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CanspoofdError(f"cannot make the output folder {out}: {exc}") from None
    rows: list[DriveRow | None] = [None] * len(specs)
    tasks: list[ReplayTask] = []
    slots: list[int] = []
    for n, spec in enumerate(specs):
        task = _task(spec, args, out)
        if isinstance(task, DriveRow):
            rows[n] = task
        else:
            tasks.append(task)
            slots.append(n)
    runner: Runner = (
        DaskRunner(args.scheduler) if args.scheduler is not None else LocalPool(args.jobs)
    )
    bar = ProgressBar(len(specs), sum(t.input_bytes for t in tasks), sys.stderr, quiet=args.quiet)
    for row in rows:
        if row is not None:
            bar.done(row, 0)
    with runner:
        for index, result in runner.run(replay_one, tasks):
            task = tasks[index]
            row = (
                DriveRow(task.name, "failed", error=result.message)
                if isinstance(result, RunnerFailure)
                else result
            )
            rows[slots[index]] = row
            bar.done(row, task.input_bytes)
    bar.close()
    finished = [row for row in rows if row is not None]
    (out / "summary.csv").write_text(summary_csv(finished))
    (out / "summary.md").write_text(summary_markdown(finished))
    if not args.quiet:
        first_line = summary_markdown(finished).splitlines()[0]
        print(f"canspoofd batch: {first_line} Table: {out / 'summary.md'}", file=sys.stderr)
    return 0 if all(row.status == "ok" for row in finished) else NOT_ALL_RAN


def _task(spec: DriveSpec, args: argparse.Namespace, out: Path) -> ReplayTask | DriveRow:
    """The replay command's arguments for a drive, or its failed row if it cannot run."""
    if spec.problem is not None or spec.can_log is None or spec.nmea is None:
        return DriveRow(spec.name, "failed", error=spec.problem or "no CAN log or NMEA file")
    offset = args.gps_offset
    if spec.gps_offset is not None:
        try:
            offset = replay_command.parse_gps_offset(spec.gps_offset)
        except argparse.ArgumentTypeError as exc:
            return DriveRow(spec.name, "failed", error=f"gps_offset: {exc}")
    events = (out / f"{spec.name}{EVENTS_SUFFIX}").resolve()
    if not events.is_relative_to(out):
        return DriveRow(spec.name, "failed", error=f"the name {spec.name!r} leads out of --out")
    argv = [
        "replay",
        *("--can", str(spec.can_log.resolve()), "--gps", str(spec.nmea.resolve())),
        *(("--profile", str(spec.profile.resolve())) if spec.profile else ()),
        *(("--vehicle", args.vehicle) if getattr(args, "vehicle", None) else ()),
        *("--method", args.method, "--detector", args.detector),
        *(() if args.threshold_m is None else ("--threshold-m", repr(args.threshold_m))),
        *(() if args.consecutive is None else ("--consecutive", str(args.consecutive))),
        *(("--positions",) if args.positions else ()),
        *(() if offset is None else ("--gps-offset", str(offset))),
        *("--events", str(events), "--quiet"),
    ]
    return ReplayTask(
        spec.name,
        tuple(argv),
        events,
        events.relative_to(out).as_posix(),
        str(spec.can_log),
        str(spec.nmea),
        spec.truth,
        _size(spec.can_log) + _size(spec.nmea),
    )


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def replay_one(task: ReplayTask) -> DriveRow:
    """Run one drive as ``canspoofd replay`` with the task's arguments, and make its row.

    In a worker process (local or Dask): the replay's warnings, which would break the progress
    bar, are dropped; what they say is the row's error (``replay.nothing_tested``).
    """
    task.events.unlink(missing_ok=True)  # a failed drive leaves no events of an earlier batch
    try:
        args = _replay_parser().parse_args(task.argv)
        with _ONE_AT_A_TIME, contextlib.redirect_stderr(io.StringIO()):
            status = replay_command.run(args)
        digest = read_events(task.events)
    # One drive's failure, whatever it is, is its row: the batch goes on with the others.
    except Exception as exc:
        message = str(exc) if isinstance(exc, CanspoofdError | OSError) else repr(exc)
        return DriveRow(task.name, "failed", error=message)
    problems = replay_command.nothing_tested(
        digest.counts, can_log=task.can_log, nmea_file=task.nmea
    )
    return drive_row(
        task.name,
        digest,
        "ok" if status == 0 and not problems else "nothing tested",
        truth=task.truth,
        events=task.events_name,
        error="; ".join(problems),
    )


def _replay_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="canspoofd")
    replay_command.add_subparser(parser.add_subparsers())
    return parser


class ProgressBar:
    """The batch's bar (``commands.progress``): the input read of all, so that its time left is
    the bytes still to read at the rate read so far; after it, drives done of all and the frames
    per second so far."""

    FORMAT = "{desc} {bar:24}{postfix} · ETA {remaining}"

    def __init__(self, total: int, total_bytes: int, stream: TextIO, *, quiet: bool) -> None:
        self.total = total
        self.started = time.monotonic()
        self.drives = 0
        self.frames = 0
        self.failed = 0
        self.bar = Progress(
            "batch",
            total=max(total_bytes, 1),
            unit="B",
            stream=stream,
            quiet=quiet or total == 0,
            bar_format=self.FORMAT,
        )

    def done(self, row: DriveRow, input_bytes: int) -> None:
        self.drives += 1
        self.frames += row.frames or 0
        self.failed += row.status != "ok"
        spent = time.monotonic() - self.started
        rate = f"{self.frames / spent:,.0f} frames/s" if spent > 0 and self.frames else "— frames/s"
        bad = f", {self.failed} not ok" if self.failed else ""
        self.bar.advance(input_bytes, postfix=f"{self.drives}/{self.total} drives{bad} · {rate}")

    def close(self) -> None:
        self.bar.close()
