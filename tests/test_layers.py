"""Imports point downward only, as the README's architecture says: a layer never imports one above it.

Read from the source (every ``import``/``from ... import`` of a ``ctbot.`` module, at any
depth, lazy ones included), so a lazy import inside a function cannot hide a cycle.
"""

import ast
from pathlib import Path

import ctbot

# lowest first; a package may import its own layer and any below it
LAYERS = [
    {"errors", "transforms", "stats", "schemas",  # schemas: the JSON files users give ctbot (pydantic)
     "_compiled"},  # the compiled inner loops of imaging and registration (numba)
    {"fiducial"},
    {"imaging"},
    {"registration", "robot"},
    {"planning"},  # pure computation: it writes files for 3D Slicer, it sends nothing
    {"net"},  # servers and protocols over the library (CONVENTIONS.md)
    {"workflow"},
    {"web"},
    {"cli", "study", "__main__"},
]
RANK = {name: i for i, layer in enumerate(LAYERS) for name in layer}
ROOT = Path(ctbot.__file__).parent


def _imports(path: Path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("ctbot."):
            yield node.lineno, node.module.split(".")[1]
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("ctbot."):
                    yield node.lineno, a.name.split(".")[1]


def test_every_package_is_in_a_layer():
    pkgs = {p.name if p.is_dir() else p.stem for p in ROOT.iterdir()
            if (p.is_dir() and (p / "__init__.py").exists()) or (p.suffix == ".py" and p.stem != "__init__")}
    assert pkgs - set(RANK) == set()


def test_imports_point_downward():
    bad = []
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT)
        here = rel.parts[0] if len(rel.parts) > 1 else rel.stem
        if here == "__init__":
            continue
        for line, there in _imports(path):
            if there in RANK and RANK[there] > RANK[here]:
                bad.append(f"{rel}:{line} ({here}) imports ctbot.{there}")
    assert bad == []
