"""Ziegler–Nichols on the discrete loop; the paper's continuous model has no Ku."""

import math

import numpy as np
import pytest

from host.tuning import discrete, zn

PAPER_NUM = [8.86, 0.9537]
PAPER_DEN = [1.0, 1.069, 5.199, 0.5215]
MOTOR = ([400.0], np.polymul([0.5, 1.0], [0.05, 1.0]))


def _p_only(ku):
    return discrete.ControllerTf(np.array([ku]), np.array([0.0]), np.array([0.0]), 0.0)


@pytest.mark.parametrize("delay", [0, 1, 2])
@pytest.mark.parametrize("model", [MOTOR, (PAPER_NUM, PAPER_DEN)], ids=["motor", "paper"])
def test_ultimate_gain_is_the_stability_limit_of_the_sampled_loop(model, delay):
    plant = discrete.discretise(*model, 200)
    ult = zn.discrete_ultimate(plant, delay)
    assert ult.finite
    assert discrete.closed_loop_stable(plant, _p_only(ult.ku * 0.999), delay)[0]
    assert not discrete.closed_loop_stable(plant, _p_only(ult.ku * 1.001), delay)[0]
    resp = discrete.plant_response(plant, np.array([ult.w180_rad_s]), delay)[0]
    assert np.degrees(np.angle(resp)) == pytest.approx(180.0, abs=1e-6) or np.degrees(
        np.angle(resp)) == pytest.approx(-180.0, abs=1e-6)
    assert ult.pu_s == pytest.approx(2 * math.pi / ult.w180_rad_s)


def test_more_delay_lowers_the_ultimate_gain():
    plant = discrete.discretise(*MOTOR, 200)
    kus = [zn.discrete_ultimate(plant, d).ku for d in (0, 1, 2, 3)]
    assert kus == sorted(kus, reverse=True)


def test_paper_model_has_no_continuous_ultimate_gain():
    ult = zn.continuous_ultimate(PAPER_NUM, PAPER_DEN)
    assert not ult.finite and "infinite gain margin" in ult.source
    with pytest.raises(ValueError, match="no finite Ku"):
        zn.table(ult)


def test_continuous_model_with_a_phase_crossover():
    # 1/(s+1)^3: Ku = 8 at w = sqrt(3)
    ult = zn.continuous_ultimate([1.0], [1.0, 3.0, 3.0, 1.0])
    assert ult.ku == pytest.approx(8.0, rel=1e-6)
    assert ult.pu_s == pytest.approx(2 * math.pi / math.sqrt(3), rel=1e-6)


def test_table_rules():
    ult = zn.Ultimate(2.0, 0.5, 4 * math.pi, "test")
    rows = {r.rule: r for r in zn.table(ult)}
    assert rows["p"].kp == 1.0 and rows["p"].ki == 0.0
    assert rows["pid"].kp == pytest.approx(1.2)
    assert rows["pid"].ki == pytest.approx(1.2 / 0.25)
    assert rows["pid"].kd == pytest.approx(1.2 * 0.0625)
    assert rows["pid-some-overshoot"].kp == pytest.approx(0.66)
    assert rows["pid-no-overshoot"].kd == pytest.approx(0.4 * 0.5 / 3)
    with pytest.raises(ValueError):
        zn.tune(ult, "nope")


def test_relay_formula():
    ult = zn.relay_ultimate(0.1, 20.0, 0.3)
    assert ult.ku == pytest.approx(4 * 0.1 / (math.pi * 20.0))
    assert ult.pu_s == 0.3
    with pytest.raises(ValueError):
        zn.relay_ultimate(0.1, 0.0, 0.3)
    # with hysteresis: the describing function's 4 d / (pi sqrt(a^2 - eps^2))
    assert zn.relay_ultimate(0.1, 5.0, 0.3, 3.0).ku == pytest.approx(4 * 0.1 / (math.pi * 4.0))
    with pytest.raises(ValueError, match="not above the hysteresis"):
        zn.relay_ultimate(0.1, 2.0, 0.3, 2.0)


def test_relay_cycles_resolve_the_period_between_samples():
    # 200 Hz, a period of 18.37 samples: whole samples give 18 or 19 (3 % off each cycle);
    # crossings interpolated between samples give every cycle to 0.1 %
    rate, pu, a = 200.0, 18.37 / 200.0, 5.0
    t = np.arange(600) / rate
    rpm = 200 + a * np.sin(2 * np.pi * t / pu + 0.3) + 0.01 * np.cos(2 * np.pi * 50 * t)
    cyc = zn.relay_cycles(t, rpm, 200.0, 0.5)
    assert cyc.periods_s.size >= 30
    assert np.max(np.abs(cyc.periods_s / pu - 1)) < 1e-3, cyc.periods_s
    assert np.all(np.abs(cyc.amplitudes_rpm / a - 1) < 0.03)
    amp, period = zn.relay_fit(cyc, 6, 0.1)
    assert period == pytest.approx(pu, rel=1e-3) and amp == pytest.approx(a, rel=0.03)


def test_relay_fit_refuses_a_growing_oscillation_and_too_few_cycles():
    periods = np.array([0.8, 0.85, 0.9, 0.95, 1.0, 1.05])  # still growing: 12 % between halves
    cyc = zn.RelayCycles(periods, np.ones(6))
    with pytest.raises(ValueError, match="period drifts"):
        zn.relay_fit(cyc, 6, 0.1)
    assert zn.relay_fit(cyc, 2, 0.1) == (1.0, pytest.approx(1.025))
    with pytest.raises(ValueError, match="6 full cycles measured, 8 needed"):
        zn.relay_fit(cyc, 8, 0.1)


def test_tuner_modules_import_without_scipy():
    # scipy.signal costs ~1.7 s: host autotune and push report a bad port before paying it
    import subprocess
    import sys

    # (numba imports the bare scipy package, ~25 ms, to check its version: not these)
    code = ("import sys, host.tuning.zn, host.tuning.closedloop, host.tuning.engine, "
            "host.cli.autotune, host.cli.push; print(sorted(set(sys.modules) & {'scipy.signal', "
            "'scipy.optimize', 'scipy.stats', 'scipy.linalg'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]", out.stdout
