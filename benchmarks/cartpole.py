"""Which CRPI settings balance the cart-pole task, and why the exploration box matters.

    python -m benchmarks.cartpole [--runs 10] [--episodes 3000] [--max-steps 10000] [--jobs 2]

Each learning run r (seed r) collects ``--episodes`` random-policy episodes of the cart-pole
task on the emulator's plant (``crpi-hil/CartPole-v0``: true state, plant noise on) from two
start distributions: ``narrow``, uniform within +-0.05 of zero in every component (our first
reading of the paper's "near (0, 0, 0, 0)"), and ``task``, the task's exploration box
(``hil.tasks.CARTPOLE.start_spread``). Every variant is trained on the same samples and
evaluated from the same 3 starts within +-0.05 of upright, counting the steps the pole stays
inside the paper's reward region (|theta| <= pi/15, |x| <= 0.4 m), capped at
``--max-steps``. Prints one JSON object and writes its table to docs/RESULTS.md.
"""

from __future__ import annotations

import argparse
import time
import warnings
from typing import Any

import numpy as np

from benchmarks._report import emit, machine, update_section, write_json

NARROW = (0.05, 0.05, 0.05, 0.05)
# (label, method, overrides). The shipped policy uses the task's train_settings.
VARIANTS: tuple[tuple[str, str, dict[str, Any]], ...] = (
    (
        "crpi-kmeans, paper rig (K=400, k=10, 30 PVFs)",
        "crpi-kmeans",
        {"n_subset": 400, "n_neighbors": 10, "n_features": 30},
    ),
    (
        "crpi-kmeans, K=600, k=20, 30 PVFs",
        "crpi-kmeans",
        {"n_subset": 600, "n_neighbors": 20, "n_features": 30},
    ),
    (
        "crpi-kmeans, task settings (K=600, k=20, 100 PVFs)",
        "crpi-kmeans",
        {"n_subset": 600, "n_neighbors": 20, "n_features": 100},
    ),
    (
        "rpi-random, same graph size (600, k=20, 100 PVFs)",
        "rpi-random",
        {"n_subset": 600, "n_neighbors": 20, "n_features": 100},
    ),
    ("lspi-rbf (3^4 grid + constant)", "lspi-rbf", {}),
)


def collect(episodes: int, seed: int, box: tuple[float, ...]) -> dict[str, np.ndarray]:
    import gymnasium as gym

    import firmware_sim.envs  # noqa: F401 (registers the environments)

    env = gym.make("crpi-hil/CartPole-v0").unwrapped
    rng = np.random.default_rng(seed)
    spread = np.asarray(box)
    rows: list[tuple[Any, ...]] = []
    for e in range(episodes):
        obs, _ = env.reset(
            seed=seed * 1_000_003 + e, options={"state": rng.uniform(-spread, spread)}
        )
        for _ in range(10_000):
            a = int(rng.integers(3))
            nxt, r, term, _, _ = env.step(np.int64(a))
            rows.append((obs, a, r, nxt, term, e))
            obs = nxt
            if term:
                break
    from crpi.samples import SAMPLE_FIELDS

    names = (*SAMPLE_FIELDS, "episode")
    return {n: np.array(c) for n, c in zip(names, zip(*rows, strict=True), strict=True)}


def balance(policy: Any, seed: int, n: int, max_steps: int) -> list[int]:
    import gymnasium as gym

    import firmware_sim.envs  # noqa: F401

    env = gym.make("crpi-hil/CartPole-v0").unwrapped
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        obs, _ = env.reset(seed=seed + i, options={"state": rng.uniform(-0.05, 0.05, 4)})
        steps = 0
        for steps in range(1, max_steps + 1):  # noqa: B007
            obs, _, term, _, _ = env.step(np.int64(policy.act(obs)))
            if term:
                break
        out.append(steps if term else max_steps)
    return out


