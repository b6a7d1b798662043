"""The package layout: every import arrow points down, and nothing imports in a circle.

Read from the source with ``ast`` (imports inside functions count too), so a lazy import that
breaks the layering fails here as surely as a top-level one.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("live2d_sync", "server")

# Each part and the parts it may import; everything else is forbidden.
ALLOWED = {
    "engine": {"engine"},
    "characters": {"characters", "engine"},
    "training": {"training", "engine"},
    # Followers that drive other apps (VTube Studio, VMC) from a server's room or a microphone.
    "apps": {"apps", "engine", "server", "top"},
    "cli": {"engine", "characters", "training", "apps", "server", "cli", "top"},
    "server": {"server", "engine", "characters", "top"},
    "top": {"engine", "top"},
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Project modules ``path`` imports (absolute names), wherever in the file."""
    mod = _module_name(path)
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.add(target)
            # ``from pkg import mod`` imports the module pkg.mod when there is one.
            out |= {f"{target}.{a.name}" for a in node.names}
    return {m for m in out if m.split(".")[0] in PACKAGES}


def _graph() -> dict[str, set[str]]:
    files = {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    graph = {}
    for name, path in files.items():
        graph[name] = {m for m in _imports(path) if m in files and m != name}
    return graph


def _part(module: str) -> str:
    parts = module.split(".")
    if parts[0] == "server":
        return "server"
    if len(parts) == 1:
        return "top"
    return parts[1] if parts[1] in ALLOWED else "top"


def test_every_import_points_down():
    bad = [f"{a} imports {b}" for a, deps in _graph().items() for b in deps
           if _part(b) not in ALLOWED[_part(a)]]
    assert not bad, "\n".join(bad)


def test_the_engine_imports_nothing_but_itself():
    graph = _graph()
    engine = [m for m in graph if m.startswith("live2d_sync.engine")]
    assert "live2d_sync.engine.lipsync" in engine
    assert all(d.startswith("live2d_sync.engine") for m in engine for d in graph[m])


def test_no_import_cycles():
    graph = _graph()
    # A package's __init__ re-exporting its own submodules is not a cycle: drop those arrows.
    def arrows(a):
        return {b for b in graph[a] if not (a.endswith("__init__") or b.startswith(a + "."))}

    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for d in arrows(m):
            if state.get(d) == 1:
                pytest.fail("import cycle: " + " -> ".join(stack[stack.index(d):] + [d]))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_readme_python_names_import_from_the_top():
    import live2d_sync

    assert callable(live2d_sync.track_file) and isinstance(live2d_sync.LipSync, type)
