"""The whole chain on the emulator, as `make demo` runs it: every step a `host` command.

host sim -> host flash -> host excite -> host identify -> host tune -> host push -> host step,
through the real pty and the real firmware in the MicroPython unix port.
"""

import json
import subprocess
import sys

import pytest

from host.files.modelfile import read_model

# four methods pushed and stepped twice: ~90 s alone, more on loaded shared cores
pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    # `make demo` as it runs: ~90 s alone
    # at 8x (the demo's default is 4x): the board's comm timeout is 2 s of wall time at any
    # speed, so only the host's own work is left to the wall clock
    proc = subprocess.run([sys.executable, "-m", "host.demo", "--plant", "bench", "--speed", "8",
                           "--out", str(out)], capture_output=True, text=True, timeout=540)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out, proc.stdout


def test_identified_model_fits_the_emulated_motor(demo):
    out, _ = demo
    model = read_model(out / "model.json")
    assert model.fit_validation_percent >= 90.0
    assert 350 < model.dc_gain < 450  # the bench motor: ~400 rpm at full duty


def test_every_method_was_pushed_and_stepped_and_holds_the_speed(demo):
    out, stdout = demo
    result = json.loads((out / "demo.json").read_text())
    methods = result["gains"]["methods"]
    assert {"zn", "simc-pi", "simc-pid", "amigo-pi", "amigo-pid", "firefly"} <= set(methods)
    stepped = set(result["measured"])  # the demo's default: one method of each family
    assert {"firefly", "zn", "simc-pi", "amigo-pid", result["gains"]["method"]} == stepped
    for method in stepped:
        measured = result["measured"][method]
        assert measured["settling_time_s"] is not None, method
        assert abs(measured["steady_state_error"]) < 0.02, (method, measured)
        assert (out / f"step_{method}.csv").stat().st_size > 0
    assert "measured on the emulator / predicted by the tuner" in stdout


def test_the_small_step_is_tuned_and_measured_from_steady_state_inside_the_limits(demo):
    out, stdout = demo
    small = json.loads((out / "demo.json").read_text())["small"]
    objective = small["gains"]["objective"]
    assert objective["from_rpm"] == 200.0 and objective["setpoint_rpm"] == 210.0
    for method, measured in small["measured"].items():
        predicted = small["gains"]["methods"][method]
        assert measured["from_rpm"] == 200.0 and abs(measured["start_rpm"] - 200) < 2, method
        assert measured["settling_time_s"] is not None, method
        assert abs(measured["steady_state_error"]) < 0.02, (method, measured)  # of 10 rpm
        # out of the duty limit, measured and predicted: the step measures the tuning
        assert max(measured["peak_duty"], predicted["peak_duty"]) < 0.9, method
    assert "200 -> 210 rpm step from steady state" in stdout
    assert objective["name"] == "ride" and "hill IAE rpm s" in stdout and "duty noise" in stdout


def test_plots_are_written(demo):
    out, _ = demo
    for name in ("fit.png", "tune.png", "steps.png", "steps_small.png", "tune_small.png",
                 "bode.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
