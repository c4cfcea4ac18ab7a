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
import warnings
from typing import Any

import numpy as np

from benchmarks._report import ROOT, emit, machine, update_section, write_json

EPISODES = (10, 20, 50, 100, 150, 200)
MAX_STEPS = 3000
PAPER = {"laplacian": "normalized", "extension": "nystrom", "constant": False}
SECTIONS = ("pendulum", "p3at", "cartpole", "rig")

# Section 1 on the cart-pole: two exploration protocols (the start box of the random
# episodes); every policy is tested from one start within +-0.05 of upright.
CARTPOLE_CAP = 10_000
CARTPOLE_PROTOCOLS = {
    "cartpole-paper": "the paper's starts, uniform within +-0.05 of (0, 0, 0, 0)",
    "cartpole-box": "the task's exploration box, hil.tasks.CARTPOLE.start_spread",
}
CARTPOLE_QUICK_DELTAS = (0.02,)


def cartpole_box(protocol: str) -> tuple[float, ...]:
    """The half-widths of the start box of a cart-pole protocol's random episodes."""
    if protocol == "cartpole-paper":
        from benchmarks.cartpole import NARROW

        return tuple(NARROW)
    if protocol == "cartpole-box":
        from hil.tasks import CARTPOLE

        return tuple(CARTPOLE.start_spread)
    raise ValueError(f"unknown cart-pole protocol {protocol!r}")


def variants(quick: bool, task: str = "pendulum") -> list[tuple[str, str, dict[str, Any]]]:
    """The methods and settings of the issue's list, for the pendulum or the cart-pole
    (``task`` "cartpole": LSPI's RBF basis is the 3^4 grid, and the trajectory deltas are
    spread wider, because in 4-D a delta-net of 0.02 or 0.05 keeps nearly every sample)."""
    out: list[tuple[str, str, dict[str, Any]]] = []
    ks = (100,) if quick else (50, 80, 100, 120)
    lks = ((10, 10),) if quick else ((5, 25), (10, 10))
    for method in ("crpi-kmeans", "crpi-fcm"):
        for k_clusters in ks:
            for l_pvf, k_nn in lks:
                out.append(
                    (
                        f"{method} K={k_clusters} l={l_pvf} k={k_nn}",
                        method,
                        {**PAPER, "n_subset": k_clusters, "n_features": l_pvf, "n_neighbors": k_nn},
                    )
                )
    for l_pvf, k_nn in lks:
        out.append(
            (
                f"rpi-random K=100 l={l_pvf} k={k_nn}",
                "rpi-random",
                {**PAPER, "n_subset": 100, "n_features": l_pvf, "n_neighbors": k_nn},
            )
        )
    if task == "pendulum":
        deltas: tuple[float, ...] = (0.02,) if quick else (0.02, 0.05, 0.1)
    else:
        deltas = CARTPOLE_QUICK_DELTAS if quick else (0.02, 0.1, 0.5)
    for eps in deltas:
        out.append(
            (
                f"rpi-trajectory eps={eps:g} l=10 k=10",
                "rpi-trajectory",
                {**PAPER, "delta": eps, "n_features": 10, "n_neighbors": 10},
            )
        )
    if task == "pendulum":
        out.append(("lspi-rbf (Lagoudakis-Parr basis)", "lspi-rbf", {"rbf": "lspi-pendulum"}))
    else:
        out.append(("lspi-rbf (3^4 grid + constant)", "lspi-rbf", {"rbf": "grid"}))
    out.append(("crpi-kmeans (ours)", "crpi-kmeans", {}))
    return out


def learning_curve(
    seed: int,
    method: str,
    overrides: dict[str, Any],
    episodes: tuple[int, ...] = EPISODES,
    task: str = "pendulum",
) -> list[int]:
    """Balancing steps of the policies learned from the first N episodes of run ``seed``
    (``task``: "pendulum", or a cart-pole protocol of ``CARTPOLE_PROTOCOLS``)."""
    return _curve(seed, method, overrides, episodes, task)[0]


