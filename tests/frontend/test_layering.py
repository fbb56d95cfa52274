"""The runtime front end imports neither the training code (its losses included) nor the back end."""

from __future__ import annotations

import ast
from pathlib import Path

FRONTEND = Path(__file__).resolve().parents[2] / "frontend"


def _imported_modules(path: Path) -> set[str]:
    """The absolute module names that ``path`` imports (``from . import x`` counts as ``cemslam.frontend``)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            names.add("cemslam.frontend" if node.level else node.module or "")
    return names


def test_the_front_end_imports_no_training_code_and_no_back_end() -> None:
    files = sorted(FRONTEND.rglob("*.py"))
    assert files
    for path in files:
        for name in _imported_modules(path):
            assert not name.startswith(("cemslam.train", "cemslam.backend")), f"{path.name} imports {name}"
            assert "losses" not in name, f"{path.name} imports the loss module {name}"
