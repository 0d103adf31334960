"""A fleet's drives: found in a folder or listed in a manifest, run one task per drive on local
processes or a Dask cluster (one ``Runner`` interface), and summarised in one table.

A drive is a CAN log, an NMEA file and a profile, with an optional GPS clock offset. What runs each
drive is the caller's (``commands.batch`` runs ``canspoofd replay``); this module finds the drives,
hands them to a runner and writes the table.
"""

from __future__ import annotations

import csv
import io
import json
import os
import tomllib
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, Protocol, TypeVar

from canspoofd.data import Fixture
from canspoofd.errors import CanspoofdError, SourceError
from canspoofd.evaluation.matrix import number_or_dash
from canspoofd.evaluation.scoring import SPOOFING_ATTACKS
from canspoofd.sinks.human import plural

# Names a CAN log may end in (what ``sources.logs.read_can_log`` reads); ``.txt`` and ``.csv``
# are left out of a folder scan, where they are more often notes or tables than CAN logs.
CAN_SUFFIXES = (".log", ".log.gz", ".candump", ".asc", ".blf", ".trc", ".mf4")
NMEA_SUFFIXES = (".nmea", ".nmea.gz")
# The profile shared by the drives of a folder (and its subfolders), when a drive has none of its
# own (NAME.toml).
FOLDER_PROFILE = "profile.toml"
MANIFEST_COLUMNS = ("name", "can", "nmea", "profile", "gps_offset")
REQUIRED_COLUMNS = ("can", "nmea")

Status = Literal["ok", "nothing tested", "failed"]
T = TypeVar("T")
R = TypeVar("R")


@dataclass(frozen=True, slots=True)
class DriveSpec:
    """One drive to run. ``problem`` says why it cannot run, when that is known before it runs."""

    name: str
    can_log: Path | None
    nmea: Path | None
    profile: Path | None
    gps_offset: str | None = None  # 'auto' or seconds, as the replay command's --gps-offset
    truth: Path | None = None  # the simulator's NAME.json beside the CAN log: the attack, if any
    problem: str | None = None


@dataclass(frozen=True, slots=True)
class DriveRow:
    """One line of the summary table: what one drive's replay found, or why it did not run."""

    name: str
    status: Status
    duration_s: float | None = None
    frames: int | None = None
    fixes: int | None = None
    alarms: int | None = None
    false_alarms: int | None = None  # None: no alarm, but no truth to judge one by
    bad_inputs: int | None = None
    error: str = ""
    events: str = ""  # the events file, as given to the replay

    @property
    def false_alarm_free(self) -> bool | None:
        """True with no alarm or none before the attack; None where alarms have no truth."""
        if self.alarms == 0:
            return True
        return None if self.false_alarms is None else self.false_alarms == 0


# -- finding the drives ---------------------------------------------------------------------------


def discover(
    root: Path, *, profile: Path | None, need_profile: bool = True, skip: Path | None = None
) -> list[DriveSpec]:
    """Every drive under ``root``: a CAN log and an NMEA file of one name in one folder.

    ``profile`` is every drive's; without it a drive takes NAME.toml beside it, or the nearest
    profile.toml from its folder up to ``root``. A CAN log without an NMEA file (or the reverse)
    is a drive with its problem, so that the summary shows it; so is a drive with no profile
    when ``need_profile`` (no preset stands for one). ``skip`` is a folder left out (the batch's
    output, when it is under ``root``).
    """
    if not root.is_dir():
        raise SourceError(f"{root} is not a folder of drives: give a folder or a manifest file")
    root = root.resolve()
    skip = None if skip is None else skip.resolve()
    found: dict[tuple[Path, str], dict[str, list[Path]]] = {}
    for path in sorted(root.rglob("*")):
        if skip is not None and path.is_relative_to(skip):
            continue
        kind, stem = _kind(path.name)
        if kind is not None and path.is_file():
            found.setdefault((path.parent, stem), {}).setdefault(kind, []).append(path)
    specs = []
    for (folder, stem), files in found.items():
        name = (folder / stem).relative_to(root).as_posix()
        can_logs, nmeas = files.get("can", []), files.get("nmea", [])
        can_log = can_logs[0] if can_logs else None
        nmea = nmeas[0] if nmeas else None
        chosen = profile or _profile_beside(folder, stem, root)
        problem = None
        if len(can_logs) > 1 or len(nmeas) > 1:
            problem = (
                f"more than one file for drive {name}: "
                f"{', '.join(p.name for p in can_logs + nmeas)}; keep one CAN log and one NMEA file"
            )
        elif can_log is None:
            problem = (
                f"no CAN log beside {nmea}: expected {stem}.log (or {', '.join(CAN_SUFFIXES)})"
            )
        elif nmea is None:
            problem = f"no NMEA file beside {can_log}: expected {stem}.nmea (or {stem}.nmea.gz)"
        elif chosen is None and need_profile:
            problem = (
                f"no profile for {name}: give --profile, or put {stem}.toml or {FOLDER_PROFILE} "
                "beside it"
            )
        specs.append(
            DriveSpec(name, can_log, nmea, chosen, truth=_truth_beside(can_log), problem=problem)
        )
    if not specs:
        raise SourceError(
            f"no drives under {root}: expected NAME.log (candump -L, or {', '.join(CAN_SUFFIXES)})"
            " beside NAME.nmea"
        )
    return specs


