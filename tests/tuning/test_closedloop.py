"""The swarm simulator against firmware.pid and firmware.failsafe, step by step, and the
paper's numbers."""

import math

import control
import numpy as np
import pytest

from fakeboard import FakeBoard  # tests/firmware
from firmware.app import App
from firmware.config import Config
from firmware.fixedpoint import DUTY_ONE, RPM_MAX_Q4
from firmware.fixedpoint_host import gain_to_q23
from host import jit
from host.tuning import closedloop, discrete, engine, kernels, loopconfig, metrics, operating
from host.tuning.loopconfig import LoopConfig

PAPER_NUM = [8.86, 0.9537]
PAPER_DEN = [1.0, 1.069, 5.199, 0.5215]


def _random_plant(rng):
    k_rpm = rng.uniform(100.0, 800.0)
    tau1, tau2 = rng.uniform(0.1, 1.5), rng.uniform(0.005, 0.1)
    if rng.random() < 0.5:
        return [k_rpm], np.polymul([tau1, 1.0], [tau2, 1.0])
    zero = rng.uniform(0.05, 0.5)  # 3 poles, 1 zero like the paper's structure
    den = np.polymul(np.polymul([tau1, 1.0], [tau2, 1.0]), [0.02, 1.0])
    return [k_rpm * zero, k_rpm], den


def _random_gains(rng, n):
    kp = np.rint(rng.uniform(0, 0.05, n) * 2**23).astype(np.int64)
    ki = np.rint(10 ** rng.uniform(-3, 0.5, n) * 2**23).astype(np.int64)
    kd = np.rint(rng.uniform(0, 0.003, n) * 2**23).astype(np.int64)
    kp[0], ki[1], kd[2] = 0, 0, 0  # the zero-coefficient paths
    return kp, ki, kd


