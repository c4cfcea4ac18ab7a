"""Learning the P3-AT gain schedule on an in-process rig (``python -m benchmarks.learn_sim_p3at``).

:class:`SimP3atRig` implements ``hil.learning.api.Rig`` for the P3-AT without a bus: the
emulator's plant (``firmware_sim.plants.p3at.P3at`` with a plant variant's parameters), the
node's odometry frame (x to 1 cm and theta to 2 pi / 4096, wrapped; y clipped to the field, as
``firmware_sim.plants.p3at.P3atNode.sample`` sends it; the DBC then rounds y to 1 mm), and the
loop's own filter (``hil.estimation.make_estimator("p3at")``, nominal parameters) driven as
``hil.loop.Controller.cycle`` drives it: after each reset the filter starts on the first frame
and ``warmup_cycles`` frames in all are read with a zero command (3, as ``hil learn``'s
``WARMUP_CYCLES``; the loop acts once ``valid_frames > warmup_cycles``), then every cycle acts
on the filtered (y, theta) with ``P3AT.command(action, (y, theta, y_rate estimate))``. An
episode ends (without acting) at the first absorbing filtered state or after ``max_steps``
acted steps.
rig_seconds = cycles * 0.05 (the warm-up included). Every episode is one reset.

``--feasibility`` first asks whether switching can win at all: on the noise-free plant (the
same rig, noise off) it improves "always set 0" by a one-step lookahead over blocks of held
actions (try each set for the next block, then set 0 to the path; keep the best; repeat), the
rollout algorithm, whose result is never slower than its base; from (0, 0, 0) on each variant
and, on variant 0, from the 20 box poses (with "set 1 while |e| > 0.9, then set 0" where set 0
never reaches the path).

The CLI learns with ``hil.learning.learn`` and ``hil.learning.p3at.make_p3at_learner`` on each
plant variant and prints JSON: per variant the resets used, the steps from (0, 0, 0) of the
learned schedule and of each fixed gain set, and on how many of 20 seeded poses of the paper's
box the learned schedule beats the best fixed set there.

    python -m benchmarks.learn_sim_p3at [--variants 0 1 2 3 4] [--quick] [--out FILE]
        [--options JSON] [--resets 100] [--test-runs 5] [--poses 20] [--feasibility]

From (0, 0, 0) each policy (learned and fixed) runs ``--test-runs`` times on a test rig with
other noise seeds and the medians are compared; from each box pose once. None: not within
3,000 steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
import warnings
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from firmware_sim.plants.p3at import P3at, P3atParams
from hil.estimation import CycleFilter, make_estimator
from hil.learning import Budget, EpisodeRequest, EpisodeResult, learn
from hil.tasks import P3AT

__all__ = ["Fixed", "SimP3atRig", "box_poses", "main", "run_policy", "variant_params"]

_X_RES = 0.01  # P3atOdometry.x: 14 bits of 1 cm
_TH_RES = 2 * math.pi / 4096  # P3atOdometry.theta: 12 bits over one turn
_Y_RES = 0.001  # P3atOdometry.y: 1 mm


def _wrap_counts(value: float, resolution: float, bits: int) -> int:
    half = 1 << (bits - 1)
    return (round(value / resolution) + half) % (2 * half) - half


def variant_params(n: int) -> P3atParams:
    """``P3atParams.variant(n)``: 0 is the nominal robot (docs/plants.md)."""
    return P3atParams.variant(n)


def box_poses(n: int = 20, seed: int = 12345) -> list[list[float]]:
    """``n`` seeded poses (x, y, theta) uniform in the paper's box."""
    rng = np.random.default_rng(seed)
    return [[float(v) for v in P3AT.initial_state(rng)] for _ in range(n)]


class Fixed:
    """A constant action: one fixed PD gain set."""

    def __init__(self, action: int) -> None:
        self.action = int(action)

    def act(self, state: Any) -> int:
        return self.action


