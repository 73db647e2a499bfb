"""The import graph runs one way: no package module imports, directly or around a circle, a module that imports it
back. Every import counts, also one inside a function or under ``TYPE_CHECKING`` (a lazy import hides a circle, it
does not remove it): shared types live on the floor below both users (``vimu.firmware_sim.samples``: the world's Truth
and the chips' Readings; ``filters.base.Settings``: what a filter is built from)."""
from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: The rooms, each a folder of the checkout and a subpackage of ``vimu``, from the floor up: a room imports only
#: from the rooms below it (the board knows nothing of analysis, the harness or the command line).
ROOMS = ("dbc", "firmware_sim", "analysis", "hil", "tools")


def modules() -> dict[str, Path]:
    out = {"vimu": REPO / "vimu" / "__init__.py", "vimu.__main__": REPO / "vimu" / "__main__.py"}
    for room in ROOMS:
        for f in (REPO / room).rglob("*.py"):
            name = ".".join(("vimu", *f.relative_to(REPO).with_suffix("").parts)).removesuffix(".__init__")
            out[name] = f
    return out


def room_of(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in ROOMS else None


def import_graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, f in mods.items():
        for node in ast.walk(ast.parse(f.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                # "from a.b import c": the module a.b.c when it is one, else a.b
                targets = [f"{node.module}.{a.name}" if resolve(f"{node.module}.{a.name}") == f"{node.module}.{a.name}"
                           else node.module for a in node.names]
            for t in targets:
                r = resolve(t)
                if r is not None and r != m:
                    graph[m].add(r)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_import_graph_has_no_circles() -> None:
    mods = modules()
    assert len(mods) > 50
    assert cycles(import_graph(mods)) == []


def test_no_room_imports_a_room_above_it() -> None:
    """dbc, firmware_sim, analysis, hil, tools: every arrow between rooms points down (``vimu`` itself, the house,
    stands on all of them)."""
    graph = import_graph(modules())
    up = sorted(f"{m} -> {t}" for m, ts in graph.items() for t in ts
                if room_of(m) and room_of(t) and ROOMS.index(room_of(t)) > ROOMS.index(room_of(m)))
    assert up == []


def test_the_room_check_sees_an_arrow_up() -> None:
    graph = {"vimu.firmware_sim.node": {"vimu.tools.cli"}, "vimu.tools.cli": {"vimu.firmware_sim.node"}}
    up = [(m, t) for m, ts in graph.items() for t in ts if ROOMS.index(room_of(t)) > ROOMS.index(room_of(m))]
    assert up == [("vimu.firmware_sim.node", "vimu.tools.cli")]


def test_the_cycle_finder_finds_a_circle_through_a_lazy_import(tmp_path: Path) -> None:
    """The check itself: a package whose two modules import each other, one of them inside a function."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg.b import g\n")
    (pkg / "b.py").write_text("def g():\n    from pkg import a\n")
    (pkg / "c.py").write_text("import pkg.a\n")
    mods = {"pkg": pkg / "__init__.py", "pkg.a": pkg / "a.py", "pkg.b": pkg / "b.py", "pkg.c": pkg / "c.py"}
    assert cycles(import_graph(mods)) == [["pkg.a", "pkg.b"]]
