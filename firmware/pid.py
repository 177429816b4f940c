"""Fixed-point discrete PID speed controller: rpm error -> duty.

Parallel form C(s) = Kp + Ki/s + Kd*s/(Tf*s + 1), discretised at the control rate:

    e[k]  = r[k] - y[k]                 r is the setpoint after the slew limit
    P[k]  = Kp * e[k]
    D[k]  = a * D[k-1] - b * (y[k] - y[k-1]),   a = Tf/(Tf+dt), b = Kd/(Tf+dt)
    u[k]  = clamp(P[k] + I[k] + D[k], out_min, out_max)
    I[k+1] = clamp(I[k] + Ki*dt*e[k], out_min, out_max)   unless u is saturated
                                                          and e pushes it further

* The integral stores Ki*e*dt (output units), so changing Ki never bumps u;
  a change of Kp is made bumpless by moving the P difference into I.
* Derivative on measurement (backward Euler, low-pass Tf): no kick on setpoint steps.
* Anti-windup by clamping (conditional integration) plus an integrator clamp
  to the output range: after any saturation, u leaves the limit on the first
  step the error changes sign.
* Gain scheduling: `stage` also takes a `firmware.schedule.Schedule`; while one is in force,
  each step picks its grid entry for the slewed setpoint r[k] (or for ``sched_hold_q4`` when
  that is >= 0: a test holds the entry of its operating point) and swaps the entry's
  coefficients in, bumplessly as above, before e[k] is formed.
* Every intermediate stays inside +-2**30 (32-bit MicroPython small ints), for
  every input and every gain that `set_gains` accepts: docs/firmware.md has the
  bounds.  P and D are clamped at +-2 x full duty, where u saturates anyway.

`step` allocates nothing: it can run in a hard timer IRQ.
"""

from firmware.fixedpoint import (
    DUTY_ONE,
    GAIN_Q,
    KD_MAX,
    KI_MAX,
    KP_MAX,
    RATE_MAX_HZ,
    RATE_MIN_HZ,
    RPM_MAX_Q4,
    const,
)

_SMALL_MAX = const(0x3FFFFFFF)  # 2**30 - 1
_TERM_MAX = const(0x10000000)  # P and D clamp: 2 x DUTY_ONE
_KI_SHIFT_MAX = const(29)  # rounding term 2**28 + product 2**29 < 2**30
_INC_MAX = const(0x20000000)  # |ki_step * e| bound: 2**29, 4 x full duty per step
_POLE_Q = const(14)  # derivative pole a in q14
_POLE_MASK = const(0x3FFF)
_SP_SHIFT = const(8)  # slewed setpoint kept in rpm_q12
_SP_ROUND = const(128)
_E_MAX = const(65535)  # 2 * RPM_MAX_Q4 + 1: the |r - y| bound for clamped inputs


def period_us(rate_hz):
    """Control period in whole microseconds; ValueError unless 50..1000 Hz divides 1 s."""
    if not RATE_MIN_HZ <= rate_hz <= RATE_MAX_HZ or 1_000_000 % rate_hz:
        raise ValueError("rate_hz must be 50..1000 and divide 1000000")
    return 1_000_000 // rate_hz


def filter_tf_us(d_filter_hz):
    """Derivative low-pass time constant Tf = 1/(2*pi*fc) in us; 0 Hz means no filter."""
    if d_filter_hz < 0:
        raise ValueError("d_filter_hz must be >= 0")
    if d_filter_hz == 0:
        return 0
    return (1_591_549 + 5 * d_filter_hz) // (10 * d_filter_hz)  # 1e7/(2 pi) = 1591549.4


