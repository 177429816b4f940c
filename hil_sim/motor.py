"""Physical model of a 36 V, 350 W hall-sensor direct-drive hub motor, its driver and its load.

The 6-step (trapezoidal) drive seen from the DC side: two phases conduct in series, so the
model is a DC motor with the line-to-line values (R = 2 R_phase, L = 2 L_phase, Ke the
line-to-line back-EMF constant that Kv, "rpm per battery volt", measures; Kt = Ke in SI):

    L di/dt = v - R i - Ke w                 (w: mechanical speed, rad/s)
    J dw/dt = Kt i - B w - T_load(w)
    T_load  = (T_coulomb + T_rolling) sgn(w) + T_grade + k_drag w |w|

The driver averages the PWM (15.6 kHz, far above the 1/(2 pi L/R) = 130 Hz electrical pole):
v = duty_eff V_bus while the bridge is enabled (duty above its dead band).  By default it is
synchronous (complementary PWM, as current e-bike controllers are): the current may reverse, the
bridge then brakes and returns energy to the battery, and a cycle-by-cycle limit holds
-i_regen_max_a <= i <= i_max_a.  ``MotorParams(synchronous=False)`` is a driver that switches
the high side only: the low side's body diodes carry the freewheel current, so i >= 0 (no
braking: the wheel coasts whenever the back-EMF exceeds the applied voltage).
With the bridge off (duty in the dead band) only the body diodes conduct: a forward current
decays into the supply (v = -V_bus), a reverse one with v = +V_bus, and i = 0 while
|Ke w| < V_bus -- no braking below a back-EMF of V_bus, rectified braking above it (either
driver, the diodes are always there).  Coulomb friction sticks the wheel at w = 0 while the net
drive torque is below it.

Integration is exact: between events the linear part is solved in modal form (two real
eigenvalues; `expsum.ExpSum`), events (current at a limit or through zero in the diodes, a
bound releasing, w = 0, breakaway) are located to 1e-10 s and the mode switched there.  Only
the aerodynamic drag is approximated: it is held constant over each substep at the substep's
mean speed.  docs/emulator.md has the parameter sources and the measured accuracy.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from hil_sim.expsum import ExpSum
from hil_sim.halls import TWO_PI, HallSensors

RPM_PER_RAD_S = 60.0 / TWO_PI
_I_DET_A = 1e-9  # events trigger this far past a current bound ...
_W_DET_RAD_S = 1e-9  # ... or past a speed bound, so that the mode switch is unambiguous
_I_TOL_A = 1e-7  # a state this close to a bound is on it
_W_TOL_RAD_S = 1e-7
_T_END_TOL_S = 1e-12
_MAX_SEGMENTS = 10_000  # per advance(); more means the mode logic chatters (a bug)

# Electrical modes: i free between its bounds, held at the upper or the lower bound, or 0 with
# the bridge's diodes blocking both ways.
FREE, HIGH, LOW, ZERO = 0, 1, 2, 3
_INF = math.inf


@dataclass(frozen=True)
class MotorParams:
    """The motor and driver; docs/emulator.md gives the source of each value.

    Resistance and inductance are line-to-line (two phases in series), as the 6-step drive
    sees them.  ``ke_v_s_per_rad`` is also the torque constant in N m/A.  ``synchronous``:
    complementary PWM (the bridge drives the current both ways, braking down to
    ``-i_regen_max_a``); False: high side only, the current cannot reverse while enabled.
    """

    v_bus_v: float = 36.0
    r_ohm: float = 0.50
    l_h: float = 0.60e-3
    ke_v_s_per_rad: float = 60.0 / (TWO_PI * 11.0)  # Kv = 11 rpm/V
    pole_pairs: int = 23
    i_max_a: float = 20.0
    i_regen_max_a: float = 20.0
    synchronous: bool = True
    dead_band_duty: float = 0.02
    j_kg_m2: float = 0.20
    b_nm_s_per_rad: float = 0.011
    coulomb_nm: float = 0.15

    def __post_init__(self):
        _check(self, positive=("v_bus_v", "r_ohm", "l_h", "ke_v_s_per_rad", "i_max_a",
                               "j_kg_m2"),
               at_least_zero=("i_regen_max_a", "b_nm_s_per_rad", "coulomb_nm"))
        if not 0.0 <= self.dead_band_duty < 1.0:
            raise ValueError(f"dead_band_duty must be in [0, 1), not {self.dead_band_duty!r}")
        check_pole_pairs(self.pole_pairs)

    @property
    def kt_nm_per_a(self):
        return self.ke_v_s_per_rad


@dataclass(frozen=True)
class RoadLoad:
    """Rider and bike on a road, reflected to the wheel axle."""

    mass_kg: float = 100.0
    wheel_radius_m: float = 0.33
    crr: float = 0.008
    cda_m2: float = 0.5
    air_density_kg_m3: float = 1.2
    grade_percent: float = 0.0
    gravity_m_s2: float = 9.81

    def __post_init__(self):
        _check(self, positive=("mass_kg", "wheel_radius_m", "gravity_m_s2"),
               at_least_zero=("crr", "cda_m2", "air_density_kg_m3"), finite=("grade_percent",))

    @property
    def _angle_rad(self):
        return math.atan(self.grade_percent / 100.0)

    @property
    def inertia_kg_m2(self):
        return self.mass_kg * self.wheel_radius_m ** 2

    @property
    def grade_nm(self):
        """Torque of gravity along the slope (N m, positive uphill: it resists forward)."""
        return self.mass_kg * self.gravity_m_s2 * math.sin(self._angle_rad) * self.wheel_radius_m

    @property
    def rolling_nm(self):
        """Rolling resistance torque magnitude (N m), a Coulomb-like friction."""
        normal_n = self.mass_kg * self.gravity_m_s2 * math.cos(self._angle_rad)
        return self.crr * normal_n * self.wheel_radius_m

    @property
    def drag_nm_s2(self):
        """k in T_drag = k w |w| (N m s^2 / rad^2), still air."""
        return 0.5 * self.air_density_kg_m3 * self.cda_m2 * self.wheel_radius_m ** 3


class Motor:
    """The motor, driver and load, advanced one control period at a time.

    Parameters
    ----------
    params : MotorParams
    load : RoadLoad or None
        None is the bench (wheel lifted): the motor's own friction only.
    halls : HallSensors or None
        None gives healthy sensors.
    theta_e0_rad : float
        Initial electrical angle of the rotor (rad).
    max_substep_us : int
        Longest substep (us); only the drag approximation depends on it.
    """

    def __init__(self, params=None, load=None, halls=None, theta_e0_rad=0.0,
                 max_substep_us=5000):
        self.params = p = params or MotorParams()
        self.load = load
        self.halls = halls or HallSensors()
        self._derive(p, load)
        self._max_sub_s = max_substep_us * 1e-6
        self.i_a = 0.0
        self.omega_rad_s = 0.0
        self.theta_rad = 0.0
        self.theta_e_rad = theta_e0_rad % TWO_PI
        self.t_us = 0
        self.halls.start(self.theta_e_rad)

    def _derive(self, p, load):
        if min(p.r_ohm, p.l_h, p.ke_v_s_per_rad, p.j_kg_m2, p.b_nm_s_per_rad, p.i_max_a,
               p.i_regen_max_a) <= 0:
            raise ValueError("R, L, Ke, J, B, i_max and i_regen_max must be > 0")
        if p.coulomb_nm < 0 or not 0 <= p.dead_band_duty < 1:
            raise ValueError("coulomb_nm must be >= 0 and dead_band_duty in [0, 1)")
        self._j = p.j_kg_m2 + (load.inertia_kg_m2 if load else 0.0)
        self._tc = p.coulomb_nm + (load.rolling_nm if load else 0.0)
        self._tg = load.grade_nm if load else 0.0
        self._kd = load.drag_nm_s2 if load else 0.0
        r_l, b_j = p.r_ohm / p.l_h, p.b_nm_s_per_rad / self._j
        disc = (r_l - b_j) ** 2 - 4.0 * p.ke_v_s_per_rad * p.kt_nm_per_a / (p.l_h * self._j)
        if disc <= 0:
            raise ValueError("underdamped electromechanical poles: this model needs real ones")
        root = math.sqrt(disc)
        self._lams = (0.5 * (-(r_l + b_j) + root), 0.5 * (-(r_l + b_j) - root))

    def set_grade(self, grade_percent):
        """The road tilts to ``grade_percent`` from now on (a hill's foot): gravity's torque
        m g sin(atan(G/100)) r and the rolling resistance (cos) change at once, the state not.
        ValueError on the bench (no road) or for a grade that is not a finite number."""
        if self.load is None:
            raise ValueError("the bench has no road: a grade needs the road plant")
        self.load = dataclasses.replace(self.load, grade_percent=grade_percent)
        self._derive(self.params, self.load)

    # -- observables ---------------------------------------------------------------------

    @property
    def pole_pairs(self):
        return self.params.pole_pairs

    @property
    def rpm(self):
        """True mechanical speed (rpm)."""
        return self.omega_rad_s * RPM_PER_RAD_S

    @property
    def hall_state(self):
        return self.halls.state

    @property
    def eigenvalues_per_s(self):
        """The two real poles of the linear motor (1/s): mechanical (slow), electrical (fast)."""
        return self._lams

    def small_signal_gain_rpm_per_duty(self, omega_rad_s=None):
        """d(rpm)/d(duty) of the steady state at ``omega_rad_s`` (default: the present speed).

        From the steady balance v = R i + Ke w, Kt i = B w + T_load(w): dw/dv = Kt / (Ke Kt +
        R (B + 2 k_drag |w|)), and dv/d(duty) = V_bus / (1 - dead band).  It is the DC gain an
        identification should find around a moving, unlimited operating point of the
        synchronous driver; the non-synchronous one has it only for rising duty.
        """
        p = self.params
        w = self.omega_rad_s if omega_rad_s is None else omega_rad_s
        slope_nm_s = p.b_nm_s_per_rad + 2.0 * self._kd * abs(w)
        dw_dv = p.kt_nm_per_a / (p.ke_v_s_per_rad * p.kt_nm_per_a + p.r_ohm * slope_nm_s)
        return dw_dv * p.v_bus_v / (1.0 - p.dead_band_duty) * RPM_PER_RAD_S

    def small_signal_tf(self, omega_rad_s):
        """(num, den): the duty -> rpm transfer function of the motor linearised at steady
        ``omega_rad_s``, both poles (electrical and mechanical), away from every limit:
        (V_bus / (1 - dead band)) Kt / ((L s + R)(J s + B + 2 k_drag |w|) + Ke Kt) in rpm.
        Its DC gain is `small_signal_gain_rpm_per_duty`; den is monic."""
        p = self.params
        slope_nm_s = p.b_nm_s_per_rad + 2.0 * self._kd * abs(omega_rad_s)
        lead = p.l_h * self._j
        den = (1.0, (p.l_h * slope_nm_s + p.r_ohm * self._j) / lead,
               (p.r_ohm * slope_nm_s + p.ke_v_s_per_rad * p.kt_nm_per_a) / lead)
        gain = p.v_bus_v / (1.0 - p.dead_band_duty) * p.kt_nm_per_a * RPM_PER_RAD_S / lead
        return (gain,), den

    def bridge_voltage_v(self, duty):
        """Average voltage the enabled bridge applies at ``duty`` (V); None: bridge off."""
        p = self.params
        if not 0.0 <= duty <= 1.0:  # also refuses NaN
            raise ValueError(f"duty must be in [0, 1], got {duty!r}")
        if duty <= p.dead_band_duty:
            return None
        return (duty - p.dead_band_duty) / (1.0 - p.dead_band_duty) * p.v_bus_v

    # -- stepping ------------------------------------------------------------------------

    def advance(self, duty, dt_us):
        """Hold ``duty`` for ``dt_us`` microseconds; return the hall edges in the period.

        Returns
        -------
        list of (int, int)
            (t_us, state): integer-microsecond stamps in (t_us_before, t_us_before + dt_us].
        """
        if not isinstance(dt_us, int) or dt_us <= 0:
            raise ValueError("dt_us must be a positive integer")
        v_on = self.bridge_voltage_v(duty)
        h_total_s = dt_us * 1e-6
        t_s = 0.0
        edges = []
        for _ in range(_MAX_SEGMENTS):
            if h_total_s - t_s <= _T_END_TOL_S:
                break
            t_s += self._segment(v_on, t_s, min(h_total_s - t_s, self._max_sub_s), edges)
        else:
            raise RuntimeError("motor: too many mode switches in one period")
        t0_us = self.t_us
        self.t_us += dt_us
        return self.halls.observe(edges, t0_us, dt_us)

    def _segment(self, v_on, t_s, h_s, edges):
        """Advance up to h_s to the first event; append true edges; return the time taken."""
        circuit = self._circuit(v_on)
        elec, s = self._settle(circuit)
        if elec == FREE and s != 0 and self._kd == 0.0 and self._free_run(circuit, s, t_s, h_s,
                                                                           edges):
            return h_s
        i_fun, w_fun, events = self._trajectory(circuit, elec, s, h_s)
        i_ends = (i_fun.at_slope(0.0), i_fun.at_slope(h_s))
        w_ends = (w_fun.at_slope(0.0), w_fun.at_slope(h_s))
        t_run = h_s
        for on_current, level, rising in events:
            fun, ends = (i_fun, i_ends) if on_current else (w_fun, w_ends)
            t_ev = fun.crossing(level, rising, 0.0, h_s, ends)
            if t_ev is not None and t_ev < t_run:
                t_run = t_ev
        theta_fun = w_fun.integral()
        dtheta = theta_fun.at(t_run)
        if dtheta != 0.0:
            self.halls.segment_edges(self.theta_e_rad, self.params.pole_pairs, theta_fun,
                                     dtheta, t_s, t_run, edges)
        if t_run == h_s:
            self.i_a, self.omega_rad_s = i_ends[1][0], w_ends[1][0]
        else:
            self.i_a, self.omega_rad_s = i_fun.at(t_run), w_fun.at(t_run)
        self.theta_rad += dtheta
        self.theta_e_rad = (self.theta_e_rad + self.params.pole_pairs * dtheta) % TWO_PI
        return t_run

    def _circuit(self, v_on):
        """(v, i_lo, i_hi, blocked): the voltage across the motor and the bounds on i, for the
        bridge state (``v_on``, None when off) and the present current and speed.  ``blocked``:
        i = 0 and no diode conducts; v is then the voltage forward conduction would see."""
        p = self.params
        if v_on is not None and p.synchronous:  # complementary PWM drives and brakes
            return v_on, -p.i_regen_max_a, p.i_max_a, False
        # diodes (and the high side, if on): forward current at v_fwd, reverse current only
        # through the upper diodes into the supply (v = +V_bus), none in between
        v_fwd, hi = (-p.v_bus_v, _INF) if v_on is None else (v_on, p.i_max_a)
        i, emf = self.i_a, p.ke_v_s_per_rad * self.omega_rad_s
        if i > _I_TOL_A or (i >= -_I_TOL_A and v_fwd > emf):
            return v_fwd, 0.0, hi, False
        if i < -_I_TOL_A or emf > p.v_bus_v:
            return p.v_bus_v, -_INF, 0.0, False
        return v_fwd, 0.0, 0.0, True

    def _free_run(self, circuit, s, t_s, h_s, edges):
        """The common case, fused: current free, wheel moving, no drag.  Shares the two
        exponentials among current, speed and angle, and proves no event can occur (each
        signal has at most one extremum: without one inside, its range is its end values).
        Returns False, having changed nothing, when an event is possible."""
        p = self.params
        v, lo, hi, _ = circuit
        ke, r, b, j = p.ke_v_s_per_rad, p.r_ohm, p.b_nm_s_per_rad, self._j
        l1, l2 = self._lams
        i0, w0 = self.i_a, self.omega_rad_s
        t_load = s * self._tc + self._tg
        den = ke * ke + r * b
        i_ss, w_ss = (b * v + ke * t_load) / den, (ke * v - r * t_load) / den
        di0 = (v - r * i0 - ke * w0) / p.l_h
        dw0 = (ke * i0 - b * w0 - t_load) / j
        a1 = (di0 - l2 * (i0 - i_ss)) / (l1 - l2)
        a2 = i0 - i_ss - a1
        b1 = (dw0 - l2 * (w0 - w_ss)) / (l1 - l2)
        b2 = w0 - w_ss - b1
        e1, e2 = math.exp(l1 * h_s), math.exp(l2 * h_s)
        i_lo, i_hi = _range(i_ss, a1, e1, a2, e2)
        w_lo, w_hi = _range(w_ss, b1, e1, b2, e2)
        if i_hi >= hi or i_lo <= lo or (w_lo <= 0.0 if s > 0 else w_hi >= 0.0):
            return False
        i1, w1 = i_ss + a1 * e1 + a2 * e2, w_ss + b1 * e1 + b2 * e2
        dtheta = w_ss * h_s + b1 * (e1 - 1.0) / l1 + b2 * (e2 - 1.0) / l2
        pp = p.pole_pairs
        crossings = self.halls.crossings(self.theta_e_rad, self.theta_e_rad + pp * dtheta)
        if crossings:
            theta_fun = ExpSum(-(b1 / l1 + b2 / l2), w_ss, (b1 / l1, b2 / l2), self._lams)
            self.halls.segment_edges(self.theta_e_rad, pp, theta_fun, dtheta, t_s, h_s, edges,
                                     crossings)
        self.i_a, self.omega_rad_s = i1, w1
        self.theta_rad += dtheta
        self.theta_e_rad = (self.theta_e_rad + pp * dtheta) % TWO_PI
        return True

    def _settle(self, circuit):
        """Put the state exactly on any bound it reached; return (electrical mode, direction)."""
        p = self.params
        v, lo, hi, blocked = circuit
        ke, r, i, w = p.ke_v_s_per_rad, p.r_ohm, self.i_a, self.omega_rad_s
        if abs(w) <= _W_TOL_RAD_S:
            w = 0.0
        if blocked:
            i, elec = 0.0, ZERO
        elif i >= hi - _I_TOL_A and v - r * hi - ke * w >= 0.0:
            i, elec = hi, HIGH
        elif i <= lo + _I_TOL_A and v - r * lo - ke * w <= 0.0:
            i, elec = lo, LOW
        else:
            i, elec = min(max(i, lo), hi), FREE
        if w != 0.0:
            s = 1 if w > 0.0 else -1
        else:
            net = p.kt_nm_per_a * i - self._tg
            s = 1 if net > self._tc else (-1 if net < -self._tc else 0)
        self.i_a, self.omega_rad_s = i, w
        return elec, s

    def _trajectory(self, circuit, elec, s, h_s):
        """(i(t), w(t), events) for the mode; events are (on current?, level, rising)."""
        if s == 0:
            return self._stuck(circuit, elec)
        t_load = s * self._tc + self._tg
        if self._kd == 0.0:
            return self._moving(circuit, elec, s, t_load)
        w0 = self.omega_rad_s
        w_end = self._moving(circuit, elec, s, t_load + self._kd * w0 * abs(w0))[1].at(h_s)
        w_mid = 0.5 * (w0 + w_end)
        return self._moving(circuit, elec, s, t_load + self._kd * w_mid * abs(w_mid))

    def _moving(self, circuit, elec, s, t_load):
        p = self.params
        v, lo, hi, _ = circuit
        ke, kt, r, b, j = p.ke_v_s_per_rad, p.kt_nm_per_a, p.r_ohm, p.b_nm_s_per_rad, self._j
        i0, w0 = self.i_a, self.omega_rad_s
        if elec == FREE:
            den = kt * ke + r * b
            i_ss, w_ss = (b * v + ke * t_load) / den, (kt * v - r * t_load) / den
            di0 = (v - r * i0 - ke * w0) / p.l_h
            dw0 = (kt * i0 - b * w0 - t_load) / j
            i_fun = _two_modes(i_ss, i0 - i_ss, di0, self._lams)
            w_fun = _two_modes(w_ss, w0 - w_ss, dw0, self._lams)
            events = _bound_events(lo, hi)
        else:
            w_ss = (kt * i0 - t_load) / b
            i_fun = ExpSum(i0)
            w_fun = ExpSum(w_ss, 0.0, (w0 - w_ss,), (-b / j,))
            events = self._release_events(v, elec, i0)
        events.append((False, -s * _W_DET_RAD_S, s < 0))  # w crosses zero: it stops
        return i_fun, w_fun, events

    def _release_events(self, v, elec, i_c):
        """Speeds at which a held current starts to move: the driver's voltage, less R i_c,
        no longer (HIGH) or again (LOW) exceeds the back-EMF; or a diode starts to conduct."""
        p = self.params
        ke = p.ke_v_s_per_rad
        if elec == HIGH:
            return [(False, (v - p.r_ohm * i_c) / ke + _W_DET_RAD_S, True)]
        if elec == LOW:
            return [(False, (v - p.r_ohm * i_c) / ke - _W_DET_RAD_S, False)]
        return [(False, v / ke - _W_DET_RAD_S, False),  # forward conduction
                (False, p.v_bus_v / ke + _W_DET_RAD_S, True)]  # rectified into the supply

    def _stuck(self, circuit, elec):
        p = self.params
        v, lo, hi, _ = circuit
        w_fun = ExpSum(0.0)
        if elec != FREE:
            return ExpSum(self.i_a), w_fun, []
        i_ss = v / p.r_ohm
        i_fun = ExpSum(i_ss, 0.0, (self.i_a - i_ss,), (-p.r_ohm / p.l_h,))
        kt = p.kt_nm_per_a
        return i_fun, w_fun, _bound_events(lo, hi) + [
            (True, (self._tg + self._tc) / kt + _I_DET_A, True),  # breaks away forward
            (True, (self._tg - self._tc) / kt - _I_DET_A, False),  # rolls back
        ]


def _bound_events(lo, hi):
    """The free current reaching its (finite) bounds."""
    events = []
    if hi < _INF:
        events.append((True, hi + _I_DET_A, True))
    if lo > -_INF:
        events.append((True, lo - _I_DET_A, False))
    return events


def _range(x_ss, a1, e1, a2, e2):
    """Bounds of x_ss + a1 e^(l1 t) + a2 e^(l2 t) over [0, h], with e_k = e^(l_k h) < 1."""
    t1, t2 = a1 * e1, a2 * e2
    return (x_ss + min(a1, t1) + min(a2, t2), x_ss + max(a1, t1) + max(a2, t2))


def _two_modes(x_ss, dx0, slope0, lams):
    """x(t) = x_ss + a1 e^(l1 t) + a2 e^(l2 t) with x(0) = x_ss + dx0 and x'(0) = slope0."""
    l1, l2 = lams
    a1 = (slope0 - l2 * dx0) / (l1 - l2)
    return ExpSum(x_ss, 0.0, (a1, dx0 - a1), lams)


def _check(params, positive=(), at_least_zero=(), finite=()):
    """ValueError naming the first field that is not a finite number in its range."""
    for name in (*positive, *at_least_zero, *finite):
        v = getattr(params, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{name} must be a finite number, not {v!r}")
        if name in positive and v <= 0:
            raise ValueError(f"{name} must be > 0, not {v!r}")
        if name in at_least_zero and v < 0:
            raise ValueError(f"{name} must be >= 0, not {v!r}")


def check_pole_pairs(pole_pairs):
    """ValueError unless a whole number >= 1 (the motor's and the paper plant's halls)."""
    if isinstance(pole_pairs, bool) or not isinstance(pole_pairs, int) or pole_pairs < 1:
        raise ValueError(f"pole_pairs must be a whole number >= 1, not {pole_pairs!r}")
