"""End to end, as a user types it: `host sim` (the real firmware on the bench motor), then
`host excite PORT` and `host identify run.csv` with their defaults.  The identified model must
fit held-out data (issue 7: validation fit >= 90 %) and find the motor's true small-signal
gain, computed from its parameters, and its mechanical pole."""

from __future__ import annotations

import json

import pytest
from hosttools import host, sim

from hil_sim.motor import RPM_PER_RAD_S, Motor
from host.files.runlog import read_run

# Simulated seconds per wall second.  The host's heartbeat (every 0.25 s of wall time) must
# reach the board well inside its 2 s comm timeout (board time): 4x gives 1 s.
SPEED = 4


@pytest.fixture(scope="module")
def bench_run(tmp_path_factory):
    """(run log, model.json) of the default excitation and identification on the bench."""
    out = tmp_path_factory.mktemp("bench")
    run_csv, model = str(out / "run.csv"), str(out / "model.json")
    with sim("--fresh", "--speed", str(SPEED), "--plant", "bench", "--seed", "1") as port:
        excite = host("excite", port, "-o", run_csv, timeout=120)
        assert excite.returncode == 0, excite.stderr
    ident = host("identify", run_csv, "-o", model, "--json", timeout=60)
    assert ident.returncode == 0, ident.stderr
    return read_run(run_csv), json.loads(open(model).read())


def test_default_model_fits_held_out_data(bench_run):
    log, doc = bench_run
    assert log.meta["stop_reason"] == "completed" and log.meta["lost"] == "0"
    assert (len(doc["poles"]), len(doc["zeros"])) == (3, 1)  # the paper's structure
    assert doc["fit_percent"]["validation"] >= 90.0


def test_dc_gain_and_pole_are_the_motors(bench_run):
    """The bench is linear around a moving operating point (the synchronous driver brakes as
    well as drives), so the identified DC gain is d(rpm)/d(duty) of the model's steady state;
    the slowest pole is the mechanical one.  The other two poles and the zero stand in for
    the actuation and hall-estimator delays (~12 ms)."""
    log, doc = bench_run
    motor = Motor()
    w_rad_s = float(log.meta["operating_rpm"]) / RPM_PER_RAD_S
    true_gain = motor.small_signal_gain_rpm_per_duty(w_rad_s)
    assert doc["dc_gain"] == pytest.approx(true_gain, rel=0.02)
    slowest = max(pole[0] for pole in doc["poles"])
    assert slowest == pytest.approx(motor.eigenvalues_per_s[0], rel=0.03)
