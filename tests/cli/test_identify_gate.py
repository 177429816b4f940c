"""The fit gate: `host identify` warns and records why a model should not be tuned on, and
`host tune` refuses it unless --force."""

import json
import math

import numpy as np
import pytest

from host import identify as idf
from host.cli import main
from host.files import modelfile
from host.identify import gate
from tests.identify.test_identify_dead_time import RATE_HZ, bench_log, write_run


def _identify(tmp_path, capsys, run):
    out = tmp_path / "model.json"
    assert main(["identify", str(run), "-o", str(out), "--max-dead-time-s", "0.01"]) == 0
    err = capsys.readouterr().err
    return modelfile.read_model(out), err, out


def _checks(model):
    return [c for c, _ in model.gate_failures]


def test_a_clean_open_loop_log_passes(tmp_path, capsys):
    """The default excitation, slewed 5 %/step as the board does (the duty's ramps are its
    own, not the speed's), passes every check."""
    model, err, _ = _identify(tmp_path, capsys, write_run(tmp_path / "run.csv", *bench_log()))
    assert model.gate_failures == () and model.gate_checked and "warning" not in err


def test_15_rpm_of_noise_fails_the_fit_and_tune_refuses_it_unless_forced(tmp_path, capsys):
    """The issue's log: 15 rpm of noise on the speed gave a validation fit near 1 %, exit 0
    and no warning, and `tune` picked kp 3.5x higher."""
    run = write_run(tmp_path / "noisy.csv", *bench_log(noise_rpm=15.0, amplitude=0.05))
    model, err, path = _identify(tmp_path, capsys, run)
    assert {"fit", "excitation"} <= set(_checks(model))
    assert model.fit_validation_percent < idf.FIT_MIN_PERCENT
    assert f"host: warning: {run}: fit gate (fit): validation fit" in err
    gains = tmp_path / "gains.json"
    assert main(["tune", str(path), "--method", "rules", "-o", str(gains)]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"host: {path}: the model failed host identify's fit gate (fit: ")
    assert err.rstrip().endswith("--force tunes it anyway") and err.count("\n") == 1
    assert not gains.exists()
    # --force passes the gate (with a warning); this model's gains then meet no hard limit
    main(["tune", str(path), "--method", "rules", "--objective", "itae", "--from-rpm", "0",
          "--setpoint", "100", "--horizon", "2", "-o", str(gains), "--force"])
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith("host: warning:") and "fit gate" in err[0]
    assert "fit gate" not in err[-1]


def _pi_step_log(seconds=20.0, kp=0.004, ki=0.03, noise_rpm=1.0, seed=4):
    """A closed loop: the board's PI on the bench's first order holding 160 rpm, stepped to
    170 rpm at 1 s, the speed noisy (so the duty keeps moving, unsaturated)."""
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE_HZ)
    phi = math.exp(-1 / (0.13 * RATE_HZ))
    setpoint = np.where(np.arange(n) < RATE_HZ, 160.0, 170.0)
    x, integ = 160.0, 0.4
    rpm, duty = np.empty(n), np.empty(n)
    for k in range(n):
        rpm[k] = round((x + noise_rpm * rng.standard_normal()) * 16) / 16
        e = setpoint[k] - rpm[k]
        duty[k] = min(max(kp * e + integ, 0.0), 0.95)
        integ += ki / RATE_HZ * e
        x = phi * x + (1 - phi) * 400.0 * duty[k]
    return np.arange(n) / RATE_HZ, duty, rpm, setpoint


def test_a_closed_loop_step_log_fails_by_its_setpoint(tmp_path, capsys):
    """The issue's case: a `host step` log (DC gain 826 against ~342, fit 99.57 %) accepted."""
    t_s, duty, rpm, setpoint = _pi_step_log()
    run = write_run(tmp_path / "step.csv", t_s, duty, rpm, {"test": "step", "target": ""},
                    setpoint)
    model, err, _ = _identify(tmp_path, capsys, run)
    assert "closed_loop" in _checks(model) and "the setpoint is 160 rpm" in err


def test_a_closed_loop_log_without_its_setpoint_fails_by_its_data():
    """Even labelled open loop with no setpoint, a PI's duty follows the speed (partial R^2
    ~1), where an open-loop PRBS's does not (slewed or not)."""
    t_s, duty, rpm, _ = _pi_step_log()
    assert gate.speed_explains_duty(duty, rpm) > 0.9
    reason = gate.closed_loop({"target": "duty"}, np.zeros(len(t_s)), duty, rpm)
    assert reason and "follows the speed" in reason
    for slew in (0.05, 1.0):
        _, duty, rpm = bench_log(slew_per_step=slew)
        assert gate.speed_explains_duty(duty, rpm) < 0.2


@pytest.mark.parametrize("meta, reason", [
    ({"stop_reason": "interrupted (Ctrl-C)"}, "stopped early: interrupted (Ctrl-C)"),
    ({"partial": "true", "stop_reason": "completed"}, "marked partial"),
    ({"test": "excite"}, "no stop_reason"),
    ({"stop_reason": "completed", "test": "excite"}, None),
    ({}, None),  # not a capture's log: nothing to tell
])
def test_a_partial_log_is_named(meta, reason):
    found = gate.partial_log(meta)
    assert (found is None) if reason is None else (reason in found)


def test_an_interrupted_capture_is_refused_unless_partial_and_then_fails_the_gate(tmp_path,
                                                                                   capsys):
    t_s, duty, rpm = bench_log()
    run = write_run(tmp_path / "run.csv", t_s, duty, rpm)
    run.write_text(run.read_text().replace("# stop_reason: completed",
                                           "# stop_reason: interrupted (Ctrl-C)"))
    out = tmp_path / "model.json"
    assert main(["identify", str(run), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"host: {run}: the capture stopped early: interrupted")
    assert "--partial" in err
    assert not out.exists()
    assert main(["identify", str(run), "-o", str(out), "--max-dead-time-s", "0.01",
                 "--partial"]) == 0
    err = capsys.readouterr().err
    assert _checks(modelfile.read_model(out)) == ["partial"] and "interrupted" in err


def test_a_weak_excitation_is_named(tmp_path, capsys):
    """+-0.002 duty moves the bench by under 1 rpm against 0.5 rpm of noise."""
    run = write_run(tmp_path / "weak.csv", *bench_log(amplitude=0.002, noise_rpm=0.5))
    model, err, _ = _identify(tmp_path, capsys, run)
    assert "excitation" in _checks(model) and "raise the excitation's amplitude" in err
    doc = json.loads((tmp_path / "model.json").read_text())
    assert doc["gate"]["passed"] is False
