"""No import cycles in the package, hidden or not.

A cycle hides behind a function-local import: module A imports B inside a function because B
(through its own module-level imports) imports A. The test reads every module's imports
(`ast`), module-level and function-local, and fails for a function-local import of a module
that reaches the importing module back through module-level imports. The one function-local
import it accepts is the root package's lazy ``dmps_jax.register_*`` (``dmps_jax/__init__.py``):
every submodule's import runs the root package first, so that edge is a deliberate way to keep
``import dmps_jax`` from importing the trainer, not a cycle of two modules that need each other.
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "dmps_jax"


def _modules() -> dict[str, Path]:
    out = {}
    for p in ROOT.rglob("*.py"):
        parts = p.relative_to(ROOT.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


def _imports(mods):
    """``{module: (module-level imports, function-local imports)}`` within the package."""
    def resolve(name):
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name

    out = {}
    for name, path in mods.items():
        top, local = set(), set()

        def visit(node, in_function):
            for child in ast.iter_child_nodes(node):
                inside = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef))
                found = []
                if isinstance(child, ast.ImportFrom) and (child.module or "").startswith("dmps_jax"):
                    found = [resolve(f"{child.module}.{a.name}") for a in child.names]
                elif isinstance(child, ast.Import):
                    found = [resolve(a.name) for a in child.names if a.name.startswith("dmps_jax")]
                (local if inside else top).update(f for f in found if f and f != name)
                visit(child, inside)

        visit(ast.parse(path.read_text()), False)
        out[name] = (top, local)
    return out


def _reached(start, imports, mods):
    """Modules run by importing ``start``: its module-level imports and their packages."""
    seen, stack = set(), [start]
    while stack:
        for target in imports[stack.pop()][0]:
            parts = target.split(".")
            for m in (".".join(parts[:i]) for i in range(1, len(parts) + 1)):
                if m in mods and m not in seen:
                    seen.add(m)
                    stack.append(m)
    return seen


def test_no_function_local_import_hides_a_cycle():
    mods = _modules()
    imports = _imports(mods)
    cycles = [f"{a} imports {b} inside a function; {b} imports {a} back"
              for a, (_, local) in sorted(imports.items()) if a != "dmps_jax"
              for b in sorted(local) if a in _reached(b, imports, mods)]
    assert not cycles, "\n".join(cycles)


def test_the_check_finds_a_cycle():
    """The check itself finds the cycle of a synthetic two-module graph."""
    mods = {"a": None, "b": None}
    imports = {"a": (set(), {"b"}), "b": ({"a"}, set())}
    assert "a" in _reached("b", imports, mods)
