"""Plant parameters by name: overrides, the seeded variant families, and the registry the
``firmware-sim`` CLI, the node and the Gymnasium environments build their plants from.

Each plant's constants are a frozen dataclass (``CartPoleParams`` in
:mod:`firmware_sim.plants.cartpole`, ``P3atParams`` in :mod:`firmware_sim.plants.p3at`). Its
classmethod ``variant(n)`` gives member
``n`` of a seeded family of physically consistent plants (``n = 0`` is the nominal plant, the
dataclass defaults; ``n >= 1`` is drawn from ``np.random.default_rng(offset + n)``, the same on
every machine), and :func:`with_overrides` replaces fields by name, validated. So

    plant_params("cartpole", variant=3, overrides={"pole_mass": "0.3"})

is what ``firmware-sim serve --plant cartpole --variant 3 --plant-param pole_mass=0.3`` runs.
An override sets exactly the field it names and nothing else follows it (a heavier pole given
as ``pole_mass`` keeps its ``pole_inertia``); the variants keep the plant consistent themselves.
"""

from __future__ import annotations

import dataclasses
import math
import operator
from collections.abc import Mapping
from typing import Any, SupportsIndex, TypeVar

__all__ = [
    "check_variant",
    "params_class",
    "params_dict",
    "parse_assignment",
    "parse_variant",
    "plant_params",
    "with_overrides",
]

P = TypeVar("P")


def __getattr__(name: str) -> Any:
    if name == "VARIANT_PLANTS":  # read from the registry (imported late: it imports us)
        from firmware_sim.plants import PLANTS

        return tuple(n for n, spec in PLANTS.items() if spec.params_class is not None)
    raise AttributeError(name)


def params_class(plant: str) -> Any:
    """The parameter dataclass of ``plant`` (a name of ``firmware_sim.plants.PLANTS``)."""
    from firmware_sim.plants import PLANTS, get_plant

    cls = get_plant(plant).params_class
    if cls is None:
        names = [n for n, spec in PLANTS.items() if spec.params_class is not None]
        raise ValueError(f"plant {plant!r} has no parameters; choose one of {', '.join(names)}")
    return cls


def check_variant(n: object) -> int:
    """``n`` as a variant number: an int >= 0 (not a bool), else ValueError."""
    if isinstance(n, bool) or not isinstance(n, SupportsIndex):
        raise ValueError(f"variant must be an integer >= 0, got {n!r}")
    try:
        value = operator.index(n)
    except TypeError:
        raise ValueError(f"variant must be an integer >= 0, got {n!r}") from None
    if value < 0:
        raise ValueError(f"variant must be an integer >= 0, got {value}")
    return int(value)


def parse_variant(text: str) -> int | str:
    """A ``--variant`` argument: ``"N"`` (an integer >= 0) or ``"rN"`` (N >= 1, a rig-like
    variant, of the plants whose params class has ``RIG_VARIATION``); ValueError otherwise."""
    t = str(text).strip()
    if t.isdigit():
        return int(t)
    if len(t) > 1 and t[0] == "r" and t[1:].isdigit() and int(t[1:]) >= 1:
        return f"r{int(t[1:])}"
    raise ValueError(
        f"--variant must be an integer >= 0 or rN with N >= 1 (a rig-like variant), got {text!r}"
    )


def log_uniform(rng: Any, low: float, high: float) -> float:
    """One draw, uniform in log(x) between ``low`` and ``high``."""
    return math.exp(float(rng.uniform(math.log(low), math.log(high))))


def _coerce(cls_name: str, name: str, kind: str, value: object) -> int | float:
    """``value`` for a field of type ``kind`` ("int" or "float"); strings are parsed."""
    label = f"{cls_name}.{name}"
    if isinstance(value, str):
        text = value.strip()
        try:
            return int(text) if kind == "int" else float(text)
        except ValueError:
            what = "an integer" if kind == "int" else "a number"
            raise ValueError(f"{label} must be {what}, got {value!r}") from None
    if isinstance(value, bool) or not isinstance(value, int | float):
        # numpy scalars are accepted through their Python value
        item = getattr(value, "item", None)
        value = item() if callable(item) else value
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{label} must be a number, got {value!r}")
    if kind == "int":
        if isinstance(value, float):
            if not value.is_integer():
                raise ValueError(f"{label} must be an integer, got {value!r}")
            return int(value)
        return value
    return float(value)


def with_overrides(params: P, overrides: Mapping[str, object]) -> P:
    """A copy of the parameter dataclass ``params`` with the fields ``overrides`` names set.

    Values may be numbers or strings (as from the command line). An unknown name is a
    ValueError that lists the valid ones; a bad value is the dataclass's own ValueError (it
    must be a finite number, positive or non-negative as the field requires, an integer for
    integer fields).
    """
    if not dataclasses.is_dataclass(params) or isinstance(params, type):
        raise TypeError(f"params must be a parameter dataclass, got {type(params).__name__}")
    cls_name = type(params).__name__
    kinds = {f.name: str(f.type) for f in dataclasses.fields(params)}
    changes: dict[str, int | float] = {}
    for name, value in overrides.items():
        if name not in kinds:
            raise ValueError(
                f"unknown {cls_name} parameter {name!r}; valid names: {', '.join(kinds)}"
            )
        changes[name] = _coerce(cls_name, name, "int" if kinds[name] == "int" else "float", value)
    return dataclasses.replace(params, **changes)


def parse_assignment(text: str) -> tuple[str, str]:
    """``"NAME=VALUE"`` -> ``(NAME, VALUE)``; ValueError if it has no ``=`` or no name."""
    name, sep, value = text.partition("=")
    name = name.strip()
    if not sep or not name or not value.strip():
        raise ValueError(f"--plant-param must be NAME=VALUE, got {text!r}")
    return name, value.strip()


def params_dict(params: object) -> dict[str, int | float]:
    """Every field of a parameter dataclass by name (JSON-ready)."""
    if not dataclasses.is_dataclass(params) or isinstance(params, type):
        raise TypeError(f"params must be a parameter dataclass, got {type(params).__name__}")
    return {f.name: getattr(params, f.name) for f in dataclasses.fields(params)}


def plant_params(
    plant: str, variant: int | str = 0, overrides: Mapping[str, object] | None = None
) -> Any:
    """``plant``'s ``Params.variant(variant)`` with ``overrides`` applied (validated). None
    for a plant without parameters (``PlantSpec.params_class`` None) when neither a variant
    nor an override is asked for; asked for, the ValueError names the plants that have them."""
    from firmware_sim.plants import get_plant

    if get_plant(plant).params_class is None and not variant and not overrides:
        return None
    cls = params_class(plant)
    if isinstance(variant, str) and not hasattr(cls, "RIG_VARIATION"):
        from firmware_sim.plants import PLANTS

        rigs = [n for n, s in PLANTS.items() if hasattr(s.params_class, "RIG_VARIATION")]
        raise ValueError(
            f"plant {plant!r} has no rig-like variants ({variant}); give a number (rig-like "
            f"variants r1, r2, ...: {', '.join(rigs)})"
        )
    base = cls.variant(variant)
    return with_overrides(base, overrides or {})
