"""Reproduce the paper's experiments (issue 6): learning curves, P3-AT tracking, the rig.

    python -m benchmarks.reproduce [--quick] [--runs 50] [--rig-runs 50] [--jobs -1]
        [--scheduler ADDRESS] [--sections pendulum,p3at,cartpole,rig]

``--sections`` picks the sections to run (default all); the results of the others are kept
from the last run in ``benchmarks/results/reproduce[-quick].json``, and only the sections run
are rewritten in docs/RESULTS.md.

Section 1, ``pendulum``: learning curves on the LSPI pendulum
(``firmware_sim.plants.pendulum``). Each learning
run r (seed r) collects 200 random-policy episodes once. Every variant then learns from the
first N of them, for N in 10, 20, 50, 100, 150 and 200. CRPI's K-means and FCM centres are
warm-started from one N to the next, as the paper does, by reusing one subsampler over the
growing data. Each policy is evaluated on its own seeded pendulum, capped at 3,000 steps. The
results are the median and interquartile range of the balancing steps over the runs, and the
success rate (3,000 steps).

Variants (``../shared/paper/NOTES.md``):

* CRPI-kmeans and CRPI-fcm with K in {50, 80, 100, 120} and (l, k) in {(5, 25), (10, 10)},
  where l is the number of PVFs and k the number of neighbours;
* RPI-random with K = 100 at both (l, k);
* RPI-trajectory with epsilon in {0.02, 0.05, 0.1} at (l, k) = (10, 10);
* LSPI with the hand-made RBF basis of Lagoudakis and Parr.

PVFs use the normalized Laplacian, Nystrom extension and no constant feature, as the paper
describes. Our own defaults (``crpi.train.DEFAULTS``: 20 PVFs plus a constant, k-NN
extension) run beside them as ``crpi-kmeans (ours)``.

Each (run, variant) is one job. The jobs run on the local cores with joblib, or, with
``--scheduler ADDRESS``, on a Dask distributed cluster: the way past one machine. The results
are the same either way, because everything is seeded. ``--quick`` runs 10 runs of a reduced
variant set in a few minutes. Prints one JSON object, writes
``benchmarks/results/reproduce[-quick].json`` and a table and figure in docs/RESULTS.md.

Section 1b, ``cartpole``: the same sweep on the cart-pole task (``crpi-hil/CartPole-v0``,
reward at the 12-degree limit pi/15 and the 0.4 m track limit), tested up to 10,000 steps
from a start within +-0.05 of upright, under two exploration protocols: the paper's random
episodes from within +-0.05 of (0, 0, 0, 0), and the task's wider box
(``hil.tasks.CARTPOLE.start_spread``). The variants are those above, with LSPI on the 3^4
RBF grid and trajectory deltas of 0.02, 0.1 and 0.5. Same joblib / Dask machinery.

Section 2, ``p3at``, P3-AT path tracking: per run, 2,355 ten-step random episodes of the
emulator's P3-AT (about 23,550 samples); CRPI and RPI (30 PVFs, 20 neighbours) on graphs of
Z = 342 and Z = 692 samples, and each of the three fixed PD gain sets; the steps from
(0, 0, 0) to the absorbing band and the path of run 0, in a table and a figure. 10 runs (2
with --quick).

Section 3, ``rig``, the paper's rig setting: per run, 3,000 random episodes from the task's
box; CRPI (K-means) and RPI (random subset of the same size) with K = 400, 10 neighbours and
30 PVFs, and with the task's settings (K = 600, 20 neighbours, 100 PVFs); each policy runs
once in closed loop through the plant's encoders and the loop's Kalman filter, and the
variances of the measured angle and position while it balances are reported
(``rig_episode``). 50 runs (4 with --quick).
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from benchmarks._report import ROOT, emit, machine, revision, update_section, write_json
from benchmarks.reproduce.cartpole import cartpole_figure, cartpole_section, cartpole_table
from benchmarks.reproduce.p3at import p3at_figure, p3at_section, p3at_table
from benchmarks.reproduce.pendulum import figure, pendulum_section, table
from benchmarks.reproduce.rig import (
    RIG_QUICK_RUNS,
    RIG_RUNS,
    rig_figure,
    rig_section,
    rig_table,
)

SECTIONS = ("pendulum", "p3at", "cartpole", "rig")


def _parse_sections(text: str) -> tuple[str, ...]:
    chosen = tuple(dict.fromkeys(t.strip() for t in text.split(",") if t.strip()))
    unknown = [t for t in chosen if t not in SECTIONS]
    if unknown or not chosen:
        raise ValueError(
            f"unknown section(s) {', '.join(unknown) or '(none given)'}; "
            f"choose from {','.join(SECTIONS)}"
        )
    return chosen


def _load(name: str) -> dict[str, Any]:
    """The results file of an earlier run, so that a run of some sections keeps the others."""
    import json

    from benchmarks._report import RESULTS_DIR

    path = RESULTS_DIR / f"{name}.json"
    if not path.exists():
        return {}
    loaded: dict[str, Any] = json.loads(path.read_text())
    return loaded


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.reproduce",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--quick", action="store_true", help="10 runs, a reduced variant set")
    ap.add_argument("--runs", type=int, help="learning runs [50; 10 with --quick]")
    ap.add_argument(
        "--rig-runs", type=int, help=f"runs of the rig section [{RIG_RUNS}; {RIG_QUICK_RUNS} quick]"
    )
    ap.add_argument(
        "--sections",
        default=",".join(SECTIONS),
        help=f"comma-separated sections to run, of {','.join(SECTIONS)} [all]; the results "
        "of the others are kept from the last run",
    )
    ap.add_argument("--jobs", type=int, default=-1, help="joblib workers [all cores]")
    ap.add_argument("--scheduler", metavar="ADDRESS", help="a Dask scheduler, e.g. tcp://host:8786")
    ap.add_argument("--no-write", action="store_true", help="do not touch docs/ or results/")
    args = ap.parse_args(argv)
    runs = args.runs if args.runs is not None else (10 if args.quick else 50)
    rig_runs = args.rig_runs
    if rig_runs is None:
        rig_runs = RIG_QUICK_RUNS if args.quick else RIG_RUNS
    if runs < 1 or rig_runs < 1:
        ap.error("--runs and --rig-runs must be at least 1")
    try:
        sections = _parse_sections(args.sections)
    except ValueError as exc:
        ap.error(str(exc))
    name = "reproduce" + ("-quick" if args.quick else "")
    cmd = "python -m benchmarks.reproduce" + (" --quick" if args.quick else "")
    full_cmd = " ".join(
        ["python -m benchmarks.reproduce"]
        + [a for a in (sys.argv[1:] if argv is None else argv) if a != "--no-write"]
    )
    workers = f"Dask at {args.scheduler}" if args.scheduler else f"joblib, {args.jobs} jobs"
    fig_dir = ROOT / "docs" / "figures"
    write = not args.no_write
    if write:
        fig_dir.mkdir(parents=True, exist_ok=True)
    result = _load(name) if write else {}
    result["benchmark"] = "reproduce"
    result["machine"] = machine()
    timing = dict(result.get("timing", {}))
    out: dict[str, Any] = {"benchmark": "reproduce", "sections": list(sections)}
    t_all = time.perf_counter()

    if "pendulum" in sections:
        result.update(
            pendulum_section(
                runs, args.quick, n_jobs=args.jobs, scheduler=args.scheduler, workers=workers
            )
        )
        timing["pendulum"] = result["seconds"]
        out.update({k: result[k] for k in ("params", "summary", "seconds")})
        if write:
            figure(
                result["summary"],
                fig_dir / f"{name}-pendulum.png",
                f"LSPI pendulum, {runs} runs: `{cmd}`",
            )
            update_section(name, table(result, f"figures/{name}-pendulum.png"))

    if "p3at" in sections:
        t0 = time.perf_counter()
        p3_runs = 2 if args.quick else 10
        section2 = p3at_section(p3_runs, args.jobs)
        result["p3at"] = section2
        timing["p3at"] = time.perf_counter() - t0
        out["p3at"] = section2["summary"]
        if write:
            p3at_figure(
                section2, fig_dir / f"{name}-p3at.png", f"P3-AT from (0, 0, 0), seed 0: `{cmd}`"
            )
            update_section(
                f"{name}-p3at", p3at_table(section2, p3_runs, cmd, f"figures/{name}-p3at.png")
            )

    if "cartpole" in sections:
        t0 = time.perf_counter()
        cp = cartpole_section(
            runs, args.quick, n_jobs=args.jobs, scheduler=args.scheduler, workers=workers
        )
        cp["command"] = full_cmd
        cp.update(revision())
        result["cartpole"] = cp
        timing["cartpole"] = cp["seconds"] = time.perf_counter() - t0
        out["cartpole"] = {k: v for k, v in cp.items() if k != "runs"}
        if write:
            cartpole_figure(cp, fig_dir / f"{name}-cartpole.png")
            update_section(f"{name}-cartpole", cartpole_table(cp, f"figures/{name}-cartpole.png"))

    if "rig" in sections:
        t0 = time.perf_counter()
        rig = rig_section(
            rig_runs, n_jobs=args.jobs, scheduler=args.scheduler, workers=workers, quick=args.quick
        )
        rig["command"] = full_cmd
        rig.update(revision())
        result["rig"] = rig
        timing["rig"] = rig["seconds"] = time.perf_counter() - t0
        out["rig"] = {k: v for k, v in rig.items() if k not in ("runs", "traces")}
        if write:
            rig_figure(rig, fig_dir / f"{name}-rig.png")
            update_section(f"{name}-rig", rig_table(rig, f"figures/{name}-rig.png"))

    timing["last_command"] = full_cmd
    timing["last_command_seconds"] = time.perf_counter() - t_all
    result["timing"] = timing
    out["timing"] = timing
    if write:
        write_json(name, result)
    emit(out)
    return 0
