"""The MicroPython plugin reports what happened: failures with their traceback, broken modules.

Each test lays out a tiny repository (firmware/ + tests/firmware/) and runs pytest on it in a
subprocess with the plugin loaded.
"""

import os
import re
import shutil
import sys
from pathlib import Path

import pytest

from mpplugin import WASM_MJS

pytest_plugins = ["pytester"]

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent


@pytest.fixture
def run(pytester, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.delenv("CI", raising=False)
    pytester.makeini("[pytest]\n")
    pytester.mkpydir("firmware")
    (pytester.path / "firmware" / "twice.py").write_text("def twice(x):\n    return 2 * x\n")
    # the wasm port, where this checkout has it
    tools = pytester.path / ".tools"
    if (ROOT / ".tools" / "node_modules").is_dir():
        tools.mkdir()
        (tools / "node_modules").symlink_to(ROOT / ".tools" / "node_modules")

    def run(source: str, *args: str):
        tests = pytester.path / "tests" / "firmware"
        tests.mkdir(parents=True, exist_ok=True)
        (tests / "test_mod.py").write_text(source)
        return pytester.runpytest_subprocess("-p", "mpplugin", "-rA", *args, "tests")

    return run


def outcomes(result) -> dict[str, str]:
    """nodeid -> PASSED/FAILED/SKIPPED/ERROR from the -rA short summary."""
    found = {}
    for line in result.outlines:
        m = re.match(r"^(PASSED|FAILED|SKIPPED|ERROR) (?:\[\d+\] )?(\S+)", line)
        if m:
            found[m[2].split("::")[-1]] = m[1]
    return found


def test_pass_and_fail_are_reported_per_interpreter_with_the_traceback(run):
    result = run(
        "from firmware.twice import twice\n\n"
        "def test_ok():\n    assert twice(2) == 4\n\n"
        "def test_bad():\n    assert twice(2) == 5, 'twice is not 5'\n"
    )
    got = outcomes(result)
    assert got["test_ok"] == "PASSED" and got["test_bad"] == "FAILED"  # CPython
    assert got["test_ok[mpy64]"] == "PASSED" and got["test_bad[mpy64]"] == "FAILED"
    if shutil.which("node") and (ROOT / WASM_MJS).exists():
        assert got["test_ok[mpy32]"] == "PASSED" and got["test_bad[mpy32]"] == "FAILED"
    text = result.stdout.str()
    assert "[mpy64] Traceback (most recent call last):" in text
    assert 'test_mod.py", line 7, in test_bad' in text and "AssertionError: twice is not 5" in text
    assert "firmware tests passed: cpython 1 (1 failed), mpy64 1 (1 failed)" in text


def test_a_module_micropython_cannot_compile_fails_every_item(run):
    # valid CPython, but MicroPython has no `match` statement
    result = run("def test_a():\n    match 1:\n        case 1:\n            pass\n\n"
                 "def test_b():\n    pass\n")
    got = outcomes(result)
    assert got["test_a"] == got["test_b"] == "PASSED"
    assert got["test_a[mpy64]"] == got["test_b[mpy64]"] == "FAILED"
    assert "mpy64 could not import test_mod.py" in result.stdout.str()
    assert "SyntaxError" in result.stdout.str()


def test_a_syntax_error_is_a_collection_error_not_silence(run):
    result = run("def test_a(:\n    pass\n")
    assert result.ret != 0
    assert "ERROR" in result.stdout.str() and "test_mod.py" in result.stdout.str()
    assert not any(k.startswith("test_a") for k, v in outcomes(result).items() if v == "PASSED")


def test_an_interpreter_that_dies_fails_the_test_it_was_in(run):
    result = run("import sys\n\ndef test_exit():\n    sys.exit(3)\n\ndef test_after():\n    pass\n")
    got = outcomes(result)
    assert got["test_exit[mpy64]"] == "FAILED" and got["test_after[mpy64]"] == "FAILED"
    assert "mpy64 died during this test: exited with status 3" in result.stdout.str()


def test_without_node_mpy32_skips_but_fails_under_ci(run, monkeypatch):
    monkeypatch.setenv("PATH", str(Path(sys.executable).parent))  # no node on it
    source = "def test_a():\n    pass\n"
    result = run(source)
    assert result.ret == 0
    assert "firmware tests passed: cpython 1, mpy64 1, mpy32 0 (1 skipped)" in result.stdout.str()
    monkeypatch.setenv("CI", "true")
    result = run(source)
    assert outcomes(result)["test_a[mpy32]"] == "FAILED"
    assert "node (Node.js) not found" in result.stdout.str()


def test_under_xdist_each_module_runs_once_per_interpreter_and_is_summed(run, pytester):
    """Every xdist worker collects every module: only the one that runs it starts its runs."""
    log = pytester.path / "imports.log"
    source = ("import sys\n"
              "try:\n"
              f"    open({str(log)!r}, 'a').write(sys.implementation.name + ' ' + __name__"
              " + '\\n')\n"
              "except OSError:\n"
              "    pass  # the WebAssembly port sees its own file system only\n\n"
              "def test_a():\n    pass\n")
    (pytester.path / "tests" / "firmware").mkdir(parents=True)
    (pytester.path / "tests" / "firmware" / "test_two.py").write_text(source)
    result = run(source, "-n", "2", "--dist", "loadfile")
    assert result.ret == 0, result.stdout.str()
    # (CPython imports each module in each worker: collecting is importing)
    runs = sorted(line for line in log.read_text().splitlines() if line.startswith("micro"))
    assert runs == ["micropython test_mod", "micropython test_two"], runs
    assert "firmware tests passed: cpython 2, mpy64 2" in result.stdout.str()
