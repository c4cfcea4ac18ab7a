"""The policies that ship with the package, used by ``hil demo``.

``cartpole.npz`` and ``p3at.npz`` are CRPI (K-means) policies learned by ``hil learn``
against the emulator, each rebuilt from the learning run kept in
``logs/examples/<task>-learn/``. Regenerate runs and policies with::

    python -m hil.policies.build

(``docs/demo.md`` lists what each was trained on and how well it does.)
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["SHIPPED", "shipped_policy_path"]


def _shipped() -> dict[str, str]:
    """Task name -> its policy file, for every task with ``<task>.npz`` in this package."""
    from hil.tasks import TASKS

    here = resources.files(__package__)
    return {name: f"{name}.npz" for name in TASKS if here.joinpath(f"{name}.npz").is_file()}


#: The tasks with a shipped policy, and its file name.
SHIPPED: dict[str, str] = _shipped()


def shipped_policy_path(task: str) -> Path:
    """The shipped policy file of ``task``; FileNotFoundError if the package lacks it."""
    try:
        name = SHIPPED[task]
    except KeyError:
        raise ValueError(
            f"no shipped policy for task {task!r}; there are {', '.join(SHIPPED)}"
        ) from None
    path = Path(str(resources.files(__package__).joinpath(name)))
    if not path.is_file():
        raise FileNotFoundError(
            f"the shipped policy {path} is missing; rebuild it with python -m hil.policies.build"
        )
    return path
