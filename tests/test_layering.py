"""The package's rooms import each other one way only, and only pipelines/ imports Dagster.

Also, by AST: the layers ``sim_eval`` < ``assets`` < ``models`` < ``pipelines`` import downwards
only; no module imports another module's private (one-underscore) name; no module is over 600 lines.
"""

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("assets", "models", "pipelines", "sim_eval")
LAYERS = ("sim_eval", "assets", "models", "pipelines")  # bottom to top: a module imports its own layer or lower
ROOMED = ("assets", "models")  # packages whose subpackages (assets.X, models.X) are rooms of their own
MAX_LINES = 600


def _room(module: str) -> str | None:
    """'assets.readers.rlds' -> 'assets.readers'; 'models.judge.training' -> 'models.judge';
    'sim_eval.validation' -> 'sim_eval'."""
    parts = module.split(".")
    if parts[0] not in PACKAGES:
        return None
    if parts[0] in ROOMED and len(parts) > 1:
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
    """'assets/readers/rlds.py' -> 'assets.readers.rlds'; a package's '__init__.py' -> the package."""
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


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


# Room edges that close a cycle, pending in files other people own right now: (importer room, imported room).
# Each is left out of the cycle check until it is gone; a test below fails once one is no longer there.
KNOWN_CYCLE_EDGES: set[tuple[str, str]] = set()  # none left: add an edge here only with its reason


def test_rooms_form_no_cycle():
    graph = room_graph()
    assert "assets.readers" in graph.get("assets.episodes", set())  # the graph is really built
    assert "models.experiment" in graph.get("models.judge", set())  # models.X are rooms too
    graph = {src: {d for d in dsts if (src, d) not in KNOWN_CYCLE_EDGES} for src, dsts in graph.items()}
    assert _cycle(graph) is None, f"import cycle between rooms: {' -> '.join(_cycle(graph))}"


def test_known_cycle_edges_are_still_there():
    graph = room_graph()
    stale = sorted(e for e in KNOWN_CYCLE_EDGES if e[1] not in graph.get(e[0], set()))
    assert stale == [], f"fixed: remove these from KNOWN_CYCLE_EDGES in tests/test_layering.py: {stale}"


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


# --- layer order: sim_eval < assets < models < pipelines ------------------------------------


def _layer(module: str) -> int | None:
    top = module.split(".")[0]
    return LAYERS.index(top) if top in LAYERS else None


def _module_imports() -> dict[str, set[str]]:
    """{module of the four packages: the modules and names it imports (absolute, incl. TYPE_CHECKING)}."""
    return {_module_of(f): _imports(f) for f in _files()}


def upward_imports(imports: dict[str, set[str]]) -> list[str]:
    """'importer -> imported' for every import of a higher layer than the importer's."""
    out = []
    for src, targets in sorted(imports.items()):
        low = _layer(src)
        for dst in sorted(targets):
            high = _layer(dst)
            if low is not None and high is not None and high > low:
                out.append(f"{src} ({LAYERS[low]}) -> {dst} ({LAYERS[high]})")
    return out


def test_no_module_imports_a_higher_layer():
    imports = _module_imports()
    assert "sim_eval.render" in imports.get("assets.curation.engine", set())  # the imports are really read
    bad = upward_imports(imports)
    assert bad == [], f"imports of a higher layer (order {' < '.join(LAYERS)}):\n" + "\n".join(bad)


def test_layer_checker_finds_an_upward_import():
    made_up = {
        "sim_eval.kinematics": {"numpy", "sim_eval.robots.registry"},
        "assets.curation.engine": {"sim_eval.render", "assets.core.types"},
        "models.judge.training": {"assets.curation.engine", "pipelines.defs.curate"},
        "pipelines.defs.curate": {"models.judge.training", "sim_eval.render"},
    }
    assert upward_imports(made_up) == ["models.judge.training (models) -> pipelines.defs.curate (pipelines)"]
    assert upward_imports({"sim_eval.render": {"assets.core.types.TimedImages"}}) != []
    assert upward_imports({"pipelines.app.cli": {"sim_eval", "assets", "models"}}) == []


# --- no private name imported across modules ---------------------------------------------------

# Private imports still pending in files that other people are editing right now: (importing module,
# private name). Each is to be renamed in its home module and dropped from here; a test below fails
# once an entry is no longer needed, so that the list only shrinks.
KNOWN_PENDING: set[tuple[str, str]] = set()  # none left: a private name used across modules gets a public name


def _is_private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _known_modules() -> set[str]:
    return {_module_of(f) for f in _files()}


def _absolute(module: str, is_package: bool, node: ast.ImportFrom) -> str | None:
    """The absolute module of a (possibly relative) ``from ... import``."""
    if node.level == 0:
        return node.module
    parts = module.split(".") if is_package else module.split(".")[:-1]
    base = parts[: len(parts) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else [])) or None


