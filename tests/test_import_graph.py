"""The project's import graph and its folded duplicates, read from the source with ``ast``.

Every module of ``shared``, ``twin_server`` and ``rt_controller`` is parsed, never imported (no
import side effects, no numba compilation). An edge ``a -> b`` is an ``import`` or ``from ...
import`` in ``a`` of a project module ``b`` (``from p import name`` is an edge to ``p.name`` when
that is a module, else to ``p``; relative imports are resolved). Each edge has a kind:

- ``module``: executed when the module is imported (module level, class bodies, ``try``);
- ``type``: under ``if TYPE_CHECKING:``. Not executed, but a real dependency of the design (the
  type checker and the reader follow it), so the circle check counts it;
- ``local``: inside a function, executed on the first call. The circle check leaves these out
  (deferring an import is the usual way to break a run-time circle) and a separate, strict xfail
  names the one circle they still close.

Importing ``a.b.c`` also runs ``a/__init__`` and ``a/b/__init__``; those implicit parent edges are
not added (a package re-exporting its submodules would otherwise be a circle with each of them).

The layering rules of issue 14 step 2 are checked as well: routers import services, schemas and
``api.deps`` only; no service module imports ``sqlalchemy.orm.Session`` (one case per module);
one module (the plan repository) writes plan rows, and only the plan service uses it.
"""

from __future__ import annotations

import ast
import functools
import math
import re
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from shared.feedback import DU_MAX_PAPER

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("shared", "twin_server", "rt_controller")
STATIC = ROOT / "twin_server" / "dashboard" / "static"
VIEWS = ("actions.js", "compare.js", "jobs.js", "machine.js")


@dataclass(frozen=True)
class Edge:
    source: str
    target: str
    kind: str  # "module", "type" or "local"
    line: int

    def __str__(self) -> str:
        return f"{self.source} -> {self.target} (line {self.line}, {self.kind})"


@dataclass
class Module:
    name: str
    path: Path
    is_package: bool
    tree: ast.Module
    edges: list[Edge] = field(default_factory=list)
    imported: list[tuple[str, int]] = field(default_factory=list)
    """Every dotted name imported, project or not: ``(name, line)``, ``from a import b`` as
    ``a.b``."""


def _module_name(path: Path) -> tuple[str, bool]:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        return ".".join(parts[:-1]), True
    return ".".join(parts), False


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(
    node: ast.AST, kind: str = "module"
) -> Iterator[tuple[ast.Import | ast.ImportFrom, str]]:
    """Every import statement below ``node`` with the kind of its context."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.Import | ast.ImportFrom):
            yield child, kind
        elif isinstance(child, ast.If) and _is_type_checking(child.test):
            for stmt in child.body:
                yield from _imports_in(stmt, "type")
            for stmt in child.orelse:
                yield from _imports_in(stmt, kind)
        elif isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            yield from _imports(child, "local")
        else:
            yield from _imports(child, kind)


def _imports_in(stmt: ast.stmt, kind: str) -> Iterator[tuple[ast.Import | ast.ImportFrom, str]]:
    if isinstance(stmt, ast.Import | ast.ImportFrom):
        yield stmt, kind
    else:
        yield from _imports(stmt, kind)


def _resolve(name: str, modules: dict[str, Module]) -> str | None:
    """The project module ``name`` refers to (itself or its nearest parent), else None."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def _load() -> dict[str, Module]:
    modules: dict[str, Module] = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            name, is_package = _module_name(path)
            modules[name] = Module(name, path, is_package, ast.parse(path.read_text(), str(path)))
    for mod in modules.values():
        for stmt, kind in _imports(mod.tree):
            if isinstance(stmt, ast.Import):
                names = targets = [alias.name for alias in stmt.names]
            else:
                base = stmt.module or ""
                if stmt.level:
                    package = mod.name if mod.is_package else mod.name.rpartition(".")[0]
                    for _ in range(stmt.level - 1):
                        package = package.rpartition(".")[0]
                    base = f"{package}.{base}" if base else package
                names = [f"{base}.{a.name}" for a in stmt.names]
                targets = [n if n in modules else base for n in names]
            mod.imported += [(n, stmt.lineno) for n in names]
            for target in targets:
                resolved = _resolve(target, modules)
                edge = Edge(mod.name, resolved or "", kind, stmt.lineno)
                if resolved not in (None, mod.name) and edge not in mod.edges:
                    mod.edges.append(edge)
    return modules


@functools.cache
def _modules() -> dict[str, Module]:
    """All project modules, parsed once per session on first use (not at collection)."""
    return _load()


def _edges(kinds: Iterable[str]) -> list[Edge]:
    wanted = set(kinds)
    return [e for m in _modules().values() for e in m.edges if e.kind in wanted]


