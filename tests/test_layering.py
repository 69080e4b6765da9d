"""The package's layering, read from its source (every import, including those inside functions):

    printer / geometry / plan and the other base modules  <-  fields  <-  toolpath  <-  motion  <-  robot  <-  ros_io

A module imports only from its own layer or a lower one, and no two modules import each other, directly or
through others. The command line (``inf3dp_ros/cli.py``, ``pipeline_cli.py``), the failure report
(``report.py``) and the package's ``__init__`` sit above every layer.
"""

from __future__ import annotations

import ast
from functools import lru_cache
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "inf3dp_ros"

LAYERS = {"fields": 1, "toolpath": 2, "motion": 3, "robot": 4, "ros_io": 5}
"""Stage subpackages in pipeline order; every other module of the package is in the base layer (0)."""
TOP = {"inf3dp_ros", "inf3dp_ros.cli", "inf3dp_ros.pipeline_cli", "inf3dp_ros.report"}
"""Above every layer: they may import any module, and no module of a layer imports them (the failure report
reads the results of every stage)."""

KNOWN_EXCEPTIONS = {
    # issue 17's single extruder model and deposited-material model (a branch of its own) moves the motion
    # stage's head model and bead check below the stages; until it is merged the motion stage reads the robot
    # stage's extruder samples and clearance query:
    ("inf3dp_ros.motion.head", "inf3dp_ros.robot.head"),
    ("inf3dp_ros.motion.pipeline", "inf3dp_ros.robot.head"),
    ("inf3dp_ros.motion.pipeline", "inf3dp_ros.robot.clearance"),
    # Plan.field() (plan.sdf(), plan.guidance()) decodes the networks the fields stage saved: the plan
    # directory's field files are read with the fields stage's network code
    ("inf3dp_ros.plan", "inf3dp_ros.fields.io"),
}
"""Imports from a lower layer to a higher one that are known and wait for their own change."""


def _module_name(path: Path, pkg: Path) -> str:
    parts = list(path.relative_to(pkg.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules(pkg: Path) -> dict[str, Path]:
    return {_module_name(p, pkg): p for p in sorted(pkg.rglob("*.py")) if "__pycache__" not in p.parts}


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """Modules of the package that ``name`` imports anywhere in its source (a ``from X import y`` where ``X.y``
    is a module counts as importing ``X.y``)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                src = ".".join(base + ([node.module] if node.module else []))
            else:
                src = node.module or ""
            targets = [f"{src}.{a.name}" if f"{src}.{a.name}" in modules else src for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in modules:  # `import inf3dp_ros.x.y` where y is a name: the module x
                t = t.rpartition(".")[0]
            if t.startswith("inf3dp_ros") and t != name:
                out.add(t)
    return out


@lru_cache(maxsize=2)
def _graph(pkg: Path = PKG) -> dict[str, set[str]]:
    modules = _modules(pkg)
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def layer(name: str) -> int:
    if name in TOP:
        return 99
    parts = name.split(".")
    return LAYERS.get(parts[1], 0) if len(parts) > 1 else 0


def test_the_import_graph_is_read_from_every_module():
    g = _graph()
    assert len(g) > 60
    # imports inside functions count: the trajectory stage imports its pipeline lazily
    assert "inf3dp_ros.robot.pipeline" in g["inf3dp_ros.robot.cli"]
    assert "inf3dp_ros.printer.profile" in g["inf3dp_ros.printer"]


def test_no_stage_imports_a_later_one():
    g = _graph()
    bad = sorted((a, b, layer(a), layer(b)) for a, deps in g.items() for b in deps
                 if layer(b) > layer(a) and (a, b) not in KNOWN_EXCEPTIONS)
    assert not bad, "imports from an earlier layer to a later one:\n" + "\n".join(
        f"  {a} (layer {la}) -> {b} (layer {lb})" for a, b, la, lb in bad)


def test_the_known_exceptions_still_exist():
    """An exception that no longer happens must leave the list (so the list only shrinks)."""
    g = _graph()
    gone = sorted(e for e in KNOWN_EXCEPTIONS if e[1] not in g.get(e[0], ()))
    assert not gone, f"remove from KNOWN_EXCEPTIONS: {gone}"


def test_no_import_cycles():
    g = _graph()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(g.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    assert not cycles, "modules importing each other: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_the_checker_sees_a_violation(tmp_path):
    """The rules catch an earlier stage importing a later one and a cycle (on a small package)."""
    pkg = tmp_path / "inf3dp_ros"
    for rel, text in {"__init__.py": "", "plan.py": "from .fields import io\n",
                      "fields/__init__.py": "", "fields/io.py": "def f():\n    from ..plan import x\n",
                      "toolpath/__init__.py": "", "toolpath/core.py": "from ..robot.ik import solve\n",
                      "robot/__init__.py": "", "robot/ik.py": "solve = 1\n"}.items():
        (pkg / rel).parent.mkdir(parents=True, exist_ok=True)
        (pkg / rel).write_text(text)
    g = _graph(pkg)
    assert "inf3dp_ros.robot.ik" in g["inf3dp_ros.toolpath.core"]
    assert layer("inf3dp_ros.robot.ik") > layer("inf3dp_ros.toolpath.core")
    assert "inf3dp_ros.plan" in g["inf3dp_ros.fields.io"] and "inf3dp_ros.fields.io" in g["inf3dp_ros.plan"]
