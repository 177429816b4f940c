"""A fast start: listing the commands imports no command module, and so none of the heavy
libraries; a command imports them only when it runs (bench/bench_start.py times it)."""

import subprocess
import sys

from tests.hosttools import ROOT

HEAVY = ("numpy", "scipy", "control", "numba", "matplotlib", "bokeh")


def _loaded_after(code: str) -> list[str]:
    probe = (f"import sys\n{code}\n"
             f"print(sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r})))")
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout
    return eval(out.strip().splitlines()[-1])


def test_host_help_imports_none_of_the_heavy_libraries():
    code = ("from host.cli import main\n"
            "import contextlib, io\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    main(['--help'])")
    assert _loaded_after(code) == []


def test_the_serial_commands_and_the_log_writer_import_no_numerics():
    # status, capture and push talk to a board: numpy and the tuner are for the tuning commands
    code = ("import host.cli.status, host.cli.capture, host.cli.push, host.cli.step, "
            "host.cli.trial, host.files.runlog")
    assert _loaded_after(code) == []
