"""SIMC and AMIGO (host.tuning.rules) against the numbers of the papers and of their formulas."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from host.tuning import rules


def _poly(*factors):
    out = np.array([1.0])
    for f in factors:
        out = np.polymul(out, f)
    return out


# Skogestad 2003, the half rule's worked example:
# g0 = (-0.3 s + 1)(0.08 s + 1) / ((2 s + 1)(s + 1)(0.4 s + 1)(0.2 s + 1)(0.05 s + 1)^3)
SKOGESTAD_NUM = _poly([-0.3, 1], [0.08, 1])
SKOGESTAD_DEN = _poly([2, 1], [1, 1], [0.4, 1], [0.2, 1], [0.05, 1], [0.05, 1], [0.05, 1])


def test_half_rule_reproduces_skogestads_example():
    first = rules.half_rule(SKOGESTAD_NUM, SKOGESTAD_DEN, order=1)
    assert_allclose([first.k, first.tau_s, first.theta_s], [1.0, 2.5, 1.47], rtol=1e-9)
    second = rules.half_rule(SKOGESTAD_NUM, SKOGESTAD_DEN, order=2)
    assert_allclose([second.tau1_s, second.tau2_s, second.theta_s], [2.0, 1.2, 0.77],
                    rtol=1e-9)


def test_simc_gains_of_skogestads_example():
    # tau_c = theta: PI Kc = 2.5 / 2.94 = 0.850, tauI = 2.5; PID Kc = 2 / 1.54 = 1.30,
    # tauI = 2, tauD = 1.2 (series); parallel kp = Kc (1 + tauD/tauI), ki = Kc/tauI, kd = Kc tauD
    pi = rules.simc_pi(rules.half_rule(SKOGESTAD_NUM, SKOGESTAD_DEN, order=1))
    assert_allclose([pi.kp, pi.kp / pi.ki, pi.kd], [0.8503, 2.5, 0.0], rtol=1e-3, atol=1e-12)
    pid = rules.simc_pid(rules.half_rule(SKOGESTAD_NUM, SKOGESTAD_DEN, order=2))
    kc = 2.0 / 1.54
    assert_allclose([pid.kp, pid.ki, pid.kd], [kc * 1.6, kc / 2.0, kc * 1.2], rtol=1e-9)


def test_simc_integral_time_is_capped_at_four_closed_loop_times():
    slow = rules.Fopdt(k=400.0, tau_s=10.0, theta_s=0.05)
    g = rules.simc_pi(slow)
    assert_allclose([g.kp, g.kp / g.ki], [10.0 / (400 * 0.1), 0.4])


@pytest.mark.parametrize("k, t, lag, want_pi, want_pid", [
    # by hand from Advanced PID Control eqs. 7.5 (PI) and 7.6 (PID): (K, Ti[, Td])
    (1.0, 1.0, 1.0, (0.25, 1.0), (0.65, 1.2 / 1.1, 0.5 / 1.3)),
    (2.0, 4.0, 0.5, (0.075 + (0.35 - 2.0 / 20.25) * 4.0, 0.175 + 104.0 / 41.75),
     ((0.2 + 0.45 * 8.0) / 2.0, 3.4 * 0.5 / 0.9, 1.0 / 4.15)),
])
def test_amigo_formulas(k, t, lag, want_pi, want_pid):
    m = rules.Fopdt(k, t, lag)
    pi, pid = rules.amigo_pi(m), rules.amigo_pid(m)
    assert_allclose([pi.kp, pi.kp / pi.ki], want_pi, rtol=1e-12)
    assert_allclose([pid.kp, pid.kp / pid.ki, pid.kd / pid.kp], want_pid, rtol=1e-12)


def test_the_half_rule_refuses_what_it_cannot_take_and_reduce_falls_back_to_a_fit():
    resonant = [400.0 * 900.0], [1.0, 6.0, 900.0]  # a lightly damped pair
    with pytest.raises(ValueError, match="real, stable poles"):
        rules.half_rule(*resonant)
    fit = rules.reduce(*resonant, dead_time_s=0.01)
    assert fit.source == "step-response fit" and fit.k == pytest.approx(400.0)
    assert fit.theta_s >= 0.01 and fit.tau_s > 0


def test_step_fit_recovers_a_first_order_plant():
    fit = rules.fit_step([400.0], [0.3, 1.0], dead_time_s=0.02)
    assert_allclose([fit.k, fit.tau_s, fit.theta_s], [400.0, 0.3, 0.02], rtol=1e-3, atol=1e-4)
    # a third order: the fit's lag and dead time span the half rule's
    m = rules.fit_step([400.0], _poly([2, 1], [0.15, 1], [0.05, 1]))
    assert 2.0 < m.tau_s < 2.2 and 0.1 < m.theta_s < 0.2


def test_baselines_include_the_loops_dead_time():
    theta = rules.loop_dead_time_s(1, 200)
    assert theta == pytest.approx(0.0075)
    names = [g.rule for g in rules.baselines([400.0], [0.3, 1.0], theta)]
    assert names == ["simc-pi", "simc-pid", "amigo-pi", "amigo-pid"]
    g = rules.baselines([400.0], [0.3, 1.0], theta)[0]
    assert g.model.theta_s == pytest.approx(theta) and g.kp == pytest.approx(0.3 / (400 * 0.015))
