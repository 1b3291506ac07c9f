"""The shape of the house: nothing outside vehicles/ branches on a vehicle's name, and the
foundations import nothing of the package."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from nnilqr import vehicles

SRC = Path(__file__).resolve().parents[1] / "src" / "nnilqr"
FOUNDATIONS = (
    "ilqr.py", "dynamics.py", "logs.py", "reference.py", "reference_numba.py", "coverage.py"
)  # fmt: skip
#: a foundation's compiled twin, itself a foundation, is the one import allowed
TWINS = {"reference.py": {"reference_numba"}}


def _sources(exclude_vehicles: bool = True) -> list[Path]:
    files = sorted(SRC.rglob("*.py"))
    return [p for p in files if not (exclude_vehicles and "vehicles" in p.relative_to(SRC).parts)]


def _names_in(node: ast.AST) -> set[str]:
    """String constants in ``node`` itself or in a literal tuple/list/set it is."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return {node.value}
    if isinstance(node, ast.Tuple | ast.List | ast.Set):
        return {e.value for e in node.elts if isinstance(e, ast.Constant)}
    return set()


def test_no_branch_on_a_vehicle_name_outside_vehicles() -> None:
    builtin = set(vehicles.names())
    hits = []
    for path in _sources():
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Compare):
                named = set().union(*(_names_in(n) for n in (node.left, *node.comparators)))
                if named & builtin:
                    hits.append(f"{path.relative_to(SRC)}:{node.lineno}")
            if isinstance(node, ast.Match):
                for case in node.cases:
                    if isinstance(case.pattern, ast.MatchValue) and (
                        _names_in(case.pattern.value) & builtin
                    ):
                        hits.append(f"{path.relative_to(SRC)}:{case.pattern.lineno}")
    assert not hits, f"comparisons with a vehicle name outside vehicles/: {hits}"


def test_the_check_finds_a_branch_when_there_is_one() -> None:
    tree = ast.parse('if vehicle == "gem":\n    pass\nif v in ("warthog", "x"):\n    pass\n')
    comps = [n for n in ast.walk(tree) if isinstance(n, ast.Compare)]
    found = [set().union(*(_names_in(n) for n in (c.left, *c.comparators))) for c in comps]
    assert found == [{"gem"}, {"warthog", "x"}]


@pytest.mark.parametrize("name", FOUNDATIONS)
def test_foundations_import_nothing_of_the_package(name: str) -> None:
    """The package root (``nnilqr``: float64 on, the version) is not a module of it."""
    tree = ast.parse((SRC / name).read_text())
    bad = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("nnilqr."):
            bad.append(node.module)
        if isinstance(node, ast.ImportFrom) and node.module == "nnilqr":
            bad += [
                a.name
                for a in node.names
                if a.name != "__version__" and a.name not in TWINS.get(name, set())
            ]
        if isinstance(node, ast.Import):
            bad += [a.name for a in node.names if a.name.startswith("nnilqr.")]
    assert not bad, f"{name} imports {bad}"


def test_vehicles_import_nothing_above_them() -> None:
    above = tuple(
        f"nnilqr.{m}"
        for m in ("cli", "experiments", "mpc", "sim", "baselines", "tracks", "ros2", "envs",
                  "report", "plots", "control_config")
    )  # fmt: skip
    bad = []
    for path in sorted((SRC / "vehicles").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            mods = []
            if isinstance(node, ast.ImportFrom):
                mods = [node.module or ""]
            elif isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            bad += [f"{path.name}: {m}" for m in mods if m.startswith(above)]
    assert not bad, bad
