"""The package's layers (pyproject.toml's import-linter contracts, docs/architecture.md), checked in process."""

from __future__ import annotations

import pkgutil
from pathlib import Path

import pytest

import robustrack

importlinter_cli = pytest.importorskip("importlinter.cli", reason="needs import-linter: pip install -e '.[test]'")
from importlinter.api import read_configuration  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.component


def _contract(name: str) -> dict:
    config = read_configuration(str(ROOT / "pyproject.toml"))
    return next(c for c in config["contracts_options"] if c["name"].startswith(name))


def test_every_subpackage_is_a_layer_and_no_module_sits_outside_one() -> None:
    layers = {name.strip() for layer in _contract("Layers")["layers"] for name in layer.split("|")}
    packages = {m.name for m in pkgutil.iter_modules(robustrack.__path__) if m.ispkg}
    modules = {m.name for m in pkgutil.iter_modules(robustrack.__path__) if not m.ispkg}
    assert packages == layers
    assert modules == {"__main__", "_entry"}  # the process's entry (signals first), above every layer


def test_the_contracts_hold(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(ROOT)
    code = importlinter_cli.lint_imports(config_filename=str(ROOT / "pyproject.toml"), no_cache=True, no_logo=True)
    out = capsys.readouterr().out
    assert code == 0, out
    assert "3 kept, 0 broken" in out


#: The longest a function of the package may be, in lines from its ``def`` (decorators excluded) to its end.
MAX_FUNCTION_LINES = 60


def test_no_function_of_the_package_is_longer_than_60_lines() -> None:
    import ast

    long = []
    for path in sorted((ROOT / "robustrack").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = node.end_lineno - node.lineno + 1  # type: ignore[operator]
                if lines > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({lines} lines)")
    assert not long, long
