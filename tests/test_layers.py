"""The package's dependencies run one way: errors -> geometry -> body -> io -> data -> model ->
train | capture -> evaluate -> viz -> cli; no private name is imported across modules."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "src" / "primocap"
ORDER = ["errors", "geometry", "body", "io", "data", "model", ("train", "capture"), "evaluate", "viz", "cli"]
RANK = {name: i for i, layer in enumerate(ORDER) for name in (layer if isinstance(layer, tuple) else (layer,))}


def _imports(path: Path):
    """(line, imported module, imported names) for every import in the file, functions included."""
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("primocap"):
            yield node.lineno, node.module, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("primocap"):
                    yield node.lineno, a.name, []


def test_no_upward_or_sideways_imports():
    bad = []
    for path in PKG.rglob("*.py"):
        layer = path.relative_to(PKG).parts[0].removesuffix(".py")
        if layer not in RANK:
            continue
        for line, module, _ in _imports(path):
            parts = module.split(".")
            if len(parts) < 2 or parts[1] not in RANK or parts[1] == layer:
                continue
            if RANK[parts[1]] >= RANK[layer]:
                bad.append(f"{path.relative_to(PKG)}:{line} imports {module}")
    assert not bad, "\n".join(bad)


def test_no_private_names_across_modules():
    bad = []
    for path in PKG.rglob("*.py"):
        for line, module, names in _imports(path):
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            if private:
                bad.append(f"{path.relative_to(PKG)}:{line} imports {', '.join(private)} from {module}")
    assert not bad, "\n".join(bad)
