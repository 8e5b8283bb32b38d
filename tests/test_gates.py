"""The gates the README's test command runs: lint, types, one version, typed packages, layers without cycles."""

import ast
import importlib.metadata
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("safe_envs", "shields", "agents", "safeshield")
LAYERS = {"safe_envs": set(), "shields": {"safe_envs"}, "agents": {"safe_envs", "shields"},
          "safeshield": {"safe_envs", "shields", "agents"}}
"""What each package may import of the others: each layer only the ones below it."""


def _run(*command):
    return subprocess.run([sys.executable, "-m", *command], cwd=ROOT, capture_output=True, text=True, timeout=600)


def test_ruff_passes():
    result = _run("ruff", "check", ".")
    assert result.returncode == 0, result.stdout + result.stderr


def test_mypy_reports_no_error():
    result = _run("mypy")  # files and strictness: [tool.mypy] in pyproject.toml
    assert result.returncode == 0, result.stdout + result.stderr


def test_the_version_has_one_source():
    import safe_envs

    assert importlib.metadata.version("safe-cbf-shields") == safe_envs.__version__
    assert "version =" not in (ROOT / "pyproject.toml").read_text().split("[project]")[1].split("[")[0]


@pytest.mark.parametrize("package", PACKAGES)
def test_packages_are_typed(package):
    assert (ROOT / package / "py.typed").is_file()


@pytest.mark.parametrize("package", PACKAGES)
def test_no_package_imports_a_layer_above_it(package):
    upward = set(PACKAGES) - LAYERS[package] - {package}
    for path in (ROOT / package).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [alias.name for alias in node.names] if isinstance(node, ast.Import) else (
                [node.module] if isinstance(node, ast.ImportFrom) and node.module and not node.level else [])
            for name in names:
                assert name.split(".")[0] not in upward, f"{path.relative_to(ROOT)} imports {name}"


SHIELDS_LAYERS = {"shields.core": 0, "shields.certificate": 1, "shields.base": 2, "shields.transforms": 2,
                  "shields.monitor": 2,
                  "shields.filters": 3, "shields.registry": 4, "shields.vector": 5, "shields.integrations": 6}
"""The layers inside ``shields`` (DESIGN.md, "The shape of the code"): a module imports only modules of its own
layer or of the layers before it; what is not listed (the package's public face and its former paths) is last."""


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(tree: ast.AST):
    """Every import statement, function-level ones and those under ``if TYPE_CHECKING:`` included: a cycle a
    type checker follows is a cycle too."""
    return [node for node in ast.walk(tree) if isinstance(node, (ast.Import, ast.ImportFrom))]


def import_graph() -> dict[str, set[str]]:
    """The four packages' modules and, for each, the modules of the four packages it imports."""
    paths = {_module_name(path): path for package in PACKAGES for path in (ROOT / package).rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for module, path in paths.items():
        targets = set()
        for node in _imports(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif node.module and not node.level:
                names = [f"{node.module}.{alias.name}" if f"{node.module}.{alias.name}" in paths else node.module
                         for alias in node.names]
            else:
                names = []
            targets.update(name for name in names if name in paths and name != module)
        graph[module] = targets
    return graph


def _rank(module: str) -> int:
    for prefix, rank in SHIELDS_LAYERS.items():
        if module == prefix or module.startswith(prefix + "."):
            return rank
    return len(SHIELDS_LAYERS)


def upward_imports(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    """The imports inside ``shields`` of a module of a later layer than the importer's."""
    return [(module, target) for module, targets in sorted(graph.items()) if module.startswith("shields")
            for target in sorted(targets) if target.startswith("shields") and _rank(target) > _rank(module)]


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles a depth-first search meets (each as the modules on it, the first repeated at the end)."""
    state: dict[str, int] = {}  # 1 on the current path, 2 done
    cycles: list[list[str]] = []

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for target in sorted(graph.get(module, ())):
            if state.get(target) == 1:
                cycles.append(path[path.index(target):] + [target])
            elif target not in state:
                visit(target, path + [target])
        state[module] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    return cycles


def test_the_layers_inside_shields_import_only_downwards():
    graph = import_graph()
    assert not upward_imports(graph), f"imports above their layer: {upward_imports(graph)}"
    assert graph["shields.filters.arcbf"], "the graph sees the filters' imports"


def test_no_import_cycle_anywhere():
    cycles = find_cycles(import_graph())
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(cycle) for cycle in cycles)


def test_the_gates_see_a_cycle_an_upward_import_and_type_checking_imports():
    """The two gates above can fail: a planted cycle, a core module importing a filter."""
    planted = {"shields.core.qp": {"shields.filters.cbf"}, "shields.filters.cbf": {"shields.core.qp"}}
    assert upward_imports(planted) == [("shields.core.qp", "shields.filters.cbf")]
    assert find_cycles(planted) == [["shields.core.qp", "shields.filters.cbf", "shields.core.qp"]]
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []
    tree = ast.parse("from shields.filters.cbf import CBFShield\nif TYPE_CHECKING:\n    import shields.vector\n")
    assert [ast.unparse(node) for node in _imports(tree)] == ["from shields.filters.cbf import CBFShield",
                                                           "import shields.vector"]
