"""Reproduce the paper's experiments (issue 6): ``python -m benchmarks.reproduce``.

What the command runs, section by section, and its options are its ``--help``: the docstring
of ``benchmarks.reproduce.cli``. One module per section; each section has a ``*_section``
function (it runs the section's jobs and returns its results), a ``*_figure`` and a ``*_table``
(its block of docs/RESULTS.md):

    curves.py    the learning-curve sweep that sections 1 and 1b share: the variants, one
                 (run, variant) job, the jobs on joblib or a Dask cluster (``run_sweep``),
                 ``summarise``, the curves' plot; the cart-pole protocols it learns under
    pendulum.py  section 1, ``pendulum``: learning curves on the LSPI pendulum
    cartpole.py  section 1b, ``cartpole``: the same sweep on the cart-pole
    p3at.py      section 2, ``p3at``: P3-AT path tracking
    rig.py       section 3, ``rig``: CRPI against RPI in closed loop through the encoders and
                 the Kalman filter (``rig_episode``)
    cli.py       ``main``: the options, the sections chosen, the results JSON
                 (``benchmarks/results/reproduce[-quick].json``), docs/RESULTS.md, the figures
    __main__.py  ``python -m benchmarks.reproduce``

Every name of the former single module (benchmarks/reproduce.py) is re-exported here. A
constant is read in its own module: patch it there (``benchmarks.reproduce.rig.RIG_CAP``,
``benchmarks.reproduce.cli.ROOT``); setting it on this package changes only the re-export.
"""

from benchmarks.reproduce.cartpole import (
    _in_order,
    cartpole_figure,
    cartpole_section,
    cartpole_table,
)
from benchmarks.reproduce.cli import SECTIONS, _load, _parse_sections, main
from benchmarks.reproduce.curves import (
    CARTPOLE_CAP,
    CARTPOLE_PROTOCOLS,
    CARTPOLE_QUICK_DELTAS,
    EPISODES,
    MAX_STEPS,
    PAPER,
    Job,
    _curve,
    _curves_panel,
    _job,
    cartpole_box,
    learning_curve,
    run_sweep,
    summarise,
    variants,
)
from benchmarks.reproduce.p3at import (
    P3AT_CAP,
    _Fixed,
    _p3at_job,
    p3at_figure,
    p3at_section,
    p3at_table,
    p3at_track,
)
from benchmarks.reproduce.pendulum import figure, pendulum_section, table
from benchmarks.reproduce.rig import (
    RIG_CAP,
    RIG_EPISODES,
    RIG_METHODS,
    RIG_MIN_STEPS,
    RIG_QUICK_RUNS,
    RIG_RUNS,
    RIG_SETTINGS,
    RIG_TRACE,
    RIG_TRANSIENT,
    _map,
    _rig_job,
    _rig_order,
    rig_episode,
    rig_figure,
    rig_section,
    rig_table,
)

__all__ = [
    "CARTPOLE_CAP",
    "CARTPOLE_PROTOCOLS",
    "CARTPOLE_QUICK_DELTAS",
    "EPISODES",
    "MAX_STEPS",
    "P3AT_CAP",
    "PAPER",
    "RIG_CAP",
    "RIG_EPISODES",
    "RIG_METHODS",
    "RIG_MIN_STEPS",
    "RIG_QUICK_RUNS",
    "RIG_RUNS",
    "RIG_SETTINGS",
    "RIG_TRACE",
    "RIG_TRANSIENT",
    "SECTIONS",
    "Job",
    "_Fixed",
    "_curve",
    "_curves_panel",
    "_in_order",
    "_job",
    "_load",
    "_map",
    "_p3at_job",
    "_parse_sections",
    "_rig_job",
    "_rig_order",
    "cartpole_box",
    "cartpole_figure",
    "cartpole_section",
    "cartpole_table",
    "figure",
    "learning_curve",
    "main",
    "p3at_figure",
    "p3at_section",
    "p3at_table",
    "p3at_track",
    "pendulum_section",
    "rig_episode",
    "rig_figure",
    "rig_section",
    "rig_table",
    "run_sweep",
    "summarise",
    "table",
    "variants",
]
