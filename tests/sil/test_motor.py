"""hil_sim.motor: physics sanity, accuracy against a fine solve_ivp reference, hall timing."""

import copy
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from hil_sim.halls import HallSensors
from hil_sim.motor import Motor, MotorParams, RoadLoad

P = MotorParams()
KE = P.ke_v_s_per_rad
PERIOD_US = 5000


def _run(motor, duty, seconds, dt_us=PERIOD_US):
    edges = []
    for _ in range(round(seconds * 1e6 / dt_us)):
        edges += motor.advance(duty, dt_us)
    return edges


def _steady_omega(duty):
    """w where the driver's voltage balances back-EMF, resistance and the friction."""
    v = (duty - P.dead_band_duty) / (1 - P.dead_band_duty) * P.v_bus_v
    return (KE * v - P.r_ohm * P.coulomb_nm) / (KE * KE + P.r_ohm * P.b_nm_s_per_rad)


def test_no_load_speed_at_full_duty_is_the_ke_value():
    m = Motor()
    _run(m, 1.0, 3.0)
    assert m.omega_rad_s == pytest.approx(_steady_omega(1.0), rel=1e-9)
    # Kv = 11 rpm/V at 36 V is 396 rpm before the friction losses
    assert 380 < m.rpm < 396
    assert m.i_a == pytest.approx((P.coulomb_nm + P.b_nm_s_per_rad * m.omega_rad_s) / KE)


def test_part_duty_steady_state_balances_viscous_and_coulomb_friction():
    m = Motor()
    _run(m, 0.5, 3.0)
    assert m.omega_rad_s == pytest.approx(_steady_omega(0.5), rel=1e-9)


def test_current_limit_holds_both_ways_and_regen_reaches_its_limit():
    m = Motor()
    currents = []
    for duty in [1.0] * 1500 + [0.0] * 100 + [1.0] * 50 + [0.1] * 100:
        m.advance(duty, 1000)
        currents.append(m.i_a)
    assert max(currents) == pytest.approx(P.i_max_a)  # it does reach the limit ...
    assert max(currents) <= P.i_max_a + 1e-9  # ... and never passes it
    # 0.1 from near full speed: the back-EMF far above the 2.9 V applied, the bridge brakes
    assert min(currents) == pytest.approx(-P.i_regen_max_a)
    assert min(currents) >= -P.i_regen_max_a - 1e-9
    # at the limit, the acceleration is the limited torque's
    m2 = Motor()
    m2.advance(1.0, 20_000)
    w1 = m2.omega_rad_s
    m2.advance(1.0, 20_000)
    accel = (m2.omega_rad_s - w1) / 0.02
    assert m2.i_a == P.i_max_a
    assert accel == pytest.approx(
        (KE * P.i_max_a - P.coulomb_nm - P.b_nm_s_per_rad * 0.5 * (w1 + m2.omega_rad_s))
        / P.j_kg_m2, rel=1e-3)


def test_non_synchronous_driver_never_reverses_the_current():
    m = Motor(MotorParams(synchronous=False))
    currents = []
    for duty in [1.0] * 200 + [0.0] * 100 + [1.0] * 50 + [0.3] * 100:
        m.advance(duty, 1000)
        currents.append(m.i_a)
    assert max(currents) == pytest.approx(P.i_max_a) and min(currents) == 0.0


def _settled_at(params, duty, seconds=2.0):
    m = Motor(params)
    _run(m, duty, seconds)
    return m


def _decel_rad_s2(m, duty, seconds=0.1):
    w0 = m.omega_rad_s
    _run(m, duty, seconds, 1000)
    return (w0 - m.omega_rad_s) / seconds


def test_lower_duty_brakes_synchronous_and_coasts_otherwise():
    """Duty 0.8 -> 0.6: the synchronous bridge drives the current negative and the wheel slows
    far faster than its friction alone would; the high-side-only driver coasts."""
    sync = _settled_at(P, 0.8)
    coast = _settled_at(MotorParams(synchronous=False), 0.8)
    friction_rad_s2 = (P.coulomb_nm + P.b_nm_s_per_rad * sync.omega_rad_s) / P.j_kg_m2
    sync.advance(0.6, 2000)
    assert sync.i_a < -1.0  # current reversed: braking, energy back to the supply
    assert _decel_rad_s2(sync, 0.6) > 5 * friction_rad_s2
    coast.advance(0.6, 2000)
    assert coast.i_a == 0.0
    assert _decel_rad_s2(coast, 0.6) == pytest.approx(friction_rad_s2, rel=0.05)


