"""The layers hold: the wire, the intersection, the simulator, training, each importing only from
its own layer or below (the import contract in pyproject.toml, checked by import-linter)."""
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

ROOT = Path(__file__).resolve().parent.parent


def test_the_import_contract_is_kept():
    lint = Path(sys.executable).with_name("lint-imports")
    result = subprocess.run([str(lint), "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert " 0 broken" in result.stdout, result.stdout


def test_the_contract_catches_a_controller_that_imports_the_simulator(tmp_path):
    """The contract is no formality: a copy of the tree whose decision module imports the
    simulator's config breaks it."""
    copy = tmp_path / "tree"
    for folder in ("msgs_py", "tsc_ros", "sim_node", "trainer"):
        shutil.copytree(ROOT / folder, copy / folder, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", copy)
    decision = copy / "tsc_ros" / "decision.py"
    decision.write_text(decision.read_text().replace("from __future__ import annotations\n",
                                                     "from __future__ import annotations\nimport sim_node.config\n", 1))
    lint = Path(sys.executable).with_name("lint-imports")
    result = subprocess.run([str(lint), "--no-cache"], cwd=copy, capture_output=True, text=True, timeout=120,
                            env={"PYTHONPATH": str(copy), "PATH": "/usr/bin:/bin"})
    assert result.returncode == 1, result.stdout + result.stderr
    assert "tsc_ros.decision -> sim_node.config" in result.stdout