def _circles(edges: list[Edge]) -> list[list[Edge]]:
    """One circle (as its edges) per strongly connected component with more than one module."""
    graph: dict[str, list[Edge]] = {name: [] for name in _modules()}
    for e in edges:
        graph[e.source].append(e)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[set[str]] = []

    def visit(v: str) -> None:  # Tarjan; the graph is small enough for recursion
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for e in graph[v]:
            if e.target not in index:
                visit(e.target)
                low[v] = min(low[v], low[e.target])
            elif e.target in on_stack:
                low[v] = min(low[v], index[e.target])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                components.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    circles = []
    for comp in components:
        # The shortest way round from the component's first module back to it (breadth first).
        start = min(comp)
        came_by: dict[str, Edge] = {}
        frontier = [start]
        while start not in came_by:
            nxt = []
            for node in frontier:
                for e in sorted(graph[node], key=lambda e: e.target):
                    if e.target in comp and e.target not in came_by:
                        came_by[e.target] = e
                        nxt.append(e.target)
            frontier = nxt
        path = [came_by[start]]
        while path[0].source != start:
            path.insert(0, came_by[path[0].source])
        circles.append(path)
    return circles


def _describe(circles: list[list[Edge]]) -> str:
    return "\n".join("circle: " + "; ".join(str(e) for e in c) for c in circles)


def _top(name: str) -> str:
    return name.partition(".")[0]


# ---------------------------------------------------------------------------- the graph
def test_the_graph_is_read() -> None:
    # Guards the rest against an empty or partial parse (every check below would pass).
    assert {"shared.kinematics", "twin_server.app", "rt_controller.loop"} <= _modules().keys()
    assert len(_edges(["module"])) > 200
    interpolator = {e.target for e in _modules()["twin_server.interpolation.interpolator"].edges}
    assert "twin_server.interpolation.arclength" in interpolator


def test_no_import_circle() -> None:
    circles = _circles(_edges(["module", "type"]))
    assert not circles, _describe(circles)


def test_no_import_circle_counting_function_local_imports() -> None:
    circles = _circles(_edges(["module", "type", "local"]))
    assert not circles, _describe(circles)


def test_the_circle_check_finds_a_circle() -> None:
    a, b = "twin_server.interpolation.interpolator", "twin_server.interpolation.limits"
    made_up = [Edge(a, b, "module", 1), Edge(b, a, "type", 1)]
    assert [{e.source for e in c} for c in _circles(made_up)] == [{a, b}]


def test_twin_server_and_rt_controller_never_import_each_other() -> None:
    crossing = [
        str(e)
        for e in _edges(["module", "type", "local"])
        if {_top(e.source), _top(e.target)} == {"twin_server", "rt_controller"}
    ]
    assert not crossing


def test_shared_imports_neither_process() -> None:
    up = [
        str(e)
        for e in _edges(["module", "type", "local"])
        if _top(e.source) == "shared" and _top(e.target) != "shared"
    ]
    assert not up


# ---------------------------------------------------------------------------- layers (step 2)
ROUTER_MAY_IMPORT = ("twin_server.services", "twin_server.api.schemas", "twin_server.api.deps")
SERVICE_MODULES = ("twin_server.services.", "twin_server.planning.service")


def _is_service(name: str) -> bool:
    return name.startswith(SERVICE_MODULES)


def test_routers_import_services_and_schemas_only() -> None:
    # api.deps is the wiring (Annotated dependency aliases) that hands the services to endpoints.
    bad = [
        str(e)
        for e in _edges(["module", "type", "local"])
        if e.source.startswith("twin_server.api.routers.")
        and not e.target.startswith(ROUTER_MAY_IMPORT)
    ]
    assert not bad, "\n".join(bad)


def _service_modules() -> list[str]:
    """The service modules, read from the tree at collection (a path walk, no parse)."""
    names = [
        f"twin_server.services.{p.stem}" for p in (ROOT / "twin_server" / "services").glob("*.py")
    ]
    names = [n for n in names if not n.endswith(".__init__")]
    return sorted([*names, "twin_server.planning.service"])


@pytest.mark.parametrize("service", _service_modules())
def test_services_never_import_a_sqlalchemy_session(service: str) -> None:
    assert _is_service(service)
    found = [
        f"{name} (line {line})"
        for name, line in _modules()[service].imported
        if name in ("sqlalchemy.orm.Session", "sqlalchemy.orm")
    ]
    assert not found, f"{service}: " + ", ".join(found)


def test_the_session_check_sees_a_session_import() -> None:
    # Guards the parametrised check against a parse that records no import at all.
    imported = [name for name, _ in _modules()["twin_server.repositories.plans"].imported]
    assert "sqlalchemy.orm.Session" in imported


PLAN_TABLES = ("PlanRow", "PlanBlockRow")
WRITE_CALLS = ("insert", "update", "delete")


