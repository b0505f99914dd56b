"""The import graph of ``haarvol`` (``core/``), ``haarvol.io`` (``io/``) and the Blender
add-on (``blender_addon/``), built from the source with :mod:`ast`: every import statement
counts, those inside functions too, so a cycle cannot hide behind a deferred import; and
Blender's modules are imported by the add-on alone."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = {"core": "haarvol", "io": "haarvol.io", "blender_addon": "blender_addon"}
ADDON = "blender_addon"
BLENDER_MODULES = {"bpy", "mathutils", "bmesh"}     # Blender's own: only there, and only the add-on's to import
DYNAMIC_IMPORTS = {"import_module", "__import__"}   # importlib.import_module("x"), __import__("x")


def module_files() -> dict[str, Path]:
    modules = {}
    for folder, package in PACKAGES.items():
        for path in (ROOT / folder).rglob("*.py"):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join([package, *parts])] = path
        for path in (ROOT / folder).rglob("*.c"):  # compiled extensions: modules that import nothing of ours
            if "PyInit_" in path.read_text():
                parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
                modules[".".join([package, *parts])] = path
    return modules


def import_names(name: str, path: Path) -> set[str]:
    """Every name the module ``name`` imports, relative imports resolved: ``import a.b`` is
    ``a.b``, ``from a.b import c`` is ``a.b.c`` (``c`` may be an attribute of ``a.b``), and
    ``importlib.import_module("a")`` or ``__import__("a")`` with a literal name is ``a``."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    if path.suffix != ".py":
        return found
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            found.update(f"{base}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            function = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
            if function in DYNAMIC_IMPORTS and isinstance(node.args[0].value, str):
                found.add(node.args[0].value)
    return found


def imported_modules(name: str, path: Path, known: set[str]) -> set[str]:
    """The modules of ``known`` that ``name`` imports: an imported name is the longest
    module of ``known`` it starts with (``a.b.c`` of an attribute ``c`` is ``a.b``)."""
    found: set[str] = set()
    for target in import_names(name, path):
        while target and target not in known:
            target = target.rpartition(".")[0]
        if target and target != name:
            found.add(target)
    return found


def import_graph() -> dict[str, set[str]]:
    files = module_files()
    known = set(files)
    return {name: imported_modules(name, path, known) for name, path in files.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as a path that returns to its start, or None."""
    state: dict[str, int] = {}  # 1 on the current path, 2 done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for child in sorted(graph.get(node, ())):
            if state.get(child) == 1:
                return path[path.index(child):] + [child]
            if child not in state and (cycle := visit(child)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (cycle := visit(start)):
            return cycle
    return None


def test_the_import_graph_has_no_cycle() -> None:
    graph = import_graph()
    assert len(graph) > 50 and graph["haarvol.encoder.runner"], "the graph builder found no imports"
    # the add-on is in the same graph: its relative imports resolved, its imports of haarvol as edges
    assert "blender_addon.targets.base" in graph["blender_addon.targets.registry"]
    assert "blender_addon.props" in graph["blender_addon.targets.shading"]          # from .. import props
    assert "haarvol.stream.refine" in graph["blender_addon.targets.base"]
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_only_the_addon_imports_blender() -> None:
    importers: dict[str, set[str]] = {}
    for name, path in module_files().items():
        for imported in import_names(name, path):
            if imported.split(".")[0] in BLENDER_MODULES:
                importers.setdefault(imported.split(".")[0], set()).add(name)
    outside = {module: sorted(n for n in names if n.split(".")[0] != ADDON) for module, names in importers.items()}
    assert not any(outside.values()), f"Blender's modules imported outside {ADDON}/: {outside}"
    assert "blender_addon.targets.shading" in importers.get("bpy", set()), "the scan found no import of bpy"


@pytest.mark.parametrize("graph, expected", [
    ({"a": {"b"}, "b": {"c"}, "c": {"a"}}, ["a", "b", "c", "a"]),
    ({"a": {"b"}, "b": {"c"}, "c": set()}, None),
    ({"a": {"a2"}, "a2": {"a2x"}, "a2x": {"a2"}}, ["a2", "a2x", "a2"]),
])
def test_the_cycle_finder_finds_cycles(graph: dict[str, set[str]], expected: list[str] | None) -> None:
    assert find_cycle(graph) == expected


def test_a_deferred_import_inside_a_function_counts(tmp_path: Path) -> None:
    source = tmp_path / "m.py"
    source.write_text("def f():\n    from haarvol.store import meta\n")
    assert imported_modules("haarvol.x", source, {"haarvol.x", "haarvol.store", "haarvol.store.meta"}) == {
        "haarvol.store.meta"}


def test_relative_and_dynamic_imports_resolve(tmp_path: Path) -> None:
    source = tmp_path / "m.py"
    source.write_text("from .. import props\nfrom .base import Target\nfrom . import objects\n"
                      "def f():\n    import importlib\n"
                      "    return importlib.import_module('bpy'), __import__('bmesh')\n")
    names = import_names("blender_addon.targets.m", source)
    assert names == {"blender_addon.props", "blender_addon.targets.base.Target", "blender_addon.targets.objects",
                     "importlib", "bpy", "bmesh"}
    known = {"blender_addon.props", "blender_addon.targets.base", "blender_addon.targets.objects"}
    assert imported_modules("blender_addon.targets.m", source, known) == known
