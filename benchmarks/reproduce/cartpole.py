"""Section 1b, ``cartpole``: the learning-curve sweep of ``benchmarks.reproduce.curves`` on
the cart-pole task, under two exploration protocols."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from benchmarks.reproduce.curves import (
    CARTPOLE_CAP,
    CARTPOLE_PROTOCOLS,
    EPISODES,
    Job,
    _curves_panel,
    cartpole_box,
    run_sweep,
    summarise,
    variants,
)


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
