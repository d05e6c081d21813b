"""The code's layout holds: imports go one way (shared <- services <- ivm), no service imports another,
and no modules import each other in a circle (imports inside functions included)."""

from __future__ import annotations

import ast
import subprocess
from pathlib import Path

from tests.conftest import clean_env

ROOT = Path(__file__).resolve().parents[1]


def _imports() -> dict[str, set[str]]:
    """module -> the ivm modules it imports (``a.b.c``), from every .py file git knows."""
    files = subprocess.run(["git", "ls-files", "services/*.py", "shared/*.py", "ivm/*.py"], cwd=ROOT,
                           capture_output=True, text=True, check=True, env=clean_env()).stdout.split()
    modules = {f[:-3].replace("/", ".").removesuffix(".__init__") for f in files}
    graph: dict[str, set[str]] = {}
    for f in files:
        name = f[:-3].replace("/", ".").removesuffix(".__init__")
        package = name if f.endswith("__init__.py") else name.rsplit(".", 1)[0]
        found: set[str] = set()
        for node in ast.walk(ast.parse((ROOT / f).read_text())):
            if isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(package.split(".")[:len(package.split(".")) - node.level + 1] + ([base] if base
                                                                                                  else []))
                for alias in node.names:
                    full = f"{base}.{alias.name}"
                    found.add(full if full in modules else base)
            elif isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
        graph[name] = {m for m in found if m in modules and m != name}
    return graph


def test_shared_imports_no_other_part_of_ivm():
    bad = {m: sorted(d for d in deps if not d.startswith("shared")) for m, deps in _imports().items()
           if m.startswith("shared")}
    assert not any(bad.values()), bad


def test_no_service_imports_another_or_the_command_line():
    bad = {}
    for m, deps in _imports().items():
        if m.startswith("services."):
            own = ".".join(m.split(".")[:2])
            wrong = sorted(d for d in deps if d.startswith("ivm") or (d.startswith("services.")
                                                                      and not d.startswith(own)))
            if wrong:
                bad[m] = wrong
    assert not bad, bad


def test_no_modules_import_each_other_in_a_circle():
    graph = _imports()
    # a package's __init__ re-exporting its modules is not a circle of its own modules
    graph = {m: {d for d in deps if not m.startswith(d + ".")} for m, deps in graph.items()}
    seen: dict[str, int] = {}  # 1: on the current path, 2: done
    circles: list[list[str]] = []

    def visit(m: str, path: list[str]) -> None:
        seen[m] = 1
        for d in sorted(graph.get(m, ())):
            if seen.get(d) == 1:
                circles.append(path[path.index(d):] + [d] if d in path else [m, d])
            elif d not in seen:
                visit(d, path + [d])
        seen[m] = 2

    for m in sorted(graph):
        if m not in seen:
            visit(m, [m])
    assert not circles, circles