def _kind(filename: str) -> tuple[Literal["can", "nmea"] | None, str]:
    """Whether a file is a CAN log or an NMEA file, and its drive's name (the name less that)."""
    for suffix in NMEA_SUFFIXES:
        if filename.endswith(suffix) and len(filename) > len(suffix):
            return "nmea", filename.removesuffix(suffix)
    for suffix in CAN_SUFFIXES:
        if filename.endswith(suffix) and len(filename) > len(suffix):
            return "can", filename.removesuffix(suffix)
    return None, filename


def _profile_beside(folder: Path, stem: str, root: Path) -> Path | None:
    if (folder / f"{stem}.toml").is_file():
        return folder / f"{stem}.toml"
    for parent in (folder, *folder.parents):
        if (parent / FOLDER_PROFILE).is_file():
            return parent / FOLDER_PROFILE
        if parent == root:
            break
    return None


def _truth_beside(can_log: Path | None) -> Path | None:
    if can_log is None:
        return None
    _, stem = _kind(can_log.name)
    truth = can_log.with_name(f"{stem}.json")
    return truth if truth.is_file() else None


def read_manifest(
    path: Path, *, profile: Path | None, need_profile: bool = True
) -> list[DriveSpec]:
    """The drives a manifest lists: a CSV with a header, or a TOML file of ``[[drive]]`` tables.

    Columns (keys): ``can`` and ``nmea`` (required), ``profile``, ``gps_offset`` ('auto' or
    seconds) and ``name`` (default: the CAN log's name). Relative paths are read against the
    manifest's folder. A TOML manifest may give a top-level ``profile`` for every drive; a
    drive's own profile wins over it, and over ``profile`` (--profile).
    """
    try:
        text = path.read_text(encoding="utf-8-sig")  # a CSV saved by a spreadsheet
    except (OSError, UnicodeDecodeError) as exc:
        raise SourceError(f"cannot read the manifest {path}: {exc}") from None
    if path.suffix.lower() == ".toml":
        rows, default = _toml_rows(text, path)
        profile = _resolve(default, path.parent) or profile
    else:
        rows = _csv_rows(text, path)
    specs = []
    for n, row in enumerate(rows, start=1):
        can_log = _resolve(row.get("can"), path.parent)
        nmea = _resolve(row.get("nmea"), path.parent)
        chosen = _resolve(row.get("profile"), path.parent) or profile
        _, stem = _kind(can_log.name) if can_log is not None else (None, f"drive{n}")
        name = row.get("name") or stem
        missing = [key for key in REQUIRED_COLUMNS if not row.get(key)]
        problem = None
        if missing:
            problem = f"{path} drive {n}: no {' or '.join(missing)} given"
        elif chosen is None and need_profile:
            problem = f"{path} drive {n}: no profile given: add a profile column, or give --profile"
        specs.append(
            DriveSpec(
                name,
                can_log,
                nmea,
                chosen,
                gps_offset=row.get("gps_offset") or None,
                truth=_truth_beside(can_log),
                problem=problem,
            )
        )
    if not specs:
        raise SourceError(f"the manifest {path} lists no drives")
    return _unique_names(specs)


def _csv_rows(text: str, path: Path) -> list[dict[str, str]]:
    reader = csv.DictReader(io.StringIO(text))
    columns = [c.strip() for c in reader.fieldnames or ()]
    _check_columns(columns, path)
    return [
        {key.strip(): (value or "").strip() for key, value in row.items() if key is not None}
        for row in reader
    ]


