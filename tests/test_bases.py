"""Every extension base says what a part must provide: a subclass that misses one of its
hooks cannot be instantiated (TypeError naming the hook), instead of failing the first time
the loop, the trainer or the node calls it. One case per hook of each base."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from crpi.basis import Basis
from crpi.subsampling import Subsampler
from firmware_sim.plants.base import NodePlant
from hil.estimation.base import Estimator

HOOKS: dict[type, dict[str, Any]] = {
    Basis: {
        "n_features": property(lambda self: 1),
        "_features_scaled": lambda self, z: np.ones((len(z), 1)),
        "to_arrays": lambda self: ({}, {}),
    },
    Subsampler: {"_select": lambda self, x: np.arange(len(x))},
    Estimator: {
        "policy_state": lambda self: np.zeros(1),
        "_rest_command": lambda self: (0.0,),
        "_initialise": lambda self, z: None,
        "_predict": lambda self, command: None,
        "_update": lambda self, z: None,
    },
    NodePlant: {"build": lambda self: None, "sample": lambda self: {}},
}
ARGS: dict[type, tuple[Any, ...]] = {
    Basis: (),
    Subsampler: (),
    Estimator: (0.05,),
    NodePlant: (np.random.default_rng(0),),
}
CASES = [(base, hook) for base, hooks in HOOKS.items() for hook in hooks]


def _part(base: type, without: str | None) -> type:
    body = {k: v for k, v in HOOKS[base].items() if k != without}
    if base is NodePlant:
        body["command_signals"] = ("force",)
    return type(f"Toy{base.__name__}", (base,), body)


@pytest.mark.parametrize(("base", "hook"), CASES, ids=[f"{b.__name__}-{h}" for b, h in CASES])
def test_a_part_that_misses_a_hook_cannot_be_made(base: type, hook: str) -> None:
    with pytest.raises(TypeError, match=hook):
        _part(base, hook)(*ARGS[base])


# A whole estimator also needs its filter's settings: the real ones are made in
# tests/hil/test_estimation.py.
WHOLE = [b for b in HOOKS if b is not Estimator]


@pytest.mark.parametrize("base", WHOLE, ids=[b.__name__ for b in WHOLE])
def test_a_part_with_every_hook_can_be_made(base: type) -> None:
    _part(base, None)(*ARGS[base])
