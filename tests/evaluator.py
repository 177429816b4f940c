"""An evaluator of the board's speed loop that shares no code with the tuner.

Tests judge the tuner's gains here, so nothing comes from `host.tuning.closedloop`,
`host.tuning.discrete` or `host.tuning.engine`: the plant is sampled by python-control, the
controller is written out in floating point from the equations in `firmware.pid`'s docstring, and
the margins, the peak sensitivity and the noise gain come from python-control's discrete transfer
functions.

The loop, at ``rate_hz`` (period dt), around an operating point (``op_rpm`` at the duty
``op_rpm / G(0)``):

- the speed is sampled at t = k dt, quantised to ``meas_q`` rpm, and used by the controller
  ``delay_samples`` periods later (the loop's own measurement and computation delay);
- the controller is the firmware's: P on the error, I stored as Ki dt e (so clamped to the
  duty range, and frozen while the output is saturated and the error pushes it further), D on
  the measurement through the filter Tf = 1/(2 pi d_filter_hz), backward Euler;
- its output is clamped to 0..``duty_max``, then slewed by at most ``duty_slew_per_step`` a
  period (None: no slew), and held for the period (zero-order hold);
- the plant G(s) = num/den sees that duty ``dead_time_s`` later (any dead time, not only whole
  periods: the hold is split at the fraction), plus the hill (a duty step at its input).

`evaluate` returns the step, the hill, the margins and the noise figure in one dict.
"""

from __future__ import annotations

import math
import warnings

import control as ct
import numpy as np

STEP_BAND = 0.02  # settled: |e| within 2 % of the step ...
SETTLED_TAIL = 0.1  # ... over the last 10 % of the horizon, where the offset is averaged too
HILL_BAND = 0.1  # recovered: within 10 % of the hill's peak deviation (at least meas_q)


def _sampled(num, den, dt: float, dead_time_s: float):
    """(phi, gamma0, gamma1, c, whole): x[k+1] = phi x[k] + gamma0 v[k - whole]
    + gamma1 v[k - whole - 1] for the duty v held over each period, y[k] = c x[k]."""
    sys = ct.ss(ct.tf(np.asarray(num, float), np.asarray(den, float)))
    if np.any(np.abs(sys.D) > 0):
        raise ValueError("the plant must be strictly proper (fewer zeros than poles)")
    whole = int(math.floor(dead_time_s / dt + 1e-9))
    frac = dead_time_s - whole * dt
    if frac <= 1e-12 * dt:
        d = ct.c2d(sys, dt, "zoh")
        return d.A, d.B[:, 0], np.zeros(len(d.A)), sys.C[0], whole
    late = ct.c2d(sys, dt - frac, "zoh")  # the part of the period after the duty changed
    early = ct.c2d(sys, frac, "zoh")  # the first `frac` s still hold the previous duty
    full = ct.c2d(sys, dt, "zoh")
    return full.A, late.B[:, 0], late.A @ early.B[:, 0], sys.C[0], whole


def _plant_tf(phi, g0, g1, c, whole: int, dt: float) -> ct.TransferFunction:
    """The sampled plant with its dead time, duty -> rpm, as a discrete transfer function."""
    zero = np.zeros((1, 1))
    p0 = ct.tf(ct.ss(phi, g0[:, None], c[None, :], zero, dt))
    p1 = ct.tf(ct.ss(phi, g1[:, None], c[None, :], zero, dt))
    zinv = ct.tf([1], [1, 0], dt)
    p = p0 + p1 * zinv if np.any(g1) else p0
    for _ in range(whole):
        p = p * zinv
    return p


def _pid_tf(kp, ki, kd, dt, tf_s) -> ct.TransferFunction:
    """u = -C(z) y of the firmware's controller for the measured speed (the feedback path):
    Kp + Ki dt/(z - 1) + Kd/(Tf + dt) (z - 1)/(z - Tf/(Tf + dt))."""
    a, b = tf_s / (tf_s + dt), kd / (tf_s + dt)
    c = ct.tf([kp], [1], dt) + ct.tf([ki * dt], [1, -1], dt)
    return c + ct.tf([b, -b], [1, -a], dt) if kd else c


