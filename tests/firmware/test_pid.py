"""firmware.pid under CPython, the 64-bit unix port and the 32-bit WebAssembly port.

Plain functions and asserts only: tests/mp runs this very file in MicroPython.
"""

from firmware.fixedpoint import DUTY_ONE, RPM_MAX_Q4
from firmware.fixedpoint_host import gain_to_q23, rpm_to_q4
from firmware.pid import Pid, coefficients
from float_pid import FloatPid
from lcg import Lcg

_DUTY_LSB = 1.0 / DUTY_ONE


def _float_reference(pid):
    """FloatPid on the very coefficients `pid` runs: the difference is the arithmetic alone."""
    kp_q23, ki_q23, kd_q23 = pid.gains_q23()
    kp, ki_step, ki_shift, pole, kd_step = coefficients(
        kp_q23, ki_q23, kd_q23, pid.rate_hz, pid.d_filter_hz)
    return FloatPid(kp / 2**23, ki_step / 2 ** (23 + ki_shift), pole / 2**14, kd_step / 2**23,
                    pid._out_min / DUTY_ONE, pid._out_max / DUTY_ONE, pid._i_q27 / DUTY_ONE,
                    pid._rpm_prev_q4 / 16)


def _pid(kp=0.004, ki=0.02, kd=0.0002, rate_hz=200, d_filter_hz=20, slew=0):
    pid = Pid(rate_hz=rate_hz, d_filter_hz=d_filter_hz, slew_rpm_per_s=slew)
    pid.set_gains(gain_to_q23(kp), gain_to_q23(ki), gain_to_q23(kd))
    return pid


def _closed_loop(pid, steps, setpoint_rpm, gain_rpm=400.0, tau_s=0.4):
    """A first-order motor (rpm = gain * duty at steady state) under `pid`."""
    dt = 1.0 / pid.rate_hz
    alpha = dt / (tau_s + dt)
    rpm = 0.0
    out = []
    for _ in range(steps):
        duty_q27 = pid.step(rpm_to_q4(setpoint_rpm), rpm_to_q4(rpm))
        rpm += alpha * (gain_rpm * duty_q27 / DUTY_ONE - rpm)
        out.append(rpm)
    return out


