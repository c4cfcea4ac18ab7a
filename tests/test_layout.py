"""The package layout's rules (docs/architecture.md), read from the source itself:

- the task is the one extension point: outside ``hil/tasks/`` and ``firmware_sim/plants/`` no
  module holds a string that names a task (the registries and the DBC's value table do);
- imports go one way: ``crpi`` imports nothing of ``hil`` or ``firmware_sim``, not even inside
  a function; ``hil`` imports nothing of ``firmware_sim`` at module level (the demo and the
  policy build start the emulator, and import it only then); ``firmware_sim`` uses of ``hil``
  only the wire contract (``hil.protocol``), the bus (``hil.bus``) and the tasks
  (``hil.tasks``); nothing in ``crpi`` or ``hil`` imports ``benchmarks``, not even inside a
  function (an installed package has no ``benchmarks``).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from hil.tasks import TASKS

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("crpi", "hil", "firmware_sim")
TASK_HOMES = ("hil/tasks/", "firmware_sim/plants/")


def sources(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def module_level_imports(path: Path) -> list[str]:
    """The modules a file imports when it is imported (not inside functions)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out: list[str] = []
    for node in tree.body:
        nodes = [node]
        if isinstance(node, ast.If):  # e.g. ``if TYPE_CHECKING:`` imports nothing at run time
            continue
        for n in nodes:
            if isinstance(n, ast.Import):
                out += [a.name for a in n.names]
            elif isinstance(n, ast.ImportFrom) and n.module and n.level == 0:
                out.append(n.module)
    return out


def test_no_module_outside_the_task_homes_names_a_task() -> None:
    names = set(TASKS)
    hits = []
    for package in PACKAGES:
        for path in sources(package):
            rel = path.relative_to(ROOT).as_posix()
            if rel.startswith(TASK_HOMES):
                continue
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.Constant) and node.value in names:
                    hits.append(f"{rel}:{node.lineno}: {node.value!r}")
    assert not hits, "task names outside hil/tasks and firmware_sim/plants:\n" + "\n".join(hits)


@pytest.mark.parametrize(
    "package, forbidden",
    [("crpi", ("hil", "firmware_sim")), ("hil", ("firmware_sim",))],
)
def test_imports_go_one_way(package: str, forbidden: tuple[str, ...]) -> None:
    bad = [
        f"{p.relative_to(ROOT)} imports {m}"
        for p in sources(package)
        for m in module_level_imports(p)
        if m.split(".")[0] in forbidden
    ]
    assert not bad, "\n".join(bad)


def test_crpi_imports_nothing_of_ours_even_inside_a_function() -> None:
    bad = []
    for path in sources("crpi"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            bad += [
                f"{path.relative_to(ROOT)}:{node.lineno} imports {m}"
                for m in names
                if m.split(".")[0] in ("hil", "firmware_sim")
            ]
    assert not bad, "\n".join(bad)


def test_the_emulator_uses_only_the_contract_and_the_tasks_of_the_controller() -> None:
    allowed = ("hil.protocol", "hil.bus", "hil.tasks")
    bad = [
        f"{p.relative_to(ROOT)} imports {m}"
        for p in sources("firmware_sim")
        for m in module_level_imports(p)
        if m.split(".")[0] == "hil" and not m.startswith(allowed)
    ]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("package", ["crpi", "hil"])
def test_the_library_and_the_controller_never_import_the_benchmarks(package: str) -> None:
    bad = []
    for path in sources(package):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            bad += [
                f"{path.relative_to(ROOT)}:{node.lineno} imports {m}"
                for m in names
                if m.split(".")[0] == "benchmarks"
            ]
    assert not bad, "\n".join(bad)