class SimP3atRig:
    """An in-process P3-AT rig (see the module doc). Episode ``i`` of the rig seeds its plant
    noise with (seed, i), so a run is reproducible; ``start=None`` draws from the paper's box."""

    def __init__(
        self,
        params: P3atParams | None = None,
        *,
        seed: int = 0,
        warmup_cycles: int = 3,
        noise: bool = True,
    ) -> None:
        self.params = params or P3atParams()
        self.seed = int(seed)
        self.warmup_cycles = int(warmup_cycles)
        self.noise = noise
        self.episodes_run = 0
        self._draw = np.random.default_rng([self.seed, 7])

    def _measure(self, plant: P3at) -> dict[str, float]:
        ox, oy, oth = (float(v) for v in plant.odometry)
        return {
            "x": _wrap_counts(ox, _X_RES, 14) * _X_RES,
            "y": round(min(max(oy, -8.192), 8.191) / _Y_RES) * _Y_RES,
            "theta": _wrap_counts(oth, _TH_RES, 12) * _TH_RES,
        }

    def run_episode(self, request: EpisodeRequest) -> EpisodeResult:
        index = self.episodes_run
        self.episodes_run += 1
        if request.start is None:
            start = P3AT.initial_state(self._draw)
        else:
            start = np.asarray(request.start, dtype=np.float64)
        plant = P3at(self.params, rng=np.random.default_rng([self.seed, index]), noise=self.noise)
        plant.reset(start)
        filt = CycleFilter(make_estimator("p3at", P3AT.period))
        est_obj = filt.estimator
        zero = P3AT.zero_command()
        last = dict(zero)
        states: list[Any] = []
        actions: list[int] = []
        cycles = steps = 0
        reached: int | None = None
        prev: tuple[np.ndarray, int] | None = None
        rows: list[tuple[np.ndarray, int, float, np.ndarray, bool]] = []
        while True:
            est = filt.cycle(self._measure(plant), last)
            cycles += 1
            command = dict(zero)
            if est is not None and filt.valid_frames > self.warmup_cycles:
                pstate = np.asarray(est_obj.policy_state(), dtype=np.float64)
                if prev is not None:
                    rows.append(
                        (prev[0], prev[1], P3AT.reward(pstate), pstate, P3AT.absorbing(pstate))
                    )
                if P3AT.absorbing(pstate):
                    reached = steps
                    break
                if steps >= request.max_steps:
                    break
                action = int(request.policy.act(pstate))
                command = P3AT.command(action, np.array([pstate[0], pstate[1], float(est[1])]))
                states.append(pstate)
                actions.append(action)
                prev = (pstate, action)
                steps += 1
            plant.step(command["v"], command["omega"], P3AT.period)
            last = command
        n = len(rows)
        samples = {
            "states": np.array([r[0] for r in rows], dtype=np.float64).reshape(n, 2),
            "actions": np.array([r[1] for r in rows], dtype=np.int64),
            "rewards": np.array([r[2] for r in rows], dtype=np.float64),
            "next_states": np.array([r[3] for r in rows], dtype=np.float64).reshape(n, 2),
            "absorbing": np.array([r[4] for r in rows], dtype=bool),
        }
        outcome: dict[str, Any] = {}
        if reached is not None:
            outcome["cycles_to_path"] = reached
        return EpisodeResult(
            samples=samples,
            steps=steps,
            cycles=cycles,
            rig_seconds=cycles * P3AT.period,
            start=[float(v) for v in start],
            outcome=outcome,
        )


def _median(values: list[int | None]) -> float | None:
    """The median with None (not reached) counted as infinitely many steps."""
    v = sorted(float("inf") if x is None else float(x) for x in values)
    m = float(np.median(v)) if v else float("inf")
    return None if math.isinf(m) or math.isnan(m) else m


def run_policy(rig: SimP3atRig, policy: Any, start: Any, cap: int = 3000) -> int | None:
    """Steps to the path of ``policy`` from ``start`` on ``rig`` (None if not within cap)."""
    res = rig.run_episode(EpisodeRequest("evaluate", policy, cap, np.asarray(start, float)))
    return res.outcome.get("cycles_to_path")


class _Sequence:
    """Play ``seq``, then ``base`` for ever."""

    def __init__(self, seq: list[int], base: int) -> None:
        self.seq, self.base, self.i = seq, base, 0

    def act(self, state: Any) -> int:
        a = self.seq[self.i] if self.i < len(self.seq) else self.base
        self.i += 1
        return a


class _Threshold:
    """Set 1 while |e| > 0.9, then set 0."""

    def act(self, state: Any) -> int:
        return 1 if abs(P3AT.y_goal - state[0]) > 0.9 else 0


def _steps(rig: SimP3atRig, seq: list[int], base: int, pose: Any) -> float:
    got = run_policy(rig, _Sequence(seq, base), pose)
    return float("inf") if got is None else float(got)


def rollout_schedule(
    rig: SimP3atRig, pose: Any, base: int = 0, block: int = 5, horizon: int = 200
) -> tuple[float, list[int]]:
    """The rollout improvement of "always ``base``" over blocks of ``block`` steps for the
    first ``horizon`` steps: (steps to the path, the schedule's first ``horizon`` actions)."""
    seq: list[int] = []
    best = _steps(rig, seq, base, pose)
    while len(seq) < horizon:
        c = [_steps(rig, seq + [a] * block, base, pose) for a in range(P3AT.n_actions)]
        a = int(np.argmin(c))
        if c[a] > best:  # never worse than the base (ties keep the base's block)
            a = base
        seq += [a] * block
        best = min(best, c[a])
    return best, seq


def feasibility(variants: list[int], poses: int) -> dict[str, Any]:
    out: dict[str, Any] = {"origin": [], "poses_variant0": []}
    for n in variants:
        rig = SimP3atRig(variant_params(n), noise=False)
        fixed = [_steps(rig, [], a, [0.0, 0.0, 0.0]) for a in range(3)]
        best, seq = rollout_schedule(rig, [0.0, 0.0, 0.0])
        out["origin"].append(
            {"variant": n, "fixed": fixed, "switching": best,
             "schedule_per_5_steps": "".join(str(a) for a in seq[::5])}
        )  # fmt: skip
    rig = SimP3atRig(variant_params(0), noise=False)
    for pose in box_poses(poses):
        fixed = [_steps(rig, [], a, pose) for a in range(3)]
        row: dict[str, Any] = {"pose": [round(p, 3) for p in pose], "fixed": fixed}
        if math.isfinite(fixed[0]):
            row["switching"] = rollout_schedule(rig, pose, 0, block=10)[0]
        else:
            got = run_policy(rig, _Threshold(), pose)
            row["set1_then_set0"] = float("inf") if got is None else got
        out["poses_variant0"].append(row)
    return out


