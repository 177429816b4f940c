"""tests/evaluator.py against loops whose answers are known in closed form."""

import math

import control as ct
import numpy as np
import pytest

from host.identify import PAPER_DEN, PAPER_NUM
from tests.evaluator import _plant_tf, _sampled, evaluate

K, TAU, DT = 400.0, 0.5, 0.005  # first order 400/(0.5 s + 1) at 200 Hz
NUM, DEN = [K / TAU], [1.0, 1.0 / TAU]
PHI = math.exp(-DT / TAU)


def test_p_control_of_a_first_order_plant_is_the_first_order_recursion():
    kp, step, steps = 0.01, 10.0, 2000  # K kp = 4: offset 1/(1 + 4)
    r = evaluate(NUM, DEN, kp=kp, ki=0.0, kd=0.0, delay_samples=0, meas_q=0, step_rpm=step)
    gain = K * kp
    lam = PHI - (1 - PHI) * gain  # Y[k+1] = phi Y + (1 - phi) K kp (r - Y)
    k = np.arange(steps)
    e = 1 - gain / (1 + gain) * (1 - lam ** k)
    assert r["step_itae"] == pytest.approx(np.sum(k * DT * e) * DT, rel=1e-9)
    assert r["offset"] == pytest.approx(1 / (1 + gain), rel=1e-9) and not r["settled"]
    dev = K * 0.05 / (1 + gain) * (1 - lam ** k)  # the hill's droop, P only
    assert r["hill_max_dev_rpm"] == pytest.approx(dev.max(), rel=1e-9)
    assert r["hill_iae"] == pytest.approx(dev.sum() * DT, rel=1e-9)
    c = gain * (1 - PHI)  # L(z) = c/(z - phi)
    assert r["gm_db"] == pytest.approx(20 * math.log10((1 + PHI) / c), abs=1e-3)
    theta = math.acos((1 + PHI ** 2 - c ** 2) / (2 * PHI))  # |L| = 1
    assert r["pm_deg"] == pytest.approx(
        180 - math.degrees(np.angle(np.exp(1j * theta) - PHI)), abs=1e-3)
    z = np.exp(1j * np.linspace(0, math.pi, 200_001))
    assert r["ms"] == pytest.approx(np.max(np.abs(1 / (1 + c / (z - PHI)))), rel=1e-6)
    # duty noise: u = -kp (y + n), n white: sum of the squared impulse response of kp/(1 + L)
    h = np.concatenate([[kp], -kp * c * lam ** np.arange(10_000)])
    assert r["duty_noise_std"] == pytest.approx(0.5 * math.sqrt(np.sum(h ** 2)), rel=1e-6)


def test_the_hill_integral_of_a_pi_loop_is_the_duty_over_ki():
    """Integral action cancels the hill: sum(e) dt = |hill|/ki exactly; no overshoot here, so
    that is the IAE."""
    ki = 0.005
    r = evaluate(NUM, DEN, kp=0.005, ki=ki, kd=0.0, meas_q=0, horizon_s=40.0)
    assert r["hill_iae"] == pytest.approx(0.05 / ki, rel=1e-3)
    assert r["settled"] and r["offset"] < 1e-3 and r["stable"]


def test_dead_time_at_the_input_is_a_shift_of_the_same_loop():
    """4 periods of plant dead time and 1 of measurement delay is the loop of 5 periods of
    measurement delay, its true speed 4 periods later."""
    gains = dict(kp=0.002, ki=0.02, kd=0.0001)
    a = evaluate(NUM, DEN, dead_time_s=4 * DT, delay_samples=1, **gains)
    b = evaluate(NUM, DEN, dead_time_s=0.0, delay_samples=5, **gains)
    for key in ("ms", "gm_db", "pm_deg", "duty_noise_std", "hill_max_dev_rpm"):
        assert a[key] == pytest.approx(b[key], rel=1e-6), key
    assert a["hill_recovery_s"] == pytest.approx(b["hill_recovery_s"] + 4 * DT, abs=1e-9)
    assert a["settling_s"] == pytest.approx(b["settling_s"] + 4 * DT, abs=1e-9)
    c = evaluate(NUM, DEN, dead_time_s=0.0, delay_samples=1, **gains)
    assert a["pm_deg"] < c["pm_deg"] - 4 and a["ms"] > c["ms"]


@pytest.mark.parametrize("dead_time_s", [0.0, 0.0125, 0.02, 0.0337])
def test_the_sampled_plant_is_the_continuous_step_delayed(dead_time_s):
    plant = _plant_tf(*_sampled(NUM, DEN, DT, dead_time_s), DT)
    t = np.arange(400) * DT
    y = ct.step_response(plant, T=t).outputs
    shifted = np.clip(t - dead_time_s, 0, None)
    assert np.max(np.abs(y - K * (1 - np.exp(-shifted / TAU)))) < 1e-9 * K


def test_the_paper_plant_margins_match_design_md():
    """design.md: the paper's G alone has a phase margin of 23.3 deg and, continuous, no gain
    margin; at 1 kHz with no delay the sampled loop is within 0.2 deg of it."""
    op_rpm = 0.5 * PAPER_NUM[-1] / PAPER_DEN[-1]
    r = evaluate(PAPER_NUM, PAPER_DEN, rate_hz=1000, delay_samples=0, kp=1.0, ki=0.0, kd=0.0,
                 d_filter_hz=0, op_rpm=op_rpm, step_rpm=0.01, meas_q=0)
    assert r["pm_deg"] == pytest.approx(23.3, abs=0.2) and r["gm_db"] > 40
    w = np.logspace(-2, 3, 200_000)
    s_cont = 1 / (1 + ct.frequency_response(ct.tf(PAPER_NUM, PAPER_DEN), w).complex.ravel())
    assert r["ms"] == pytest.approx(np.max(np.abs(s_cont)), rel=0.01)


def test_unstable_gains_are_reported_unstable():
    r = evaluate(NUM, DEN, kp=0.5, ki=0.5, kd=0.0)
    assert not r["stable"] and r["ms"] == math.inf and r["duty_noise_std"] == math.inf
    assert r["gm_db"] < 0


def test_the_slew_limit_slows_the_step_and_the_operating_point_is_checked():
    gains = dict(kp=0.004, ki=0.02, kd=0.0)
    free = evaluate(NUM, DEN, step_rpm=100.0, **gains)
    slewed = evaluate(NUM, DEN, step_rpm=100.0, duty_slew_per_step=0.0005, **gains)
    assert slewed["step_itae"] > free["step_itae"] * 1.2
    with pytest.raises(ValueError, match="operating point duty"):
        evaluate(NUM, DEN, op_rpm=390.0, **gains)