class _Loop:
    """The nonlinear loop (limits, slew, quantiser) in time, for one gain set."""

    def __init__(self, phi, g0, g1, c, whole, *, dt, delay_samples, kp, ki, kd, tf_s, duty_max,
                 duty_slew_per_step, op_rpm, op_duty, meas_q):
        self.phi, self.g0, self.g1, self.c, self.whole = phi, g0, g1, c, whole
        self.dt, self.delay = dt, delay_samples
        self.kp, self.ki_dt, self.tf_s = kp, ki * dt, tf_s
        self.a, self.b = tf_s / (tf_s + dt), kd / (tf_s + dt)
        self.duty_max, self.slew = duty_max, duty_slew_per_step
        self.op_rpm, self.op_duty, self.meas_q = op_rpm, op_duty, meas_q

    def _quantise(self, rpm: float) -> float:
        return round(rpm / self.meas_q) * self.meas_q if self.meas_q else rpm

    def run(self, steps: int, setpoint_rpm: float, hill_duty: float) -> np.ndarray:
        """The true speed at t = k dt, k = 0 .. steps-1, from rest at the operating point, for
        a setpoint and a hill applied from t = 0."""
        phi, g0, g1, c = (a.tolist() for a in (self.phi, self.g0, self.g1, self.c))
        n = range(len(phi))
        x = [0.0] * len(phi)  # plain floats: ~5x faster than numpy on a 1..6-state plant
        lag = self.whole + 1  # duty history the plant still needs
        v_hist = [0.0] * (lag + 1)  # plant inputs (duty + hill) - op_duty, newest last
        y_op = self._quantise(self.op_rpm)
        y_hist = [y_op] * self.delay  # the measurements not yet used, oldest first
        integ, deriv, prev_y, prev_u = self.op_duty, 0.0, y_op, self.op_duty
        out = np.empty(steps)
        for k in range(steps):
            rpm = self.op_rpm + sum(c[i] * x[i] for i in n)
            out[k] = rpm
            y_hist.append(self._quantise(rpm))
            y = y_hist.pop(0)  # taken `delay` periods ago
            e = setpoint_rpm - y
            deriv = self.a * deriv - self.b * (y - prev_y)
            prev_y = y
            raw = self.kp * e + integ + deriv
            u = min(max(raw, 0.0), self.duty_max)
            if not ((raw > self.duty_max and e > 0) or (raw < 0.0 and e < 0)):
                integ = min(max(integ + self.ki_dt * e, 0.0), self.duty_max)
            if self.slew is not None:
                u = min(max(u, prev_u - self.slew), prev_u + self.slew)
            prev_u = u
            v_hist.append(u + hill_duty - self.op_duty)
            v_hist.pop(0)
            v0, v1 = v_hist[-1 - self.whole], v_hist[-2 - self.whole]
            x = [sum(phi[i][j] * x[j] for j in n) + g0[i] * v0 + g1[i] * v1 for i in n]
        return out


