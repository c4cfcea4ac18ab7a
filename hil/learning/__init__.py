"""Learning on the rig (``hil learn``): the iteration, its contract with the rig, and the
tasks' learning strategies. Pure computation: nothing here opens a bus."""

from typing import Any

from hil.learning.api import Budget, EpisodeRequest, EpisodeResult, Rig
from hil.learning.loop import Learner, LearnResult, RecordedEpisode, learn

__all__ = [
    "Budget",
    "EpisodeRequest",
    "EpisodeResult",
    "LearnResult",
    "Learner",
    "RecordedEpisode",
    "Rig",
    "learn",
    "make_learner",
]


def make_learner(task: Any, method: str = "crpi-kmeans", *, seed: int = 0, **options: Any) -> Any:
    """The learning strategy of ``task`` (a ``hil.tasks`` task or its name).

    method : a ``crpi.train`` method (crpi-kmeans, crpi-fcm, rpi-random, rpi-trajectory,
        lspi-rbf)
    seed : every random choice of the learner derives from (seed, iteration, purpose)
    options : the keys of ``hil.learning.cartpole.DEFAULTS`` (cart-pole) or the fields of
        ``hil.learning.p3at.P3atLearnerOptions`` (P3-AT)
    """
    if isinstance(task, str):
        from hil.tasks import get_task

        task = get_task(task)
    return task.make_learner(method, seed=seed, **options)
