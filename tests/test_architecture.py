"""The house's floors: no import runs back up, no extension reaches into another package's CLI.

A *room* is what docs/ARCHITECTURE.md draws: one top-level module or sub-package of ``piezo_env``,
or one of the top-level packages ``baselines``, ``tuners`` and ``scripts``. The rooms must form a
directed acyclic graph under "imports" (lazy imports inside functions count: a cycle through a
function-level import is still a cycle, only hidden). The package face ``piezo_env/__init__.py``
only hands names on and is not a room.

These checks read the source with :mod:`ast`; nothing is imported or run.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("piezo_env", "baselines", "tuners", "scripts")


def _sources():
    for top in PACKAGES:
        for f in sorted((ROOT / top).rglob("*.py")):
            if "__pycache__" not in f.parts:
                yield f


def _module_name(f: Path) -> str:
    parts = list(f.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _resolve(name: str) -> Path | None:
    """The file of module ``name`` in this tree, or None (third-party, stdlib)."""
    p = ROOT.joinpath(*name.split("."))
    if (p / "__init__.py").exists():
        return p / "__init__.py"
    if p.with_suffix(".py").exists():
        return p.with_suffix(".py")
    return None


def _room(f: Path) -> str | None:
    rel = f.relative_to(ROOT).parts
    if rel[0] != "piezo_env":
        return rel[0]
    if rel == ("piezo_env", "__init__.py"):
        return None  # the package's face
    return "piezo_env/" + rel[1].removesuffix(".py")


def _imports(f: Path):
    """(line, imported file, names) of every import of a module of this tree in ``f``."""
    mod = _module_name(f)
    pkg = mod if f.name == "__init__.py" else mod.rpartition(".")[0]
    for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            for a in node.names:
                target = _resolve(a.name)
                if target:
                    yield node.lineno, target, ()
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            for a in node.names:  # `from pkg import submodule` imports the submodule, not the face
                sub = _resolve(f"{name}.{a.name}")
                if sub:
                    yield node.lineno, sub, ()
                else:
                    target = _resolve(name)
                    if target:
                        yield node.lineno, target, (a.name,)


def _room_graph():
    edges = defaultdict(set)
    where = {}
    for f in _sources():
        a = _room(f)
        for line, target, _names in _imports(f):
            b = _room(target)
            if a and b and a != b:
                edges[a].add(b)
                where.setdefault((a, b), f"{f.relative_to(ROOT)}:{line}")
    return edges, where


def test_the_rooms_form_floors():
    """No circle between rooms, so every room stands above all it imports (docs/ARCHITECTURE.md)."""
    edges, where = _room_graph()
    # Tarjan-free check: a depth-first search that reports the first back edge it meets
    state, cycles = {}, []

    def visit(a, path):
        state[a] = "open"
        for b in sorted(edges.get(a, ())):
            if state.get(b) == "open":
                loop = path[path.index(b):] + [b]
                cycles.append(" -> ".join(f"{x} ({where[(x, y)]})" for x, y in zip(loop, loop[1:])))
            elif b not in state:
                visit(b, path + [b])
        state[a] = "done"

    for a in sorted(edges):
        if a not in state:
            visit(a, [a])
    assert not cycles, "imports that run back up a floor:\n" + "\n".join(cycles)


def test_the_graph_reader_sees_a_known_arrow():
    """The reader above is not blind: it sees arrows that exist (so an empty answer means something)."""
    edges, _ = _room_graph()
    assert "piezo_env/loop" in edges["piezo_env/simulator"]      # Simulator packs a KernelBatch
    assert "piezo_env/foreign" in edges["piezo_env/hardware"]    # the foreign stage as a backend
    assert "piezo_env" not in edges and None not in edges


def test_no_private_name_is_imported_from_another_room():
    """An extension uses another room's public names only (issue 15: no `from piezo_env.cli import _x`)."""
    bad = []
    for f in _sources():
        for line, target, names in _imports(f):
            if _room(target) != _room(f):
                bad += [f"{f.relative_to(ROOT)}:{line} imports {n} from {target.relative_to(ROOT)}"
                        for n in names if n.startswith("_") and not n.startswith("__")]
    assert not bad, "\n".join(bad)
