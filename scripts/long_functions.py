"""List the functions of the package longer than a limit (def line to last line, docstring
included): ``python scripts/long_functions.py [LIMIT]`` (default 80). Exit status 1 if any.

The structure rule of the project (docs/architecture.md): no function in ``common/``,
``reconstruction/``, ``model/``, ``adapt/``, ``cli/`` over ~80 lines; split by
responsibility. ``tests/test_environment.py`` runs this check.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "reconstruction", "model", "adapt", "cli")
LIMIT = 80


def long_functions(limit: int = LIMIT, root: Path = ROOT) -> list[tuple[int, str]]:
    """(lines, "path::name") of every function over ``limit`` lines, longest first."""
    rows = []
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
            for node in ast.walk(tree):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    n = node.end_lineno - node.lineno + 1
                    if n > limit:
                        rows.append((n, f"{path.relative_to(root)}::{node.name}"))
    return sorted(rows, reverse=True)


def main() -> int:
    limit = int(sys.argv[1]) if len(sys.argv) > 1 else LIMIT
    rows = long_functions(limit)
    for n, name in rows:
        print(f"{n:5d}  {name}")
    print(f"{len(rows)} functions over {limit} lines in {', '.join(PACKAGES)}")
    return 1 if rows else 0


if __name__ == "__main__":
    raise SystemExit(main())
