"""Identification on the road, as a user types it: `host sim` (the real firmware), then
`host excite PORT --closed-loop --setpoint-rpm R0` and `host identify run.csv`.  The speed stays
in the board's envelope, the model fitted through the logged loop finds the motor's true
small-signal gain and the open-loop identification's model, and a host killed mid-run leaves
the board at rest."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest
from hosttools import ROOT, host, sim

from hil_sim.motor import RPM_PER_RAD_S, Motor
from host.files.runlog import read_run

SPEED = 4  # the host's 0.25 s heartbeat must land well inside the 2 s comm timeout
R0, A = 150.0, 20.0


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """The port of one emulated bench motor, and the closed- and open-loop models of it."""
    out = tmp_path_factory.mktemp("bench")
    with sim("--fresh", "--speed", str(SPEED), "--plant", "bench", "--seed", "1") as port:
        runs = {}
        for name, extra in (("closed", ["--closed-loop", "--amplitude-rpm", str(A)]),
                            ("open", [])):
            csv, model = str(out / f"{name}.csv"), str(out / f"{name}.json")
            r = host("excite", port, *extra, "--setpoint-rpm", str(R0), "-o", csv,
                     timeout=180)
            assert r.returncode == 0, r.stderr
            ident = host("identify", csv, "-o", model, timeout=300)
            assert ident.returncode == 0, ident.stderr
            runs[name] = (read_run(csv), json.loads(open(model).read()))
        yield port, runs


def test_the_speed_stays_in_the_envelope_and_the_header_holds_the_loop(bench):
    _, runs = bench
    log, _ = runs["closed"]
    m = log.meta
    assert (m["target"], m["stop_reason"], m["lost"]) == ("setpoint", "completed", "0")
    assert float(m["envelope_rpm"]) == 2 * A and float(m["amplitude_rpm"]) == A
    for key in ("kp_q23", "ki_q23", "kd_q23", "rate_hz", "d_filter_hz", "slew_rpm_per_s",
                "duty_max_pct", "duty_slew_pct_per_s"):
        assert key in m, key
    assert set(log.setpoint_rpm) <= {R0, R0 - A, R0 + A}
    assert abs(log.rpm - R0).max() < 2 * A  # the board's envelope never had to act
    assert 0.2 < log.duty.min() and log.duty.max() < 0.6  # no open-loop duty jumps


def test_the_closed_loop_model_is_the_motor_and_the_open_loop_model(bench):
    _, runs = bench
    (log, closed), (_, opened) = runs["closed"], runs["open"]
    motor = Motor()
    true_gain = motor.small_signal_gain_rpm_per_duty(float(log.meta["operating_rpm"])
                                                     / RPM_PER_RAD_S)
    assert closed["source"]["method"].startswith("closed-loop")
    assert closed["dc_gain"] == pytest.approx(true_gain, rel=0.02)
    assert closed["fit_percent"]["validation"] >= 95.0 and closed["gate"]["passed"]
    assert closed["dc_gain"] == pytest.approx(opened["dc_gain"], rel=0.02)
    slowest = max(p[0] for p in closed["poles"])
    assert slowest == pytest.approx(motor.eigenvalues_per_s[0], rel=0.03)
    print(f"[closed-loop] bench DC gain {closed['dc_gain']:.2f} (open loop "
          f"{opened['dc_gain']:.2f}, true {true_gain:.2f}), validation fit "
          f"{closed['fit_percent']['validation']:.2f} % (open loop "
          f"{opened['fit_percent']['validation']:.2f} %)")


def test_a_host_killed_mid_excitation_leaves_the_board_at_rest(bench, tmp_path):
    port, _ = bench
    proc = subprocess.Popen([sys.executable, "-m", "host", "excite", port, "--closed-loop",
                             "--setpoint-rpm", str(R0), "--settle-s", "0.5", "-o",
                             str(tmp_path / "killed.csv")], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # the capture starts once the start is steady
        time.sleep(0.5)
        if (tmp_path / "killed.csv").exists() and (tmp_path / "killed.csv").stat().st_size > 4096:
            break
    proc.kill()  # no stop, no setpoint 0: the board must end the test itself
    proc.communicate()
    log = read_run(tmp_path / "killed.csv")
    assert log.duty.max() > 0.2 and set(log.setpoint_rpm) - {R0}  # it was exciting
    time.sleep(2.5 * 2 / SPEED + 1)  # past the 2 s comm timeout (board time)
    st = host("status", port, "--json")
    assert st.returncode == 0, st.stderr
    status = json.loads(st.stdout)
    assert status["mode_name"] == "idle" and "comm_timeout" in status["faults"], status
    cap = host("capture", port, "--seconds", "0.5", "-o", str(tmp_path / "after.csv"))
    assert cap.returncode == 0, cap.stderr
    after = read_run(tmp_path / "after.csv")
    assert after.duty.max() == 0 and after.setpoint_rpm.max() == 0


def test_on_the_road_slow_bits_find_the_true_gain(tmp_path):
    """The road: rider and bike, drag growing with speed, a 7 s mechanical time constant.
    50 ms bits put too little of the PRBS below the plant's pole (docs/identification.md);
    500 ms bits find the gain within 2 %."""
    from hil_sim.plants import make_plant

    with sim("--fresh", "--speed", str(SPEED), "--plant", "road", "--seed", "1") as port:
        csv, model = str(tmp_path / "road.csv"), str(tmp_path / "road.json")
        r = host("excite", port, "--closed-loop", "--setpoint-rpm", "100", "--bit-ms", "500",
                 "--seconds", "64", "--settle-timeout-s", "240", "-o", csv, timeout=400)
        assert r.returncode == 0, r.stderr
    ident = host("identify", csv, "--poles", "2", "--zeros", "1", "-o", model, timeout=300)
    assert ident.returncode == 0, ident.stderr
    doc = json.loads(open(model).read())
    log = read_run(csv)
    true_gain = make_plant("road", seed=1).small_signal_gain_rpm_per_duty(
        float(log.meta["operating_rpm"]) / RPM_PER_RAD_S)
    assert doc["dc_gain"] == pytest.approx(true_gain, rel=0.02)
    assert doc["fit_percent"]["validation"] >= 95.0 and doc["gate"]["passed"]
    print(f"[closed-loop] road DC gain {doc['dc_gain']:.2f} (true {true_gain:.2f}), "
          f"validation fit {doc['fit_percent']['validation']:.2f} %")
