"""Size limits and import placement, checked in CI (``python -m tools.code_limits``).

Limits: a module at most 300 lines, a function at most 60 lines and 8
parameters (``self`` / ``cls`` not counted). Imports belong at the top; a
block of imports inside a function must say why in a comment on one of its
lines or the line above it (start-up time, an optional dependency).
Checked: the package, the two command shims, ``benchmarks/``, ``studies/`` and
``tools/``; tests are not (a test module is a list of cases).

Exceptions live in ``ALLOWED``, one line of reason each. Exits 1 on a breach,
printing the worst five of each kind.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCANNED = ("dronegates_jax", "benchmarks", "studies", "tools", "train.py", "eval.py")
MAX_MODULE_LINES, MAX_FUNCTION_LINES, MAX_PARAMETERS = 300, 60, 8

ALLOWED: dict[str, str] = {
    # "path.py:function": "why a split would hurt reading",
}


def _parameters(node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    a = node.args
    names = [*a.posonlyargs, *a.args, *a.kwonlyargs]
    count = len(names) + (a.vararg is not None) + (a.kwarg is not None)
    return count - (1 if names and names[0].arg in ("self", "cls") else 0)


def _unexplained_imports(tree: ast.Module, lines: list[str]) -> list[int]:
    """First lines of the import blocks inside functions that carry no ``#``
    comment on any of their lines or on the line just above the block."""
    starts = set()
    for func in ast.walk(tree):
        if not isinstance(func, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        imports = sorted({(n.lineno, n.end_lineno) for n in ast.walk(func) if isinstance(n, (ast.Import, ast.ImportFrom))})
        block: list[tuple[int, int]] = []
        for first, last in imports + [(10**9, 10**9)]:
            gap = lines[block[-1][1]:first - 1] if block else []
            if block and (first == 10**9 or any(line.strip() for line in gap)):
                span = lines[block[0][0] - 2:block[-1][1]]
                if not any("#" in line for line in span):
                    starts.add(block[0][0])
                block = []
            block.append((first, last))
    return sorted(starts)


def scan(root: Path = ROOT) -> dict[str, list[tuple[int, str]]]:
    """Every breach by kind: ``{"module": [(lines, where)], "function": ...,
    "parameters": ..., "import": [(line, where)]}``."""
    found: dict[str, list[tuple[int, str]]] = {"module": [], "function": [], "parameters": [], "import": []}
    files = []
    for name in SCANNED:
        path = root / name
        files += sorted(path.rglob("*.py")) if path.is_dir() else [path] if path.exists() else []
    for path in files:
        rel = path.relative_to(root).as_posix()
        source = path.read_text()
        lines = source.splitlines()
        tree = ast.parse(source)
        if len(lines) > MAX_MODULE_LINES and rel not in ALLOWED:
            found["module"].append((len(lines), rel))
        for node in ast.walk(tree):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            where = f"{rel}:{node.name}"
            if where in ALLOWED:
                continue
            length = node.end_lineno - node.lineno + 1
            if length > MAX_FUNCTION_LINES:
                found["function"].append((length, f"{where} (l.{node.lineno})"))
            if _parameters(node) > MAX_PARAMETERS:
                found["parameters"].append((_parameters(node), f"{where} (l.{node.lineno})"))
        for line in _unexplained_imports(tree, lines):
            found["import"].append((line, f"{rel}:{line}: {lines[line - 1].strip()}"))
    return found


def main() -> int:
    found = scan()
    limits = {"module": f"modules over {MAX_MODULE_LINES} lines", "function": f"functions over {MAX_FUNCTION_LINES} lines",
              "parameters": f"functions with more than {MAX_PARAMETERS} parameters",
              "import": "import blocks inside a function without a reason (a # comment on or above them)"}
    for kind, rows in found.items():
        if rows:
            print(f"{len(rows)} {limits[kind]}; the worst five:")
            for size, where in sorted(rows, reverse=kind != "import")[:5]:
                print(f"  {size:5d}  {where}")
    if any(found.values()):
        return 1
    print("code limits: every module, function and import within bounds")
    return 0


if __name__ == "__main__":
    sys.exit(main())
