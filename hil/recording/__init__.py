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
footer, which ``RrdReader(...).stream()`` still reads (``rerun rrd verify`` then fails: no
footer).

Layout, one module per job; each imports only those listed before it:

- :mod:`~hil.recording.atomic_json`, :func:`write_json_atomic` (the run's JSON files, over
  :func:`crpi._io.atomic_write`);
- :mod:`~hil.recording.canlog`, the CAN log: :data:`CAN_FORMATS`, python-can's writer for
  each, and :func:`read_can_log` (with the canutils line check);
- :mod:`~hil.recording.rerun_view`, the rerun side: entity paths, blueprint, series styles,
  the cycles sent to ``run.rrd`` as batched columns (:class:`~hil.recording.rerun_view.RerunView`);
- :mod:`~hil.recording.run_folder`, :class:`RunRecorder` (the folder, ``run.json`` and
  ``summary.json``, and the two recordings above driven per cycle) and
  :func:`default_run_folder`.

The public names are re-exported here; import them from ``hil.recording``. The cost of
:meth:`RunRecorder.cycle` is measured by ``python -m benchmarks.recording`` (from a source
checkout).
"""

from hil.recording.atomic_json import write_json_atomic
from hil.recording.canlog import CAN_FORMATS, read_can_log
from hil.recording.run_folder import (
    RUN_FORMAT,
    RUN_FORMAT_VERSION,
    RunRecorder,
    default_run_folder,
)

__all__ = [
    "CAN_FORMATS",
    "RUN_FORMAT",
    "RUN_FORMAT_VERSION",
    "RunRecorder",
    "default_run_folder",
    "read_can_log",
    "write_json_atomic",
]