def _curve(
    seed: int, method: str, overrides: dict[str, Any], episodes: tuple[int, ...], task: str
) -> tuple[list[int], list[int]]:
    """(balancing steps, number of samples) for each N in ``episodes``."""
    from crpi import Samples, train
    from crpi.subsampling import make_subsampler
    from crpi.train import DEFAULTS

    data: dict[str, Any]
    if task == "pendulum":
        from firmware_sim.plants.pendulum import balance_steps, collect_random_episodes

        data = collect_random_episodes(max(episodes), np.random.default_rng(seed))

        def evaluate(policy: Any, rng_seed: int) -> int:
            rng = np.random.default_rng(rng_seed)
            return int(balance_steps([policy.act], rng, max_steps=MAX_STEPS)[0])

    elif task in CARTPOLE_PROTOCOLS:
        from benchmarks.cartpole import balance, collect

        data = collect(max(episodes), seed, cartpole_box(task))

        def evaluate(policy: Any, rng_seed: int) -> int:
            return int(balance(policy, rng_seed, 1, CARTPOLE_CAP)[0])

    else:
        raise ValueError(f"unknown task {task!r}")
    sub = None
    if method in ("crpi-kmeans", "crpi-fcm"):
        k = overrides.get("n_subset", DEFAULTS["n_subset"])
        sub = make_subsampler(method.split("-")[1], n_clusters=k, seed=seed)
    steps, sizes = [], []
    for n in episodes:
        keep = data["episode"] < n
        samples = Samples(**{k: v[keep] for k, v in data.items()}, n_actions=3)
        sizes.append(len(samples))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                policy, _ = train(samples, method, seed=seed, subsampler=sub, **overrides)
            except ValueError:  # e.g. fewer samples than K at 10 episodes: nothing learned
                steps.append(0)
                continue
        steps.append(evaluate(policy, 1_000_000 + seed * 100 + n))
    return steps, sizes


Job = tuple[Any, ...]  # (seed, label, method, overrides, episodes[, task])


def _job(args: Job) -> dict[str, Any]:
    seed, label, method, overrides, episodes = args[:5]
    task = args[5] if len(args) > 5 else "pendulum"
    t0 = time.perf_counter()
    steps, sizes = _curve(seed, method, overrides, episodes, task)
    out = {"seed": seed, "variant": label, "steps": steps}
    if task != "pendulum":
        out.update(task=task, samples=sizes)
    out["seconds"] = time.perf_counter() - t0
    return out


def run_sweep(
    jobs: list[Job],
    *,
    n_jobs: int = -1,
    scheduler: str | None = None,
) -> list[dict[str, Any]]:
    """The jobs on joblib workers, or on the Dask cluster at ``scheduler``; results in job
    order either way."""
    if scheduler is not None:
        from distributed import Client

        with Client(scheduler) as client:
            futures = client.map(_job, jobs, pure=False)
            return list(client.gather(futures))
    from joblib import Parallel, delayed

    return list(Parallel(n_jobs=n_jobs)(delayed(_job)(j) for j in jobs))


def summarise(
    results: list[dict[str, Any]], episodes: tuple[int, ...], cap: int = MAX_STEPS
) -> dict[str, dict[str, Any]]:
    by: dict[str, list[list[int]]] = {}
    for r in results:
        by.setdefault(r["variant"], []).append(r["steps"])
    out: dict[str, dict[str, Any]] = {}
    for label, curves in by.items():
        a = np.asarray(curves, dtype=float)  # (runs, len(episodes))
        out[label] = {
            "episodes": list(episodes),
            "median": np.median(a, axis=0).tolist(),
            "q25": np.percentile(a, 25, axis=0).tolist(),
            "q75": np.percentile(a, 75, axis=0).tolist(),
            "success": np.mean(a >= cap, axis=0).tolist(),
            "runs": len(curves),
        }
    return out


def figure(summary: dict[str, dict[str, Any]], path: Any, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5.5))
    _curves_panel(ax, summary, title, MAX_STEPS)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _curves_panel(ax: Any, summary: dict[str, dict[str, Any]], title: str, cap: int) -> None:
    for label, s in summary.items():
        x = s["episodes"]
        (line,) = ax.plot(x, s["median"], marker="o", ms=3, label=label)
        ax.fill_between(x, s["q25"], s["q75"], color=line.get_color(), alpha=0.12)
    ax.set_xlabel("training episodes")
    ax.set_ylabel(f"balancing steps (median, IQR band; cap {cap})")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=6, ncol=2, loc="upper left")
    ax.grid(alpha=0.3)


