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
    test_cmd = cmds[1].replace("pip install -e", "pip install -q -e")
    assert test_cmd in ci


def test_ruff_clean() -> None:
    pytest.importorskip("ruff")
    r = subprocess.run([sys.executable, "-m", "ruff", "check", "."], cwd=REPO,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_mypy_clean() -> None:
    pytest.importorskip("mypy")
    r = subprocess.run([sys.executable, "-m", "mypy"], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
