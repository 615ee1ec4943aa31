"""Every public function and class of the pipeline has a numpydoc Parameters section
(Attributes or Parameters for a class) and an Examples section (issue 16).

The pipeline: ``ctbot.{fiducial,imaging,registration,planning,robot}`` and
``ctbot.transforms``, ``ctbot.stats`` (not the CLI, servers, GUI or workflow). Public: a
top-level ``def``/``class`` whose name does not start with ``_`` and, where the module has
``__all__``, is listed in it. A function without parameters needs no Parameters section.
The Examples themselves run as doctests (``--doctest-modules`` in pyproject.toml).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "ctbot"
PIPELINE = ["fiducial", "imaging", "registration", "planning", "robot", "transforms.py", "stats.py"]

_PARAMS = re.compile(r"^\s*Parameters\n\s*-{3,}\s*$", re.M)
_ATTRS = re.compile(r"^\s*(Attributes|Parameters)\n\s*-{3,}\s*$", re.M)
_EXAMPLES = re.compile(r"^\s*Examples?\n\s*-{3,}\s*$", re.M)


def pipeline_modules() -> list[Path]:
    out: list[Path] = []
    for part in PIPELINE:
        p = SRC / part
        out += sorted(p.rglob("*.py")) if p.is_dir() else [p]
    return out


def _dunder_all(tree: ast.Module) -> set[str] | None:
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) else []
        if any(isinstance(t, ast.Name) and t.id == "__all__" for t in targets):
            return set(ast.literal_eval(node.value))
    return None


def _has_parameters(node: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    a = node.args
    names = [x.arg for x in a.posonlyargs + a.args + a.kwonlyargs]
    names = [n for n in names if n not in ("self", "cls")]
    return bool(names or a.vararg or a.kwarg)


def public_definitions(path: Path) -> list[ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef]:
    """The public top-level functions and classes of one module, by the rule above."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    listed = _dunder_all(tree)
    return [n for n in tree.body
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))
            and not n.name.startswith("_") and (listed is None or n.name in listed)]


def missing_sections(node) -> list[str]:
    """The numpydoc sections ``node``'s docstring lacks (empty when complete)."""
    doc = ast.get_docstring(node) or ""
    missing = []
    if isinstance(node, ast.ClassDef):
        if not _ATTRS.search(doc):
            missing.append("Attributes/Parameters")
    elif _has_parameters(node) and not _PARAMS.search(doc):
        missing.append("Parameters")
    if not _EXAMPLES.search(doc):
        missing.append("Examples")
    return missing


def test_the_walk_finds_the_pipeline():
    mods = pipeline_modules()
    rel = {str(m.relative_to(SRC)) for m in mods}
    assert {"transforms.py", "stats.py", "registration/api.py", "imaging/simulate/fast.py"} <= rel
    names = {n.name for m in mods for n in public_definitions(m)}
    assert {"register_spots", "invert", "ik", "Design", "radial_quantile"} <= names
    assert not any(n.startswith("_") for n in names)


def test_the_check_can_fail():
    tree = ast.parse('def f(x):\n    """One line."""\n\nclass C:\n    """Attributes\n    ----------\n    a : int\n    """\n'
                     'def g():\n    """Examples\n    --------\n    >>> g()\n    """\n')
    f, c, g = tree.body
    assert missing_sections(f) == ["Parameters", "Examples"]
    assert missing_sections(c) == ["Examples"]
    assert missing_sections(g) == []


@pytest.mark.parametrize("module", pipeline_modules(), ids=lambda p: str(p.relative_to(SRC)))
def test_every_public_definition_has_parameters_and_examples(module):
    gaps = [f"{module.relative_to(SRC)}:{n.lineno} {n.name}: no {' or '.join(missing_sections(n))} section"
            for n in public_definitions(module) if missing_sections(n)]
    assert not gaps, "numpydoc sections missing:\n" + "\n".join(gaps)
