"""The recording of a controller run: raw CAN traffic, a rerun recording and a summary.

A run writes one folder (default ``logs/<YYYYmmdd-HHMMSS>-<task>/``)::

    run.json      what the run is: task, state and measured names, start time, versions;
                  written first (atomically) and updated at close
    can.log       every frame sent and received, python-can's canutils format (``candump -L``)
                  with the direction (`` R`` / `` T``); flushed once per control cycle
    run.rrd       a rerun recording with a blueprint: timelines ``step`` and ``time``, entities
                  ``/<task>/state/<name>``, ``/<task>/measured/<name>``, ``/<task>/action``,
                  and for the P3-AT ``/world/path`` and ``/world/goal``
    summary.json  written last, atomically, by :meth:`RunRecorder.close`; its presence means
                  the run closed cleanly

Crash safety (docs/recording.md has the measurements): the CAN log is flushed to the operating
system at the end of every :meth:`RunRecorder.cycle`, so a ``kill -9`` loses at most the cycle
in progress, and a half-written last line is reported by :func:`read_can_log` rather than
misread. The rrd gets the cycles in batches of ``rrd_batch`` (200, 10 s at 20 Hz) through
rerun's background batcher (0.2 s tick): a ``kill -9`` loses up to about ``rrd_batch`` cycles
plus the tick, which ``hil replay`` rebuilds from the CAN log, and leaves the file without its
footer, which
``RrdReader(...).stream()`` still reads (``rerun rrd verify`` then fails: no footer).

``python -m hil.recording bench`` measures the cost of :meth:`RunRecorder.cycle`.
"""

from __future__ import annotations

import copy
import io
import json
import math
import os
import platform
import re
import tempfile
import threading
import time
import uuid
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any, Final

import can
import rerun as rr
import rerun.blueprint as rrb

__all__ = [
    "CAN_FORMATS",
    "RUN_FORMAT",
    "RUN_FORMAT_VERSION",
    "RunRecorder",
    "default_run_folder",
    "read_can_log",
    "write_json_atomic",
]

RUN_FORMAT: Final = "crpi-hil-run"
RUN_FORMAT_VERSION: Final = 1

CAN_FORMATS: Final = (".log", ".asc", ".trc")
"""The CAN log formats a run can be recorded in: python-can's text formats that keep the
direction and can be flushed line by line. ``.log`` (canutils) is the default and the one
:func:`read_can_log` checks line by line. ``.csv`` drops the direction and ``.blf`` buffers
128 KiB objects in memory (a kill lost 591 of 1,501 cycles), so neither is offered."""

APPLICATION_ID: Final = "crpi-hil"

_TEXT_READERS: Final[dict[str, type[can.CanutilsLogReader | can.ASCReader | can.TRCReader]]] = {
    ".log": can.CanutilsLogReader,
    ".asc": can.ASCReader,
    ".trc": can.TRCReader,
}

_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*")

# One line of python-can's CanutilsLogWriter (candump -L plus a direction): timestamp,
# channel, id#data (or id#R[dlc] for remote frames, id##<flags><data> for CAN FD), R or T.
_CANUTILS_LINE = re.compile(
    r"\(\d+(?:\.\d+)?\) \S+ (?:[0-9A-F]{3}|[0-9A-F]{8})#"
    r"(?:R\d*|#[0-9A-F](?:[0-9A-F]{2})*|(?:[0-9A-F]{2})*)(?: [RT])?",
    re.IGNORECASE,
)


# Which measured signal shows the same quantity as a state component, for the blueprint's
# "state vs measured" views. Names that agree pair up by themselves (P3-AT: y, theta).
def _task_layout(task_name: str) -> Any:
    """The task called ``task_name`` (its ``rerun_*`` layout), None for a name no task has."""
    from hil.tasks import TASKS

    return TASKS.get(task_name)


def _crpi_hil_version() -> str:
    from importlib import metadata

    try:
        return metadata.version("crpi-hil")
    except metadata.PackageNotFoundError:
        pass
    pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
    try:
        import tomllib

        with pyproject.open("rb") as f:
            project = tomllib.load(f)["project"]
        if project["name"] == "crpi-hil":
            return str(project["version"])
    except (OSError, KeyError, ValueError):
        pass
    return "unknown"


