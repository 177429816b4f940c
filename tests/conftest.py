"""Shared test set-up: the import path and the MicroPython runner plugin (tests/mp/mpplugin.py).

Tests import with ``--import-mode=importlib`` (pyproject.toml), so a host test and a firmware
test may share a basename (tests/cli/test_excite.py, tests/firmware/test_excite.py). The folders
tests import from go on sys.path here, explicitly: the repository root (``tests.peer``),
tests/ (``silhelp``), tests/firmware (``heap``, as MicroPython sees it) and tests/mp (the plugin).
A suite started with SIGINT ignored gets its default back, so that Ctrl-C reaches the commands
the tests start.
"""

import signal
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
for _dir in (HERE.parent, HERE, HERE / "firmware", HERE / "mp"):
    if str(_dir) not in sys.path:
        sys.path.insert(0, str(_dir))

pytest_plugins = ["mpplugin"]

# The tests end `host` commands with SIGINT, as a user's Ctrl-C.  A suite started with SIGINT
# ignored (`nohup make test &`, a background job of a script) would hand that to every command
# it starts, and they would ignore it: give this process, and so its children, the default.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


# The files that take longest (docs/testing.md, "Measured"), by basename (a test file's folder
# may change, its name stays).
# Under the Makefile's `pytest -n N --dist loadfile --no-loadscope-reorder` the workers take
# files in collection order: these start first, so none of them starts last and runs alone.
LONG_FIRST = ("test_chain.py", "test_operate.py", "test_identify_closed_loop_sil.py",
              "test_dashboard.py", "test_hill_sil.py", "test_schedule_sil.py",
              "test_table_trial_sil.py", "test_mpplugin.py", "test_autotune.py", "test_trial.py",
              "test_paper_step.py", "test_survey_sil.py", "test_firefly.py",
              "test_identify_emulator.py", "test_tune_schedule_sil.py", "test_serve.py",
              "test_robustness.py", "test_fuzz.py")


def pytest_collection_modifyitems(items: list) -> None:
    """The long files first; the order within each file is kept (the sort is stable)."""
    rank = {name: i for i, name in enumerate(LONG_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank))
               if item.path.parent.name != "firmware" else len(rank))
