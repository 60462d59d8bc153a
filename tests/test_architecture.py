"""The layers of docs/architecture.md, checked on the source: every import runs downwards, and no
module imports itself back through others.

Imports are read with `ast`, so deferred imports inside functions count as much as module-level
ones; imports under `if TYPE_CHECKING:` count for the direction (a type names its layer too) but
not as a cycle (they never run).
"""

from __future__ import annotations

import ast
import shutil
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("cell", "trees", "perception", "sim_backend", "drivers")

# Layer of each package prefix (longest prefix wins), lowest first.
LAYERS: dict[str, int] = {
    "cell.base": 0,
    "perception": 1,
    "sim_backend": 1,
    "drivers": 1,
    "cell.runtime": 2,
    "trees": 3,
    "cell.app": 4,
    "cell": 4,  # cell/__init__.py and cell/__main__.py (`python -m cell`) stand on top
}
# Packages beside the base that must not know each other.
SIBLINGS = {"perception", "sim_backend", "drivers"}


@dataclass(frozen=True)
class Import:
    source: str  # importing module
    target: str  # imported module (as resolved to a project module)
    line: int
    type_only: bool


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_modules(root: Path) -> dict[str, Path]:
    return {
        module_name(p, root): p
        for pkg in PACKAGES
        if (root / pkg).is_dir()
        for p in (root / pkg).rglob("*.py")
    }


def _type_checking_lines(tree: ast.Module) -> set[int]:
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for child in node.body:
                lines.update(range(child.lineno, (child.end_lineno or child.lineno) + 1))
    return lines


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> list[Import]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    type_only = _type_checking_lines(tree)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: list[Import] = []
    for node in ast.walk(tree):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            # `from pkg import mod` imports the module pkg.mod when there is one
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        for target in targets:
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.append(Import(name, target, node.lineno, node.lineno in type_only))
    return found


def layer_of(module: str) -> tuple[int, str]:
    prefix = max((p for p in LAYERS if module == p or module.startswith(p + ".")), key=len)
    return LAYERS[prefix], prefix


def direction_violations(root: Path) -> list[str]:
    modules = project_modules(root)
    bad = []
    for name, path in sorted(modules.items()):
        for imp in imports_of(name, path, modules):
            (src_layer, src_pkg), (dst_layer, dst_pkg) = layer_of(imp.source), layer_of(imp.target)
            upward = dst_layer > src_layer
            across = src_pkg in SIBLINGS and dst_pkg in SIBLINGS and src_pkg != dst_pkg
            if upward or across:
                bad.append(f"{path.relative_to(root)}:{imp.line}: {src_pkg} imports {imp.target} ({dst_pkg})")
    return bad


def import_cycles(root: Path) -> list[list[str]]:
    """Strongly connected groups of modules that import each other at run time (Tarjan)."""
    modules = project_modules(root)
    graph = {
        name: sorted({i.target for i in imports_of(name, path, modules) if not i.type_only})
        for name, path in modules.items()
    }
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                cycles.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def test_every_import_runs_down_the_layers() -> None:
    bad = direction_violations(REPO)
    assert not bad, "imports against the layers of docs/architecture.md:\n" + "\n".join(bad)


def test_no_import_cycles() -> None:
    cycles = import_cycles(REPO)
    assert not cycles, "modules that import each other:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_a_wrong_import_is_caught(tmp_path: Path) -> None:
    """The checks themselves: an upward import, a sibling import and a cycle in a copy of the tree."""
    for pkg in PACKAGES:
        shutil.copytree(REPO / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    with (tmp_path / "cell/base/geometry.py").open("a") as fh:
        fh.write("\n\ndef _late():\n    from cell.runtime.safety import SafeArm  # upward, and deferred\n")
    with (tmp_path / "perception/views.py").open("a") as fh:
        fh.write("\nimport sim_backend.truth  # a sibling\n")
    bad = direction_violations(tmp_path)
    assert any("cell/base/geometry.py" in b and "cell.runtime.safety" in b for b in bad)
    assert any("perception/views.py" in b and "sim_backend.truth" in b for b in bad)
    assert any(
        "cell.base.geometry" in group and "cell.runtime.safety" in group for group in import_cycles(tmp_path)
    )
