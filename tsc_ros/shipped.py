"""Where the project's shipped files are (the corridor's config, the DDS profile, the policies):
`params/` of the source tree in a checkout or an editable install, else the installed
distribution's `share/tsc-ros/params` (pyproject.toml's data-files put them there)."""
from __future__ import annotations

import sys
from pathlib import Path


def params_dir() -> Path:
    source = Path(__file__).resolve().parent.parent / "params"
    if source.is_dir():
        return source
    return Path(sys.prefix) / "share" / "tsc-ros" / "params"


PARAMS_DIR = params_dir()