def _one_variant(n: int, args: argparse.Namespace) -> dict[str, Any]:
    from hil.learning.p3at import make_p3at_learner

    params = variant_params(n)
    rig = SimP3atRig(params, seed=args.seed + 100 * n)
    options = json.loads(args.options) if args.options else {}
    learner = make_p3at_learner(method=args.method, seed=args.seed + n, **options)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = learn(
            rig,
            learner,
            Budget(max_resets=args.resets, max_rig_seconds=args.rig_seconds),
            period=P3AT.period,
        )
    learn_s = time.perf_counter() - t0
    policy = res.policy
    # Tests on a separate rig (other noise seeds): they are not part of the learning budget.
    # From (0, 0, 0) every policy runs test_runs times (the plant noise differs per run) and
    # the medians are compared; from each box pose once.
    test = SimP3atRig(params, seed=10_000 + args.seed + 100 * n)
    origin = [0.0, 0.0, 0.0]
    runs0: dict[str, list[int | None]] = {"learned": []}
    runs0.update({P3AT.action_names[a]: [] for a in range(3)})
    for _ in range(args.test_runs):
        for a in range(3):
            runs0[P3AT.action_names[a]].append(run_policy(test, Fixed(a), origin))
        runs0["learned"].append(run_policy(test, policy, origin) if policy is not None else None)
    med = {k: _median(v) for k, v in runs0.items()}
    fixed0 = {k: v for k, v in med.items() if k != "learned"}
    learned0 = med["learned"]
    poses = box_poses(args.poses)
    wins = 0
    reachable = 0
    per_pose = []
    for pose in poses:
        fx = [run_policy(test, Fixed(a), pose) for a in range(3)]
        best = min((f for f in fx if f is not None), default=None)
        got = run_policy(test, policy, pose) if policy is not None else None
        win = got is not None and (best is None or got < best)
        wins += int(win)
        reachable += int(best is not None or got is not None)
        per_pose.append({"pose": [round(p, 3) for p in pose], "fixed": fx, "learned": got})
    best0 = min((v for v in fixed0.values() if v is not None), default=None)
    return {
        "variant": n,
        "params": dataclasses.asdict(params),
        "resets": res.resets,
        "rig_seconds": round(res.rig_seconds, 1),
        "stopped": res.stopped,
        "goal_reached_in_learning": res.goal_reached,
        "best_iteration": res.best_iteration,
        "learn_seconds": round(learn_s, 1),
        "steps_from_origin": {"learned": learned0, **fixed0},
        "runs_from_origin": runs0,
        "beats_every_fixed_from_origin": learned0 is not None
        and best0 is not None
        and learned0 < best0,
        "poses_won": wins,
        "poses": len(poses),
        "poses_reached_by_some_policy": reachable,
        "per_pose": per_pose,
        "iterations": [
            {
                "iteration": r["iteration"],
                "resets": r["resets"],
                "evaluation": r["evaluation"],
                "samples": r["samples"],
            }
            for r in res.rows
        ],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.learn_sim_p3at", description=__doc__)
    ap.add_argument("--variants", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--method", default="crpi-kmeans")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resets", type=int, default=100)
    ap.add_argument("--rig-seconds", type=float, default=1e9)
    ap.add_argument("--poses", type=int, default=20)
    ap.add_argument("--test-runs", type=int, default=5, help="runs from (0, 0, 0) per policy")
    ap.add_argument("--options", default="", help="JSON of make_p3at_learner options")
    ap.add_argument("--quick", action="store_true", help="variant 0 only, 5 poses")
    ap.add_argument("--out", default="")
    ap.add_argument("--feasibility", action="store_true", help="the switching search only")
    args = ap.parse_args(argv)
    if args.feasibility:
        text = json.dumps(feasibility(args.variants, args.poses), indent=1).replace(
            "Infinity", "null"
        )
        if args.out:
            with open(args.out, "w") as f:
                f.write(text + "\n")
        print(text)
        return 0
    if args.quick:
        args.variants, args.poses = args.variants[:1], min(args.poses, 5)
    out: dict[str, Any] = {
        "command": "python -m benchmarks.learn_sim_p3at " + " ".join(argv or sys.argv[1:]),
        "variants": [_one_variant(n, args) for n in args.variants],
    }
    summary: list[dict[str, Any]] = [
        {
            k: v[k]
            for k in ("variant", "resets", "steps_from_origin", "beats_every_fixed_from_origin",
                      "poses_won", "poses_reached_by_some_policy", "poses")
        }
        for v in out["variants"]
    ]  # fmt: skip
    out["summary"] = summary
    text = json.dumps(out, indent=1)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
