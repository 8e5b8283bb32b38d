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