def _random_setpoints(rng, steps, n):
    levels = rng.uniform(-50, 700, size=(steps // 100 + 1, n))
    sp = np.repeat(levels, 100, axis=0)[:steps]
    return np.rint(sp * 16).astype(np.int64)


def _firmware_duties(config, kp, ki, kd, setpoint_q4, rpm_q4):
    """The board's speed mode, ``fs.output(pid.step(target, rpm), 0)``, on a replayed rpm."""
    pid = config.firmware_pid()
    pid.set_gains(int(kp), int(ki), int(kd))
    pid.reset(0, config.out_min_q27)
    fs = config.firmware_output()
    return [fs.output(pid.step(int(s), int(y)), 0)
            for s, y in zip(setpoint_q4, rpm_q4, strict=True)]


CONFIGS = [
    LoopConfig(),
    LoopConfig(rate_hz=1000, d_filter_hz=0, delay_samples=0, duty_max_pct=100,
               duty_slew_pct_per_s=20_000),
    LoopConfig(rate_hz=50, d_filter_hz=5, delay_samples=2, slew_rpm_per_s=300,
               out_min_q27=DUTY_ONE // 20, duty_max_pct=90, duty_slew_pct_per_s=150),
    LoopConfig(rate_hz=250, d_filter_hz=100, delay_samples=3, slew_rpm_per_s=2000,
               duty_slew_pct_per_s=333),
]


def test_defaults_are_the_firmwares(tmp_path):
    fw = App(FakeBoard(str(tmp_path)), Config())  # the application as the board builds it
    config = LoopConfig()
    assert (config.rate_hz, config.d_filter_hz) == (fw.pid.rate_hz, fw.pid.d_filter_hz)
    assert config.out_max_q27 == fw.fs.duty_max_q27 == fw.pid._out_max
    assert config.duty_slew_q27 == fw.fs.duty_slew_q27


@pytest.mark.parametrize("config", CONFIGS, ids=range(len(CONFIGS)))
def test_replayed_measurements_give_the_firmwares_duties(config):
    rng = np.random.default_rng(config.rate_hz + config.delay_samples)
    n, steps = 12, 600
    num, den = _random_plant(rng)
    plant = discrete.discretise(num, den, config.rate_hz)
    kp, ki, kd = _random_gains(rng, n)
    gains = loopconfig.swarm_gains(kp, ki, kd, config)
    sp = _random_setpoints(rng, steps, n)
    run = closedloop.simulate(plant, gains, sp, config)
    steps_q27 = np.diff(run.duty_q27, axis=0)
    assert np.any(run.duty_q27 == config.out_max_q27)  # saturation happened,
    assert np.any(np.abs(steps_q27) == config.duty_slew_q27)  # the slew limited,
    if config.out_min_q27 == 0:  # and a request <= 0 cut the duty at once
        assert np.any(steps_q27 < -config.duty_slew_q27)
    for j in range(n):
        want = _firmware_duties(config, kp[j], ki[j], kd[j], sp[:, j], run.rpm_q4[:, j])
        assert np.array_equal(run.duty_q27[:, j], want), j


def test_extreme_measurements_and_negative_values_replay_exactly():
    # A plant that leaves the rpm range: the measurement clamp and >>/& on negatives.
    config = LoopConfig(d_filter_hz=50)
    plant = discrete.discretise([30000.0], [0.05, 1.0], config.rate_hz)
    rng = np.random.default_rng(5)
    kp, ki, kd = _random_gains(rng, 8)
    gains = loopconfig.swarm_gains(kp, ki, kd, config)
    sp = _random_setpoints(rng, 400, 8) * 4
    run = closedloop.simulate(plant, gains, sp, config)
    assert run.rpm_q4.max() == RPM_MAX_Q4
    for j in range(8):
        want = _firmware_duties(config, kp[j], ki[j], kd[j], sp[:, j], run.rpm_q4[:, j])
        assert np.array_equal(run.duty_q27[:, j], want), j


def _scalar_loop(plant, config, gains_q23, setpoint_q4, load=None, start=None):
    """The board's loop written plainly: firmware Pid, float64 plant, quantised delayed rpm,
    ``load`` (duty per step) added before the plant, from rest or from ``start``."""
    pid = config.firmware_pid()
    pid.set_gains(*gains_q23)
    fs = config.firmware_output()
    if start is None:
        pid.reset(0, config.out_min_q27)
        x, pending = np.zeros(plant.order), [0] * config.delay_samples
    else:
        pid.reset(start.rpm_q4, start.duty_q27)
        fs.duty_q27 = start.duty_q27
        x, pending = start.x.copy(), [start.rpm_q4] * config.delay_samples
    load = np.zeros(len(setpoint_q4)) if load is None else load
    duties = []
    for s, extra in zip(setpoint_q4, load, strict=True):
        y16 = 16.0 * float(plant.c[0] @ x)
        pending.append(int(np.rint(min(max(y16, -RPM_MAX_Q4), RPM_MAX_Q4))))
        duty = fs.output(pid.step(int(s), pending.pop(0)), 0)
        duties.append(duty)
        x = plant.a @ x + plant.b[:, 0] * (duty / DUTY_ONE + extra)
    return duties


def test_full_closed_loop_matches_a_scalar_loop_with_the_firmware_pid():
    rng = np.random.default_rng(11)
    for config in CONFIGS[:3]:
        num, den = _random_plant(rng)
        plant = discrete.discretise(num, den, config.rate_hz)
        kp, ki, kd = _random_gains(rng, 4)
        sp = _random_setpoints(rng, 500, 1)[:, 0]
        run = closedloop.simulate(plant, loopconfig.swarm_gains(kp, ki, kd, config), sp,
                                  config)
        for j in range(4):
            want = _scalar_loop(plant, config, (int(kp[j]), int(ki[j]), int(kd[j])), sp)
            assert np.array_equal(run.duty_q27[:, j], want), (config, j)


def test_a_hill_at_the_plant_input_matches_a_scalar_loop_with_the_firmware_pid():
    # the load enters after the failsafe's output, before the plant: the duty the board
    # computes answers it; bit for bit as the firmware modules do it
    rng = np.random.default_rng(12)
    for config in CONFIGS[:3]:
        num, den = _random_plant(rng)
        plant = discrete.discretise(num, den, config.rate_hz)
        dc_rpm = float(np.polyval(num, 0) / np.polyval(den, 0))
        start = operating.operating_point(plant, config, 0.4 * dc_rpm)
        kp, ki, kd = _random_gains(rng, 4)
        sp = np.full(400, start.rpm_q4)
        hill = np.r_[np.zeros(10), np.full(390, -0.05)]
        run = closedloop.simulate(plant, loopconfig.swarm_gains(kp, ki, kd, config), sp,
                                  config, start=start, load_duty=hill)
        assert np.any(run.duty_q27 != start.duty_q27)  # the loop answered the hill
        for j in range(4):
            want = _scalar_loop(plant, config, (int(kp[j]), int(ki[j]), int(kd[j])), sp, hill,
                                start)
            assert np.array_equal(run.duty_q27[:, j], want), (config, j)


def _firmware_duties_from(config, gains_q23, start, setpoint_q4, rpm_q4):
    """The board after holding ``start`` for long: Pid.reset(rpm, duty), the failsafe's last
    applied duty the same, then speed mode on a replayed rpm."""
    pid = config.firmware_pid()
    pid.set_gains(*(int(g) for g in gains_q23))
    pid.reset(start.rpm_q4, start.duty_q27)
    fs = config.firmware_output()
    fs.duty_q27 = start.duty_q27
    return [fs.output(pid.step(int(s), int(y)), 0)
            for s, y in zip(setpoint_q4, rpm_q4, strict=True)]


@pytest.mark.parametrize("config", CONFIGS[:3], ids=range(3))
def test_a_start_at_an_operating_point_replays_the_firmware_exactly(config):
    rng = np.random.default_rng(70 + config.rate_hz)
    num, den = _random_plant(rng)
    plant = discrete.discretise(num, den, config.rate_hz)
    dc_rpm = float(np.polyval(num, 0) / np.polyval(den, 0))
    start = operating.operating_point(plant, config, 0.4 * dc_rpm)
    kp, ki, kd = _random_gains(rng, 6)
    sp = closedloop.step_setpoint_q4(0.5 * dc_rpm, 3, config)
    run = closedloop.simulate(plant, loopconfig.swarm_gains(kp, ki, kd, config), sp, config,
                              start=start)
    # steady at R0, not at rest (to the duty's resolution: u0 is a duty_q27)
    assert run.rpm[0] == pytest.approx(0.4 * dc_rpm, abs=dc_rpm / DUTY_ONE)
    assert np.all(run.rpm_q4[:config.delay_samples + 1] == start.rpm_q4)
    for j in range(6):
        want = _firmware_duties_from(config, (kp[j], ki[j], kd[j]), start, sp,
                                     run.rpm_q4[:, j])
        assert np.array_equal(run.duty_q27[:, j], want), j
    steady = closedloop.simulate(plant, loopconfig.swarm_gains(kp, ki, kd, config),
                                 np.full(50, start.rpm_q4), config, start=start)
    assert np.all(steady.duty_q27 == start.duty_q27)  # held: nothing moves without a step


def test_operating_point_is_the_equilibrium_of_its_duty():
    config = LoopConfig()
    plant = discrete.discretise([400.0], np.polymul([0.5, 1], [0.05, 1]), config.rate_hz)
    op = operating.operating_point(plant, config, 200.0)
    assert op.duty_q27 == round(0.5 * DUTY_ONE) and op.rpm_q4 == 200 * 16
    assert np.allclose(plant.a @ op.x + plant.b[:, 0] * 0.5, op.x)
    with pytest.raises(ValueError, match="outside the loop"):
        operating.operating_point(plant, config, 390.0)  # needs 97.5 % duty
    rest = operating.operating_point(plant, config, 0.0)
    assert rest.duty_q27 == 0 and not rest.x.any()


def test_figures_from_an_operating_point_are_of_the_change():
    # P-only on a first-order plant without delay: from steady R0 the loop moves towards
    # R1 by the fraction L/(1 + L) of the step, L = K kp (the integral holds u0).
    config = LoopConfig(delay_samples=0, d_filter_hz=0, duty_slew_pct_per_s=100 * 200)
    plant = discrete.discretise([400.0], [0.5, 1.0], config.rate_hz)
    kp_q23 = int(0.002 * 2**23)
    gains = loopconfig.swarm_gains([kp_q23], [0], [0], config)
    start = operating.operating_point(plant, config, 150.0)
    sp = closedloop.step_setpoint_q4(250, 10, config)
    run = closedloop.simulate(plant, gains, sp, config, step_rpm=250, start=start)
    loop_gain = 400 * kp_q23 / 2**23
    frac = loop_gain / (1 + loop_gain)
    assert run.rpm[-1, 0] == pytest.approx(150 + 100 * frac, abs=0.05)
    m = run.metrics
    assert m.steady_state_error[0] == pytest.approx(1 - frac, abs=2e-3)
    assert m.itae[0] == pytest.approx((1 - frac) * 10**2 / 2, rel=0.02)
    assert m.peak_duty[0] == pytest.approx(start.duty_q27 / DUTY_ONE + loop_gain / 400 * 100,
                                           abs=1e-6)
    again = metrics.step_metrics(run, 250, from_rpm=150)  # the recorded-run path agrees
    assert all(np.array_equal(getattr(m, k), getattr(again, k)) for k in m.__dataclass_fields__)
    with pytest.raises(ValueError, match="differ from its start"):
        closedloop.simulate(plant, gains, sp, config, step_rpm=150, start=start)


def test_step_metrics_of_a_known_first_order_response():
    # P-only control of a first-order plant, no delay: y -> K kp/(1 + K kp) r exactly.
    config = LoopConfig(delay_samples=0, d_filter_hz=0, duty_slew_pct_per_s=100 * 200)
    plant = discrete.discretise([400.0], [0.5, 1.0], config.rate_hz)
    kp_q23 = int(0.002 * 2**23)
    gains = loopconfig.swarm_gains([kp_q23], [0], [0], config)
    run = closedloop.simulate(plant, gains, closedloop.step_setpoint_q4(100, 10, config), config)
    m = metrics.step_metrics(run, 100.0)
    final = 400 * kp_q23 / 2**23 / (1 + 400 * kp_q23 / 2**23)
    assert m.steady_state_error[0] == pytest.approx(1 - final, abs=2e-3)
    assert m.overshoot_percent[0] == 0.0
    assert np.isinf(m.rise_time_s[0])  # never reaches 90 % of the setpoint
    assert np.isinf(m.settling_time_s[0])
    assert m.itae[0] == pytest.approx((1 - final) * 10**2 / 2, rel=0.02)
    assert m.peak_duty[0] == pytest.approx(kp_q23 / 2**23 * 100, abs=1e-6)  # kp * e at t = 0
    assert m.saturated_s[0] == 0.0


def test_margins_match_python_control_on_the_discrete_loop():
    config = LoopConfig()
    plant = discrete.discretise([400.0], np.polymul([0.5, 1], [0.05, 1]), config.rate_hz)
    q = np.array([[0.01, 0.1, 0.0002], [0.03, 0.5, 0.001], [0.002, 0.02, 0.0]]) * 2**23
    q = np.rint(q).astype(np.int64)
    gains = loopconfig.swarm_gains(q[:, 0], q[:, 1], q[:, 2], config)
    ctl = gains.controller_tf()
    ours = discrete.margins(plant, ctl, config.delay_samples)
    dt = plant.dt_s
    g = control.tf(plant.num_z, plant.den_z, dt) * control.tf([1], [1, 0], dt)
    for j in range(3):
        c = (control.tf([ctl.kp[j]], [1], dt) + control.tf([ctl.ki_dt[j]], [1, -1], dt)
             + control.tf([ctl.b[j], -ctl.b[j]], [1, -ctl.a], dt))
        gm, pm, *_ = control.stability_margins(c * g, method="frd")
        assert 20 * np.log10(gm) == pytest.approx(ours.gain_margin_db[j], abs=0.05)
        assert pm == pytest.approx(ours.phase_margin_deg[j], abs=0.2)
    assert ours.stable.all()


def test_peak_sensitivity_and_duty_noise_match_python_control():
    # Ms = max |1/(1 + L)|; the duty's noise gain is the H2 norm of C/(1 + L): the root sum of
    # squares of its impulse response (python-control's discrete feedback, not our grid)
    config = LoopConfig()
    plant = discrete.discretise([400.0], np.polymul([0.5, 1], [0.05, 1]), config.rate_hz)
    q = np.rint(np.array([[0.01, 0.1, 0.0002], [0.03, 0.5, 0.001], [0.002, 0.02, 0.0]])
                * 2**23).astype(np.int64)
    ctl = loopconfig.swarm_gains(q[:, 0], q[:, 1], q[:, 2], config).controller_tf()
    ours = discrete.margins(plant, ctl, config.delay_samples)
    noise = discrete.duty_noise_gain(plant, ctl, config.delay_samples)
    dt = plant.dt_s
    g = control.tf(plant.num_z, plant.den_z, dt) * control.tf([1], [1, 0], dt)
    w = np.linspace(1e-3, np.pi / dt * 0.9999, 20000)
    for j in range(3):
        c = (control.tf([ctl.kp[j]], [1], dt) + control.tf([ctl.ki_dt[j]], [1, -1], dt)
             + control.tf([ctl.b[j], -ctl.b[j]], [1, -ctl.a], dt))
        s = control.feedback(control.tf([1], [1], dt), c * g)
        ms = np.max(np.abs(s(np.exp(1j * w * dt))))
        assert ours.ms[j] == pytest.approx(ms, rel=2e-3)
        pulse = np.r_[1.0, np.zeros(3999)]
        _, h = control.forced_response(control.feedback(c, g), T=np.arange(4000) * dt,
                                       U=pulse)
        assert noise[j] == pytest.approx(np.sqrt(np.sum(np.square(h))), rel=1e-3)


def test_margins_on_the_shared_parts_equal_those_computed_afresh():
    # margins() keeps the candidate-independent curves and polynomials per plant (by value),
    # delay and pole; an explicit grid computes them afresh, and plain Python runs the kernel
    config = LoopConfig()
    rng = np.random.default_rng(12)
    q = np.rint(rng.uniform(0, 1, (40, 3)) * [0.05, 2.0, 0.004] * 2**23).astype(np.int64)
    ctl = loopconfig.swarm_gains(q[:, 0], q[:, 1], q[:, 2], config).controller_tf()
    for num, den in (([400.0], np.polymul([0.5, 1], [0.05, 1])), (PAPER_NUM, PAPER_DEN)):
        for delay in (0, 1, 3):
            plant = discrete.discretise(num, den, config.rate_hz)
            shared = discrete.margins(plant, ctl, delay)
            again = discrete.margins(discrete.discretise(num, den, config.rate_hz), ctl, delay)
            afresh = discrete.margins(plant, ctl, delay, discrete.frequency_grid(plant.dt_s))
            for m in (again, afresh):
                for f in ("gain_margin_db", "phase_margin_deg", "stable", "ms"):
                    assert np.array_equal(getattr(m, f), getattr(shared, f)), (delay, f)
            assert 5 < shared.stable.sum() < 40 and np.isfinite(shared.gain_margin_db).any()
    gm, pm, ms = np.empty(3), np.empty(3), np.empty(3)
    g = discrete.plant_response(plant, discrete.frequency_grid(plant.dt_s), 1)
    parts = [g, g * 0.5, g * 0.25]
    discrete._margins_kernel(*parts, ctl.kp[:3], ctl.ki_dt[:3], ctl.b[:3], gm, pm, ms)
    gm_py, pm_py, ms_py = np.empty(3), np.empty(3), np.empty(3)
    jit.plain(discrete._margins_kernel)(*parts, ctl.kp[:3], ctl.ki_dt[:3], ctl.b[:3], gm_py,
                                        pm_py, ms_py)
    assert np.array_equal(gm, gm_py) and np.array_equal(pm, pm_py)
    loop = (ctl.kp[:3, None] * parts[0] + ctl.ki_dt[:3, None] * parts[1]
            + ctl.b[:3, None] * parts[2])
    assert ms == pytest.approx(1.0 / np.min(np.abs(1.0 + loop), axis=1), rel=1e-12)
    assert np.array_equal(ms, ms_py)


def test_paper_open_loop_numbers():
    g = control.tf(PAPER_NUM, PAPER_DEN)
    info = control.step_info(g)
    assert info["RiseTime"] == pytest.approx(0.556, abs=0.005)
    assert info["SettlingTime"] == pytest.approx(9.44, abs=0.05)
    assert control.dcgain(g) == pytest.approx(1.829, abs=0.001)
    gm, pm, _, _, wgc, _ = control.stability_margins(g)
    assert np.isinf(gm)
    assert pm == pytest.approx(23.3, abs=0.05)
    assert wgc == pytest.approx(3.64, abs=0.01)


def _ideal_pid_step(kp, ki, kd, horizon_s=10.0):
    s = control.tf("s")
    loop = control.feedback((kp + ki / s + kd * s) * control.tf(PAPER_NUM, PAPER_DEN))
    t = np.linspace(0, horizon_s, 20001)
    y = control.step_response(loop, t).outputs
    return (np.max(y) - 1) * 100, np.trapezoid(t * np.abs(1 - y), t)


def test_paper_firefly_gains_lose_to_its_ziegler_nichols_gains_with_an_ideal_pid():
    os_ff, itae_ff = _ideal_pid_step(14.86, 2.41, 0.09)
    os_zn, itae_zn = _ideal_pid_step(8.61, 9.95, 1.79)
    assert os_ff == pytest.approx(74, abs=1)
    assert itae_ff == pytest.approx(1.29, abs=0.01)
    assert os_zn == pytest.approx(10.6, abs=0.3)
    assert itae_zn == pytest.approx(0.059, abs=0.002)


def test_kernel_as_plain_python_gives_the_compiled_results():
    # host.jit: one definition; numba compiles it, plain Python runs the same code.
    config = CONFIGS[2]
    rng = np.random.default_rng(3)
    plant = discrete.discretise(*_random_plant(rng), config.rate_hz)
    kp, ki, kd = _random_gains(rng, 3)
    gains = loopconfig.swarm_gains(kp, ki, kd, config)
    sp = closedloop.step_setpoint_q4(300.0, 2.0, config)
    fast = closedloop.simulate(plant, gains, sp, config, step_rpm=300.0, compiled=True)
    slow = closedloop.simulate(plant, gains, sp, config, step_rpm=300.0, compiled=False)
    assert np.array_equal(fast.duty_q27, slow.duty_q27)
    assert np.array_equal(fast.rpm, slow.rpm)
    assert fast.metrics.row(1) == slow.metrics.row(1)


def _driver_outputs(kernel, plant, gains, sp, config, step_rpm, record, start, load=None):
    n_sp = 1 if sp.ndim == 1 else sp.shape[1]
    traces = sp.shape[0] * gains.size if record else 0
    load = np.zeros(sp.shape[0]) if load is None else load
    args = closedloop._kernel_args(plant, gains, sp, n_sp, config, step_rpm, traces, start,
                                   load)
    kernel(*args)
    return args[6:10]  # rpm, rpm_q4, duty_q27 traces and the figures' table


@pytest.mark.parametrize("config", CONFIGS, ids=range(len(CONFIGS)))
def test_lockstep_driver_gives_the_reference_loops_bits(config):
    # simulate's compiled driver runs the step functions time-major; kernels.loop runs them
    # candidate by candidate (the plain-Python baseline): the same numbers, bit for bit, in every
    # output.
    rng = np.random.default_rng(40 + config.rate_hz)
    lags = [[1.0 / rng.uniform(5, 60), 1.0] for _ in range(4)]
    for order, n in ((1, 1), (2, 7), (3, 12), (4, 5)):  # the paper's order 3 has a zero
        den = np.array([1.0])
        for lag in lags[:order]:
            den = np.polymul(den, lag)
        num = np.polymul([0.05, 1.0] if order == 3 else [1.0], [rng.uniform(100, 800)])
        plant = discrete.discretise(num, den, config.rate_hz)
        dc_rpm = float(np.polyval(num, 0) / np.polyval(den, 0))
        kp, ki, kd = _random_gains(rng, max(n, 3))
        gains = loopconfig.swarm_gains(kp[:n], ki[:n], kd[:n], config)
        steps = closedloop.step_setpoint_q4(0.3 * dc_rpm, 2, config).shape[0]
        hill = np.r_[np.zeros(20), np.full(steps - 20, -0.05)]  # one value a step: the kernels
        # index it unchecked (a shorter array read past its end: garbage, different each run)
        for start_rpm, sp, step_rpm, record, load in (
                (0.0, closedloop.step_setpoint_q4(0.5 * dc_rpm, 2, config), 0.5 * dc_rpm, False,
                 None),
                (0.3 * dc_rpm, closedloop.step_setpoint_q4(0.5 * dc_rpm, 2, config),
                 0.5 * dc_rpm, True, None),
                (0.0, _random_setpoints(rng, 300, n), None, True, None),
                (0.3 * dc_rpm, closedloop.step_setpoint_q4(0.3 * dc_rpm, 2, config), None, True,
                 hill)):
            start = operating.operating_point(plant, config, start_rpm)
            want = _driver_outputs(kernels.loop, plant, gains, sp, config, step_rpm,
                                   record, start, load)
            got = _driver_outputs(kernels.lockstep, plant, gains, sp, config, step_rpm,
                                  record, start, load)
            for w, g in zip(want, got, strict=True):
                assert np.array_equal(w, g, equal_nan=True), (plant.order, n, start_rpm)
            if record:
                assert np.any(got[2] != got[2][0])  # the duty moved


def test_lockstep_driver_is_valid_python_too():
    config = CONFIGS[3]  # delay 3, slew
    plant = discrete.discretise(PAPER_NUM, PAPER_DEN, config.rate_hz)
    kp, ki, kd = _random_gains(np.random.default_rng(9), 3)
    gains = loopconfig.swarm_gains(kp, ki, kd, config)
    sp = closedloop.step_setpoint_q4(1.0, 0.4, config)
    start = operating.operating_point(plant, config, 0.0)
    want = _driver_outputs(kernels.loop, plant, gains, sp, config, 1.0, True, start)
    got = _driver_outputs(jit.plain(kernels.lockstep), plant, gains, sp, config, 1.0, True,
                          start)
    for w, g in zip(want, got, strict=True):
        assert np.array_equal(w, g, equal_nan=True)


def test_figures_measured_while_running_equal_those_of_the_recorded_run():
    config = LoopConfig()
    plant = discrete.discretise([400.0], np.polymul([0.5, 1], [0.05, 1]), config.rate_hz)
    kp, ki, kd = _random_gains(np.random.default_rng(8), 6)
    gains = loopconfig.swarm_gains(kp, ki, kd, config)
    run = closedloop.simulate(plant, gains, closedloop.step_setpoint_q4(150, 5, config), config,
                              step_rpm=150.0)
    again = metrics.step_metrics(run, 150.0)
    for j in range(6):
        assert run.metrics.row(j) == again.row(j)
    quiet = closedloop.simulate(plant, gains, closedloop.step_setpoint_q4(150, 5, config),
                                config, step_rpm=150.0, record=False)
    assert quiet.duty_q27 is None and np.array_equal(quiet.metrics.itae, run.metrics.itae)


@pytest.mark.parametrize("compiled", [True, False])
def test_a_speed_only_record_is_the_full_records_speed(compiled):
    """``record="rpm"`` (the hill's figures need only the speed) keeps the same trace, to the
    bit, on both drivers, and no measurement or duty trace."""
    config = LoopConfig()
    plant = discrete.discretise([400.0], np.polymul([0.5, 1], [0.05, 1]), config.rate_hz)
    gains = loopconfig.swarm_gains(*_random_gains(np.random.default_rng(9), 5), config)
    start = operating.operating_point(plant, config, 150.0)
    sp = closedloop.step_setpoint_q4(150, 2, config)
    full, rpm = (closedloop.simulate(plant, gains, sp, config, start=start, load_duty=-0.05,
                                     record=r, compiled=compiled) for r in (True, "rpm"))
    assert np.array_equal(full.rpm, rpm.rpm) and rpm.rpm_q4 is None and rpm.duty_q27 is None
    with pytest.raises(ValueError):
        closedloop.simulate(plant, gains, sp, config, record="duty")


def test_figures_are_of_the_speed_as_measured_in_rpm_q4():
    # A residual below half of 1/16 rpm reads as 0 on the board: it costs nothing, while one
    # that reads as 1/16 rpm off does, and simulate scores the same quantised speed.
    config = LoopConfig()
    t = np.arange(2001) / config.rate_hz

    def itae(rpm_offset):
        rpm = np.full((t.size, 1), 200.0 + rpm_offset)
        rpm[0] = 0.0
        run = metrics.LoopRun(t_s=t, rpm=rpm, rpm_q4=np.rint(rpm * 16).astype(np.int64),
                              duty_q27=np.full((t.size, 1), DUTY_ONE // 2), config=config)
        return metrics.step_metrics(run, 200.0).itae[0]

    assert itae(-0.03) == itae(0.03) == 0.0
    assert itae(-0.04) == pytest.approx(np.sum(t[1:]) / config.rate_hz / 16 / 200)
    plant = discrete.discretise([400.0], np.polymul([0.5, 1], [0.05, 1]), config.rate_hz)
    gains = loopconfig.swarm_gains(*_random_gains(np.random.default_rng(3), 4), config)
    run = closedloop.simulate(plant, gains, closedloop.step_setpoint_q4(150, 5, config), config,
                              step_rpm=150.0)
    quantised = metrics.LoopRun(t_s=run.t_s, rpm=np.rint(run.rpm * 16) / 16,
                                rpm_q4=run.rpm_q4, duty_q27=run.duty_q27, config=config)
    for j in range(4):
        assert metrics.step_metrics(quantised, 150.0).row(j) == run.metrics.row(j)


def test_stability_test_agrees_with_the_roots():
    rng = np.random.default_rng(2)
    roots = rng.uniform(0.3, 1.1, (400, 5)) * np.exp(1j * rng.uniform(0, np.pi, (400, 5)))
    polys = np.array([np.real(np.poly(np.r_[r[:2], np.conj(r[:2]), abs(r[4])])) for r in roots])
    want = np.max(np.abs(roots[:, [0, 1, 4]]), axis=1) < 1 - 1e-9
    got = np.zeros(400, dtype=bool)
    discrete._schur_cohn(polys, np.zeros(400, dtype=bool), got)
    assert np.array_equal(got, want) and 20 < want.sum() < 380
    with_one = np.array([np.convolve(p, [1.0, -1.0]) for p in polys])
    discrete._schur_cohn(with_one, np.ones(400, dtype=bool), got)
    assert np.array_equal(got, want)


def test_the_kernels_table_has_one_column_per_step_figure():
    import dataclasses

    assert kernels.METRICS == len(dataclasses.fields(metrics.StepMetrics))


def test_the_current_limit_holds_the_acceleration_and_both_drivers_agree():
    # the power stage's current limit as the tuner's loop has it: on a first order
    # K/(tau s + 1) the input is at most rpm/K + a tau/K, so the speed rises at the rate a and
    # no faster; inf is no limit (the same bits as without it); both drivers agree bit for bit
    config = LoopConfig()
    k, tau, accel = 400.0, 0.5, 50.0
    plant = discrete.discretise([k / tau], [1.0, 1.0 / tau], config.rate_hz)
    headroom = closedloop.current_headroom_duty(plant, accel)
    assert headroom == pytest.approx(accel * tau / k, rel=1e-9)
    assert closedloop.current_headroom_duty(plant, None) == math.inf
    gains = loopconfig.swarm_gains(np.array([gain_to_q23(0.05)]), np.array([gain_to_q23(0.2)]),
                                   np.array([0]), config)
    start = operating.operating_point(plant, config, 100.0)
    sp = closedloop.step_setpoint_q4(150.0, 2.0, config)
    limited = closedloop.simulate(plant, gains, sp, config, step_rpm=150.0, start=start,
                                  headroom_duty=headroom)
    free = closedloop.simulate(plant, gains, sp, config, step_rpm=150.0, start=start)
    same = closedloop.simulate(plant, gains, sp, config, step_rpm=150.0, start=start,
                               headroom_duty=math.inf)
    assert np.array_equal(free.rpm, same.rpm) and np.array_equal(free.duty_q27, same.duty_q27)
    slope = np.diff(limited.rpm[:, 0]) * config.rate_hz
    assert slope.max() <= accel * (1 + 1e-9)
    assert slope[2:100].min() > 0.97 * accel  # at the limit for the first half second
    assert limited.metrics.rise_time_s[0] > 2 * free.metrics.rise_time_s[0]
    with pytest.raises(ValueError):
        closedloop.current_headroom_duty(plant, -1.0)
    for kernel in (kernels.loop, kernels.lockstep):
        args = closedloop._kernel_args(plant, gains, sp, 1, config, 150.0, sp.shape[0], start,
                                       np.zeros(sp.shape[0]), headroom)
        kernel(*args)
        assert np.array_equal(args[6], limited.rpm[:, 0]), kernel


def _hill_numpy(rpm, hold, band, dt, measure):
    """The hill's figures as whole-array numpy, the formulas the kernel replaces."""
    rpm = np.asarray(rpm, float)
    if measure:
        rpm = np.rint(np.clip(rpm * 16.0, -RPM_MAX_Q4, RPM_MAX_Q4)) / 16.0
    dev = np.abs(rpm - hold)
    dev = dev[:, None] if dev.ndim == 1 else dev
    outside = dev > band
    last = np.where(outside.any(axis=0), dev.shape[0] - 1 - np.argmax(outside[::-1], axis=0), -1)
    recovery = np.where(last >= dev.shape[0] - 1, np.inf, (last + 1) * dt)
    return dev.sum(axis=0) * dt, dev.max(axis=0), recovery


def test_the_hill_figures_in_one_pass_equal_the_whole_array_formulas():
    # a droop and recovery per candidate, one that never recovers, one never outside the band,
    # one beyond the rpm_q4 range; the tuner's (measured from the true speed) and the board log's
    rng = np.random.default_rng(5)
    steps, n, hold, band, dt = 400, 6, 150.0, 2.0, 0.005
    t = np.arange(steps)[:, None]
    rpm = hold - rng.uniform(0.5, 8.0, n) * np.exp(-t / rng.uniform(5, 80, n)) * (t > 3)
    rpm += rng.normal(0.0, 0.05, (steps, n))
    rpm[:, 1] = hold - 5.0  # never recovers
    rpm[:, 2] = hold + 0.3  # never outside
    rpm[100:, 3] = 5000.0  # clipped at the measurement's range
    for measure in (True, False):
        for trace in (rpm, rpm[:, 0]):
            got = engine._hill_figures(trace, hold, band, dt, measure)
            want = _hill_numpy(trace, hold, band, dt, measure)
            for a, b in zip((got.iae_rpm_s, got.max_dev_rpm, got.recovery_s), want, strict=True):
                assert a == pytest.approx(b, rel=1e-12, abs=0.0), measure
    got = engine._hill_figures(rpm, hold, band, dt, True)
    assert np.isinf(got.recovery_s[1]) and got.recovery_s[2] == 0.0
    assert got.max_dev_rpm[3] == pytest.approx(RPM_MAX_Q4 / 16 - hold)
    iae, peak, last = np.zeros(n), np.zeros(n), np.full(n, -1, dtype=np.int64)
    jit.plain(engine._hill_kernel)(rpm, hold, band, True, iae, peak, last)
    assert np.array_equal(iae * dt, got.iae_rpm_s) and np.array_equal(peak, got.max_dev_rpm)


def test_the_duty_noise_kernel_equals_the_whole_array_formula():
    # the rms of |C/(1 + L)| over the noise grid, compiled and as plain Python, against numpy
    config = LoopConfig()
    rng = np.random.default_rng(8)
    q = np.rint(rng.uniform(0, 1, (30, 3)) * [0.05, 2.0, 0.004] * 2**23).astype(np.int64)
    ctl = loopconfig.swarm_gains(q[:, 0], q[:, 1], q[:, 2], config).controller_tf()
    plant = discrete.discretise([400.0], np.polymul([0.5, 1], [0.05, 1]), config.rate_hz)
    f_i, f_d, g = discrete._noise_parts(plant, 1, ctl.a)
    c = ctl.kp[:, None] + ctl.ki_dt[:, None] * f_i + ctl.b[:, None] * f_d
    want = np.sqrt(np.mean(np.abs(c / (1.0 + c * g)) ** 2, axis=1))
    got, plain = np.empty(30), np.empty(30)
    discrete._noise_kernel(f_i, f_d, g, ctl.kp, ctl.ki_dt, ctl.b, got)
    jit.plain(discrete._noise_kernel)(f_i, f_d, g, ctl.kp, ctl.ki_dt, ctl.b, plain)
    assert got == pytest.approx(want, rel=1e-12) and plain == pytest.approx(want, rel=1e-12)
    stable = discrete.closed_loop_stable(plant, ctl, 1)
    assert 0 < stable.sum() < 30
    assert np.array_equal(discrete.duty_noise_gain(plant, ctl, 1), np.where(stable, got, np.inf))
