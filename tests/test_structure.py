"""The project stays in small pieces: no class over 300 lines, no function over 80 (issue 16),
in core/, webapp/ and hvslab/."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("core", "webapp", "hvslab")
MAX_CLASS_LINES = 300
MAX_FUNCTION_LINES = 80


def sizes(source: str, name: str) -> list[tuple[str, str, int]]:
    """(kind, qualified name, lines) of every class and function in ``source``, nested ones too."""
    found: list[tuple[str, str, int]] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
                kind = "class" if isinstance(child, ast.ClassDef) else "function"
                qualified = f"{prefix}.{child.name}"
                found.append((kind, qualified, child.end_lineno - child.lineno + 1))
                visit(child, qualified)
            else:
                visit(child, prefix)

    visit(ast.parse(source), name)
    return found


def oversized(found: list[tuple[str, str, int]]) -> list[str]:
    limits = {"class": MAX_CLASS_LINES, "function": MAX_FUNCTION_LINES}
    return [f"{kind} {name}: {n} lines" for kind, name, n in found if n > limits[kind]]


def test_no_class_or_function_is_too_long():
    found = [s for pkg in PACKAGES for path in sorted((ROOT / pkg).rglob("*.py"))
             for s in sizes(path.read_text(encoding="utf-8"), str(path.relative_to(ROOT)))]
    assert len(found) > 500  # the walk sees the packages
    assert oversized(found) == []


def test_the_measure_sees_long_classes_and_functions():
    long_function = "def f():\n" + "    x = 1\n" * 80
    assert oversized(sizes(long_function, "m")) == ["function m.f: 81 lines"]
    long_class = "class C:\n" + "".join(f"    def m{i}(self):\n        pass\n" for i in range(150))
    assert oversized(sizes(long_class, "m")) == ["class m.C: 301 lines"]
    nested = "class C:\n    def g(self):\n" + "        y = 2\n" * 80
    assert oversized(sizes(nested, "m")) == ["function m.C.g: 81 lines"]
