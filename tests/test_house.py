"""The shape of the code: no import cycle between railmpc's modules, no tracked file
that points outside the repository, no overlong file or function, and every module on
the design map."""

from __future__ import annotations

import ast
import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"


def _modules() -> dict[str, Path]:
    mods = {}
    for path in (SRC / "railmpc").rglob("*.py"):
        parts = path.relative_to(SRC).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        mods[name] = path
    return mods


def import_graph() -> dict[str, set[str]]:
    """Every railmpc module and the railmpc modules it imports: at the top, under
    TYPE_CHECKING or inside a function (a deferred import hides a cycle, it does not
    remove it)."""
    mods = _modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for name, path in mods.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*up, base] if base else up)
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            graph[name] |= {t for t in targets if t in mods and t != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_cycle() -> None:
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_module_imports_itself_back() -> None:
    graph = import_graph()
    assert graph.get("railmpc.closed_loop")  # the graph sees imports at all
    assert cycles(graph) == []


def test_the_loop_knows_no_particular_controller() -> None:
    graph = import_graph()
    assert not {m for m in graph["railmpc.closed_loop"] if m.startswith("railmpc.controllers.")}


def test_reports_take_results_and_never_import_a_runner() -> None:
    runners = {"railmpc.api", "railmpc.journey", "railmpc.montecarlo", "railmpc.sweep", "railmpc.reproduction"}
    runners |= {"railmpc.closed_loop"}
    graph = import_graph()
    for name, deps in graph.items():
        if name.startswith("railmpc.report"):
            assert not deps & runners, (name, deps & runners)


def _tracked() -> list[Path]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=False)
    if out.returncode != 0:  # not a git checkout (an unpacked sdist): every file under the root
        return [p for p in ROOT.rglob("*") if p.is_file() and ".git" not in p.parts]
    return [ROOT / line for line in out.stdout.splitlines()]


def test_no_tracked_file_points_outside_the_repository() -> None:
    """The team's workbench (the folder beside the repository) and this machine's folders
    are not in a clone. The patterns are joined here, so that this file holds none itself."""
    outside = tuple(a + b for a, b in ((".." + "/", "shared"), ("/", "work/"), ("/", "home/"), ("/", "tmp/")))
    hits = []
    for path in _tracked():
        if path.suffix in {".png", ".parquet"} or not path.is_file():
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        hits += [f"{path.relative_to(ROOT)}: {p}" for p in outside if p in text]
    assert hits == []


MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 80


def test_no_source_file_is_over_500_lines() -> None:
    long = {str(p.relative_to(SRC)): n for p, n in _line_counts() if n > MAX_FILE_LINES}
    assert long == {}


def _line_counts() -> list[tuple[Path, int]]:
    return [(p, len(p.read_text().splitlines())) for p in (SRC / "railmpc").rglob("*.py")]


def test_no_function_is_over_80_lines() -> None:
    long = []
    for path in (SRC / "railmpc").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno is not None:
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(SRC)}:{node.lineno} {node.name} ({n} lines)")
    assert long == []


def test_every_module_is_on_the_design_map() -> None:
    """docs/design.md names every module of railmpc (its path under ``src/railmpc/``, or
    the file's name as ``name.py``, ``name.Thing`` or ``name`` in a row of its package),
    so that a module added without its place on the map fails here."""
    doc = (ROOT / "docs" / "design.md").read_text()
    missing = []
    for path in sorted((SRC / "railmpc").rglob("*.py")):
        rel = path.relative_to(SRC / "railmpc")
        if rel.name == "__init__.py":
            continue
        stem = re.escape(rel.stem)
        named = (
            re.escape(rel.as_posix()),
            re.escape(rel.with_suffix("").as_posix()) + r"[.`]",
            rf"[`/ (]{stem}(\.py|\.[A-Za-z_])",
            rf"`{stem}`",
        )
        if not any(re.search(pattern, doc) for pattern in named):
            missing.append(rel.as_posix())
    assert missing == []
