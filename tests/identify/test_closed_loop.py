"""Identification through the loop (host.identify.closed_loop) on data from the host's
bit-exact firmware loop (host.tuning.closedloop, proven equal to firmware.pid and the
failsafe's output stage by tests/tuning): a setpoint PRBS around a held speed, the board's
default gains, the measurement quantised to rpm_q4 and one period late."""

from __future__ import annotations

import json

import numpy as np
import pytest

from firmware.config import Config
from firmware.excite import Prbs
from firmware.fixedpoint import DUTY_ONE, RPM_ONE
from host import identify as idf
from host.files.runlog import BASIC_COLUMNS, RunLogWriter
from host.identify import closed_loop as cl
from host.identify.gate import check as check_gate
from host.tuning import loopconfig, operating
from host.tuning.closedloop import simulate
from host.tuning.discrete import discretise
from tests.hosttools import run

RATE_HZ = 200
GAIN, POLE = 401.0, 7.66  # the bench motor's small-signal gain rpm/duty and mechanical pole
R0, A = 150.0, 20.0


def _prbs_q4(order=9, bit_steps=10) -> np.ndarray:
    gen = Prbs()
    gen.configure(round(A * RPM_ONE), order, 1, bit_steps)
    gen.start()
    n = gen.length_steps()
    return np.array([round(R0 * RPM_ONE)] * 200 + [round(R0 * RPM_ONE) + gen.step()
                                                    for _ in range(n)], dtype=np.int64)


@pytest.fixture(scope="module")
def logged():
    """(t_s, setpoint, rpm, duty, meta) as the board would log them."""
    cfg = loopconfig.LoopConfig()
    plant = discretise([GAIN * POLE], [1.0, POLE], RATE_HZ)
    kp, ki, kd = Config.default_gains_q23
    gains = loopconfig.swarm_gains(kp, ki, kd, cfg)
    start = operating.operating_point(plant, cfg, R0)
    sp_q4 = _prbs_q4()
    out = simulate(plant, gains, sp_q4, cfg, start=start)
    rpm = out.rpm_q4[:, 0] / RPM_ONE
    duty = out.duty_q27[:, 0] / DUTY_ONE
    meta = {"test": "excite", "target": "setpoint", "rate_hz": RATE_HZ, "kp_q23": kp,
            "ki_q23": ki, "kd_q23": kd, "d_filter_hz": cfg.d_filter_hz,
            "slew_rpm_per_s": cfg.slew_rpm_per_s, "duty_max_pct": cfg.duty_max_pct,
            "duty_slew_pct_per_s": cfg.duty_slew_pct_per_s, "operating_rpm": R0,
            "offset_duty": float(duty[0]), "operating_setpoint_rpm": R0,
            "stop_reason": "completed"}
    return np.arange(len(rpm)) / RATE_HZ, sp_q4 / RPM_ONE, rpm, duty, meta


def test_the_float_loop_is_the_firmware_loop_to_its_quantisation(logged):
    """`closed_loop.simulate` with the true plant (its one period of measurement delay as a
    dead time) gives the bit-exact loop's speed and duty to within the rpm_q4 quantisation."""
    t, sp, rpm, duty, meta = logged
    loop = cl.Loop.from_meta({k: str(v) for k, v in meta.items()})
    y, u = cl.simulate([GAIN * POLE], [1.0, POLE], 1, loop, sp, R0, float(duty[0]))
    assert np.max(np.abs(y - rpm)) < 1.0 / RPM_ONE
    assert np.max(np.abs(u - duty)) < 0.002 / RPM_ONE * 2
    assert np.ptp(duty) > 0.05  # the setpoint PRBS moves the duty


def test_the_plant_is_found_through_the_loop(logged):
    t, sp, rpm, duty, meta = logged
    record = idf.prepare(t, duty, rpm)
    loop = cl.Loop.from_meta({k: str(v) for k, v in meta.items()})
    res = cl.identify(record, sp, loop, R0, float(duty[0]), 1, 0, max_delay=4)
    assert res.model.dc_gain == pytest.approx(GAIN, rel=0.005)
    assert np.roots(res.model.den)[0].real == pytest.approx(-POLE, rel=0.01)
    assert res.delay_samples == 1 and res.fit_validation_percent > 99
    assert res.model.uncertainty.dc_gain_std < 0.01 * GAIN
    # the model fitted through the loop passes the gate; the same log is closed loop for the
    # open-loop method, whose model the gate refuses
    meta_s = {k: str(v) for k, v in meta.items()}
    assert check_gate(res, meta_s, sp, through_loop=True) == ()
    direct = idf.identify(record, 1, 0, delay_samples=1)
    assert [c for c, _ in check_gate(direct, meta_s, sp)] == ["closed_loop"]


def _write(path, logged, **meta_changes):
    t, sp, rpm, duty, meta = logged
    meta = {**meta, **meta_changes}
    with RunLogWriter(path, meta, BASIC_COLUMNS) as log:
        for k in range(len(t)):
            log.write_row((t[k], k & 0xFF, sp[k], rpm[k], duty[k], 0, 0))


def test_identify_chooses_the_method_from_the_header(tmp_path, logged):
    csv, model = tmp_path / "run.csv", tmp_path / "model.json"
    _write(csv, logged)
    r = run("identify", str(csv), "--poles", "1", "--zeros", "0", "-o", str(model))
    assert r.returncode == 0 and r.stderr == "", r.stderr
    doc = json.loads(model.read_text())
    assert doc["source"]["method"] == cl.METHOD and doc["source"]["loop"]["kp_q23"] == 16777
    assert doc["dc_gain"] == pytest.approx(GAIN, rel=0.005) and doc["gate"]["passed"]
    forced = run("identify", str(csv), "--method", "open-loop", "-o", str(model))
    assert forced.returncode == 0
    assert "fit gate (closed_loop)" in forced.stderr  # refused by the gate, not fitted silently
    assert json.loads(model.read_text())["gate"]["failures"][0]["check"] == "closed_loop"


def test_a_log_without_its_loop_is_one_line(tmp_path, logged):
    csv = tmp_path / "run.csv"
    _write(csv, logged, target="duty")
    r = run("identify", str(csv), "--method", "closed-loop", "-o", str(tmp_path / "m.json"))
    assert r.returncode == 1 and r.stderr.startswith("host: ")
    assert len(r.stderr.strip().splitlines()) == 1 and "--closed-loop` log" in r.stderr
    t, sp, rpm, duty, meta = logged
    _write(csv, (t, sp, rpm, duty, {k: v for k, v in meta.items() if k != "ki_q23"}))
    r = run("identify", str(csv), "-o", str(tmp_path / "m.json"))
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1
    assert "lacks ki_q23" in r.stderr, r.stderr
