"""Learning on the rig (``hil learn``): the iteration, its contract with the rig, and the
tasks' learning strategies. Pure computation: nothing here opens a bus."""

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
]
