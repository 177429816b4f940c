"""A fast start: listing the commands imports no command module, and so none of the heavy
libraries; a command imports them only when it runs (bench/bench_start.py times it)."""

import subprocess
import sys

from host.files import modelfile
from tests.hosttools import ROOT, paper_model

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


def _tune_zn(tmp_path, tag: str, prelude: str) -> tuple[list[str], str, bytes]:
    """``host tune --method zn`` in a fresh process after ``prelude``: the heavy libraries it
    loaded, its report and its gains.json."""
    model, gains = tmp_path / "model.json", tmp_path / f"gains-{tag}.json"
    modelfile.write_model(model, paper_model())
    code = (f"{prelude}\nfrom host.cli import main\n"
            f"main(['tune', {str(model)!r}, '--method', 'zn', '--max-duty-noise', '0.5', '-o', "
            f"{str(gains)!r}])")  # ZN's sets chatter (duty noise ~0.16): one chosen all the same
    probe = (f"import sys\n{code}\n"
             f"print(sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r})))")
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout.splitlines()
    return eval(out[-1]), "\n".join(out[:-1]), gains.read_bytes()


def test_tune_zn_loads_no_numba_and_gives_the_compiled_kernels_gains(tmp_path):
    # a few candidates run as plain Python: numba's import and cache load cost more
    heavy, report, gains = _tune_zn(tmp_path, "plain", "")
    assert "numba" not in heavy and "numpy" in heavy
    heavy_jit, report_jit, gains_jit = _tune_zn(tmp_path, "jit",
                                                "from host import jit\njit.PLAIN_BUDGET = -1")
    assert "numba" in heavy_jit
    assert report == report_jit and "zn-some-overshoot*" in report
    assert gains == gains_jit