def _json_default(obj: Any) -> Any:
    """numpy scalars and arrays (anything with ``tolist``) and paths; else TypeError."""
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serializable: {obj!r}")


def _fsync_path(path: Path) -> None:
    """fsync a file, or a folder to make a rename or a new file in it durable (POSIX; a no-op
    where unsupported)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_json_atomic(path: str | os.PathLike[str], obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` so that readers see the old file or the new one.

    The text goes to a temporary file in the same folder, is fsynced, and replaces ``path``
    with ``os.replace``; the folder is fsynced after. numpy scalars and arrays are written as
    numbers and lists. Raises TypeError (before touching the disk) for anything else that JSON
    cannot hold.
    """
    from crpi._io import atomic_write

    data = (json.dumps(obj, indent=2, default=_json_default) + "\n").encode("utf-8")
    atomic_write(path, lambda fh: fh.write(data), mode=0o644, sync_folder=True)


def default_run_folder(task_name: str, root: str | os.PathLike[str] = "logs") -> Path:
    """``<root>/<YYYYmmdd-HHMMSS>-<task>`` (local time), with ``-2``, ``-3``, ... appended
    when that folder already exists and is not empty. The folder is not created."""
    name = _check_name("task_name", task_name)
    base = Path(root) / f"{time.strftime('%Y%m%d-%H%M%S')}-{name}"
    for n in range(1, 1000):
        candidate = base if n == 1 else base.with_name(f"{base.name}-{n}")
        if not candidate.exists() or (candidate.is_dir() and not any(candidate.iterdir())):
            return candidate
    raise FileExistsError(f"{base} and 998 numbered variants exist; choose a folder")


def _check_name(kind: str, name: object) -> str:
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        raise ValueError(
            f"{kind} must be a non-empty name of letters, digits, '_', '.', '-' "
            f"(it becomes a file and entity path), got {name!r}"
        )
    return name


def _check_names(kind: str, names: Sequence[str]) -> tuple[str, ...]:
    if isinstance(names, str):
        raise TypeError(f"{kind} must be a sequence of names, got the string {names!r}")
    out = tuple(_check_name(kind, n) for n in names)
    dupes = sorted({n for n in out if out.count(n) > 1})
    if dupes:
        raise ValueError(f"{kind} must be unique; repeated: {', '.join(dupes)}")
    return out


