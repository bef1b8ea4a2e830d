"""Repository invariants: README set-up commands match CI; ruff and mypy are clean."""

import subprocess
import sys

import pytest

from tests.conftest import REPO


def readme_commands() -> list[str]:
    lines = (REPO / "README.md").read_text().splitlines()
    block = lines[lines.index("```sh") + 1:]
    return block[: block.index("```")]


def test_readme_starts_with_two_setup_commands_and_ci_runs_the_test_one() -> None:
    cmds = readme_commands()
    assert len(cmds) == 2
    ci = (REPO / ".ci" / "run").read_text()
    ci_cmds = [line.replace("pip install -q ", "pip install ") for line in ci.splitlines()]
    assert cmds[1] in ci_cmds
    assert all("-c constraints.txt" in c for c in cmds if "pip install" in c)


def test_ruff_clean() -> None:
    pytest.importorskip("ruff")
    r = subprocess.run([sys.executable, "-m", "ruff", "check", "."], cwd=REPO,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_mypy_clean() -> None:
    pytest.importorskip("mypy")
    r = subprocess.run([sys.executable, "-m", "mypy"], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_layers_and_torch_contracts_hold() -> None:
    """lab → service → tiles → models, never back; torch only in the lab (pyproject's
    ``[tool.importlinter]``)."""
    pytest.importorskip("importlinter")
    r = subprocess.run([sys.executable, "-c", "import sys; from importlinter.cli import "
                        "lint_imports_command as m; sys.exit(m())"], cwd=REPO,
                       capture_output=True, text=True)
    assert "2 kept, 0 broken" in r.stdout, r.stdout + r.stderr
    assert r.returncode == 0, r.stdout + r.stderr


def test_no_import_cycles() -> None:
    grimp = pytest.importorskip("grimp")
    graph = grimp.build_graph("lab", "service", "tiles", "models")
    cycles = sorted({tuple(sorted((m, imp))) for m in graph.modules
                     for imp in graph.find_modules_directly_imported_by(m)
                     if graph.chain_exists(importer=imp, imported=m)})
    assert not cycles, f"import cycles: {cycles}"