def test_regen_limit_is_a_parameter_and_holds():
    params = MotorParams(i_regen_max_a=5.0)
    m = _settled_at(params, 1.0)
    currents = []
    for _ in range(50):
        m.advance(0.1, 1000)
        currents.append(m.i_a)
    assert min(currents) == pytest.approx(-5.0) and min(currents) >= -5.0 - 1e-9
    # held at the limit the braking torque is the limit's
    w0 = m.omega_rad_s
    m.advance(0.1, 10_000)
    decel = (w0 - m.omega_rad_s) / 0.01
    w_mid = 0.5 * (w0 + m.omega_rad_s)
    assert m.i_a == -5.0
    assert decel == pytest.approx(
        (KE * 5.0 + P.coulomb_nm + P.b_nm_s_per_rad * w_mid) / P.j_kg_m2, rel=1e-3)
    with pytest.raises(ValueError, match="i_regen_max"):
        Motor(MotorParams(i_regen_max_a=0.0))


def test_duty_zero_after_braking_freewheels():
    """Bridge off with a reverse current: it returns through the diodes (v = +V_bus, against
    the back-EMF) within a few milliseconds, then the wheel coasts on its friction (no braking
    below V_bus)."""
    m = _settled_at(P, 0.9)
    m.advance(0.5, 1000)
    assert m.i_a < -5.0
    m.advance(0.0, 5000)
    assert m.i_a == 0.0
    friction_rad_s2 = (P.coulomb_nm + P.b_nm_s_per_rad * m.omega_rad_s) / P.j_kg_m2
    assert _decel_rad_s2(m, 0.0) == pytest.approx(friction_rad_s2, rel=0.05)
    assert m.i_a == 0.0


def test_bridge_off_above_the_supply_back_emf_rectifies_and_brakes():
    m = Motor()
    w_diode = P.v_bus_v / KE
    m.omega_rad_s = 1.2 * w_diode  # driven faster than the no-load speed (downhill)
    m.advance(0.0, 10_000)  # 8 electrical time constants: the current follows the speed
    assert m.i_a == pytest.approx((P.v_bus_v - KE * m.omega_rad_s) / P.r_ohm, rel=0.02)
    _run(m, 0.0, 1.0, 1000)
    assert m.omega_rad_s < w_diode and m.i_a == 0.0


def test_small_signal_gain_is_the_slope_of_the_steady_state():
    """d(rpm)/d(duty) from the parameters against the simulated steady states either side."""
    gain = Motor().small_signal_gain_rpm_per_duty()
    lo, hi = _settled_at(P, 0.38, 3.0), _settled_at(P, 0.42, 3.0)
    assert (hi.rpm - lo.rpm) / 0.04 == pytest.approx(gain, rel=1e-6)
    assert 380 < gain < 420  # about 400 rpm at full duty: a few hundred rpm per unit duty
    road = Motor(P, RoadLoad())
    w = 20.0
    assert road.small_signal_gain_rpm_per_duty(w) < gain  # drag stiffens the balance


def test_freewheel_current_decays_fast_then_speed_follows_friction():
    m = Motor()
    _run(m, 1.0, 2.0)
    m.advance(0.0, 1000)  # bridge off: the current returns to the supply within 1 ms
    assert m.i_a == 0.0
    w0, tau_s, wc = m.omega_rad_s, P.j_kg_m2 / P.b_nm_s_per_rad, P.coulomb_nm / P.b_nm_s_per_rad
    _run(m, 0.0, 5.0, 1000)
    assert m.omega_rad_s == pytest.approx((w0 + wc) * math.exp(-5.0 / tau_s) - wc, rel=1e-9)
    t_stop_s = 5.001 + tau_s * math.log((m.omega_rad_s + wc) / wc)
    _run(m, 0.0, t_stop_s - 5.001 + 0.5, 1000)
    theta = m.theta_rad
    _run(m, 0.0, 1.0)
    assert m.omega_rad_s == 0.0 and m.theta_rad == theta  # stopped by Coulomb friction


def test_dead_band_and_bad_duty():
    m = Motor()
    assert _run(m, P.dead_band_duty, 0.5) == []
    assert m.omega_rad_s == 0.0 and m.i_a == 0.0
    for bad in (-0.01, 1.01, float("nan")):
        with pytest.raises(ValueError):
            m.advance(bad, PERIOD_US)
    with pytest.raises(ValueError):
        m.advance(0.5, 5.0)


X0 = (2.0, 10.0)  # i_a, omega_rad_s: moving, so the reference needs no stiction logic