def evaluate(num, den, *, rate_hz: float = 200, delay_samples: int = 1,
             dead_time_s: float = 0.0, kp: float, ki: float, kd: float,
             d_filter_hz: float = 20, duty_max: float = 0.95,
             duty_slew_per_step: float | None = None, op_rpm: float = 200.0,
             step_rpm: float = 10.0, hill_duty: float = -0.05, meas_q: float = 1 / 16,
             noise_rpm: float = 0.5, horizon_s: float = 10.0,
             op_duty: float | None = None) -> dict:
    """Score gains (duty/rpm, duty/(rpm s), duty s/rpm) on G(s) = num/den (rpm per duty, s).

    Returns
    -------
    dict
        ``step_itae``: sum over the horizon of t |e|/r dt for a setpoint step of ``step_rpm``
        from the operating point, on the true speed (s^2); ``hill_iae`` (rpm s),
        ``hill_max_dev_rpm`` and ``hill_recovery_s`` (back within 10 % of the peak deviation
        for good; inf if not by the horizon) for ``hill_duty`` added at the plant input;
        ``ms`` (peak of |1/(1 + L)| on the unit circle, inf if the linear loop is unstable),
        ``gm_db``, ``pm_deg`` (python-control's `stability_margins` of L; inf when there is no
        crossover); ``duty_noise_std``: the duty's standard deviation from white measurement
        noise of ``noise_rpm`` rpm per sample through C z^-delay/(1 + L) (inf if unstable);
        ``settled``: the step within 2 % over the horizon's last 10 %; ``offset``: the mean
        |e|/r there (fraction); ``settling_s``: the last time outside 2 %; ``stable``.
    op_duty : float, optional
        The operating point's duty; default ``op_rpm / G(0)`` (needed for a pole at 0).
    """
    dt = 1.0 / rate_hz
    if not (delay_samples >= 0 and dead_time_s >= 0 and horizon_s > 0 and step_rpm != 0):
        raise ValueError("need delay_samples >= 0, dead_time_s >= 0, horizon_s > 0, step != 0")
    num, den = np.atleast_1d(np.asarray(num, float)), np.atleast_1d(np.asarray(den, float))
    if op_duty is None:
        if den[-1] == 0:
            raise ValueError("a pole at the origin: give op_duty")
        op_duty = op_rpm * den[-1] / num[-1]
    if not 0.0 < op_duty < duty_max:
        raise ValueError(f"operating point duty {op_duty:g} is outside 0..{duty_max:g}")
    tf_s = 1.0 / (2 * math.pi * d_filter_hz) if d_filter_hz else 0.0
    sampled = _sampled(num, den, dt, dead_time_s)

    plant = _plant_tf(*sampled, dt)
    delay = ct.tf([1], [1] + [0] * delay_samples, dt)
    cfb = _pid_tf(kp, ki, kd, dt, tf_s)
    loop = cfb * delay * plant
    char = np.polyadd(np.asarray(loop.den[0][0]), np.asarray(loop.num[0][0]))
    stable = bool(np.all(np.abs(np.roots(char)) < 1.0))
    omega = np.linspace(1e-4, math.pi, 20_000) / dt
    resp = ct.frequency_response(loop, omega)
    l_jw = np.asarray(resp.complex).ravel()
    ms = float(np.max(1.0 / np.abs(1.0 + l_jw))) if stable else math.inf
    with warnings.catch_warnings():  # its fallback to the frequency response is fine here
        warnings.simplefilter("ignore")
        gm, pm = ct.stability_margins(loop)[:2]
    at_nyquist = complex(loop(-1.0))  # a phase crossover at z = -1 itself, which
    if at_nyquist.real < 0 and abs(at_nyquist.imag) <= 1e-12 * abs(at_nyquist):  # it misses
        gm = min(gm, -1.0 / at_nyquist.real)
    gm_db = 20 * math.log10(gm) if np.isfinite(gm) and gm > 0 else math.inf
    pm_deg = float(pm) if np.isfinite(pm) else math.inf
    noise_std = math.inf
    if stable:
        noise = ct.ss(ct.feedback(cfb * delay, plant))  # n -> u: C z^-d / (1 + L)
        with warnings.catch_warnings():  # scipy's rcond warning near z = 1; the result is
            warnings.simplefilter("ignore")  # checked against the impulse response's sum
            gram = ct.dlyap(noise.A, noise.B @ noise.B.T)
        var = noise.C @ gram @ noise.C.T + noise.D @ noise.D.T
        noise_std = float(noise_rpm * math.sqrt(max(float(var[0, 0]), 0.0)))

    sim = _Loop(*sampled, dt=dt, delay_samples=delay_samples, kp=kp, ki=ki, kd=kd, tf_s=tf_s,
                duty_max=duty_max, duty_slew_per_step=duty_slew_per_step, op_rpm=op_rpm,
                op_duty=op_duty, meas_q=meas_q)
    steps = int(round(horizon_s * rate_hz))
    t = np.arange(steps) * dt
    err = (op_rpm + step_rpm - sim.run(steps, op_rpm + step_rpm, 0.0)) / step_rpm
    tail = slice(steps - max(1, int(round(SETTLED_TAIL * steps))), steps)
    outside = np.nonzero(np.abs(err) > STEP_BAND)[0]
    dev = sim.run(steps, op_rpm, hill_duty) - op_rpm
    peak = float(np.max(np.abs(dev)))
    away = np.nonzero(np.abs(dev) > max(HILL_BAND * peak, meas_q))[0]
    return {
        "step_itae": float(np.sum(t * np.abs(err)) * dt),
        "hill_iae": float(np.sum(np.abs(dev)) * dt),
        "hill_max_dev_rpm": peak,
        "hill_recovery_s": (0.0 if not len(away) else
                            math.inf if away[-1] == steps - 1 else float((away[-1] + 1) * dt)),
        "ms": ms, "gm_db": gm_db, "pm_deg": pm_deg, "duty_noise_std": noise_std,
        "settled": bool(np.all(np.abs(err[tail]) <= STEP_BAND)),
        "offset": float(abs(np.mean(err[tail]))),
        "settling_s": 0.0 if not len(outside) else float((outside[-1] + 1) * dt),
        "stable": stable,
    }