def _toml_rows(text: str, path: Path) -> tuple[list[dict[str, str]], str | None]:
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SourceError(f"the manifest {path} is not valid TOML: {exc}") from None
    drives = document.get("drive", [])
    if not isinstance(drives, list) or not all(isinstance(d, dict) for d in drives):
        raise SourceError(f"the manifest {path}: each drive is a [[drive]] table")
    rows: list[dict[str, str]] = []
    for drive in drives:
        _check_columns(list(drive), path)
        rows.append({key: str(value) for key, value in drive.items()})
    default = document.get("profile")
    return rows, None if default is None else str(default)


def _check_columns(columns: Sequence[str], path: Path) -> None:
    unknown = sorted(set(columns) - set(MANIFEST_COLUMNS))
    absent = [c for c in REQUIRED_COLUMNS if c not in columns]
    if unknown or absent:
        raise SourceError(
            f"the manifest {path} has "
            + (f"unknown columns {', '.join(unknown)}" if unknown else "")
            + ("; " if unknown and absent else "")
            + (f"no {' or '.join(absent)} column" if absent else "")
            + f": its columns are {', '.join(MANIFEST_COLUMNS)} (can and nmea required)"
        )


def _resolve(value: str | None, base: Path) -> Path | None:
    if not value:
        return None
    path = Path(value).expanduser()
    return path if path.is_absolute() else base / path


def _unique_names(specs: list[DriveSpec]) -> list[DriveSpec]:
    """Two drives of one name (two cars' 'can0.log') get '~2', '~3': one events file each."""
    seen: dict[str, int] = {}
    unique = []
    for spec in specs:
        seen[spec.name] = seen.get(spec.name, 0) + 1
        if seen[spec.name] > 1:
            spec = replace(spec, name=f"{spec.name}~{seen[spec.name]}")
        unique.append(spec)
    return unique


# -- what the events say --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class EventsDigest:
    """What a drive's summary table row needs of its JSON-lines events."""

    start: float | None
    end: float | None
    counts: dict[str, int]
    alarm_times: tuple[float, ...]


def read_events(events: Path) -> EventsDigest:
    """The started and summary events' times, the summary's counts and every alarm's time."""
    start = end = None
    counts: dict[str, int] = {}
    alarm_times: list[float] = []
    with events.open() as handle:
        for line in handle:
            event = json.loads(line)
            kind = event.get("event")
            if kind == "started":
                start = float(event["time"])
            elif kind == "spoofing_detected":
                alarm_times.append(float(event["time"]))
            elif kind == "summary":
                end = float(event["time"])
                counts = event.get("counts", {})
    return EventsDigest(start, end, counts, tuple(alarm_times))


def drive_row(
    name: str,
    digest: EventsDigest,
    status: Status,
    *,
    truth: Path | None,
    events: str,
    error: str = "",
) -> DriveRow:
    """A drive's row from its events' digest.

    An alarm is false when it is raised before a spoofing attack starts, or anywhere on a drive
    whose truth shows none (the rule of ``evaluation.scoring``); without a truth file only a drive
    with no alarm is known to be free of false ones.
    """
    false_alarms = None
    if truth is not None:
        attack_start = _attack_start(truth)
        false_alarms = sum(attack_start is None or t < attack_start for t in digest.alarm_times)
    start, end = digest.start, digest.end
    return DriveRow(
        name=name,
        status=status,
        duration_s=end - start if start is not None and end is not None else None,
        frames=digest.counts.get("frames", 0),
        fixes=digest.counts.get("fixes", 0),
        alarms=len(digest.alarm_times),
        false_alarms=false_alarms,
        bad_inputs=digest.counts.get("bad_inputs", 0),
        error=error,
        events=events,
    )


def _attack_start(truth: Path) -> float | None:
    """When the spoofing in a simulated drive's truth file starts; None when it has none."""
    fixture = Fixture(truth.stem, truth, truth, json.loads(truth.read_text()))
    return fixture.attack_start if fixture.attack in SPOOFING_ATTACKS else None


# -- the summary table ----------------------------------------------------------------------------

SUMMARY_COLUMNS = (
    "drive",
    "status",
    "duration_s",
    "frames",
    "fixes",
    "alarms",
    "false_alarm_free",
    "bad_inputs",
    "error",
    "events",
)


def _cells(row: DriveRow) -> list[str]:
    free = row.false_alarm_free
    return [
        row.name,
        row.status,
        "" if row.duration_s is None else f"{row.duration_s:.1f}",
        *("" if n is None else str(n) for n in (row.frames, row.fixes, row.alarms)),
        "" if free is None or row.status == "failed" else ("yes" if free else "no"),
        "" if row.bad_inputs is None else str(row.bad_inputs),
        row.error,
        row.events,
    ]