def _writes_plan_rows(tree: ast.Module) -> bool:
    """A construction ``PlanRow(...)`` or a statement ``insert/update/delete(PlanRow)``."""
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        func = node.func
        name = func.id if isinstance(func, ast.Name) else getattr(func, "attr", None)
        if name in PLAN_TABLES:
            return True
        if name in WRITE_CALLS and any(
            isinstance(a, ast.Name) and a.id in PLAN_TABLES for a in node.args
        ):
            return True
    return False


def test_one_module_writes_plan_rows() -> None:
    writers = sorted(m.name for m in _modules().values() if _writes_plan_rows(m.tree))
    assert writers == ["twin_server.repositories.plans"]


def test_only_the_plan_service_uses_the_plan_repository() -> None:
    # The repository is the one module that writes plan rows, the plan service its one user
    # (the app wires it in); others read plans through the service.
    users = sorted(
        m.name
        for m in _modules().values()
        if any(n == "twin_server.repositories.plans.PlanRepository" for n, _ in m.imported)
    )
    assert users == ["twin_server.app", "twin_server.planning.service"]


# ---------------------------------------------------------------------------- folded duplicates
def _functions(tree: ast.AST) -> Iterator[ast.FunctionDef | ast.AsyncFunctionDef]:
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            yield node


def _calls(fn: ast.AST, names: set[str]) -> bool:
    return any(
        isinstance(n, ast.Call)
        and (getattr(n.func, "attr", None) in names or getattr(n.func, "id", None) in names)
        for n in ast.walk(fn)
    )


def _where(predicate: Callable[[ast.FunctionDef | ast.AsyncFunctionDef], bool]) -> list[str]:
    return sorted(
        f"{m.name}.{fn.name}"
        for m in _modules().values()
        for fn in _functions(m.tree)
        if predicate(fn)
    )


def test_the_nurbs_quotient_rule_is_written_once() -> None:
    # The binomial sum C^(k) = (A^(k) - sum binom(k, i) w^(i) C^(k-i)) / w.
    assert _where(lambda fn: _calls(fn, {"comb"})) == [
        "twin_server.toolpath.nurbs.rational_derivatives"
    ]


def _assigns_a_negated_name(fn: ast.AST) -> bool:
    # The orientation row ``O_k = -cos a`` (``out[5] = -ca``): the forward kinematics' mark.
    return any(
        isinstance(n, ast.Assign)
        and isinstance(n.targets[0], ast.Subscript)
        and isinstance(n.value, ast.UnaryOp)
        and isinstance(n.value.op, ast.USub)
        and isinstance(n.value.operand, ast.Name)
        for n in ast.walk(fn)
    )


def test_the_forward_kinematics_is_written_once() -> None:
    # Before the fold this found three copies: forward_many, forward_into and the MPCC recursion.
    found = _where(
        lambda fn: _calls(fn, {"sin"}) and _calls(fn, {"cos"}) and _assigns_a_negated_name(fn)
    )
    assert found == ["shared.kinematics.tool_pose_into"]
    mpcc = _modules()["twin_server.compensation.mpcc"].tree
    recursion = next(fn for fn in _functions(mpcc) if fn.name == "_recursion")
    assert _calls(recursion, {"_tool_pose_into"})


def _du_max_literals(tree: ast.AST) -> list[int]:
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Tuple | ast.List) and len(node.elts) == len(DU_MAX_PAPER):
            values = [e.value for e in node.elts if isinstance(e, ast.Constant)]
            if len(values) == len(DU_MAX_PAPER) and all(
                isinstance(v, float) and math.isclose(v, d, rel_tol=1e-12)
                for v, d in zip(values, DU_MAX_PAPER, strict=True)
            ):
                lines.append(node.lineno)
    return lines


def test_the_paper_du_max_is_spelled_once() -> None:
    spelled = [
        f"{m.name} line {line}" for m in _modules().values() for line in _du_max_literals(m.tree)
    ]
    assert not spelled, "\n".join(spelled)


def test_the_du_max_literal_check_sees_a_literal() -> None:
    assert _du_max_literals(ast.parse("D = (2e-5, 2e-5, 2e-5, 0.02, 0.02)")) == [1]


def _js(name: str) -> str:
    return (STATIC / name).read_text()


def test_dashboard_helpers_live_in_api_js() -> None:
    # The views share one lifetime helper (requests, timers) and one toolpath-name lookup.
    defined = {
        name: [f for f in sorted(p.name for p in STATIC.glob("*.js")) if re.search(pattern, _js(f))]
        for name, pattern in {
            "toolpathNames": r"function\s+toolpathNames\b",
            "ViewLife": r"class\s+ViewLife\b",
            "later": r"function\s+later\b|\blater\s*=\s*\(",
            "AbortController": r"new\s+AbortController\b",
        }.items()
    }
    assert defined == {
        "toolpathNames": ["api.js"],
        "ViewLife": ["api.js"],
        "later": [],
        "AbortController": ["api.js"],
    }
    for view in VIEWS:
        assert "new ViewLife()" in _js(view), view
    assert len(re.findall(r"new\s+window\.uPlot\(", _js("charts.js"))) == 1
