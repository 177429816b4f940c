"""tests/conftest.py gives the suite SIGINT's default handler back: started with SIGINT ignored
(`nohup make test &`, a script's background job), every `host` command a test ends with
Ctrl-C inherited the ignore, ran on and failed its test (four did in one rehearsal)."""

import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CTRL_C_TEST = "tests/cli/test_capture.py::test_ctrl_c_keeps_a_complete_file"


def test_a_suite_started_with_sigint_ignored_still_ends_its_commands_with_ctrl_c():
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                           CTRL_C_TEST], cwd=ROOT, capture_output=True, text=True, timeout=120,
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    assert done.returncode == 0, done.stdout[-2000:]
