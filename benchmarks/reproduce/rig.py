"""Section 3, ``rig``: the paper's rig setting, CRPI against RPI, each policy run in closed
loop through the plant's encoders and the loop's Kalman filter (``rig_episode``); steps
balanced and the variances of the measured angle and position."""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np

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