def _reference(params, load, duties, dt_s):
    """The same hybrid equations through solve_ivp at a tight tolerance: the driver's current
    bounds as a sliding mode (the derivative projected onto the constraint); with the bridge
    off, the diode current's zero crossing as a terminal event, after which i stays 0 (these
    runs stay below the supply's back-EMF, V_bus / Ke)."""
    j = params.j_kg_m2 + (load.inertia_kg_m2 if load else 0.0)
    tc = params.coulomb_nm + (load.rolling_nm if load else 0.0)
    tg, kd = (load.grade_nm, load.drag_nm_s2) if load else (0.0, 0.0)
    r, ll, b = params.r_ohm, params.l_h, params.b_nm_s_per_rad
    lo = -params.i_regen_max_a if params.synchronous else 0.0
    m = Motor(params, load)
    x = np.array([X0[0], X0[1], 0.0])
    out = []
    for duty in duties:
        v_on = m.bridge_voltage_v(duty)
        # off: the diodes apply -V_bus to a forward current, +V_bus to a reverse one
        v = v_on if v_on is not None else -np.sign(x[0]) * params.v_bus_v
        bounds = (lo, params.i_max_a) if v_on is not None else (-np.inf, np.inf)

        def rhs(_t, y, v=v, bounds=bounds, blocked=False):
            i, w, _ = y
            di = 0.0 if blocked else (v - r * i - KE * w) / ll
            if (i >= bounds[1] and di > 0) or (i <= bounds[0] and di < 0):
                di = 0.0
            dw = (KE * i - b * w - tc * np.sign(w) - tg - kd * w * abs(w)) / j
            return [di, dw, w]

        def zero_current(_t, y):
            return y[0]

        zero_current.terminal = True
        blocked = v_on is None and x[0] == 0.0
        sol = solve_ivp(lambda t, y, b=blocked: rhs(t, y, blocked=b), (0, dt_s), x,
                        method="DOP853", rtol=1e-10, atol=1e-10,
                        events=zero_current if v_on is None and not blocked else None)
        x = sol.y[:, -1]
        if sol.status == 1:  # the diodes stop conducting: i = 0 for the rest of the period
            x[0] = 0.0
            sol = solve_ivp(lambda t, y: rhs(t, y, blocked=True), (sol.t[-1], dt_s), x,
                            method="DOP853", rtol=1e-10, atol=1e-10)
            x = sol.y[:, -1]
        out.append(x.copy())
    return np.array(out)


def _model(params, load, duties, dt_us):
    m = Motor(params, load)
    m.i_a, m.omega_rad_s = X0
    out = []
    for duty in duties:
        m.advance(duty, dt_us)
        out.append([m.i_a, m.omega_rad_s, m.theta_rad])
    return np.array(out)