def summary_csv(rows: Sequence[DriveRow]) -> str:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(SUMMARY_COLUMNS)
    writer.writerows(_cells(row) for row in rows)
    return out.getvalue()


def summary_markdown(rows: Sequence[DriveRow]) -> str:
    """The table for people: the totals first, then one line per drive (events files left out)."""
    ran = [r for r in rows if r.status != "failed"]
    hours = sum(r.duration_s or 0.0 for r in ran) / 3600.0
    frames = sum(r.frames or 0 for r in ran)
    lines = [
        f"{plural(len(rows), 'drive')}: {sum(r.status == 'ok' for r in rows)} ok, "
        f"{sum(r.status == 'nothing tested' for r in rows)} with nothing tested, "
        f"{sum(r.status == 'failed' for r in rows)} failed; {hours:.2f} h, "
        f"{plural(frames, 'frame')}, {plural(sum(r.alarms or 0 for r in ran), 'alarm')}.",
        "",
        "| drive | status | duration | frames | fixes | alarms | false-alarm-free? "
        "| bad inputs | error |",
        "|---|---|--:|--:|--:|--:|---|--:|---|",
    ]
    for row in rows:
        cells = _cells(row)[:-1]
        cells[2] = number_or_dash(row.duration_s, " s")
        cells = [c.replace("|", "\\|").replace("\n", " ") or "—" for c in cells]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# -- runners --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RunnerFailure:
    """A task the runner could not run to its end (its worker died, or lost its scheduler)."""

    message: str


class Runner(Protocol):
    """Runs one function over many items, yielding each (index, result) as it is done."""

    def run(
        self, fn: Callable[[T], R], items: Sequence[T]
    ) -> Iterator[tuple[int, R | RunnerFailure]]: ...

    def __enter__(self) -> Runner: ...

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None: ...


class LocalPool:
    """Processes on this machine: ``jobs`` at once (default: every core)."""

    def __init__(self, jobs: int | None = None) -> None:
        self.jobs = jobs or os.cpu_count() or 1
        self.where = f"{self.jobs} local process{'es' if self.jobs > 1 else ''}"

    def __enter__(self) -> LocalPool:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        return None

    def run(
        self, fn: Callable[[T], R], items: Sequence[T]
    ) -> Iterator[tuple[int, R | RunnerFailure]]:
        if not items:
            return
        with ProcessPoolExecutor(max_workers=min(self.jobs, len(items))) as pool:
            futures: dict[Future[R], int] = {
                pool.submit(fn, item): n for n, item in enumerate(items)
            }
            for future in as_completed(futures):
                try:
                    result: R | RunnerFailure = future.result()
                except BrokenProcessPool as exc:
                    result = RunnerFailure(
                        f"its worker process died ({exc}): out of memory? try fewer --jobs"
                    )
                yield futures[future], result


class DaskRunner:
    """An existing Dask distributed cluster, through its scheduler's address (``tcp://HOST:PORT``).

    Its workers run the same function on the same paths: they need canspoofd installed and the
    drives (and the output folder) on a file system they share with this machine.
    """

    def __init__(self, address: str, *, timeout_s: float = 10.0) -> None:
        self.address = address
        self.where = f"the Dask cluster at {address}"
        self.timeout_s = timeout_s
        self._client: Any = None

    def __enter__(self) -> DaskRunner:
        try:
            from distributed import Client
        except ImportError:
            raise CanspoofdError(
                "--scheduler runs on Dask distributed, which is not installed: "
                "pip install 'canspoofd[fleet]'"
            ) from None
        try:
            # distributed leaves Client and as_completed unannotated.
            self._client = Client(self.address, timeout=self.timeout_s)  # type: ignore[no-untyped-call]
        except (OSError, TimeoutError) as exc:
            raise SourceError(
                f"cannot reach the Dask scheduler at {self.address} ({exc}): is `dask scheduler` "
                "running there, and is the address its tcp://HOST:PORT?"
            ) from None
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def run(
        self, fn: Callable[[T], R], items: Sequence[T]
    ) -> Iterator[tuple[int, R | RunnerFailure]]:
        from distributed import as_completed as dask_completed

        if not items:
            return
        # pure=False: two drives with equal arguments are still two tasks.
        futures = self._client.map(fn, list(items), pure=False)
        index = {future.key: n for n, future in enumerate(futures)}
        for future in dask_completed(futures):  # type: ignore[no-untyped-call]
            try:
                result: R | RunnerFailure = future.result()
            except Exception as exc:  # whatever the cluster raised, it is this one drive's row
                result = RunnerFailure(f"the Dask cluster could not run it: {exc!r}")
            yield index[future.key], result