def one_run(seed: int, episodes: int, max_steps: int) -> dict[str, Any]:
    from crpi import ConvergenceWarning, Samples, train
    from hil.tasks import CARTPOLE

    out: dict[str, Any] = {"seed": seed, "data": {}}
    for data, box in (("narrow", NARROW), ("task", tuple(CARTPOLE.start_spread))):
        samples = Samples(**collect(episodes, seed, box), n_actions=3)
        res: dict[str, Any] = {"samples": len(samples), "steps": {}}
        for label, method, kw in VARIANTS:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                policy, _ = train(samples, method, seed=seed, task="cartpole", **kw)
            res["steps"][label] = balance(policy, 10_000 + 10 * seed, 3, max_steps)
        out["data"][data] = res
    return out


def summarise(runs: list[dict[str, Any]], max_steps: int) -> dict[str, Any]:
    summary: dict[str, Any] = {}
    for data in ("narrow", "task"):
        summary[data] = {}
        for label, _, _ in VARIANTS:
            steps = np.array([r["data"][data]["steps"][label] for r in runs])  # (runs, 3)
            per_run = steps.min(axis=1)  # a run succeeds when all three starts balance
            summary[data][label] = {
                "median_steps": float(np.median(steps)),
                "runs_all_balanced": int(np.sum(per_run >= max_steps)),
                "starts_balanced": int(np.sum(steps >= max_steps)),
                "starts": int(steps.size),
            }
    return summary


def table(result: dict[str, Any]) -> str:
    p = result["params"]
    lines = [
        "## Cart-pole: which CRPI settings balance it",
        "",
        f"`python -m benchmarks.cartpole --runs {p['runs']} --episodes {p['episodes']} "
        f"--max-steps {p['max_steps']}` (seeds 0-{p['runs'] - 1}; "
        f"{result['seconds']:.0f} s on this machine). Each run: {p['episodes']} random "
        "episodes from each start box, every variant trained on the same samples, each "
        f"policy started 3 times within +-0.05 of upright, capped at {p['max_steps']} steps "
        "(0.05 s each) inside |theta| <= pi/15, |x| <= 0.4 m.",
        "",
        "| exploration starts | variant | median steps | runs with all 3 starts balanced | "
        "starts balanced |",
        "|---|---|---:|---:|---:|",
    ]
    for data, text in (
        ("narrow", "+-0.05 (narrow)"),
        ("task", "the task's box"),
    ):
        n = result["mean_samples"][data]
        for label, s in result["summary"][data].items():
            lines.append(
                f"| {text}, ~{n:.0f} samples | {label} | {s['median_steps']:.0f} | "
                f"{s['runs_all_balanced']}/{p['runs']} | {s['starts_balanced']}/{s['starts']} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.cartpole",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=3000)
    ap.add_argument("--max-steps", type=int, default=10_000)
    ap.add_argument("--jobs", type=int, default=-1, help="joblib workers [all cores]")
    ap.add_argument("--no-write", action="store_true", help="do not touch docs/ or results/")
    args = ap.parse_args(argv)
    if min(args.runs, args.episodes, args.max_steps) < 1:
        ap.error("--runs, --episodes and --max-steps must be at least 1")
    from joblib import Parallel, delayed

    t0 = time.perf_counter()
    runs = Parallel(n_jobs=args.jobs)(
        delayed(one_run)(seed, args.episodes, args.max_steps) for seed in range(args.runs)
    )
    result = {
        "benchmark": "cartpole",
        "params": {"runs": args.runs, "episodes": args.episodes, "max_steps": args.max_steps},
        "summary": summarise(runs, args.max_steps),
        "mean_samples": {
            d: float(np.mean([r["data"][d]["samples"] for r in runs])) for d in ("narrow", "task")
        },
        "runs": runs,
        "seconds": time.perf_counter() - t0,
        "machine": machine(),
    }
    if not args.no_write:
        write_json("cartpole", result)
        update_section("cartpole", table(result))
    emit({k: v for k, v in result.items() if k != "runs"})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
