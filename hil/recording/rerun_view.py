"""How a run looks in rerun, and its ``run.rrd``: :class:`RerunView` owns the entity paths, the
blueprint, the series styles and the recording stream, and sends the buffered cycles to the
file as columns; the ``resolve_*`` functions fill in a task's defaults (the task's
``rerun_*`` layout) for the state/measurement pairs, the 2D path and the goal line."""

from __future__ import annotations

import math
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Final

import rerun as rr
import rerun.blueprint as rrb

APPLICATION_ID: Final = "crpi-hil"


def _task_layout(task_name: str) -> Any:
    """The task called ``task_name`` (its ``rerun_*`` layout), None for a name no task has."""
    from hil.tasks import TASKS

    return TASKS.get(task_name)


def resolve_pairs(
    task_name: str,
    state_names: Sequence[str],
    measured_names: Sequence[str],
    pairs: Mapping[str, str] | None,
) -> dict[str, str]:
    """Which measured signal shows the same quantity as a state component, for the
    blueprint's "state vs measured" views: by default (``pairs`` None) the task's
    ``rerun_pairs`` plus the names that agree (P3-AT: y, theta); else ``pairs``, checked."""
    if pairs is None:
        task = _task_layout(task_name)
        default = task.rerun_pairs if task is not None else {}
        out = {s: m for s, m in default.items() if m in measured_names}
        for s in state_names:
            if s not in out and s in measured_names:
                out[s] = s
        return {s: out[s] for s in state_names if s in out}
    out = dict(pairs)
    for s, m in out.items():
        if s not in state_names or m not in measured_names:
            raise ValueError(
                f"pairs maps state names to measured names; {s!r}: {m!r} is not "
                f"(state {list(state_names)}, measured {list(measured_names)})"
            )
    return out


def resolve_path_xy(
    task_name: str, measured_names: Sequence[str], path_xy: tuple[str, str] | None
) -> tuple[str, str] | None:
    """The two measured signals of the ``/world/path`` view: by default the task's
    ``rerun_path_xy`` when both are measured (else no world view); else ``path_xy``, checked."""
    if path_xy is None:
        task = _task_layout(task_name)
        xy = None if task is None else task.rerun_path_xy
        if xy is not None and set(xy) <= set(measured_names):
            return (xy[0], xy[1])
        return None
    if len(path_xy) != 2 or not all(n in measured_names for n in path_xy):
        raise ValueError(
            f"path_xy must name two measured signals of {list(measured_names)}, got {path_xy!r}"
        )
    return (path_xy[0], path_xy[1])


def resolve_goal_y(
    task_name: str, path_xy: tuple[str, str] | None, goal_y: float | None
) -> float | None:
    """``goal_y``, or for a run with a world view the task's ``rerun_goal_y`` when None."""
    task = _task_layout(task_name)
    if goal_y is None and path_xy is not None and task is not None:
        goal_y = task.rerun_goal_y
    return goal_y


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


class RerunView:
    """The rerun recording of one run, streamed to ``path`` from construction on.

    Entities ``/<task>/state/<name>``, ``/<task>/measured/<name>``, ``/<task>/action`` and,
    with ``path_xy``, ``/world/path`` and ``/world/goal``; timelines ``step`` and ``time``.
    :meth:`add` buffers one cycle's rows, :meth:`flush` sends them (one ``send_columns`` per
    entity), :meth:`close` sends the rest and finishes the file. When to flush is the
    caller's choice (:class:`~hil.recording.RunRecorder` does every ``rrd_batch`` cycles).
    ``pairs``, ``path_xy`` and ``goal_y`` are taken as given (see the ``resolve_*``
    functions). Not thread-safe: one thread (the loop's) calls it.
    """

    def __init__(
        self,
        path: Path,
        task_name: str,
        state_names: Sequence[str],
        measured_names: Sequence[str],
        *,
        pairs: Mapping[str, str],
        path_xy: tuple[str, str] | None,
        goal_y: float | None,
        recording_name: str,
        start_unix: float,
        flush_tick: float | None = None,
    ) -> None:
        self.task_name = task_name
        self.state_names = tuple(state_names)
        self.measured_names = tuple(measured_names)
        self.pairs = pairs
        self.path_xy = path_xy
        self.goal_y = goal_y
        self._path_prev: tuple[float, float] | None = None
        self._x_range: list[float] | None = None

        t = task_name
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

        config = None if flush_tick is None else rr.ChunkBatcherConfig(flush_tick=flush_tick)
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4(), batcher_config=config)
        rec.save(path, default_blueprint=self.blueprint())
        rec.send_recording_name(recording_name)
        rec.send_recording_start_time_nanos(int(start_unix * 1e9))
        self._rec = rec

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

    def warm_up(self) -> None:
        """Do rerun's expensive first calls: log the static series styles (and the goal
        line) and build each archetype once."""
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
        # Build (not send) what flush sends, so that its first call is not the slow one.
        rr.Scalars.columns(scalars=[0.0])
        rr.TimeColumn("step", sequence=[0])
        rr.TimeColumn("time", duration=[0.0])
        rec.flush()

    def _log_goal(self, x0: float, x1: float) -> None:
        if self.goal_y is None:
            return
        g = float(self.goal_y)
        self._rec.log(
            "/world/goal",
            rr.LineStrips2D([[[x0, g], [x1, g]]], labels=[f"goal y = {g:g}"]),
            static=True,
        )

    def add(
        self,
        step: int,
        t: float,
        state: Sequence[float] | None,
        measured: Mapping[str, float] | None,
        action: int | None,
    ) -> int:
        """Buffer one cycle (``state`` must have one value per state name; None parts are
        skipped, measured names not recorded ignored). Returns the cycles buffered."""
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
        self._batch_steps.append(step)
        self._batch_times.append(t)
        return len(self._batch_steps)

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

    def flush(self) -> None:
        """Send the buffered cycles to rerun (one ``send_columns`` per entity with rows)."""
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

    def close(self) -> None:
        """Send the buffered cycles, log the goal line again over the x range driven, and
        finish the file (rerun writes its footer); the stream is disconnected even when
        that fails."""
        try:
            self.flush()
            if self.path_xy is not None and self._x_range is not None:
                lo, hi = self._x_range
                pad = max(0.5, 0.05 * (hi - lo))
                self._log_goal(lo - pad, hi + pad)
            self._rec.flush()
        finally:
            self._rec.disconnect()