def test_matches_float_reference_on_random_inputs():
    # Same coefficients, same inputs: the difference is the fixed-point arithmetic alone.
    for rate_hz, d_filter_hz in ((50, 10), (200, 20), (1000, 0), (1000, 100)):
        pid = _pid(kp=0.003, ki=0.05, kd=0.0001, rate_hz=rate_hz, d_filter_hz=d_filter_hz)
        ref = _float_reference(pid)
        rnd = Lcg(rate_hz)
        worst = 0.0
        y_q4 = 0
        for k in range(2000):
            r_q4 = rpm_to_q4(200 if (k // 300) % 2 else 120)
            y_q4 += rnd.below(161) - 80
            y_q4 = max(0, min(y_q4, 16 * 400))
            u = pid.step(r_q4, y_q4) / DUTY_ONE
            worst = max(worst, abs(u - ref.step(r_q4 / 16, y_q4 / 16)))
        assert worst < 2000 * 2 * _DUTY_LSB, (rate_hz, d_filter_hz, worst)


def test_coefficients_within_their_resolution_of_the_ideal():
    kp, ki, kd = 0.0123, 0.0456, 0.000789
    for rate_hz in (50, 200, 1000):
        dt = 1.0 / rate_hz
        tf = 1.0 / (2 * 3.141592653589793 * 20)
        c = coefficients(gain_to_q23(kp), gain_to_q23(ki), gain_to_q23(kd), rate_hz, 20)
        assert abs(c[0] / 2**23 - kp) <= 0.5 / 2**23
        ki_dt = c[1] / 2 ** (23 + c[2])
        assert abs(ki_dt - ki * dt) <= ki * dt * 2**-12 + 0.5 / 2**23 * dt
        assert abs(c[3] / 2**14 - tf / (tf + dt)) <= 1.0 / 2**14
        assert abs(c[4] / 2**23 - kd / (tf + dt)) <= 1.0 / 2**23 + kd / (tf + dt) * 1e-4


def test_closed_loop_step_reaches_setpoint():
    pid = _pid()
    rpm = _closed_loop(pid, 2000, 250.0)
    assert abs(rpm[-1] - 250.0) < 0.5
    assert max(rpm) < 250.0 * 1.2


def test_output_is_clamped_for_any_input():
    pid = _pid(kp=63.9, ki=31.9, kd=0.05, rate_hz=1000, d_filter_hz=0)
    pid.set_output_limits(DUTY_ONE // 10, DUTY_ONE * 9 // 10)
    rnd = Lcg(7)
    for _ in range(3000):
        u = pid.step(rnd.below(1 << 20) - (1 << 19), rnd.below(1 << 20) - (1 << 19))
        assert DUTY_ONE // 10 <= u <= DUTY_ONE * 9 // 10


def test_anti_windup_leaves_saturation_when_error_reverses():
    pid = _pid(kp=0.002, ki=0.5, kd=0.0)
    for _ in range(4000):  # 20 s stuck at 100 rpm while asking for 400: saturated high
        u = pid.step(rpm_to_q4(400), rpm_to_q4(100))
    assert u == DUTY_ONE and pid.saturated == 1
    assert pid.i_q27 <= DUTY_ONE
    u = pid.step(rpm_to_q4(90), rpm_to_q4(100))  # the first step with a negative error
    assert u < DUTY_ONE
    # and it keeps coming down: the integral had not wound up beyond the limit
    for _ in range(10):
        u_next = pid.step(rpm_to_q4(90), rpm_to_q4(100))
        assert u_next < u
        u = u_next


def test_no_integration_while_saturated_in_the_same_direction():
    pid = _pid(kp=0.01, ki=1.0, kd=0.0)
    pid.step(rpm_to_q4(400), 0)
    i_sat = pid._i_q27
    for _ in range(500):
        pid.step(rpm_to_q4(400), 0)
    assert pid._i_q27 == i_sat  # P alone saturates: the integral stays where it was


def test_gain_change_is_bumpless():
    pid = _pid(kp=0.002, ki=0.01, kd=0.0)
    for _ in range(50):
        before = pid.step(rpm_to_q4(250), rpm_to_q4(200))
    pid.set_gains(gain_to_q23(0.004), gain_to_q23(0.03), 0)
    after = pid.step(rpm_to_q4(250), rpm_to_q4(200))
    # one integration step of the old ki (ki * dt * e) separates the two outputs,
    # where doubling kp without the bumpless transfer would jump by 0.002 * 50 = 0.1
    one_step_q27 = gain_to_q23(0.01) * rpm_to_q4(50) // 200
    assert abs(after - before - one_step_q27) <= one_step_q27 // 4096 + 2


def test_no_derivative_kick_on_setpoint_step():
    pid = _pid(kp=0.0, ki=0.0, kd=0.5, d_filter_hz=0)
    pid.step(0, rpm_to_q4(100))
    pid.step(0, rpm_to_q4(100))
    pid.step(rpm_to_q4(300), rpm_to_q4(100))
    assert pid.d_q27 == 0


def test_derivative_acts_on_measurement_and_decays():
    pid = _pid(kp=0.0, ki=0.0, kd=0.01, d_filter_hz=20)
    pid.reset(rpm_to_q4(100), DUTY_ONE // 2)
    pid.step(rpm_to_q4(100), rpm_to_q4(101))
    kick = pid.d_q27
    assert kick < 0  # speed rising: D pushes the duty down
    for _ in range(100):
        pid.step(rpm_to_q4(100), rpm_to_q4(101))
    assert kick < pid.d_q27 <= 0 and abs(pid.d_q27) < abs(kick) // 100


def test_slew_limit_ramps_the_setpoint():
    pid = _pid(kp=1.0 / 1024, ki=0.0, kd=0.0, slew=100)  # 100 rpm/s at 200 Hz
    for _ in range(200):  # one second
        pid.step(rpm_to_q4(300), 0)
    ramp_rpm = pid.p_q27 / DUTY_ONE * 1024
    assert abs(ramp_rpm - 100.0) < 0.1, ramp_rpm
    for _ in range(400):
        pid.step(rpm_to_q4(300), 0)
    assert abs(pid.p_q27 / DUTY_ONE * 1024 - 300.0) < 0.1


def test_reset_starts_without_a_bump():
    pid = _pid()
    pid.reset(rpm_to_q4(180), DUTY_ONE * 45 // 100)
    assert pid.step(rpm_to_q4(180), rpm_to_q4(180)) == DUTY_ONE * 45 // 100


def test_components_add_up_to_the_output():
    pid = _pid(kp=0.003, ki=0.05, kd=0.0003)
    _closed_loop(pid, 100, 200.0)
    u = pid.step(rpm_to_q4(200), rpm_to_q4(150))
    assert u == min(DUTY_ONE, max(0, pid.p_q27 + pid.i_q27 + pid.d_q27))


def test_rejects_gains_and_rates_out_of_range():
    bad = (
        lambda: coefficients(-1, 0, 0, 200, 20),
        lambda: coefficients(64 << 23, 0, 0, 200, 20),
        lambda: coefficients(0, 32 << 23, 0, 200, 20),
        lambda: coefficients(0, 0, 1 << 23, 200, 20),
        lambda: coefficients(0, 0, gain_to_q23(0.2), 1000, 0),  # kd/dt >= 128
        lambda: Pid(rate_hz=49),
        lambda: Pid(rate_hz=1001),
        lambda: Pid(rate_hz=300),  # 3333.3 us is not a whole period
        lambda: Pid(d_filter_hz=-1),
        lambda: Pid(out_min_q27=DUTY_ONE, out_max_q27=0),
    )
    for make in bad:
        try:
            make()
        except ValueError:
            continue
        raise AssertionError("accepted an out-of-range configuration")


def test_input_clamp_keeps_the_error_bounded():
    pid = _pid(kp=0.001, ki=0.0, kd=0.0)
    pid.step(1 << 29, -(1 << 29))
    assert pid._e_q4 == 2 * RPM_MAX_Q4
