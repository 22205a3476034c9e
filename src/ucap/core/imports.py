"""The package's import graph, read from the source: its layers, and the code a module runs.

Every ``import`` of a ucap module counts, lazy ones inside functions too: a
function that imports a module when called depends on it as surely as the
top of the file does. The root ``ucap`` package is a facade (it re-exports
the public names) and counts as no module's dependency.

The layers, bottom to top (:data:`LAYERS`): a module imports only its own
subpackage and the layers below it; ``train`` and ``act`` stand side by side
and never import each other (acting needs no training code, training no
acting code). ``tests/test_layers.py`` holds the package to it, and the stage
cache (:mod:`ucap.experiments.jobs`) keys each stage on the files its entry
modules reach (:func:`closure`).
"""

from __future__ import annotations

import ast
from functools import lru_cache
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1]
ROOT = "ucap"
#: subpackage (or top-level module) -> rank; a module imports only ranks below its own, or its own subpackage.
LAYERS = {"core": 0, "world": 1, "data": 2, "models": 3, "train": 4, "act": 4, "eval": 5, "experiments": 6,
          "cli": 7, "pretrained": 7, "__main__": 8}


def module_files(package: Path = PACKAGE) -> dict[str, Path]:
    """Every module of the package: dotted name -> file (a package is its ``__init__.py``)."""
    modules = {}
    for path in sorted(package.rglob("*.py")):
        parts = path.relative_to(package.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        modules[name] = path
    return modules


def imports_of(path: Path, modules) -> set[str]:
    """The ucap modules the file at ``path`` imports (``from pkg import name`` counts ``pkg.name`` when that
    is a module), the root facade left out."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [f"{node.module}.{alias.name}" if f"{node.module}.{alias.name}" in modules else node.module
                     for alias in node.names]
        else:
            continue
        found.update(name for name in names if name in modules and name != ROOT)
    return found


@lru_cache(maxsize=None)
def graph(package: Path = PACKAGE) -> dict[str, frozenset[str]]:
    """module -> the modules it imports."""
    modules = module_files(package)
    return {name: frozenset(imports_of(path, modules) - {name}) for name, path in modules.items()}


def layer_of(module: str) -> str | None:
    """The layer a module belongs to: its first name under ``ucap`` (None for the root facade)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def upward_imports(edges: dict[str, frozenset[str]]) -> list[str]:
    """Every import that breaks the layers, as ``"importer -> imported (layer -> layer)"``."""
    broken = []
    for importer, imported in sorted(edges.items()):
        here = layer_of(importer)
        if here is None:
            continue  # the facade re-exports from anywhere
        if here not in LAYERS:
            broken.append(f"{importer}: in no layer (add {here!r} to ucap.core.imports.LAYERS)")
            continue
        for name in sorted(imported):
            there = layer_of(name)
            if there != here and (there not in LAYERS or LAYERS[there] >= LAYERS[here]):
                broken.append(f"{importer} -> {name} ({here} -> {there})")
    return broken


def closure(entries: tuple[str, ...], package: Path = PACKAGE) -> tuple[str, ...]:
    """The source files (relative to the package, sorted) of ``entries`` and of every module they reach."""
    edges, seen, todo = graph(package), set(), list(entries)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        if name not in edges:
            raise KeyError(f"{name} is not a module of the package")
        seen.add(name)
        todo.extend(edges[name])
    files = module_files(package)
    return tuple(sorted(files[name].relative_to(package).as_posix() for name in seen))
