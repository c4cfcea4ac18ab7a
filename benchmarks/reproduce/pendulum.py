"""Section 1, ``pendulum``: learning curves on the LSPI pendulum
(``firmware_sim.plants.pendulum``); the sweep itself is ``benchmarks.reproduce.curves``."""

from __future__ import annotations

import time
from typing import Any

from benchmarks.reproduce.curves import (
    EPISODES,
    MAX_STEPS,
    Job,
    _curves_panel,
    run_sweep,
    summarise,
    variants,
)


def pendulum_section(
    runs: int,
    quick: bool,
    *,
    n_jobs: int = -1,
    scheduler: str | None = None,
    workers: str = "",
) -> dict[str, Any]:
    """Section 1: the learning-curve sweep of every variant on the pendulum (its results
    are the top level of the results file: params, summary, runs, seconds)."""
    jobs: list[Job] = [
        (seed, label, method, kw, EPISODES)
        for label, method, kw in variants(quick)
        for seed in range(runs)
    ]
    t0 = time.perf_counter()
    results = run_sweep(jobs, n_jobs=n_jobs, scheduler=scheduler)
    return {
        "params": {
            "quick": quick,
            "runs": runs,
            "episodes": list(EPISODES),
            "max_steps": MAX_STEPS,
            "workers": workers,
        },
        "summary": summarise(results, EPISODES),
        "runs": results,
        "seconds": time.perf_counter() - t0,
    }


def figure(summary: dict[str, dict[str, Any]], path: Any, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5.5))
    _curves_panel(ax, summary, title, MAX_STEPS)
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
