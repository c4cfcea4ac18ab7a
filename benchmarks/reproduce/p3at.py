"""Section 2, ``p3at``: P3-AT path tracking from (0, 0, 0), CRPI and RPI against the fixed
PD gain sets. Its jobs run on joblib only (``--scheduler`` is not used here)."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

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