def coefficients(kp_q23, ki_q23, kd_q23, rate_hz, d_filter_hz):
    """The per-step integers the controller runs on, from gains in physical units.

    Returns ``(kp_q23, ki_step, ki_shift, d_pole_q14, kd_step_q23)``:
    ``ki_step / 2**(23 + ki_shift)`` is Ki*dt, with the shift chosen per gain
    so that ``ki_step * e`` stays below 2**29 for every error (relative
    resolution better than 2**-12 for any Ki); ``d_pole_q14`` is Tf/(Tf+dt) and
    ``kd_step_q23`` is Kd/(Tf+dt).  Integer arithmetic only, rounded to nearest,
    so the host's tuner gets the very numbers the board runs (whose floats are
    32-bit).  Raises ValueError for gains outside the documented ranges.
    """
    if not (0 <= kp_q23 < KP_MAX << GAIN_Q and 0 <= ki_q23 < KI_MAX << GAIN_Q
            and 0 <= kd_q23 < KD_MAX << GAIN_Q):
        raise ValueError("gains out of range: 0 <= kp < 64, 0 <= ki < 32, 0 <= kd < 1")
    dt_us = period_us(rate_hz)
    # The finest scale whose products stay in range: the largest shift <= _KI_SHIFT_MAX with
    # ki_step * _E_MAX <= _INC_MAX, else 0.  ki_step never decreases as the shift grows, so
    # the test holds for every shift up to the answer and for none above: a binary search
    # finds it in 5 tries.
    ki_dt = ki_q23 * dt_us
    ki_shift, hi = 0, _KI_SHIFT_MAX
    while ki_shift < hi:  # the answer is in [ki_shift, hi]
        mid = (ki_shift + hi + 1) >> 1
        if ((ki_dt << mid) + 500_000) // 1_000_000 * _E_MAX <= _INC_MAX:
            ki_shift = mid
        else:
            hi = mid - 1
    ki_step = ((ki_dt << ki_shift) + 500_000) // 1_000_000
    tf_us = filter_tf_us(d_filter_hz)
    den_us = tf_us + dt_us
    d_pole_q14 = ((tf_us << _POLE_Q) + den_us // 2) // den_us
    kd_step_q23 = (kd_q23 * 1_000_000 + den_us // 2) // den_us
    if kd_step_q23 > _SMALL_MAX:
        raise ValueError("kd too large for this rate and filter: kd/(Tf+dt) must be < 128")
    return kp_q23, ki_step, ki_shift, d_pole_q14, kd_step_q23


def step_coefficients(kp_q23, ki_q23, kd_q23, rate_hz, d_filter_hz):
    """Everything `Pid.step` multiplies and clamps by, for one gain set (ValueError if invalid).

    ``(kp_q23, ki_q23, kd_q23, kp, ki_step, ki_shift, ki_round, d_pole_q14, kd_step_q23,
    e_lim_p, e_lim_i, dy_lim)``: the gains as given, `coefficients`, the rounding term of the
    integral's shift, and the error and speed-change clamps that keep each product in range.
    The host's closed-loop simulation takes its integers from here.
    """
    kp, ki_step, ki_shift, pole, kd_step = coefficients(
        kp_q23, ki_q23, kd_q23, rate_hz, d_filter_hz)
    return (kp_q23, ki_q23, kd_q23, kp, ki_step, ki_shift, (1 << ki_shift) >> 1, pole, kd_step,
            _limit(kp, _TERM_MAX), _limit(ki_step, _INC_MAX), _limit(kd_step, _TERM_MAX))


def slew_step_q12(slew_rpm_per_s, rate_hz):
    """The setpoint's largest change per step in rpm_q12 (0: no limit; at least 1 if limited)."""
    if not 0 <= slew_rpm_per_s <= 100_000:
        raise ValueError("slew_rpm_per_s must be 0..100000")
    step = (slew_rpm_per_s * period_us(rate_hz) * 4096 + 500_000) // 1_000_000
    return 1 if slew_rpm_per_s and not step else step


# The step's constants, for the host's simulation (the underscored consts above are inlined
# by the MicroPython compiler and cost no RAM; these names are the same numbers, exported).
TERM_MAX_Q27 = _TERM_MAX
POLE_Q = _POLE_Q
SP_SHIFT = _SP_SHIFT
E_MAX_Q4 = _E_MAX


# Where `step_coefficients` puts what the step multiplies and clamps by: the step indexes the
# tuple in force (one attribute, one name on the board, instead of one per coefficient).
_KP = const(3)
_KI_STEP = const(4)
_KI_SHIFT = const(5)
_KI_ROUND = const(6)
_POLE = const(7)
_KD_STEP = const(8)
_E_LIM_P = const(9)
_E_LIM_I = const(10)
_DY_LIM = const(11)


def _limit(coeff, bound):
    """Largest |x| with coeff * |x| <= bound (no limit needed when coeff is 0)."""
    return bound // coeff if coeff else _E_MAX


class Pid:
    """Speed PID on rpm_q4 in, duty_q27 out.  See the module docstring."""

    def __init__(self, rate_hz=200, d_filter_hz=20, slew_rpm_per_s=0,
                 out_min_q27=0, out_max_q27=DUTY_ONE):
        self.rate_hz = rate_hz
        self.d_filter_hz = d_filter_hz
        self._c = step_coefficients(0, 0, 0, rate_hz, d_filter_hz)  # in force; checks the rates
        self.schedule = None  # the Schedule in force (its entry is self._c), None: one gain set
        self.sched_hold_q4 = -1  # >= 0: schedule by this speed instead of the slewed setpoint
        self._i_q27 = out_min_q27
        self._slew_q12 = slew_step_q12(slew_rpm_per_s, rate_hz)  # setpoint slew, rider comfort
        self.slew_rpm_per_s = slew_rpm_per_s
        self.set_output_limits(out_min_q27, out_max_q27)
        self.reset(0, out_min_q27)
        self.set_gains(0, 0, 0)
        self._apply(self._staged)

    # -- configuration: may allocate, so never from the control IRQ --

    def set_gains(self, kp_q23, ki_q23, kd_q23):
        """Stage new gains; the next `step` applies them whole and bumplessly.

        Validation and the per-step coefficients happen here (ValueError if out
        of range); the step only swaps in the finished tuple, so a control IRQ
        never sees half a gain set.
        """
        self._staged = step_coefficients(kp_q23, ki_q23, kd_q23, self.rate_hz, self.d_filter_hz)

    def stage(self, gains):
        """Stage a tuple made earlier by `step_coefficients` (a revert), or a Schedule (a table:
        `firmware/schedule.py`): one store, no allocation, so the control step may call it;
        applied by the next `step`, which clears the schedule for a tuple."""
        self._staged = gains

    def source(self):
        """What runs (or is staged for the next step): a coefficient tuple or a Schedule."""
        g = self._staged
        if g is None:
            g = self.schedule if self.schedule is not None else self._c
        return g

    def gains_q23(self):
        """The gains in force (or staged for the next step): (kp_q23, ki_q23, kd_q23); under a
        schedule, those of its entry for the present scheduling speed."""
        g = self.source()
        if not isinstance(g, tuple):
            h = self.sched_hold_q4
            g = g.pick(h if h >= 0 else (self._sp_q12 + _SP_ROUND) >> _SP_SHIFT)
        return g[0], g[1], g[2]

    def _apply(self, g):
        e = self._e_q4  # move the change of P into I, so u does not jump
        c = self._c
        lim = c[_E_LIM_P]
        old_p = c[_KP] * (lim if e > lim else -lim if e < -lim else e)
        self._c = g
        self.kp_q23, self.ki_q23, self.kd_q23 = g[0], g[1], g[2]
        lim = g[_E_LIM_P]
        i = self._i_q27 + old_p - g[_KP] * (lim if e > lim else -lim if e < -lim else e)
        self._i_q27 = self._out_max if i > self._out_max else self._out_min if (
            i < self._out_min) else i
        self._staged = None

    def set_output_limits(self, out_min_q27, out_max_q27):
        if not 0 <= out_min_q27 < out_max_q27 <= DUTY_ONE:
            raise ValueError("output limits must satisfy 0 <= min < max <= 1")
        self._out_min, self._out_max = out_min_q27, out_max_q27
        self._i_q27 = _clamp_range(self._i_q27, out_min_q27, out_max_q27)

    def reset(self, rpm_q4, duty_q27):
        """Start (or restart) from the present speed and duty without a bump."""
        rpm_q4 = _clamp(rpm_q4, RPM_MAX_Q4)
        self._sp_q12 = rpm_q4 << _SP_SHIFT
        self._rpm_prev_q4 = rpm_q4
        self._e_q4 = 0
        self._i_q27 = _clamp_range(duty_q27, self._out_min, self._out_max)
        self.p_q27 = 0
        self.i_q27 = self._i_q27
        self.d_q27 = 0
        self._d_q27 = 0
        self.saturated = 0

    # -- the control step: allocation-free, small ints only --

    def step(self, setpoint_q4, rpm_q4):
        """One control period: setpoint and measured speed (rpm_q4) -> duty_q27."""
        g = self._staged
        if g is not None:
            if isinstance(g, tuple):
                self.schedule = None
                self._apply(g)
            else:
                self.schedule = g  # its entry is swapped in below
                self._staged = None
        if rpm_q4 > RPM_MAX_Q4:
            rpm_q4 = RPM_MAX_Q4
        elif rpm_q4 < -RPM_MAX_Q4:
            rpm_q4 = -RPM_MAX_Q4
        if setpoint_q4 > RPM_MAX_Q4:
            setpoint_q4 = RPM_MAX_Q4
        elif setpoint_q4 < -RPM_MAX_Q4:
            setpoint_q4 = -RPM_MAX_Q4
        target = setpoint_q4 << _SP_SHIFT
        sp = self._sp_q12
        slew = self._slew_q12
        if slew and target - sp > slew:
            sp += slew
        elif slew and sp - target > slew:
            sp -= slew
        else:
            sp = target
        self._sp_q12 = sp
        r = (sp + _SP_ROUND) >> _SP_SHIFT
        if self.schedule is not None:
            h = self.sched_hold_q4
            g = self.schedule.pick(h if h >= 0 else r)
            if g is not self._c:
                self._apply(g)
        e = r - rpm_q4
        self._e_q4 = e

        c = self._c
        lim = c[_E_LIM_P]
        p = c[_KP] * (lim if e > lim else -lim if e < -lim else e)

        dy = rpm_q4 - self._rpm_prev_q4
        self._rpm_prev_q4 = rpm_q4
        lim = c[_DY_LIM]
        dy = lim if dy > lim else -lim if dy < -lim else dy
        d = self._d_q27
        a = c[_POLE]
        d = a * (d >> _POLE_Q) + ((a * (d & _POLE_MASK)) >> _POLE_Q) - c[_KD_STEP] * dy
        d = _TERM_MAX if d > _TERM_MAX else -_TERM_MAX if d < -_TERM_MAX else d
        self._d_q27 = d

        i = i_now = self._i_q27
        u = p + i + d
        hi = self._out_max
        lo = self._out_min
        sat = 1 if u > hi else -1 if u < lo else 0
        if not ((sat > 0 and e > 0) or (sat < 0 and e < 0)):
            lim = c[_E_LIM_I]
            ei = lim if e > lim else -lim if e < -lim else e
            i += (c[_KI_STEP] * ei + c[_KI_ROUND]) >> c[_KI_SHIFT]
            self._i_q27 = hi if i > hi else lo if i < lo else i
        self.p_q27 = p
        self.i_q27 = i_now
        self.d_q27 = d
        self.saturated = sat
        return hi if sat > 0 else lo if sat < 0 else u


def _clamp(x, bound):
    return bound if x > bound else -bound if x < -bound else x


def _clamp_range(x, lo, hi):
    return hi if x > hi else lo if x < lo else x
