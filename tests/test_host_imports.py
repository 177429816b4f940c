"""The host's modules import one another without a cycle, and its packages in one direction
(docs/architecture.md): the engine packages never reach back into the commands.

Every import counts, at module level or inside a function. Static, in CPython.
"""

from __future__ import annotations

import ast
from pathlib import Path

HOST = Path(__file__).resolve().parent.parent / "host"
# package -> the host packages it must not import (top-level modules are shared helpers)
FORBIDDEN = {"board": {"cli"}, "files": {"cli", "board", "tuning", "identify"},
             "identify": {"cli", "board", "files", "tuning"},
             "tuning": {"cli", "board", "files", "identify"}}


def _module(path: Path) -> str:
    parts = path.relative_to(HOST.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _graph() -> dict[str, set[str]]:
    modules = {_module(path) for path in HOST.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for path in HOST.rglob("*.py"):
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                # `from pkg import sub` is an import of pkg.sub; `from mod import name`, of mod
                targets = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules
                           else node.module for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            found |= {t for t in targets if t in modules}
        graph[_module(path)] = found - {_module(path)}
    return graph


def _package(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 2 or (len(parts) == 2 and parts[1] in FORBIDDEN) else None


def test_no_module_of_the_host_imports_itself_back():
    graph = _graph()
    cycles = []

    def visit(node: str, path: list[str], done: set[str]) -> None:
        for nxt in sorted(graph[node]):
            if nxt in path:
                cycles.append(path[path.index(nxt):] + [nxt])
            elif nxt not in done:
                visit(nxt, path + [nxt], done)
        done.add(node)

    done: set[str] = set()
    for start in sorted(graph):
        if start not in done:
            visit(start, [start], done)
    assert not cycles, cycles


def test_the_engine_packages_import_nothing_of_the_commands():
    wrong = [f"{m} imports {d}" for m, deps in _graph().items() for d in deps
             if _package(d) in FORBIDDEN.get(_package(m) or "", set())]
    assert not wrong, wrong


def test_only_the_emulators_command_imports_the_emulator():
    # host flash knows an emulated board by its registry entry (host.board.registry), not by
    # importing hil_sim: the emulator is a program the host talks to, like a board
    users = set()
    for path in HOST.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([node.module or ""] if isinstance(node, ast.ImportFrom)
                     else [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            if any(n == "hil_sim" or n.startswith("hil_sim.") for n in names):
                users.add(_module(path))
    assert users == {"host.cli.sim"}, users