def table(result: dict[str, Any], figure_rel: str) -> str:
    p = result["params"]
    eps = p["episodes"]
    cmd = "python -m benchmarks.reproduce" + (" --quick" if p["quick"] else "")
    lines = [
        "## Reproduction 1: learning curves on the LSPI pendulum"
        + (" (quick)" if p["quick"] else ""),
        "",
        f"`{cmd}` (seeds 0-{p['runs'] - 1}; {result['seconds']:.0f} s on "
        f"{p['workers']}). Median balancing steps (cap {MAX_STEPS}) and success rate over "
        f"{p['runs']} learning runs, by number of random training episodes.",
        "",
        "| variant | " + " | ".join(f"{n} ep" for n in eps) + " |",
        "|---|" + "---:|" * len(eps),
    ]
    for label, s in result["summary"].items():
        cells = [
            f"{m:.0f} ({100 * sr:.0f}%)" for m, sr in zip(s["median"], s["success"], strict=True)
        ]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += ["", f"![learning curves]({figure_rel})", ""]
    return "\n".join(lines)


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
        jobs: list[Job] = [
            (seed, label, method, kw, EPISODES)
            for label, method, kw in variants(args.quick)
            for seed in range(runs)
        ]
        t0 = time.perf_counter()
        results = run_sweep(jobs, n_jobs=args.jobs, scheduler=args.scheduler)
        result.update(
            params={
                "quick": args.quick,
                "runs": runs,
                "episodes": list(EPISODES),
                "max_steps": MAX_STEPS,
                "workers": workers,
            },
            summary=summarise(results, EPISODES),
            runs=results,
            seconds=time.perf_counter() - t0,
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


# ---------------------------------------------------------------------- 2. P3-AT tracking
P3AT_CAP = 3000


def p3at_track(policy_act: Any, seed: int = 0) -> tuple[int | None, list[tuple[float, float]]]:
    """Steps from (0, 0, 0) to the absorbing band (None if not within the cap), and the
    (x, y) path, on the emulator's P3-AT plant (``crpi-hil/P3at-v0``)."""
    import gymnasium as gym

    import firmware_sim.envs  # noqa: F401 (registers the environments)

    env = gym.make("crpi-hil/P3at-v0").unwrapped
    obs, _ = env.reset(seed=seed, options={"pose": np.zeros(3)})
    path = [(0.0, 0.0)]
    for t in range(1, P3AT_CAP + 1):
        obs, _, term, _, _ = env.step(np.int64(policy_act(obs)))
        x, y, _ = env.plant.state
        path.append((float(x), float(y)))
        if term:
            return t, path
    return None, path


class _Fixed:
    """A constant action: one fixed PD gain set."""

    def __init__(self, action: int) -> None:
        self.action = action

    def __call__(self, state: Any) -> int:
        return self.action


def _p3at_job(seed: int) -> dict[str, Any]:
    from crpi import Samples, train
    from firmware_sim.envs import random_episodes
    from hil.tasks import P3AT

    samples = Samples(**random_episodes("crpi-hil/P3at-v0", 2355, seed=seed), n_actions=3)
    out: dict[str, Any] = {"seed": seed, "samples": len(samples), "steps": {}, "paths": {}}
    policies: dict[str, Any] = {
        f"fixed gains {P3AT.action_names[a]}": _Fixed(a) for a in range(P3AT.n_actions)
    }
    for z in (342, 692):
        for method in ("crpi-kmeans", "rpi-random"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                pol, _ = train(
                    samples, method, seed=seed, task="p3at",
                    n_subset=z, n_neighbors=20, n_features=30,
                )  # fmt: skip
            policies[f"{method} Z={z}"] = pol.act
    for label, act in policies.items():
        steps, path = p3at_track(act, seed)
        out["steps"][label] = steps
        out["paths"][label] = path[::10]
    out["absorbing"] = int(samples.absorbing.sum())
    return out


def p3at_section(runs: int, n_jobs: int) -> dict[str, Any]:
    from joblib import Parallel, delayed

    results = list(Parallel(n_jobs=n_jobs)(delayed(_p3at_job)(s) for s in range(runs)))
    labels = list(results[0]["steps"])
    summary = {}
    for label in labels:
        got = [r["steps"][label] for r in results]
        reached = [g for g in got if g is not None]
        summary[label] = {
            "median_steps": float(np.median(reached)) if reached else None,
            "reached": len(reached),
            "runs": runs,
        }
    return {
        "summary": summary,
        "absorbing_samples": [r["absorbing"] for r in results],
        "paths_seed0": results[0]["paths"],
        "runs": results,
    }


def p3at_figure(section: dict[str, Any], path: Any, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4.5))
    for label, pts in section["paths_seed0"].items():
        xy = np.asarray(pts)
        ax.plot(xy[:, 0], xy[:, 1], label=label, lw=1.2)
    ax.axhline(1.0, color="k", lw=0.8, ls="--", label="path y = 1 m")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def p3at_table(section: dict[str, Any], runs: int, cmd: str, figure_rel: str) -> str:
    lines = [
        "## Reproduction 2: P3-AT path tracking from (0, 0, 0)",
        "",
        f"`{cmd}` (seeds 0-{runs - 1}): per run, 2,355 ten-step random episodes of the "
        "emulator's P3-AT from the paper's start box (about 23,550 samples; absorbing "
        f"transitions per run: {section['absorbing_samples']}), CRPI and RPI with 30 PVFs and "
        "20 neighbours on graphs of Z = 342 and 692, and each fixed PD gain set; steps from "
        f"(0, 0, 0) until |y - 1| < 5 mm and |theta| < 2 degrees (cap {P3AT_CAP}).",
        "",
        "| controller | median steps to the path | runs that reached it |",
        "|---|---:|---:|",
    ]
    for label, s in section["summary"].items():
        med = "-" if s["median_steps"] is None else f"{s['median_steps']:.0f}"
        lines.append(f"| {label} | {med} | {s['reached']}/{s['runs']} |")
    lines += ["", f"![P3-AT paths, seed 0]({figure_rel})", ""]
    return "\n".join(lines)


# ------------------------------------------------------- 1b. learning curves on the cart-pole
def cartpole_section(
    runs: int,
    quick: bool,
    *,
    n_jobs: int = -1,
    scheduler: str | None = None,
    workers: str = "",
    protocols: tuple[str, ...] = tuple(CARTPOLE_PROTOCOLS),
    episodes: tuple[int, ...] = EPISODES,
) -> dict[str, Any]:
    """Section 1 on the cart-pole: the learning-curve sweep of every variant under each
    exploration protocol, on the same joblib / Dask machinery as the pendulum."""
    chosen = variants(quick, task="cartpole")
    jobs: list[Job] = [
        (seed, label, method, kw, episodes, protocol)
        for protocol in protocols
        for label, method, kw in chosen
        for seed in range(runs)
    ]
    t0 = time.perf_counter()
    results = run_sweep(jobs, n_jobs=n_jobs, scheduler=scheduler)
    summary, samples = {}, {}
    for protocol in protocols:
        mine = [r for r in results if r["task"] == protocol]
        summary[protocol] = summarise(mine, episodes, cap=CARTPOLE_CAP)
        samples[protocol] = np.mean([r["samples"] for r in mine], axis=0).tolist()
    return {
        "params": {
            "quick": quick,
            "runs": runs,
            "episodes": list(episodes),
            "max_steps": CARTPOLE_CAP,
            "workers": workers,
            "protocols": {p: list(cartpole_box(p)) for p in protocols},
        },
        "summary": summary,
        "mean_samples": samples,
        "runs": results,
        "seconds": time.perf_counter() - t0,
    }


def _in_order(section: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The section's summaries by protocol and variant in the sweep's order (a summary read
    back from the JSON file has its keys sorted)."""
    labels = [v[0] for v in variants(section["params"]["quick"], "cartpole")]
    out = {}
    for protocol in CARTPOLE_PROTOCOLS:
        if protocol in section["summary"]:
            got = section["summary"][protocol]
            out[protocol] = {k: got[k] for k in sorted(got, key=lambda k: labels.index(k))}
    return out


def cartpole_figure(section: dict[str, Any], path: Any) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = section["params"]
    ordered = _in_order(section)
    protocols = list(ordered)
    fig, axes = plt.subplots(1, len(protocols), figsize=(8 * len(protocols), 6), squeeze=False)
    for ax, protocol in zip(axes[0], protocols, strict=True):
        box = "+-(" + ", ".join(f"{v:g}" for v in p["protocols"][protocol]) + ")"
        _curves_panel(
            ax,
            ordered[protocol],
            f"cart-pole, exploration starts {box}; {p['runs']} runs, seeds 0-{p['runs'] - 1}",
            CARTPOLE_CAP,
        )
        ax.set_yscale("symlog", linthresh=10)
        ax.set_ylim(0, 3 * CARTPOLE_CAP)  # the cap in view: room above the curves
        ax.axhline(CARTPOLE_CAP, color="k", lw=0.8, ls="--")
        if ax is not axes[0][0]:
            ax.get_legend().remove()
    fig.suptitle(f"`{section['command']}`", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def cartpole_table(section: dict[str, Any], figure_rel: str) -> str:
    p = section["params"]
    eps = p["episodes"]
    quick = " (quick)" if p["quick"] else ""
    lines = [
        f"## Reproduction 1b: learning curves on the cart-pole{quick}",
        "",
        f"`{section['command']}` (seeds 0-{p['runs'] - 1}; this section "
        f"{section['seconds']:.0f} s on {p['workers']}). Run r collects {max(eps)} "
        "random-policy episodes of the emulator's cart-pole (`crpi-hil/CartPole-v0`: true "
        "state, plant noise on; reward 0 while |theta| <= pi/15 and |x| <= 0.4 m, the "
        "transition that leaves it absorbing) and every variant learns from the first N; "
        "K-means and FCM centres warm-start from one N to the next. Each policy is tested "
        f"once from a seeded start within +-0.05 of upright, capped at {p['max_steps']} steps "
        "(0.05 s each). Cell: median balancing steps [interquartile range] (success rate, "
        f"{p['max_steps']} steps) over {p['runs']} learning runs; 0 where there are fewer "
        "samples than K and nothing is learned. PVF variants use the "
        "paper's normalized Laplacian with the Nystrom extension and no constant feature; "
        "`(ours)` is `crpi.train.DEFAULTS`. The trajectory deltas are "
        + ", ".join(
            f"{kw['delta']:g}"
            for _, m, kw in variants(p["quick"], "cartpole")
            if m == "rpi-trajectory"
        )
        + " (in these 4-D scaled states 0.02 keeps nearly every sample: at 200 episodes "
        "a delta-net of 0.02 keeps ~1,400 of ~1,400, 0.1 ~1,200, 0.5 ~300-450).",
        "",
    ]
    for protocol, summary in _in_order(section).items():
        box = ", ".join(f"{v:g}" for v in p["protocols"][protocol])
        n = section["mean_samples"][protocol]
        lines += [
            f"**{CARTPOLE_PROTOCOLS[protocol]}** (+-({box}); mean samples at "
            + ", ".join(f"{e} ep: {s:.0f}" for e, s in zip(eps, n, strict=True))
            + ")",
            "",
            "| variant | " + " | ".join(f"{e} ep" for e in eps) + " |",
            "|---|" + "---:|" * len(eps),
        ]
        for label, s in summary.items():
            cells = [
                f"{m:.0f} [{a:.0f}-{b:.0f}] ({100 * sr:.0f}%)"
                for m, a, b, sr in zip(s["median"], s["q25"], s["q75"], s["success"], strict=True)
            ]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += [f"![cart-pole learning curves]({figure_rel})", ""]
    return "\n".join(lines)


# --------------------------------------------------------------------- 3. the rig setting
RIG_SETTINGS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("paper rig (K=400, k=10, 30 PVFs)", {"n_subset": 400, "n_neighbors": 10, "n_features": 30}),
    ("task (K=600, k=20, 100 PVFs)", {"n_subset": 600, "n_neighbors": 20, "n_features": 100}),
)
RIG_METHODS = ("crpi-kmeans", "rpi-random")
RIG_EPISODES = 3000  # random episodes from the task's box, as hil.tasks.CARTPOLE explores
RIG_CAP = 2000  # steps of 0.05 s: 100 s on the rig
RIG_TRANSIENT = 20  # the first second after the start is left out of the variances
RIG_MIN_STEPS = 40  # a variance needs at least 20 steps after the transient
RIG_RUNS = 50
RIG_QUICK_RUNS = 4
RIG_TRACE = 600  # steps of run 0 kept for the figure (30 s)


def rig_episode(
    policy_act: Any, seed: int, cap: int = RIG_CAP, transient: int = RIG_TRANSIENT
) -> dict[str, Any]:
    """One closed-loop test as the rig runs it: the emulator's cart-pole plant (force noise
    on), measured through its encoders (cart position and pole angle quantised to whole
    counts), the state estimated by the loop's Kalman filter (``hil.estimation``), the
    policy acting on the estimate every 0.05 s. Starts within +-0.05 of upright (true state);
    ends when the true state leaves |theta| <= pi/15, |x| <= 0.4 m, or after ``cap`` steps.

    Returns the steps balanced, the measured (x, theta) of every step before the failure,
    and their variances over the steps after ``transient`` (None when fewer than
    ``RIG_MIN_STEPS`` steps balanced)."""
    from firmware_sim.plants.cartpole import CartPole
    from hil.estimation import CartPoleEstimator
    from hil.tasks import CARTPOLE

    rng = np.random.default_rng(seed)
    plant = CartPole(rng=rng, noise=True)
    plant.reset(rng.uniform(-0.05, 0.05, 4))
    est = CartPoleEstimator(CARTPOLE.period, params=plant.params)
    cart, pole = plant.measure()
    est.reset({"cart_position": cart, "pole_angle": pole})
    xs: list[float] = []
    thetas: list[float] = []
    for _ in range(cap):
        force = CARTPOLE.command(int(policy_act(est.policy_state())), est.state)["force"]
        plant.step(force, CARTPOLE.period)
        if CARTPOLE.absorbing(plant.state):
            break
        cart, pole = plant.measure()
        xs.append(cart)
        thetas.append(pole)
        est.step({"cart_position": cart, "pole_angle": pole}, command={"force": force})
    balanced = len(xs)
    out: dict[str, Any] = {"steps": balanced, "x": xs, "theta": thetas}
    if balanced >= RIG_MIN_STEPS:
        out["var_x"] = float(np.var(xs[transient:]))
        out["var_theta"] = float(np.var(thetas[transient:]))
    else:
        out["var_x"] = out["var_theta"] = None
    return out


def _rig_job(seed: int) -> dict[str, Any]:
    from benchmarks.cartpole import collect
    from crpi import Samples, train
    from hil.tasks import CARTPOLE

    t0 = time.perf_counter()
    samples = Samples(
        **collect(RIG_EPISODES, seed, tuple(CARTPOLE.start_spread)), n_actions=CARTPOLE.n_actions
    )
    out: dict[str, Any] = {"seed": seed, "samples": len(samples), "results": {}}
    for setting, kw in RIG_SETTINGS:
        for method in RIG_METHODS:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                policy, _ = train(samples, method, seed=seed, task="cartpole", **kw)
            # The same start for every policy of the run.
            ep = rig_episode(policy.act, 3_000_000 + seed, cap=RIG_CAP)
            if seed != 0:
                ep.pop("x"), ep.pop("theta")
            else:
                ep["x"], ep["theta"] = ep["x"][:RIG_TRACE], ep["theta"][:RIG_TRACE]
            out["results"][f"{method}, {setting}"] = ep
    out["seconds"] = time.perf_counter() - t0
    return out


def _map(fn: Any, items: list[Any], n_jobs: int, scheduler: str | None) -> list[Any]:
    if scheduler is not None:
        from distributed import Client

        with Client(scheduler) as client:
            return list(client.gather(client.map(fn, items, pure=False)))
    from joblib import Parallel, delayed

    return list(Parallel(n_jobs=n_jobs)(delayed(fn)(i) for i in items))


def rig_section(
    runs: int,
    *,
    n_jobs: int = -1,
    scheduler: str | None = None,
    workers: str = "",
    quick: bool = False,
) -> dict[str, Any]:
    """Section 3: CRPI against RPI (a random subset of the same size) in the rig setting,
    and in the task's settings; steps balanced and the variances of angle and position."""
    t0 = time.perf_counter()
    results = _map(_rig_job, list(range(runs)), n_jobs, scheduler)
    summary = {}
    for label in results[0]["results"]:
        eps = [r["results"][label] for r in results]
        steps = np.array([e["steps"] for e in eps])
        with_var = [e for e in eps if e["var_x"] is not None]
        full = [e for e in eps if e["steps"] >= RIG_CAP]

        def med(group: list[dict[str, Any]], key: str) -> float | None:
            return float(np.median([e[key] for e in group])) if group else None

        summary[label] = {
            "runs": runs,
            "balanced_cap": len(full),
            "median_steps": float(np.median(steps)),
            "q25_steps": float(np.percentile(steps, 25)),
            "q75_steps": float(np.percentile(steps, 75)),
            "with_variance": len(with_var),
            "median_var_theta": med(with_var, "var_theta"),
            "median_var_x": med(with_var, "var_x"),
            "median_var_theta_balanced": med(full, "var_theta"),
            "median_var_x_balanced": med(full, "var_x"),
        }
    return {
        "params": {
            "quick": quick,
            "runs": runs,
            "episodes": RIG_EPISODES,
            "cap": RIG_CAP,
            "transient": RIG_TRANSIENT,
            "min_steps": RIG_MIN_STEPS,
            "workers": workers,
        },
        "summary": summary,
        "mean_samples": float(np.mean([r["samples"] for r in results])),
        "traces": {k: {"x": v["x"], "theta": v["theta"]} for k, v in results[0]["results"].items()},
        "runs": results,
        "seconds": time.perf_counter() - t0,
    }


def _rig_order(got: dict[str, Any]) -> dict[str, Any]:
    """Rows by setting, CRPI before RPI (a section read back from JSON has sorted keys)."""
    want = [f"{m}, {s}" for s, _ in RIG_SETTINGS for m in RIG_METHODS]
    return {k: got[k] for k in sorted(got, key=lambda k: want.index(k) if k in want else 99)}


def rig_figure(section: dict[str, Any], path: Any) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a_th, a_x) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for label, tr in _rig_order(section["traces"]).items():
        t = 0.05 * (1 + np.arange(len(tr["x"])))
        a_th.plot(t, np.degrees(tr["theta"]), lw=0.9, label=label)
        a_x.plot(t, 100 * np.asarray(tr["x"]), lw=0.9, label=label)
    a_th.set_ylabel("pole angle (deg, encoder)")
    a_x.set_ylabel("cart position (cm, encoder)")
    a_x.set_xlabel("time (s)")
    for ax in (a_th, a_x):
        ax.grid(alpha=0.3)
    a_th.legend(fontsize=7)
    a_th.set_title(
        "closed loop through the encoders and the Kalman filter, seed 0, first "
        f"{RIG_TRACE * 0.05:g} s (a trace ends where its policy failed)\n`{section['command']}`",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def rig_table(section: dict[str, Any], figure_rel: str) -> str:
    p = section["params"]

    def num(v: float | None, scale: float) -> str:
        return "-" if v is None else f"{v * scale:.3g}"

    secs = f"{p['cap'] * 0.05:g} s"
    lines = [
        "## Reproduction 3: the rig setting, CRPI against RPI"
        + (" (quick)" if p.get("quick") else ""),
        "",
        f"`{section['command']}` ({p['runs']} runs, seeds 0-{p['runs'] - 1}; this section "
        f"{section['seconds']:.0f} s on {p['workers']}). Run r collects {p['episodes']} "
        "random-policy episodes from the task's exploration box "
        f"(~{section['mean_samples']:.0f} samples; from the paper's +-0.05 starts nothing "
        "learns, see 1b), and trains CRPI (K-means) and RPI (a uniform random subset of the "
        "same size) in the paper's rig setting and in the task's settings. Each policy then "
        "runs once as on the rig: the emulator's plant with its force noise, its encoders "
        "(cart 22.75 um and pole 1.53 mrad per count), the loop's Kalman filter in between, "
        "from one seeded start within +-0.05 of upright (the same for all four policies), "
        f"for at most {p['cap']} steps ({secs}), until |theta| > pi/15 or |x| > 0.4 m. "
        "*While balancing* = the measured (encoder) angle and position over the steps from "
        f"the {p['transient'] + 1}st (after a 1 s transient) until the failure or the cap; "
        f"a variance needs at least {p['min_steps']} steps. Variances are medians over the "
        "runs, in mrad^2 and mm^2.",
        "",
        f"| policy | runs balanced {secs} | median steps [IQR] | runs with a variance | "
        f"var(theta), those runs | var(x), those runs | var(theta), {secs} runs | "
        f"var(x), {secs} runs |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for label, s in _rig_order(section["summary"]).items():
        lines.append(
            f"| {label} | {s['balanced_cap']}/{s['runs']} | {s['median_steps']:.0f} "
            f"[{s['q25_steps']:.0f}-{s['q75_steps']:.0f}] | {s['with_variance']} | "
            f"{num(s['median_var_theta'], 1e6)} | {num(s['median_var_x'], 1e6)} | "
            f"{num(s['median_var_theta_balanced'], 1e6)} | {num(s['median_var_x_balanced'], 1e6)} |"
        )
    lines += ["", f"![rig traces, seed 0]({figure_rel})", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
