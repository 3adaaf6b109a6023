"""The package's rooms import each other one way only, and only pipelines/ imports Dagster."""

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("assets", "models", "pipelines", "sim_eval")


def _room(module: str) -> str | None:
    """'assets.readers.rlds' -> 'assets.readers'; 'sim_eval.validation' -> 'sim_eval'."""
    parts = module.split(".")
    if parts[0] not in PACKAGES:
        return None
    if parts[0] == "assets" and len(parts) > 1:
        return ".".join(parts[:2])
    return parts[0]


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


def _module_of(path: Path) -> str:
    return ".".join(path.relative_to(REPO).with_suffix("").parts)


def _files():
    for pkg in PACKAGES:
        yield from sorted((REPO / pkg).rglob("*.py"))


def room_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for f in _files():
        src = _room(_module_of(f))
        for imp in _imports(f):
            dst = _room(imp)
            if dst and src and dst != src and not dst.startswith(src + "."):
                graph.setdefault(src, set()).add(dst)
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}

    def visit(n: str, stack: list[str]) -> list[str] | None:
        state[n] = 1
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return stack + [n, m]
            if m not in state and (c := visit(m, stack + [n])):
                return c
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (c := visit(n, [])):
            return c
    return None


def test_rooms_form_no_cycle():
    graph = room_graph()
    assert "assets.readers" in graph.get("assets.episodes", set())  # the graph is really built
    assert _cycle(graph) is None, f"import cycle between rooms: {' -> '.join(_cycle(graph))}"


def test_cycle_detector_finds_a_two_room_cycle():
    assert _cycle({"a": {"b"}, "b": {"a"}}) is not None
    assert _cycle({"a": {"b"}, "b": {"c"}}) is None


def test_core_imports_no_other_room():
    graph = room_graph()
    assert graph.get("assets.core", set()) == set()


def test_only_pipelines_imports_dagster():
    offenders = [
        str(f.relative_to(REPO))
        for f in _files()
        if not f.is_relative_to(REPO / "pipelines")
        and any(i == "dagster" or i.startswith("dagster.") for i in _imports(f))
    ]
    assert offenders == []


def test_registry_and_core_load_without_drake():
    code = "import sys, sim_eval.robots.registry, assets.core.types, assets.core.files; print('pydrake' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