def test_exact_against_fine_reference_in_the_linear_region():
    duties = [0.4] * 40 + [0.55] * 40 + [0.45] * 40
    ref = _reference(P, None, duties, 5e-3)
    got = _model(P, None, duties, 5000)
    np.testing.assert_allclose(got[:, 1], ref[:, 1], rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(got[:, 2], ref[:, 2], rtol=1e-7, atol=1e-7)


@pytest.mark.parametrize("synchronous", [True, False])
def test_accurate_through_limit_freewheel_and_road_drag(synchronous):
    params = MotorParams(synchronous=synchronous)
    load = RoadLoad(grade_percent=2.0)
    duties = [1.0] * 60 + [0.0] * 30 + [0.6] * 30
    ref = _reference(params, load, duties, 5e-3)
    got = _model(params, load, duties, 5000)
    np.testing.assert_allclose(got[:, 1], ref[:, 1], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got[:, 0], ref[:, 0], rtol=1e-4, atol=1e-3)


def test_accurate_through_regen_limit_and_freewheel_from_reverse_current():
    params = MotorParams(i_regen_max_a=8.0)
    duties = [1.0] * 60 + [0.3] * 20 + [0.6] * 10 + [0.2] * 2 + [0.0] * 10 + [0.5] * 20
    ref = _reference(params, None, duties, 5e-3)
    got = _model(params, None, duties, 5000)
    assert got[:, 0].min() == pytest.approx(-8.0)  # the run does brake at the limit
    np.testing.assert_allclose(got[:, 1], ref[:, 1], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(got[:, 0], ref[:, 0], rtol=1e-4, atol=1e-4)


def test_step_size_invariance():
    coarse, fine = Motor(), Motor()
    duties = [1.0] * 60 + [0.2] * 40 + [0.0] * 20 + [0.7] * 40
    e_coarse, e_fine = [], []
    for duty in duties:
        e_coarse += coarse.advance(duty, 5000)
        for _ in range(5):
            e_fine += fine.advance(duty, 1000)
    assert fine.omega_rad_s == pytest.approx(coarse.omega_rad_s, rel=1e-10)
    assert fine.theta_rad == pytest.approx(coarse.theta_rad, rel=1e-10)
    assert e_fine == e_coarse


def test_edges_per_revolution():
    m = Motor()
    _run(m, 0.3, 0.3)
    theta0 = m.theta_rad
    edges = _run(m, 0.8, 2.0)
    revs = (m.theta_rad - theta0) / (2 * math.pi)
    assert abs(len(edges) - 6 * P.pole_pairs * revs) <= 1
    states = [s for _, s in edges]
    assert set(states) == {1, 2, 3, 4, 5, 6}
    t = [t for t, _ in edges]
    assert t == sorted(t)


def test_edge_stamps_are_the_microsecond_of_the_true_crossing():
    """Each stamp is floor(true time): the edge angle lies between the rotor's angle at
    t_us and t_us + 1, found by advancing a copy to there (exact at any step size)."""
    m = Motor(theta_e0_rad=0.3)
    m.advance(1.0, 300_000)  # mid-acceleration, then a step down
    checked = 0
    for duty in (1.0, 1.0, 1.0, 0.5, 0.5):
        before = copy.deepcopy(m)
        for t_us, state in m.advance(duty, PERIOD_US):
            probe = copy.deepcopy(before)
            if t_us > probe.t_us:
                probe.advance(duty, t_us - probe.t_us)
            assert probe.hall_state != state
            probe.advance(duty, 1)
            assert probe.hall_state == state
            checked += 1
    assert checked >= 10


def test_deterministic_for_a_seed():
    def edges(seed):
        m = Motor(halls=HallSensors(jitter_us=5.0, glitch_hz=20.0, seed=seed))
        return _run(m, 0.9, 1.0)

    assert edges(3) == edges(3)
    assert edges(3) != edges(4)


def test_road_steady_speed_matches_the_force_balance():
    load = RoadLoad()
    m = Motor(P, load)
    _run(m, 0.8, 60.0, 10_000)

    def net_torque(w):
        v = (0.8 - P.dead_band_duty) / (1 - P.dead_band_duty) * P.v_bus_v
        i = min((v - KE * w) / P.r_ohm, P.i_max_a)
        return (KE * i - P.b_nm_s_per_rad * w - P.coulomb_nm - load.rolling_nm
                - load.drag_nm_s2 * w * w)

    w_ss = brentq(net_torque, 1.0, 40.0)
    assert m.omega_rad_s == pytest.approx(w_ss, rel=1e-4)
    assert 20 < m.omega_rad_s * load.wheel_radius_m * 3.6 < 45  # km/h: an e-bike's speed


def test_road_grade_holds_or_rolls_back():
    held = Motor(P, RoadLoad(grade_percent=0.5))  # gravity below rolling + motor friction
    assert _run(held, 0.0, 2.0) == [] and held.omega_rad_s == 0.0
    steep = Motor(P, RoadLoad(grade_percent=4.0))
    edges = _run(steep, 0.0, 2.0)
    assert steep.omega_rad_s < 0 and len(edges) > 6
    # a hill start: the motor's torque breaks away forward
    _run(steep, 1.0, 4.0)
    assert steep.omega_rad_s > 0


def test_a_grade_step_is_the_same_road_from_then_on_and_the_linear_model_is_its_slope():
    # Motor.set_grade (host sim --grade-step-at): from the step on, the motor runs as one built
    # on the new grade from the same state; the bench has no road to tilt
    stepped, built = Motor(P, RoadLoad()), None
    _run(stepped, 0.6, 3.0)
    built = copy.deepcopy(stepped)
    stepped.set_grade(2.0)
    built.load = RoadLoad(grade_percent=2.0)
    built._derive(P, built.load)
    assert stepped._tg == pytest.approx(RoadLoad(grade_percent=2.0).grade_nm)
    _run(stepped, 0.6, 1.0)
    _run(built, 0.6, 1.0)
    assert stepped.omega_rad_s == built.omega_rad_s and stepped.i_a == built.i_a
    with pytest.raises(ValueError, match="road"):
        Motor(P).set_grade(1.0)
    with pytest.raises(ValueError, match="grade_percent"):
        stepped.set_grade(math.nan)
    # small_signal_tf: its DC gain is the steady slope, its poles the motor's at that speed
    w = stepped.omega_rad_s
    num, den = stepped.small_signal_tf(w)
    assert num[0] / den[-1] == pytest.approx(stepped.small_signal_gain_rpm_per_duty(w), rel=1e-12)
    bench = Motor(P)
    assert np.sort(np.roots(bench.small_signal_tf(0.0)[1])) == pytest.approx(
        np.sort(bench.eigenvalues_per_s), rel=1e-9)
