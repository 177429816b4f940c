"""Dead time: `host identify` finds a known input delay (and none where there is none), and
model.json carries it."""

import json

import numpy as np
import pytest
from scipy import signal

from host import identify as idf
from host.cli import main
from host.files import modelfile
from host.files.runlog import RunLogWriter

RATE_HZ = 200.0
NUM, DEN = np.array([400.0 / 0.13]), np.array([1.0, 1.0 / 0.13])  # the bench: 400 rpm/duty, 0.13 s


def bench_log(dead_samples=0, noise_rpm=0.2, amplitude=0.15, seed=3, slew_per_step=0.05,
              seconds=20.0):
    """(t_s, duty, rpm): the default excitation (PRBS order 10, 50 ms bits, +-amplitude around
    0.4, the board's 5 %/step slew) on the bench's first order, its duty acting
    ``dead_samples`` periods late, white rpm noise, rpm quantised to 1/16 as the board's."""
    rng = np.random.default_rng(seed)
    samples = int(round(seconds * RATE_HZ))
    seq = signal.max_len_seq(10, state=rng.integers(0, 2, 10) | np.eye(10, dtype=int)[0])[0]
    target = 0.4 + amplitude * (2.0 * np.repeat(np.tile(seq, 2), 10)[:samples] - 1)
    duty = np.empty(samples)
    prev = 0.4
    for k in range(samples):  # the board's slew on every change of duty
        prev = duty[k] = min(max(target[k], prev - slew_per_step), prev + slew_per_step)
    acting = np.concatenate([np.full(dead_samples, duty[0]), duty[:samples - dead_samples]])
    t_s = np.arange(samples) / RATE_HZ
    rpm = signal.lsim((NUM, DEN), acting - 0.4, t_s, interp=False)[1] + 0.4 * 400.0
    rpm += rng.standard_normal(samples) * noise_rpm
    return t_s, duty, np.round(rpm * 16) / 16


def write_run(path, t_s, duty, rpm, meta=None, setpoint_rpm=0.0):
    meta = {"firmware_version": "test", "rate_hz": 200, "test": "excite", "target": "duty",
            **(meta or {})}
    setpoint = np.broadcast_to(setpoint_rpm, t_s.shape)
    with RunLogWriter(path, meta) as w:
        for i in range(len(t_s)):
            w.write_row([t_s[i], i, setpoint[i], rpm[i], duty[i], 0, 0])
        w.note("stop_reason", "completed")
    return path


@pytest.mark.parametrize("dead_samples", [0, 4])
def test_the_dead_time_of_a_first_order_is_found(dead_samples):
    """20 ms at 200 Hz is 4 samples; the first order alone, and --auto, find it exactly."""
    record = idf.prepare(*bench_log(dead_samples))
    fixed = idf.identify_dead_time(record, 1, 0)
    assert fixed.delay_samples == dead_samples
    assert fixed.dead_time_s == pytest.approx(dead_samples / RATE_HZ)
    orders = [(1, 0), (2, 0), (2, 1)]
    auto = idf.identify_auto(record, orders, max_delay=None)
    assert auto.delay_samples == dead_samples
    assert (auto.model.n_poles, auto.model.n_zeros) == (1, 0)
    assert auto.model.dc_gain == pytest.approx(400.0, rel=0.005)
    assert auto.model.poles[0].real == pytest.approx(-1 / 0.13, rel=0.01)
    without = idf.identify_auto(record, orders)  # no dead time tried: more poles stand in
    if dead_samples:
        assert auto.fit_validation_percent > without.fit_validation_percent - 0.05
        assert without.model.n_poles + without.model.n_zeros > 1


def test_spare_dynamics_hold_the_rest_of_a_dead_time():
    """3 poles and 1 zero can make up part of the delay: the best fit is at most the true
    dead time, and the scan records every dead time it tried."""
    result = idf.identify_dead_time(idf.prepare(*bench_log(4)), 3, 1)
    assert 2 <= result.delay_samples <= 4
    tried = [c[2] for c in result.candidates]
    assert tried == list(range(len(tried))) and max(tried) > 4


def test_host_identify_writes_and_prints_the_dead_time(tmp_path, capsys):
    run = write_run(tmp_path / "run.csv", *bench_log(4))
    out = tmp_path / "model.json"
    assert main(["identify", str(run), "--poles", "1", "--zeros", "0", "-o", str(out)]) == 0
    table = capsys.readouterr().out
    assert "dead time        20 ms (4 samples)" in table and "1p0z+4" in table
    assert modelfile.read_model(out).dead_time_s == pytest.approx(0.02)
    doc = json.loads(out.read_text())
    assert doc["source"]["dead_time_samples"] == 4
    assert main(["identify", str(run), "--poles", "1", "--zeros", "0", "--max-dead-time-s", "0",
                 "-o", str(out)]) == 0
    assert modelfile.read_model(out).dead_time_s == 0.0
    assert "tried" not in capsys.readouterr().out  # one fit: no dead time tried


def test_host_tune_adds_the_dead_time_to_the_loop_delay(tmp_path, capsys):
    run = write_run(tmp_path / "run.csv", *bench_log(4))
    out = tmp_path / "model.json"
    assert main(["identify", str(run), "--poles", "1", "--zeros", "0", "-o", str(out)]) == 0
    capsys.readouterr()
    assert main(["tune", str(out), "--method", "rules", "--setpoint", "200", "--horizon", "2",
                 "--delay", "1"]) == 0
    assert "1 sample delay, the plant's dead time 4 samples (0.02 s)" in capsys.readouterr().out