def _dotted(node: ast.AST) -> list[str] | None:
    """``a.b.c`` -> ['a', 'b', 'c']; None for anything but a name followed by attributes."""
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return None
    return [node.id, *reversed(parts)]


def private_uses(source: str, module: str, modules: set[str], is_package: bool = False) -> list[tuple[str, str]]:
    """(module, 'home.module._name') for every private name of another of ``modules`` that ``source``
    imports (``from home.module import _name``) or reads off an imported module (``home.module._name``,
    ``alias._name``). ``from m import public as _alias`` imports a public name: fine. Dunder names are fine."""
    tree = ast.parse(source)
    bound: dict[str, str] = {}  # local name -> the module of ours it is bound to
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] not in PACKAGES:
                    continue
                if a.asname:
                    bound[a.asname] = a.name
                else:
                    bound[a.name.split(".")[0]] = a.name.split(".")[0]
                hidden = [p for p in a.name.split(".") if _is_private(p)]
                if hidden and a.name.rsplit(".", 1)[0] != module:
                    out.append((module, a.name))
        elif isinstance(node, ast.ImportFrom):
            home = _absolute(module, is_package, node)
            if not home or home.split(".")[0] not in PACKAGES or home == module:
                continue
            for a in node.names:
                if _is_private(a.name):
                    out.append((module, f"{home}.{a.name}"))
                elif f"{home}.{a.name}" in modules:
                    bound[a.asname or a.name] = f"{home}.{a.name}"
    for node in ast.walk(tree):
        if not isinstance(node, ast.Attribute) or not _is_private(node.attr):
            continue
        chain = _dotted(node)
        if not chain or chain[0] not in bound:
            continue
        owner = bound[chain[0]]
        for part in chain[1:-1]:  # a.b.c._x: walk down while the chain names our modules
            if f"{owner}.{part}" not in modules:
                break
            owner = f"{owner}.{part}"
        else:
            if owner in modules and owner != module:
                out.append((module, f"{owner}.{chain[-1]}"))
    return sorted(set(out))


def _checked_files():
    """The four packages' modules and the benchmark scripts."""
    yield from _files()
    yield from sorted((REPO / "benchmarks").glob("*.py"))


def private_imports() -> list[tuple[str, str]]:
    modules = _known_modules()
    out = []
    for f in _checked_files():
        out += private_uses(f.read_text(), _module_of(f), modules, f.name == "__init__.py")
    return out


def test_no_private_name_is_imported_across_modules():
    found = private_imports()
    bad = [f"{m} uses {name}" for m, name in found if (m, name.rsplit(".", 1)[1]) not in KNOWN_PENDING]
    assert bad == [], "private names used outside their module (give them a public name):\n" + "\n".join(bad)


def test_known_pending_private_imports_are_still_there():
    found = {(m, name.rsplit(".", 1)[1]) for m, name in private_imports()}
    stale = sorted(KNOWN_PENDING - found)
    assert stale == [], f"fixed: remove these from KNOWN_PENDING in tests/test_layering.py: {stale}"


def test_private_import_checker_on_made_up_modules():
    mods = {"assets.a", "assets.b", "assets.pkg", "assets.pkg.c"}
    src = """
import assets.pkg.c
import assets.b as bee
from assets.a import _hidden, public, __version__
from assets.b import shown as _alias
from assets import pkg
from assets.pkg import c

x = bee._secret + assets.pkg.c._deep + pkg.c._deeper + c._near + bee.__doc__ + bee.ok
y = self._own + bee.obj._attr_of_an_object
"""
    assert private_uses(src, "assets.z", mods) == [
        ("assets.z", "assets.a._hidden"),
        ("assets.z", "assets.b._secret"),
        ("assets.z", "assets.pkg.c._deep"),
        ("assets.z", "assets.pkg.c._deeper"),
        ("assets.z", "assets.pkg.c._near"),
    ]
    assert private_uses("from assets.a import _x\nimport numpy as np\nnp._y", "assets.a", mods) == []
    assert private_uses("from ._impl import _x", "assets.pkg", mods | {"assets.pkg._impl"}, is_package=True) == [
        ("assets.pkg", "assets.pkg._impl._x")
    ]


# --- module size --------------------------------------------------------------------------------


def test_no_module_is_over_600_lines():
    sizes = {str(f.relative_to(REPO)): len(f.read_text().splitlines()) for f in _files()}
    assert len(sizes) > 50  # the files are really found
    big = [f"{p}: {n} lines" for p, n in sorted(sizes.items()) if n > MAX_LINES]
    assert big == [], f"modules over {MAX_LINES} lines (split them):\n" + "\n".join(big)
