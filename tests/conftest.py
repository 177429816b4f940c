"""Shared test set-up: the import path and the MicroPython runner plugin (tests/mp/mpplugin.py).

Tests import with ``--import-mode=importlib`` (pyproject.toml), so a host test and a firmware
test may share a basename (tests/cli/test_excite.py, tests/firmware/test_excite.py). The folders
tests import from go on sys.path here, explicitly: the repository root (``tests.peer``),
tests/ (``silhelp``), tests/firmware (``heap``, as MicroPython sees it) and tests/mp (the plugin).
"""

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
for _dir in (HERE.parent, HERE, HERE / "firmware", HERE / "mp"):
    if str(_dir) not in sys.path:
        sys.path.insert(0, str(_dir))

pytest_plugins = ["mpplugin"]
