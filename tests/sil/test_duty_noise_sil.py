"""The duty noise measured on the emulator beside the tuner's prediction, with the commands a
user types: `host sim --set jitter_us=20` (each hall stamp late by a latency of std 20 us, the
tuner's default `--edge-jitter-us`), `host push`, `host step --from-rpm 200 ... --model`.

The bench motor's own linearised model (`hil_sim.motor.Motor.small_signal_tf`) is the model, so
what is left is the noise's: the hall estimator's speed noise at 200 rpm (23 pole pairs, 6
edges averaged: 2.3 edges a control period, 0.434 rpm, 24x the 1/16 rpm quantisation's) times
the H2 gain of C/(1 + L).  docs/tuning.md ("The duty noise measured") has the numbers and where
the white-noise figure stops holding (below ~1 edge a control period, and near the loop's
limits).
"""

from __future__ import annotations

import json

import pytest
from hosttools import gains, host, sim

from hil_sim.motor import RPM_PER_RAD_S, Motor
from host.files import gainsfile, modelfile
from host.tuning import engine

SPEED = 8  # simulated seconds per wall second
R0, R1 = 200.0, 210.0
JITTER_US = 20.0
# `host tune --from-rpm 200 --setpoint 210 --horizon 2` on the model below: its AMIGO PI and its
# firefly PID (Ms 1.33 and 1.61)
SETS = {"amigo-pi": (94615, 1459889, 0), "firefly": (152965, 3043138, 360)}
TOLERANCE = 0.15  # the 2 s window's std is known to ~7 %; the white-noise figure to a few %


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    """{set: `host step --json` at R0 on the jittered bench} from one emulator."""
    out = tmp_path_factory.mktemp("noise")
    num, den = Motor().small_signal_tf(R0 / RPM_PER_RAD_S)
    k = num[0] / den[-1]
    modelfile.write_model(out / "model.json", modelfile.Model(
        num=num, den=den, sample_rate_hz=200.0, operating_point_duty=R0 / k,
        operating_point_rpm=R0, fit_estimation_percent=100.0, fit_validation_percent=100.0))
    runs = {}
    with sim("--plant", "bench", "--fresh", "--speed", str(SPEED), "--set",
             f"jitter_us={JITTER_US:g}") as port:
        for name, q23 in SETS.items():
            gainsfile.write(out / f"{name}.json", gains(*q23, gm_db=12.0, pm_deg=50.0))
            pushed = host("push", port, str(out / f"{name}.json"))
            assert pushed.returncode == 0, pushed.stderr
            r = host("step", port, "--from-rpm", str(R0), "--rpm", str(R1), "--seconds", "1",
                     "--settle-s", "2", "--model", str(out / "model.json"), "--json", "-o",
                     str(out / f"{name}.csv"), timeout=180)
            assert r.returncode == 0, r.stderr
            runs[name] = json.loads(r.stdout)
    return runs


@pytest.mark.parametrize("name", SETS)
def test_the_duty_noise_measured_is_the_predicted(measured, name):
    got = measured[name]
    pred = got["predicted"]
    sigma = engine.hall_noise_rpm(R0, 23, 6, JITTER_US)  # the board's pole pairs, edges
    assert pred["noise_rpm"] == pytest.approx(sigma)
    assert sigma > 20 * (1 / 16) / 12 ** 0.5  # the jitter's, not the quantisation's
    assert got["duty_noise_window_s"] == 2.0
    assert got["duty_noise"] == pytest.approx(pred["duty_noise"], rel=TOLERANCE), (
        got["duty_noise"], pred["duty_noise"])


def test_the_noise_follows_the_gains(measured):
    # the PID's duty noise is twice the PI's, measured as predicted: the measurement sees the
    # loop's gain on the noise, not a floor of its own
    pi, pid = measured["amigo-pi"], measured["firefly"]
    assert pid["predicted"]["duty_noise"] > 1.8 * pi["predicted"]["duty_noise"]
    assert pid["duty_noise"] > 1.6 * pi["duty_noise"]