def _make_run_folder(folder: Path) -> None:
    """Create ``folder`` (and parents); an existing empty folder is accepted, anything else
    in the way is refused."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    try:
        folder.mkdir()
    except FileExistsError:
        if not folder.is_dir():
            raise FileExistsError(f"run folder {folder} exists and is not a folder") from None
        if any(folder.iterdir()):
            raise FileExistsError(
                f"run folder {folder} already holds a run (it is not empty); "
                "a recording never overwrites one: choose a new folder "
                "(default_run_folder gives a fresh one)"
            ) from None


class _Column:
    """The rows of one entity not yet sent to rerun."""

    __slots__ = ("path", "steps", "times", "values")

    def __init__(self, path: str) -> None:
        self.path = path
        self.steps: list[int] = []
        self.times: list[float] = []
        self.values: list[Any] = []

    def add(self, step: int, t: float, value: Any) -> None:
        self.steps.append(step)
        self.times.append(t)
        self.values.append(value)

    def clear(self) -> None:
        self.steps = []
        self.times = []
        self.values = []


class RunRecorder:
    """Records one controller run into a folder: CAN log, rerun recording, summary.

    Parameters
    ----------
    folder : path
        The run folder. Created with its parents; an existing empty folder is used, a
        non-empty one is refused with FileExistsError.
    task_name : str
        ``cartpole``, ``p3at`` or any name; it is the root of the rerun entity paths.
    state_names : sequence of str
        The filtered state's components, in the order :meth:`cycle` receives them.
    measured_names : sequence of str
        The raw measurement signals to record (e.g. the DBC signals of the encoder frame);
        other keys in the mapping given to :meth:`cycle` are ignored.
    can_format : {".log", ".asc", ".trc"}
        The CAN log format, see :data:`CAN_FORMATS`.
    metadata : mapping, optional
        Anything JSON can hold, stored under ``"metadata"`` in ``run.json``.
    pairs : mapping, optional
        ``{state name: measured name}`` shown together in one time series view; by default
        names that agree, plus ``x``/``cart_position`` and ``theta``/``pole_angle`` for
        ``cartpole``.
    path_xy : (str, str) or None, optional
        The measured signals that give the 2D position for ``/world/path``; by default
        ``("x", "y")`` for ``p3at`` when both are measured, else no world view.
    goal_y : float or None, optional
        The goal line ``y = goal_y`` under ``/world/goal``; by default the P3-AT task's.
    rrd_batch : int, optional
        Cycles buffered before they go to rerun as columns (``send_columns``, one call per
        entity); default 200 (10 s at 20 Hz). A ``send_columns`` call costs about 0.2 ms
        whatever its length, so batching makes :meth:`cycle` cheap on average (every 200th
        call pays a few ms); 1 costs over 1 ms per cycle and makes the file 40 times larger.
        rerun-sdk 0.41 also keeps memory per chunk sent (about 0.4 kB per entity and send,
        for the life of the stream): over an hour at 20 Hz the process grows by about 15 MB
        at 20 and 2.6 MB at 200 (docs/recording.md). The price: a ``kill -9`` loses up to
        ``rrd_batch`` cycles more of the rrd (the CAN log is unaffected, and ``hil replay``
        rebuilds the rrd from it). :meth:`flush_rrd` sends the buffer early.
    rrd_flush_tick : float or None, optional
        Seconds between the rerun batcher's flushes to the file (rerun's default, 0.2 s, or
        ``RERUN_FLUSH_TICK_SECS`` when None).
    start_unix : float or None, optional
        The run's start as a Unix time; now by default.
    fsync_interval : float or None, optional
        Also fsync the CAN log at most this often (seconds) inside :meth:`cycle`, against
        power loss. None (default): fsync only at close; a kill of the process loses nothing
        that was flushed, with or without fsync, and an fsync on the loop's thread can stall
        it (one took 54 ms here).

    Attributes
    ----------
    paths : dict
        ``{"can", "rrd", "summary", "meta"}`` -> the files of the run.
    cycles : int
        :meth:`cycle` calls so far.
    frames : dict
        ``{"rx": n, "tx": n}`` frames recorded so far.
    """

    def __init__(
        self,
        folder: str | os.PathLike[str],
        task_name: str,
        state_names: Sequence[str],
        measured_names: Sequence[str],
        *,
        can_format: str = ".log",
        metadata: Mapping[str, Any] | None = None,
        pairs: Mapping[str, str] | None = None,
        path_xy: tuple[str, str] | None = None,
        goal_y: float | None = None,
        rrd_batch: int = 200,
        rrd_flush_tick: float | None = None,
        fsync_interval: float | None = None,
        start_unix: float | None = None,
    ) -> None:
        self.folder = Path(folder)
        self.task_name = _check_name("task_name", task_name)
        self.state_names = _check_names("state_names", state_names)
        self.measured_names = _check_names("measured_names", measured_names)
        fmt = can_format.lower() if can_format.startswith(".") else f".{can_format.lower()}"
        if fmt not in CAN_FORMATS:
            raise ValueError(
                f"can_format must be one of {', '.join(CAN_FORMATS)} (text formats that keep "
                f"the direction and flush per cycle), got {can_format!r}"
            )
        self.can_format = fmt
        self.pairs = self._resolve_pairs(pairs)
        self.path_xy = self._resolve_path_xy(path_xy)
        task = _task_layout(self.task_name)
        if goal_y is None and self.path_xy is not None and task is not None:
            goal_y = task.rerun_goal_y
        self.goal_y = goal_y
        if fsync_interval is not None and not fsync_interval >= 0:
            raise ValueError(f"fsync_interval must be >= 0 seconds or None, got {fsync_interval}")
        self.fsync_interval = fsync_interval
        if isinstance(rrd_batch, bool) or not isinstance(rrd_batch, int) or rrd_batch < 1:
            raise ValueError(f"rrd_batch must be an integer >= 1 (cycles), got {rrd_batch!r}")
        self.rrd_batch = rrd_batch
        meta_extra = dict(metadata or {})
        json.dumps(meta_extra, default=_json_default)  # TypeError before anything is created

        _make_run_folder(self.folder)
        self.paths: dict[str, Path] = {
            "can": self.folder / f"can{fmt}",
            "rrd": self.folder / "run.rrd",
            "summary": self.folder / "summary.json",
            "meta": self.folder / "run.json",
        }
        self.cycles = 0
        self.frames = {"rx": 0, "tx": 0}
        self.frames_after_close = 0
        self._closed = False
        self._warm = False
        self._lock = threading.Lock()
        self._last_fsync = time.monotonic()
        # The recording's start (rerun's recording start time; ``time`` counts from it);
        # ``hil replay`` passes the log's first timestamp.
        self._start_unix = time.time() if start_unix is None else float(start_unix)
        self._path_prev: tuple[float, float] | None = None
        self._x_range: list[float] | None = None

        t = self.task_name
        self._state_paths = tuple(f"/{t}/state/{n}" for n in self.state_names)
        self._measured_paths = tuple((n, f"/{t}/measured/{n}") for n in self.measured_names)
        self._action_path = f"/{t}/action"
        # Per entity, the rows not yet sent to rerun.
        self._state_cols = tuple(_Column(p) for p in self._state_paths)
        self._measured_cols = tuple((n, _Column(p)) for n, p in self._measured_paths)
        self._action_col = _Column(self._action_path)
        self._path_col = _Column("/world/path")
        self._columns = (
            *self._state_cols,
            *(c for _, c in self._measured_cols),
            self._action_col,
            self._path_col,
        )
        self._batch_steps: list[int] = []
        self._batch_times: list[float] = []

        self._meta: dict[str, Any] = {
            "format": RUN_FORMAT,
            "format_version": RUN_FORMAT_VERSION,
            "task": self.task_name,
            "state_names": list(self.state_names),
            "measured_names": list(self.measured_names),
            "pairs": dict(self.pairs),
            "files": {k: p.name for k, p in self.paths.items() if k != "meta"},
            "can_format": fmt,
            "started_at": datetime.fromtimestamp(self._start_unix, UTC).isoformat(),
            "started_unix": self._start_unix,
            "versions": {
                "crpi-hil": _crpi_hil_version(),
                "python-can": can.__version__,
                "rerun-sdk": rr.__version__,
                "python": platform.python_version(),
            },
            "metadata": meta_extra,
            "closed": False,
        }
        write_json_atomic(self.paths["meta"], self._meta)

        # "x": a second recorder on the same folder cannot truncate this log.
        can_file = self.paths["can"].open("x", encoding="utf-8", newline="")
        try:
            self._writer = self._open_writer(can_file)
            self._can_file = can_file
            self._rec = self._open_rrd(rrd_flush_tick)
        except BaseException:
            can_file.close()
            raise

    # -- construction helpers -------------------------------------------------------------

    def _resolve_pairs(self, pairs: Mapping[str, str] | None) -> dict[str, str]:
        if pairs is None:
            task = _task_layout(self.task_name)
            default = task.rerun_pairs if task is not None else {}
            out = {s: m for s, m in default.items() if m in self.measured_names}
            for s in self.state_names:
                if s not in out and s in self.measured_names:
                    out[s] = s
            return {s: out[s] for s in self.state_names if s in out}
        out = dict(pairs)
        for s, m in out.items():
            if s not in self.state_names or m not in self.measured_names:
                raise ValueError(
                    f"pairs maps state names to measured names; {s!r}: {m!r} is not "
                    f"(state {list(self.state_names)}, measured {list(self.measured_names)})"
                )
        return out

    def _resolve_path_xy(self, path_xy: tuple[str, str] | None) -> tuple[str, str] | None:
        if path_xy is None:
            task = _task_layout(self.task_name)
            xy = None if task is None else task.rerun_path_xy
            if xy is not None and set(xy) <= set(self.measured_names):
                return (xy[0], xy[1])
            return None
        if len(path_xy) != 2 or not all(n in self.measured_names for n in path_xy):
            raise ValueError(
                f"path_xy must name two measured signals of {list(self.measured_names)}, "
                f"got {path_xy!r}"
            )
        return (path_xy[0], path_xy[1])

    def _open_writer(self, can_file: io.TextIOWrapper) -> can.io.generic.TextIOMessageWriter:
        if self.can_format == ".log":
            return can.CanutilsLogWriter(can_file, channel="can0")
        if self.can_format == ".asc":
            return can.ASCWriter(can_file)
        return can.TRCWriter(can_file)

    def _open_rrd(self, flush_tick: float | None) -> rr.RecordingStream:
        config = None if flush_tick is None else rr.ChunkBatcherConfig(flush_tick=flush_tick)
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4(), batcher_config=config)
        rec.save(self.paths["rrd"], default_blueprint=self.blueprint())
        rec.send_recording_name(self.folder.name)
        rec.send_recording_start_time_nanos(int(self._start_unix * 1e9))
        return rec

    def blueprint(self) -> rrb.Blueprint:
        """The layout sent with the recording: per state component a time series of the
        filtered value and its measurement, the unpaired measurements, the action, and for a
        path task a 2D view of the trajectory up to the time cursor."""
        t = self.task_name
        views: list[rrb.View] = []
        for name, path in zip(self.state_names, self._state_paths, strict=True):
            contents = [path]
            if name in self.pairs:
                contents.append(f"/{t}/measured/{self.pairs[name]}")
            views.append(rrb.TimeSeriesView(name=name, contents=contents))
        paired = set(self.pairs.values())
        unpaired = [p for n, p in self._measured_paths if n not in paired]
        if unpaired:
            views.append(rrb.TimeSeriesView(name="measured", contents=unpaired))
        views.append(rrb.TimeSeriesView(name="action", contents=[self._action_path]))
        series = rrb.Grid(*views, name=t)
        if self.path_xy is None:
            layout: rrb.Container = series
        else:
            world = rrb.Spatial2DView(
                name="path (rerun 2D: y points down)",
                origin="/world",
                time_ranges=rrb.VisibleTimeRange(
                    "step",
                    start=rrb.TimeRangeBoundary.infinite(),
                    end=rrb.TimeRangeBoundary.cursor_relative(),
                ),
            )
            layout = rrb.Horizontal(series, world, column_shares=[3, 2])
        return rrb.Blueprint(layout, rrb.TimePanel(timeline="step"), collapse_panels=True)

    # -- the run --------------------------------------------------------------------------

    def warm_up(self) -> None:
        """Do rerun's expensive first calls before the real-time loop: log the static
        series styles (and the goal line) and build each archetype once. Idempotent;
        :meth:`cycle` calls it if it was not called."""
        if self._warm:
            return
        self._check_open()
        rec = self._rec
        for name, path in zip(self.state_names, self._state_paths, strict=True):
            rec.log(path, rr.SeriesLines(names=f"{name} (filtered)", widths=2.0), static=True)
        for name, path in self._measured_paths:
            rec.log(
                path,
                rr.SeriesPoints(names=f"{name} (measured)", markers="circle", marker_sizes=2.0),
                static=True,
            )
        rec.log(
            self._action_path,
            rr.SeriesLines(names="action", interpolation_mode="StepAfter"),
            static=True,
        )
        if self.path_xy is not None:
            self._log_goal(-1.0, 10.0)
            rr.LineStrips2D.columns(strips=[[[0.0, 0.0], [0.0, 0.0]]])
        # Build (not send) what flush_rrd sends, so that its first call is not the slow one.
        rr.Scalars.columns(scalars=[0.0])
        rr.TimeColumn("step", sequence=[0])
        rr.TimeColumn("time", duration=[0.0])
        rec.flush()
        self._warm = True

    def _log_goal(self, x0: float, x1: float) -> None:
        if self.goal_y is None:
            return
        g = float(self.goal_y)
        self._rec.log(
            "/world/goal",
            rr.LineStrips2D([[[x0, g], [x1, g]]], labels=[f"goal y = {g:g}"]),
            static=True,
        )

    def can_frame(self, msg: can.Message, *, rx: bool) -> None:
        """Record one frame sent (``rx=False``) or received (``rx=True``). Buffered; the
        next :meth:`cycle` flushes it. A frame without a timestamp (python-can's send does
        not stamp one) is stamped with ``time.time()``, the clock python-can's receivers
        use. The caller's message is not modified. Thread-safe (a Notifier thread may call
        it); after :meth:`close` frames are counted in ``frames_after_close`` and dropped."""
        rx = bool(rx)
        if msg.is_rx is not rx or not msg.timestamp:
            msg = copy.copy(msg)
            msg.is_rx = rx
            if not msg.timestamp:
                msg.timestamp = time.time()
        with self._lock:
            if self._closed:
                self.frames_after_close += 1
                return
            self._writer.on_message_received(msg)
            self.frames["rx" if rx else "tx"] += 1

    def cycle(
        self,
        step: int,
        t: float,
        state: Sequence[float] | None,
        measured: Mapping[str, float] | None,
        action: int | None,
    ) -> None:
        """Record one control cycle: ``step`` (cycle index) and ``t`` (seconds since the
        start) set the timelines; ``state`` (the filtered state, ``len(state_names)``
        values), ``measured`` (signal name -> value; names not in ``measured_names`` are
        ignored, missing ones skipped) and ``action`` (the action index) are logged when not
        None. Then the CAN log is flushed, so that a kill loses at most the next cycle.

        Raises RuntimeError after :meth:`close` and ValueError for a state of the wrong
        length (before anything of this cycle is logged).
        """
        if self._closed:
            raise RuntimeError(f"the recorder of {self.folder} is closed")
        if state is not None and len(state) != len(self._state_paths):
            raise ValueError(
                f"state must have {len(self._state_paths)} values "
                f"({', '.join(self.state_names)}), got {len(state)}"
            )
        if not self._warm:
            self.warm_up()
        try:
            if state is not None:
                for col, value in zip(self._state_cols, state, strict=True):
                    col.add(step, t, float(value))
            if measured is not None:
                for name, col in self._measured_cols:
                    signal = measured.get(name)
                    if signal is not None:
                        col.add(step, t, float(signal))
                if self.path_xy is not None:
                    self._add_path(step, t, measured, self.path_xy)
            if action is not None:
                self._action_col.add(step, t, float(action))
            self.cycles += 1
            self._batch_steps.append(step)
            self._batch_times.append(t)
            if len(self._batch_steps) >= self.rrd_batch:
                self.flush_rrd()
        finally:
            self._flush_can()

    def _add_path(
        self, step: int, t: float, measured: Mapping[str, float], xy: tuple[str, str]
    ) -> None:
        x, y = measured.get(xy[0]), measured.get(xy[1])
        if x is None or y is None:
            return
        cur = (float(x), float(y))
        prev = cur if self._path_prev is None else self._path_prev
        self._path_col.add(step, t, (prev, cur))
        self._path_prev = cur
        if math.isfinite(cur[0]):
            if self._x_range is None:
                self._x_range = [cur[0], cur[0]]
            else:
                self._x_range[0] = min(self._x_range[0], cur[0])
                self._x_range[1] = max(self._x_range[1], cur[0])

    def flush_rrd(self) -> None:
        """Send the buffered cycles to rerun (one ``send_columns`` per entity with rows).
        :meth:`cycle` calls it every ``rrd_batch`` cycles and :meth:`close` at the end."""
        n = len(self._batch_steps)
        if n == 0:
            return
        rec = self._rec
        # A column with a row in every buffered cycle (the usual case) shares the time
        # columns: building them is a third of a send_columns call's cost.
        every_cycle = [
            rr.TimeColumn("step", sequence=self._batch_steps),
            rr.TimeColumn("time", duration=self._batch_times),
        ]
        self._batch_steps = []
        self._batch_times = []
        for col in self._columns:
            if not col.steps:
                continue
            if len(col.steps) == n:
                indexes = every_cycle
            else:
                indexes = [
                    rr.TimeColumn("step", sequence=col.steps),
                    rr.TimeColumn("time", duration=col.times),
                ]
            if col is self._path_col:
                columns: Any = rr.LineStrips2D.columns(strips=col.values)
            else:
                columns = rr.Scalars.columns(scalars=col.values)
            col.clear()
            rec.send_columns(col.path, indexes=indexes, columns=columns)

    def _flush_can(self) -> None:
        with self._lock:
            if self._can_file.closed:
                return
            self._can_file.flush()
            if self.fsync_interval is not None:
                now = time.monotonic()
                if now - self._last_fsync >= self.fsync_interval:
                    os.fsync(self._can_file.fileno())
                    self._last_fsync = now

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"the recorder of {self.folder} is closed")

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self, summary: Mapping[str, Any]) -> Path:
        """Close the CAN log (flush, fsync), finish the rrd (rerun writes its footer), update
        ``run.json`` and write ``summary`` to ``summary.json`` atomically, last. Returns the
        run folder. A second call does nothing and returns the folder.

        ``summary`` must be JSON-serializable (numpy values are fine); otherwise TypeError is
        raised before anything is closed, so the call can be repeated with a fixed summary.
        """
        if self._closed:
            return self.folder
        json.dumps(summary, default=_json_default)
        with self._lock:
            self._closed = True
            try:
                self._can_file.flush()
                os.fsync(self._can_file.fileno())
            finally:
                self._writer.stop()
        try:
            self.flush_rrd()
            if self.path_xy is not None and self._x_range is not None:
                lo, hi = self._x_range
                pad = max(0.5, 0.05 * (hi - lo))
                self._log_goal(lo - pad, hi + pad)
            self._rec.flush()
        finally:
            self._rec.disconnect()
        _fsync_path(self.paths["rrd"])
        self._meta.update(
            {
                "closed": True,
                "ended_at": datetime.now(UTC).isoformat(),
                "duration_s": time.time() - self._start_unix,
                "cycles": self.cycles,
                "frames": dict(self.frames),
            }
        )
        write_json_atomic(self.paths["meta"], self._meta)
        write_json_atomic(self.paths["summary"], summary)
        return self.folder

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Close with ``{"aborted": true, "error": ...}`` when leaving on an exception (an
        explicit :meth:`close` before wins), else with an empty summary."""
        if self._closed:
            return
        if exc_type is None:
            self.close({})
        else:
            self.close({"aborted": True, "error": f"{exc_type.__name__}: {exc}"})

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"RunRecorder({str(self.folder)!r}, task={self.task_name!r}, {state})"


