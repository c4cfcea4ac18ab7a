"""The cart-pole's learning strategy on a rig with a few dozen hand resets.

Every episode starts where a person can put the rig (the rig's person-like start: cart near
the centre, pole near upright, at rest). Random-action episodes from there last ~10-20 steps
and never see the track limits, so the policy is not learned from them directly: they fit a
dynamics model (:mod:`hil.learning.model`, ``s' = A s + B u + c`` on the filtered states),
and CRPI learns from thousands of synthetic random episodes through that model from the
task's wide exploration box (Dyna-style), together with every real transition. Several CRPI
candidates (seeds) are trained each iteration and ranked by a rollout in the fitted model
from person-like starts; only the best is evaluated on the rig. The evaluation episodes are
data too; later iterations explore with the best policy so far plus random actions.

Every decision is a function of (seed, iteration, episodes): the generators are seeded from
``(seed, iteration, purpose)``, so a resumed run replays the same fits.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.learning.api import EpisodeRequest, EpisodeResult
from hil.learning.loop import RecordedEpisode
from hil.learning.model import (
    ArxModel,
    BatchFilter,
    filtered_episodes,
    fit_arx_model,
    fit_linear_model,
    model_rollout,
    synthetic_episodes,
)
from hil.learning.policies import EpsilonPolicy, RandomPolicy

__all__ = ["DEFAULTS", "CartPoleLearner", "EpsilonPolicy", "RandomPolicy"]

# Purposes of the seeded generators (the third entry of the seed sequence).
_EXPLORE, _DYNA, _SELECT, _TRAIN = 1, 2, 3, 4

DEFAULTS: dict[str, Any] = {
    # the policy learner
    "method": "crpi-kmeans",
    "train": None,  # crpi.train overrides; None: the task's train_settings
    "gamma": None,  # None: the task's gamma (0.95)
    # "paper": 0 inside, -1 on leaving (the task's); "quadratic": also -w ((x/x_lim)^2 +
    # (theta/theta_lim)^2) / 2 inside, w = reward_weight * (1 - gamma), so that staying inside
    # forever always beats leaving
    # The default, measured (docs/RESULTS.md, "Learning on the rig"; python -m
    # benchmarks.learn_sim --variants 1-10 --option eval_steps=2000 ...): with the paper's
    # reward 4 of the first 9 variants passed the 10,000-cycle check, with "quadratic" at
    # weight 4 5 of the first 6 (the paper's reward saw 3 of those 6). The 0/-1 reward with
    # gamma 0.95 looks about one second ahead; the cart's slow drift to the track's end is
    # what the policies of the paper's reward failed on after thousands of cycles.
    "reward": "quadratic",
    "reward_weight": 4.0,
    "warm_start": False,  # carry each candidate's K-means / FCM subsampler across iterations
    # exploration on the rig
    "first_explore": 8,  # random-action episodes in iteration 0
    "explore": 1,  # episodes per later iteration: best policy so far + random actions
    "epsilon": 0.3,  # their share of random actions
    "explore_steps": 200,  # cap of an exploration episode
    "eval_steps": 1000,  # cap of an evaluation episode; the goal is to run it out
    # the model and its synthetic data
    # "arx": an input-output model of the positions, seen through the loop's own filter;
    # "linear": s' = A s + B u + c on the filtered states; "none": the rig's data only
    "model": "arx",
    "dyna_episodes": 3000,
    "dyna_steps": 200,
    "dyna_box": None,  # None: the task's start_spread
    "model_ridge": 1e-6,
    # model-based policy iteration: rounds of synthetic episodes with the chosen policy
    # (plus random actions) through the model, then CRPI again on everything
    "dyna_rounds": 0,
    "dyna_policy_episodes": 500,
    "dyna_policy_steps": 400,
    "dyna_epsilon": 0.2,
    # choosing among candidates in the model before a reset is spent
    "candidates": 4,
    "select_starts": 8,
    "select_steps": 2000,
    "select_noise": 1.0,  # the model's residual noise times this in the ranking rollouts
    "keep_best": False,  # the best policy evaluated so far competes in the ranking too
    # A policy whose evaluation runs out is evaluated again from new starts, this many times,
    # without retraining, before the goal counts: one run from one start says little about
    # 10,000 cycles from another (docs/RESULTS.md, "Learning on the rig").
    "confirm": 1,
    "person_box": (0.1, 0.0, 0.05, 0.0),  # |x|, |x_dot|, |theta|, |theta_dot| of a person's start
}


def _samples_of(episodes: Sequence[RecordedEpisode]) -> dict[str, NDArray[Any]]:
    keys = ("states", "actions", "rewards", "next_states", "absorbing")
    parts: dict[str, list[NDArray[Any]]] = {k: [] for k in keys}
    ep: list[NDArray[np.int64]] = []
    for i, e in enumerate(episodes):
        s = e.result.samples
        n = len(s.get("actions", ()))
        if n == 0:
            continue
        for k in keys:
            parts[k].append(np.asarray(s[k]))
        ep.append(np.full(n, i, dtype=np.int64))
    if not ep:
        return {}
    out = {k: np.concatenate(v) for k, v in parts.items()}
    out["states"] = out["states"].reshape(len(out["actions"]), -1)
    out["next_states"] = out["next_states"].reshape(len(out["actions"]), -1)
    out["episode"] = np.concatenate(ep)
    return out


class CartPoleLearner:
    """The :class:`hil.learning.loop.Learner` of the cart-pole (see the module docstring).

    ``options`` are the keys of :data:`DEFAULTS`.
    """

    def __init__(self, task: Any, *, seed: int = 0, **options: Any) -> None:
        unknown = set(options) - set(DEFAULTS)
        if unknown:
            raise ValueError(f"unknown learner option(s): {', '.join(sorted(unknown))}")
        self.task = task
        self.seed = int(seed)
        self.options = {**DEFAULTS, **options}
        o = self.options
        if o["reward"] not in ("paper", "quadratic"):
            raise ValueError(f"reward must be 'paper' or 'quadratic', got {o['reward']!r}")
        if o["model"] not in ("arx", "linear", "none"):
            raise ValueError(f"model must be 'arx', 'linear' or 'none', got {o['model']!r}")
        self.method = str(o["method"])
        self.action_input = np.array([task.forces[a] for a in range(task.n_actions)], float)
        self._policies: dict[int, Any] = {}
        self._subsamplers: dict[int, Any] = {}
        self.model: Any = None
        self._filter: Any = None

    # -- helpers ---------------------------------------------------------------------------

    def _rng(self, iteration: int, purpose: int, *more: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, iteration, purpose, *more])

    def _inside(self, s: NDArray[np.float64]) -> NDArray[np.bool_]:
        t = self.task
        return (np.abs(s[:, 2]) <= t.angle_limit) & (np.abs(s[:, 0]) <= t.position_limit)

    def _absorbing(self, s: NDArray[np.float64]) -> NDArray[np.bool_]:
        return ~self._inside(s)

    def _reward(self, s: NDArray[np.float64]) -> NDArray[np.float64]:
        inside = self._inside(s)
        if self.options["reward"] == "paper":
            return np.where(inside, 0.0, -1.0)
        t = self.task
        gamma = t.gamma if self.options["gamma"] is None else float(self.options["gamma"])
        w = float(self.options["reward_weight"]) * (1.0 - gamma)
        cost = 0.5 * ((s[:, 0] / t.position_limit) ** 2 + (s[:, 2] / t.angle_limit) ** 2)
        return np.where(inside, -w * np.minimum(cost, 1.0), -1.0)

    def _box_starts(self, box: Sequence[float]) -> Any:
        spread = np.asarray(box, dtype=np.float64)

        def draw(rng: np.random.Generator, n: int) -> NDArray[np.float64]:
            return rng.uniform(-spread, spread, size=(n, spread.size))

        return draw

    def _scores(self, episodes: Sequence[RecordedEpisode], before: int) -> dict[int, float]:
        return {
            e.iteration: self.score(e.result)
            for e in episodes
            if e.kind == "evaluate" and e.iteration < before
        }

    def _train_kw(self) -> dict[str, Any]:
        o = self.options
        kw = dict(self.task.train_settings if o["train"] is None else o["train"])
        if self.method == "lspi-rbf":
            kw = {k: v for k, v in kw.items() if k not in ("n_subset", "n_neighbors", "n_features")}
        kw["gamma"] = self.task.gamma if o["gamma"] is None else float(o["gamma"])
        return kw

    # -- the Learner protocol --------------------------------------------------------------

    def _passed(self, result: EpisodeResult) -> bool:
        """An evaluation that ran out its cap without leaving the region."""
        return bool(
            result.steps >= int(self.options["eval_steps"])
            and result.outcome.get("longest_balanced_run", 0) >= result.steps
        )

    def _streak(self, iteration: int, episodes: Sequence[RecordedEpisode]) -> int:
        """Consecutive passed evaluations of one policy, ending with iteration's (0 if it
        failed): the iterations after a pass re-evaluate the same policy (``confirm``)."""
        evals = {e.iteration: e.result for e in episodes if e.kind == "evaluate"}
        n, it = 0, iteration
        while it in evals and self._passed(evals[it]):
            n += 1
            if n > int(self.options["confirm"]) or not self._confirming(it, episodes):
                break
            it -= 1
        return n

    def _confirming(self, iteration: int, episodes: Sequence[RecordedEpisode]) -> bool:
        """Whether ``iteration`` re-evaluates the previous iteration's policy."""
        if iteration == 0 or int(self.options["confirm"]) <= 0:
            return False
        streak = self._streak(iteration - 1, episodes)
        return 0 < streak <= int(self.options["confirm"])

    def explore_requests(
        self, iteration: int, episodes: Sequence[RecordedEpisode]
    ) -> list[EpisodeRequest]:
        o, n_a = self.options, self.task.n_actions
        if self._confirming(iteration, episodes):
            return []  # the same policy again, from a new start
        if iteration == 0:
            return [
                EpisodeRequest(
                    "explore",
                    RandomPolicy(n_a, (self.seed, 0, _EXPLORE, i)),
                    int(o["explore_steps"]),
                    label=f"explore 0.{i}",
                )
                for i in range(int(o["first_explore"]))
            ]
        scores = self._scores(episodes, iteration)
        out = []
        for i in range(int(o["explore"])):
            seed = (self.seed, iteration, _EXPLORE, i)
            if scores:
                best = max(scores, key=lambda k: (scores[k], k))
                policy: Any = EpsilonPolicy(self._policies[best], n_a, o["epsilon"], seed)
            else:
                policy = RandomPolicy(n_a, seed)
            out.append(
                EpisodeRequest(
                    "explore", policy, int(o["explore_steps"]), label=f"explore {iteration}.{i}"
                )
            )
        return out

    def fit(
        self, iteration: int, episodes: Sequence[RecordedEpisode]
    ) -> tuple[Any, dict[str, Any]]:
        if self._confirming(iteration, episodes):
            self._streak_before = self._streak(iteration - 1, episodes)
            policy = self._policies[iteration - 1]
            self._policies[iteration] = policy
            return policy, {"confirmation": self._streak_before, "of_iteration": iteration - 1}
        self._streak_before = 0

        o, task = self.options, self.task
        real = _samples_of(episodes)
        if real:
            real["rewards"] = self._reward(real["next_states"])
        info: dict[str, Any] = {"real_samples": len(real.get("actions", ()))}
        data = dict(real)
        model = self._fit_model(episodes, real) if real else None
        if model is not None:
            info["model_noise_std"] = np.round(np.sqrt(np.diag(model.noise_cov)), 6).tolist()
            if int(o["dyna_episodes"]) > 0:
                box = task.start_spread if o["dyna_box"] is None else o["dyna_box"]
                syn = self._simulate(
                    model, int(o["dyna_episodes"]), box, self._rng(iteration, _DYNA),
                    int(o["dyna_steps"]),
                )  # fmt: skip
                info["synthetic_samples"] = len(syn["actions"])
                base = int(real["episode"].max()) + 1
                data = {
                    k: np.concatenate([real[k], syn[k] + (base if k == "episode" else 0)])
                    for k in real
                }
        rounds = int(o["dyna_rounds"]) if model is not None else 0
        champion = None
        scores = self._scores(episodes, iteration)
        if o["keep_best"] and scores:
            champion = self._policies[max(scores, key=lambda k: (scores[k], k))]
        chosen, policy, tinfo, tseed, sel = self._train_select(
            iteration, 0, data, model, champion if rounds == 0 else None
        )
        box = task.start_spread if o["dyna_box"] is None else o["dyna_box"]
        for rnd in range(1, rounds + 1):
            assert model is not None
            syn = self._simulate(
                model, int(o["dyna_policy_episodes"]), box, self._rng(iteration, _DYNA, rnd),
                int(o["dyna_policy_steps"]), policy, float(o["dyna_epsilon"]),
            )  # fmt: skip
            base = int(data["episode"].max()) + 1
            data = {
                k: np.concatenate([data[k], syn[k] + (base if k == "episode" else 0)]) for k in data
            }
            chosen, policy, tinfo, tseed, sel = self._train_select(
                iteration, rnd, data, model, champion if rnd == rounds else None
            )
        info.update(
            {
                "samples": len(data["actions"]),
                "candidate": chosen,
                "champion_kept": bool(tinfo.get("champion", False)),
                "train_seed": tseed,
                "model_scores": sel,
                "lspi_iterations": tinfo.get("lspi_iterations"),
                "train_seconds": tinfo.get("seconds"),
            }
        )
        self._policies[iteration] = policy
        return policy, info

    def _fit_model(self, episodes: Sequence[RecordedEpisode], real: dict[str, NDArray[Any]]) -> Any:
        o = self.options
        if o["model"] == "linear":
            u = self.action_input[real["actions"]]
            self.model = fit_linear_model(
                real["states"], u, real["next_states"], ridge=float(o["model_ridge"])
            )
            return self.model
        if o["model"] == "arx":
            positions, inputs = [], []
            for e in episodes:
                smp = e.result.samples
                if len(smp.get("actions", ())) == 0:
                    continue
                st = np.asarray(smp["states"], dtype=np.float64)
                last = np.asarray(smp["next_states"], dtype=np.float64)[-1:]
                positions.append(np.vstack([st, last])[:, [0, 2]])
                inputs.append(self.action_input[np.asarray(smp["actions"])])
            self.model = fit_arx_model(positions, inputs, ridge=float(o["model_ridge"]))
            return self.model
        return None

    def _simulate(
        self,
        model: Any,
        n: int,
        box: Sequence[float],
        rng: np.random.Generator,
        steps: int,
        policy: Any = None,
        epsilon: float = 1.0,
        balanced_only: bool = False,
        noise_scale: float = 1.0,
    ) -> Any:
        """Episodes through the fitted model: Samples arrays, or the steps balanced."""
        starts = self._box_starts(box)
        if isinstance(model, ArxModel):
            if self._filter is None:
                from hil.estimation import CartPoleEstimator

                self._filter = BatchFilter(CartPoleEstimator(self.task.period))
            return filtered_episodes(
                model, self._filter, n_episodes=n, starts=starts,
                action_input=self.action_input, reward=self._reward, absorbing=self._absorbing,
                rng=rng, max_steps=steps, period=self.task.period, act_batch=policy,
                epsilon=epsilon, balanced_only=balanced_only, noise_scale=noise_scale,
            )  # fmt: skip
        if balanced_only:
            return model_rollout(
                model, policy, starts(rng, n), action_input=self.action_input,
                absorbing=self._absorbing, steps=steps, rng=rng,
            )  # fmt: skip
        return synthetic_episodes(
            model, n_episodes=n, starts=starts, action_input=self.action_input,
            reward=self._reward, absorbing=self._absorbing, rng=rng, max_steps=steps,
            act_batch=policy, epsilon=epsilon,
        )  # fmt: skip

    def _train_select(
        self, iteration: int, rnd: int, data: dict[str, Any], model: Any, champion: Any = None
    ) -> tuple[int, Any, dict[str, Any], int, list[float] | None]:
        """Train the CRPI candidates on ``data``; the one that balances longest in the model
        from person-like starts (the first when there is no model or one candidate)."""
        from crpi import Samples, train
        from crpi.subsampling import make_subsampler
        from crpi.train import METHODS

        o, task = self.options, self.task
        samples = Samples(**data, n_actions=task.n_actions)
        kw = self._train_kw()
        if "n_subset" in kw:  # little data (no model): at most half the samples as centres
            kw["n_subset"] = max(2, min(int(kw["n_subset"]), len(samples) // 2))
            kw["n_neighbors"] = max(1, min(int(kw.get("n_neighbors", 20)), kw["n_subset"] - 1))
        n_cand = max(1, int(o["candidates"]))
        sub_name = METHODS[self.method]
        cands = []
        for c in range(n_cand):
            tseed = (
                self.seed * 1000 + c
                if o["warm_start"]
                else int(self._rng(iteration, _TRAIN, c, rnd).integers(2**31))
            )
            sub = None
            if o["warm_start"] and sub_name in ("kmeans", "fcm"):
                sub = self._subsamplers.get(c)
                if sub is None:
                    sub = make_subsampler(sub_name, n_clusters=kw.get("n_subset", 100), seed=tseed)
                    self._subsamplers[c] = sub
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                policy, tinfo = train(
                    samples, self.method, seed=tseed, subsampler=sub, task=task.name, **kw
                )
            cands.append((policy, tinfo, tseed))
        if champion is not None:
            cands.append((champion, {"champion": True}, -1))
        chosen, sel = 0, None
        if len(cands) > 1 and model is not None:
            sel = []
            for c, (policy, _, _) in enumerate(cands):
                bal = self._simulate(
                    model, int(o["select_starts"]), o["person_box"],
                    self._rng(iteration, _SELECT, c + 1, rnd), int(o["select_steps"]),
                    policy, 0.0, balanced_only=True, noise_scale=float(o["select_noise"]),
                )  # fmt: skip
                sel.append(float(bal.mean()))
            chosen = int(np.argmax(sel))
        policy, tinfo, tseed = cands[chosen]
        return chosen, policy, tinfo, tseed, sel

    def evaluate_request(self, iteration: int, policy: Any) -> EpisodeRequest:
        return EpisodeRequest(
            "evaluate", policy, int(self.options["eval_steps"]), label=f"evaluate {iteration}"
        )

    def goal_reached(self, result: EpisodeResult) -> bool:
        """This evaluation ran out, and so did the ``confirm`` ones of the same policy
        before it."""
        before = getattr(self, "_streak_before", 0)
        return self._passed(result) and before + 1 >= 1 + int(self.options["confirm"])

    def score(self, result: EpisodeResult) -> float:
        return float(result.outcome.get("longest_balanced_run", result.steps))


def for_task(
    task: Any, method: str, *, seed: int = 0, goal_cycles: int | None = None, **options: Any
) -> CartPoleLearner:
    """The cart-pole's ``hil learn`` strategy (``Task.learner_entry``): ``goal_cycles`` is the
    length of an evaluation episode."""
    if goal_cycles is not None:
        options["eval_steps"] = goal_cycles
    return CartPoleLearner(task, seed=seed, method=method, **options)
