"""Every console script pyproject.toml declares is installed and answers --help (exit 0, its
usage), without starting anything."""
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_the_console_script_answers_help(name, tmp_path):
    script = Path(sys.executable).with_name(name)
    done = subprocess.run([str(script), "--help"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("usage:"), done.stdout[:200]
    assert not list(tmp_path.iterdir())        # nothing run, nothing written