def read_can_log(path: str | os.PathLike[str]) -> tuple[list[can.Message], dict[str, Any]]:
    """Read a CAN log up to where it is readable, and say what was wrong with it.

    python-can's readers misread or raise on a half-written last line (docs/recording.md),
    which is what a killed recorder leaves. Here an unterminated last line is dropped and
    reported as ``cut_off``; in a ``.log`` file every complete line is checked against the
    canutils syntax and lines that fail are skipped and counted in ``bad_lines``. For
    ``.asc`` and ``.trc`` the complete lines go through python-can's reader, and an error
    stops the reading there (counted as one bad line). Other formats are read with
    ``can.LogReader`` until an error (``cut_off``).

    Returns
    -------
    messages : list of can.Message
    report : dict
        ``path``, ``format``, ``frames``, ``rx``, ``tx``, ``cut_off`` (the file ends inside a
        record), ``cut_bytes`` (bytes of the dropped partial record), ``bad_lines``, and
        ``error`` (the first parse error, or None).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    report: dict[str, Any] = {
        "path": str(path),
        "format": suffix,
        "frames": 0,
        "rx": 0,
        "tx": 0,
        "cut_off": False,
        "cut_bytes": 0,
        "bad_lines": 0,
        "error": None,
    }
    messages: list[can.Message] = []
    if suffix in CAN_FORMATS:
        raw = path.read_bytes()
        end = raw.rfind(b"\n") + 1
        if end < len(raw):
            report["cut_off"] = True
            report["cut_bytes"] = len(raw) - end
        text = raw[:end].decode("utf-8", errors="replace")
        if suffix == ".log":
            good = []
            for line in text.splitlines():
                s = line.strip()
                if not s:
                    continue
                if _CANUTILS_LINE.fullmatch(s):
                    good.append(s)
                else:
                    report["bad_lines"] += 1
                    if report["error"] is None:
                        report["error"] = f"not a canutils line: {s[:80]!r}"
            text = "\n".join(good) + "\n"
        reader = _TEXT_READERS[suffix](io.StringIO(text))
        try:
            for msg in reader:
                messages.append(msg)
        except (ValueError, IndexError, TypeError, KeyError) as exc:
            report["bad_lines"] += 1
            report["error"] = report["error"] or f"{type(exc).__name__}: {exc}"
    else:
        try:
            with can.LogReader(path) as any_reader:
                for msg in any_reader:
                    messages.append(msg)
        except Exception as exc:  # any reader's error on a damaged file: report, not raise
            report["cut_off"] = True
            report["error"] = f"{type(exc).__name__}: {exc}"
    report["frames"] = len(messages)
    report["rx"] = sum(1 for m in messages if m.is_rx)
    report["tx"] = report["frames"] - report["rx"]
    return messages, report


def _bench(
    n: int = 2000, *, rrd_batch: int = 200, fsync_interval: float | None = None
) -> dict[str, Any]:
    """Microseconds per ``cycle()`` (median, mean, p99, max) for cartpole: 4 state values,
    2 measured signals and the action, with the 3 frames of a cycle recorded before it (their
    ``can_frame`` calls are timed apart), and the process's resident memory (VmRSS) after
    warm-up and before close: rerun keeps memory per chunk sent, so its growth depends on
    ``rrd_batch`` (``--cycles 72000`` is one hour at 20 Hz). The run goes to a temporary
    folder, removed after."""
    import shutil
    import statistics
    from array import array

    def rss_mb() -> float | None:
        try:
            with open("/proc/self/status", encoding="ascii") as fh:
                for line in fh:
                    if line.startswith("VmRSS:"):
                        return int(line.split()[1]) / 1024
        except OSError:
            pass
        return None

    root = Path(tempfile.mkdtemp(prefix="crpi-hil-bench-"))
    try:
        from hil.tasks import CARTPOLE

        rec = RunRecorder(
            root / "run",
            CARTPOLE.name,
            CARTPOLE.state_names,
            CARTPOLE.measured_signals,
            rrd_batch=rrd_batch,
            fsync_interval=fsync_interval,
        )
        t = time.perf_counter()
        rec.warm_up()
        warm_up_s = time.perf_counter() - t
        rss_start = rss_mb()
        sync = can.Message(arbitration_id=0x080, data=[0], is_extended_id=False)
        enc = can.Message(arbitration_id=0x180, data=bytes(8), is_extended_id=False)
        cmd = can.Message(arbitration_id=0x200, data=bytes(8), is_extended_id=False)
        # Preallocated, so the timings themselves do not add to the RSS growth measured.
        frame_us = array("d", bytes(8 * n))
        cycle_us = array("d", bytes(8 * n))
        for i in range(n):
            a = time.perf_counter()
            rec.can_frame(sync, rx=False)
            enc.timestamp = time.time()
            rec.can_frame(enc, rx=True)
            rec.can_frame(cmd, rx=False)
            b = time.perf_counter()
            measured = {"cart_position": 0.01 * i, "pole_angle": 0.02}
            rec.cycle(i, i * 0.05, (0.01 * i, 0.1, 0.02, 0.3), measured, i % 3)
            c = time.perf_counter()
            frame_us[i] = (b - a) * 1e6
            cycle_us[i] = (c - b) * 1e6
            time.sleep(0.001)
        rss_end = rss_mb()
        t = time.perf_counter()
        rec.close({"bench_cycles": n})
        close_s = time.perf_counter() - t
        rrd_bytes = rec.paths["rrd"].stat().st_size
    finally:
        shutil.rmtree(root, ignore_errors=True)

    def q(xs: Sequence[float], p: float) -> float:
        return sorted(xs)[min(len(xs) - 1, int(p * len(xs)))]

    return {
        "cycles": n,
        "rrd_batch": rrd_batch,
        "fsync_interval": fsync_interval,
        "cycle_us": {
            "median": round(statistics.median(cycle_us), 1),
            "mean": round(statistics.fmean(cycle_us), 1),
            "p99": round(q(cycle_us, 0.99), 1),
            "max": round(max(cycle_us), 1),
        },
        "can_frame_x3_us": {
            "median": round(statistics.median(frame_us), 1),
            "p99": round(q(frame_us, 0.99), 1),
        },
        "warm_up_s": round(warm_up_s, 4),
        "close_s": round(close_s, 4),
        "rrd_bytes_per_cycle": round(rrd_bytes / n, 1),
        "rss_mb_after_warm_up": None if rss_start is None else round(rss_start, 1),
        "rss_growth_mb": (
            None if rss_start is None or rss_end is None else round(rss_end - rss_start, 2)
        ),
    }


if __name__ == "__main__":  # pragma: no cover - a measurement, not a test
    import argparse

    parser = argparse.ArgumentParser(prog="python -m hil.recording")
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("bench", help="measure the cost of RunRecorder.cycle()")
    bench.add_argument("--cycles", type=int, default=2000)
    bench.add_argument("--rrd-batch", type=int, default=200)
    bench.add_argument("--fsync-interval", type=float, default=None)
    args = parser.parse_args()
    result = _bench(args.cycles, rrd_batch=args.rrd_batch, fsync_interval=args.fsync_interval)
    print(json.dumps(result, indent=2))
