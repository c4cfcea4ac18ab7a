"""Reproduce the paper's experiments: learning curves on the LSPI inverted pendulum.

    python -m benchmarks.reproduce [--quick] [--runs 50] [--jobs -1] [--scheduler ADDRESS]

Sections 1 and 2 of issue 6 (section 3, the rig setting, is not here yet). Section 1, on the
LSPI pendulum (``firmware_sim.plants.pendulum``). Each learning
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

Section 2, P3-AT path tracking: per run, 2,355 ten-step random episodes of the emulator's
P3-AT (about 23,550 samples); CRPI and RPI (30 PVFs, 20 neighbours) on graphs of Z = 342 and
Z = 692 samples, and each of the three fixed PD gain sets; the steps from (0, 0, 0) to the
absorbing band and the path of run 0, in a table and a figure. 10 runs (2 with --quick).
"""

from __future__ import annotations

import argparse
import time
import warnings
from typing import Any

import numpy as np

from benchmarks._report import ROOT, emit, machine, update_section, write_json

EPISODES = (10, 20, 50, 100, 150, 200)
MAX_STEPS = 3000
PAPER = {"laplacian": "normalized", "extension": "nystrom", "constant": False}


def variants(quick: bool) -> list[tuple[str, str, dict[str, Any]]]:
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
    for eps in (0.02,) if quick else (0.02, 0.05, 0.1):
        out.append(
            (
                f"rpi-trajectory eps={eps:g} l=10 k=10",
                "rpi-trajectory",
                {**PAPER, "delta": eps, "n_features": 10, "n_neighbors": 10},
            )
        )
    out.append(("lspi-rbf (Lagoudakis-Parr basis)", "lspi-rbf", {"rbf": "lspi-pendulum"}))
    out.append(("crpi-kmeans (ours)", "crpi-kmeans", {}))
    return out


def learning_curve(
    seed: int, method: str, overrides: dict[str, Any], episodes: tuple[int, ...] = EPISODES
) -> list[int]:
    """Balancing steps of the policies learned from the first N episodes of run ``seed``."""
    from crpi import Samples, train
    from crpi.subsampling import make_subsampler
    from crpi.train import DEFAULTS
    from firmware_sim.plants.pendulum import balance_steps, collect_random_episodes

    data = collect_random_episodes(max(episodes), np.random.default_rng(seed))
    sub = None
    if method in ("crpi-kmeans", "crpi-fcm"):
        k = overrides.get("n_subset", DEFAULTS["n_subset"])
        sub = make_subsampler(method.split("-")[1], n_clusters=k, seed=seed)
    steps = []
    for n in episodes:
        keep = data["episode"] < n
        samples = Samples(**{k: v[keep] for k, v in data.items()}, n_actions=3)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                policy, _ = train(samples, method, seed=seed, subsampler=sub, **overrides)
            except ValueError:  # e.g. fewer samples than K at 10 episodes: nothing learned
                steps.append(0)
                continue
        rng = np.random.default_rng(1_000_000 + seed * 100 + n)
        steps.append(int(balance_steps([policy.act], rng, max_steps=MAX_STEPS)[0]))
    return steps


def _job(args: tuple[int, str, str, dict[str, Any], tuple[int, ...]]) -> dict[str, Any]:
    seed, label, method, overrides, episodes = args
    t0 = time.perf_counter()
    steps = learning_curve(seed, method, overrides, episodes)
    return {"seed": seed, "variant": label, "steps": steps, "seconds": time.perf_counter() - t0}


def run_sweep(
    jobs: list[tuple[int, str, str, dict[str, Any], tuple[int, ...]]],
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
    results: list[dict[str, Any]], episodes: tuple[int, ...]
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
            "success": np.mean(a >= MAX_STEPS, axis=0).tolist(),
            "runs": len(curves),
        }
    return out


def figure(summary: dict[str, dict[str, Any]], path: Any, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5.5))
    for label, s in summary.items():
        x = s["episodes"]
        (line,) = ax.plot(x, s["median"], marker="o", ms=3, label=label)
        ax.fill_between(x, s["q25"], s["q75"], color=line.get_color(), alpha=0.12)
    ax.set_xlabel("training episodes")
    ax.set_ylabel(f"balancing steps (median, IQR band; cap {MAX_STEPS})")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=6, ncol=2, loc="upper left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.reproduce",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--quick", action="store_true", help="10 runs, a reduced variant set")
    ap.add_argument("--runs", type=int, help="learning runs [50; 10 with --quick]")
    ap.add_argument("--jobs", type=int, default=-1, help="joblib workers [all cores]")
    ap.add_argument("--scheduler", metavar="ADDRESS", help="a Dask scheduler, e.g. tcp://host:8786")
    ap.add_argument("--no-write", action="store_true", help="do not touch docs/ or results/")
    args = ap.parse_args(argv)
    runs = args.runs if args.runs is not None else (10 if args.quick else 50)
    if runs < 1:
        ap.error("--runs must be at least 1")
    jobs = [
        (seed, label, method, kw, EPISODES)
        for label, method, kw in variants(args.quick)
        for seed in range(runs)
    ]
    t0 = time.perf_counter()
    results = run_sweep(jobs, n_jobs=args.jobs, scheduler=args.scheduler)
    workers = f"Dask at {args.scheduler}" if args.scheduler else f"joblib, {args.jobs} jobs"
    result = {
        "benchmark": "reproduce",
        "params": {
            "quick": args.quick,
            "runs": runs,
            "episodes": list(EPISODES),
            "max_steps": MAX_STEPS,
            "workers": workers,
        },
        "summary": summarise(results, EPISODES),
        "runs": results,
        "seconds": time.perf_counter() - t0,
        "machine": machine(),
    }
    p3_runs = 2 if args.quick else 10
    section2 = p3at_section(p3_runs, args.jobs)
    result["p3at"] = section2
    result["seconds"] = time.perf_counter() - t0
    if not args.no_write:
        name = "reproduce" + ("-quick" if args.quick else "")
        cmd = "python -m benchmarks.reproduce" + (" --quick" if args.quick else "")
        fig_dir = ROOT / "docs" / "figures"
        fig_dir.mkdir(parents=True, exist_ok=True)
        write_json(name, result)
        figure(
            result["summary"],
            fig_dir / f"{name}-pendulum.png",
            f"LSPI pendulum, {runs} runs: `python -m benchmarks.reproduce"
            + (" --quick`" if args.quick else "`"),
        )
        update_section(name, table(result, f"figures/{name}-pendulum.png"))
        p3at_figure(
            section2, fig_dir / f"{name}-p3at.png", f"P3-AT from (0, 0, 0), seed 0: `{cmd}`"
        )
        update_section(
            f"{name}-p3at", p3at_table(section2, p3_runs, cmd, f"figures/{name}-p3at.png")
        )
    emit(
        {
            **{k: v for k, v in result.items() if k not in ("runs", "p3at")},
            "p3at": section2["summary"],
        }
    )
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


if __name__ == "__main__":
    raise SystemExit(main())
