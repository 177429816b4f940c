"""Identification under feedback: the plant fitted through the board's own, known loop.

A log of `host excite --closed-loop` holds the setpoint r the board's generator produced, the
speed y its hall estimator measured and the duty u its PID computed from them.  u is not a
free input: it answers the measurement noise in y, so an output-error fit of y on u (the
open-loop method) is biased, and the fit gate refuses it.  The setpoint is the one signal
that is independent of the noise.  The controller is known exactly (its gains, rate, filter,
limits and slews are in the log's header, and its arithmetic is `firmware.pid`'s), so the
plant G is fitted such that the loop the board runs, G in it, driven by the logged setpoint
alone, reproduces the measured speed (the indirect method, as a closed-loop output-error
fit): consistent whatever the noise's colour, because the simulated speed depends on r only.
docs/identification.md gives the reasons over the two-stage and direct methods.

`Loop` is the controller from the log's header, `simulate` the loop, `identify` the fit (first
2/3 fit, last 1/3 validate, the dead time scanned) as an `Identification` whose model is an
`Estimate` like the open-loop fit's, so model.json and the fit gate take it unchanged.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from firmware.config import duty_limits_q27
from firmware.fixedpoint import DUTY_ONE, GAIN_Q
from firmware.pid import POLE_Q, SP_SHIFT, slew_step_q12, step_coefficients
from host import jit
from host.errors import HostError
from host.identify.fit import Estimate, Uncertainty, fit_percent
from host.identify.identification import (
    DEAD_TIME_PATIENCE,
    DEAD_TIME_STOP_POINTS,
    ESTIMATION_FRACTION,
    Identification,
)
from host.identify.output_error import _den_from_factors, _factors_from_poles
from host.identify.records import MIN_SAMPLES, Record

METHOD = "closed-loop output error through the logged controller (indirect)"
LOOP_KEYS = ("kp_q23", "ki_q23", "kd_q23", "rate_hz", "d_filter_hz", "slew_rpm_per_s",
             "duty_max_pct", "duty_slew_pct_per_s")
START_TAU_S = (0.03, 0.3, 3.0, 30.0)  # first-order starts tried, s
TOL = 1e-8  # the search's relative tolerances on the cost and the parameters
MAX_ITERATIONS = 100
FIRST_ORDER_DELAY = 2  # samples: the first-order fits' dead time (the board's ~2 samples)
FAST_POLE_OF_NYQUIST = 0.15  # extra poles start at this fraction of the Nyquist rad/s


def is_closed_loop_log(meta: Mapping[str, str]) -> bool:
    """Whether the log is a setpoint excitation (`host excite --closed-loop`)."""
    return meta.get("test") == "excite" and meta.get("target") == "setpoint"


@dataclass(frozen=True)
class Loop:
    """The board's speed loop as the log's header records it (the firmware's units)."""

    kp_q23: int
    ki_q23: int
    kd_q23: int
    rate_hz: int
    d_filter_hz: int
    slew_rpm_per_s: int
    duty_max_pct: int
    duty_slew_pct_per_s: int

    @classmethod
    def from_meta(cls, meta: Mapping[str, str]) -> Loop:
        missing = [k for k in LOOP_KEYS if k not in meta]
        if missing:
            raise HostError(f"the header lacks {', '.join(missing)}: a closed-loop log needs "
                            "the loop it ran (`host excite --closed-loop` writes it)")
        try:
            loop = cls(*(int(meta[k]) for k in LOOP_KEYS))
            loop.coefficients()
        except ValueError as exc:
            raise HostError(f"the header's loop is not one the board runs: {exc}") from None
        return loop

    def coefficients(self) -> np.ndarray:
        """[kp, ki*dt, kd/(Tf+dt), Tf/(Tf+dt), duty max, duty slew per step, setpoint slew
        rpm per step (0: none)] as floats of the very integers `firmware.pid` runs on."""
        c = step_coefficients(self.kp_q23, self.ki_q23, self.kd_q23, self.rate_hz,
                              self.d_filter_hz)
        duty_max, slew = duty_limits_q27(self.duty_max_pct, self.duty_slew_pct_per_s,
                                         self.rate_hz)
        return np.array([c[3] / 2.0**GAIN_Q, c[4] / 2.0 ** (GAIN_Q + c[5]), c[8] / 2.0**GAIN_Q,
                         c[7] / 2.0**POLE_Q, duty_max / DUTY_ONE, slew / DUTY_ONE,
                         slew_step_q12(self.slew_rpm_per_s, self.rate_hz)
                         / 2.0 ** (SP_SHIFT + 4)])


@jit.kernel
def _loop_kernel(a, b, c, delay, coefs, setpoint, y0, u0, integral0, y_out, u_out):
    """The loop, step by step as the board runs it: y = y0 + c x; the PID of `firmware.pid`
    on (setpoint, y) in floats (conditional integration, derivative on measurement, output
    clamp 0..duty max); the output stage (0 at once for a request <= 0, else the duty slew);
    the plant advanced by the duty ``delay`` steps earlier, as a deviation from u0."""
    n, order = setpoint.shape[0], a.shape[0]
    kp, ki_dt, kd_b, pole, umax, uslew, sp_slew = (coefs[0], coefs[1], coefs[2], coefs[3],
                                                   coefs[4], coefs[5], coefs[6])
    x = np.zeros(order)
    xn = np.zeros(order)
    pending = np.zeros(delay + 1)
    integral, dterm, y_prev, u_prev, sp = integral0, 0.0, y0, u0, setpoint[0]
    for k in range(n):
        y = y0
        for i in range(order):
            y += c[i] * x[i]
        target = setpoint[k]
        if sp_slew > 0 and target - sp > sp_slew:
            sp += sp_slew
        elif sp_slew > 0 and sp - target > sp_slew:
            sp -= sp_slew
        else:
            sp = target
        e = sp - y
        dterm = pole * dterm - kd_b * (y - y_prev)
        y_prev = y
        u = kp * e + integral + dterm
        sat = 1 if u > umax else (-1 if u < 0.0 else 0)
        if not ((sat > 0 and e > 0) or (sat < 0 and e < 0)):
            integral = min(max(integral + ki_dt * e, 0.0), umax)
        u = min(max(u, 0.0), umax)
        if u <= 0.0:
            u = 0.0
        else:
            u = min(max(u, u_prev - uslew), u_prev + uslew)
        u_prev = u
        y_out[k] = y
        u_out[k] = u
        for j in range(delay, 0, -1):
            pending[j] = pending[j - 1]
        pending[0] = u - u0
        v = pending[delay]
        for i in range(order):
            s = b[i] * v
            for j in range(order):
                s += a[i, j] * x[j]
            xn[i] = s
        for i in range(order):
            x[i] = xn[i]


def simulate(num, den, delay_samples: int, loop: Loop, setpoint_rpm: np.ndarray, y0: float,
             u0: float) -> tuple[np.ndarray, np.ndarray]:
    """(speed, duty) of the loop with plant y = y0 + G(s)(u - u0) behind ``delay_samples``
    of dead time, driven by ``setpoint_rpm``, from the plant at rest at (y0, u0) and the PID
    applying u0 there: its integral u0 - kp (r - y0), so a start a little off the setpoint
    (a slow loop's integral still creeping) is simulated as it was, not as an equilibrium."""
    a, b, c = zoh(num, den, 1.0 / loop.rate_hz)
    sp = np.ascontiguousarray(setpoint_rpm, dtype=float)
    y, u = np.empty(len(sp)), np.empty(len(sp))
    coefs = loop.coefficients()
    _loop_kernel(a, b, c, int(delay_samples), coefs, sp, float(y0), float(u0),
                 float(u0 - coefs[0] * (sp[0] - y0)), y, u)
    return y, u


def zoh(num, den, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C) of the strictly proper num/den under a zero-order hold at ``dt_s``, in the
    controllable canonical form, by one matrix exponential (the search calls this at every
    evaluation: scipy's tf2ss and cont2discrete are far slower)."""
    den = np.asarray(den, float)
    num = np.asarray(num, float)
    n = len(den) - 1
    if n < 1 or len(num) > n or den[0] != 1.0:
        raise ValueError("need a monic den and a strictly proper model")
    m = np.zeros((n + 1, n + 1))
    m[0, :n] = -den[1:]
    m[1:n, :n - 1] += np.eye(n - 1)
    m[0, n] = 1.0
    e = np.empty_like(m)
    _expm(m * dt_s, e)
    c = np.zeros(n)
    c[n - len(num):] = num
    return np.ascontiguousarray(e[:n, :n]), np.ascontiguousarray(e[:n, n]), c


@jit.kernel
def _expm(m, out):
    """exp(m) of a small matrix by scaling and squaring a 16-term Taylor series: loops, no
    BLAS (whose threads spin on a busy machine's cores for a matrix this small)."""
    n = m.shape[0]
    norm = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row += abs(m[i, j])
        norm = max(norm, row)
    squarings = 0
    while norm > 0.25:
        norm *= 0.5
        squarings += 1
    scale = 0.5**squarings
    term = np.eye(n)
    nxt = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            out[i, j] = 1.0 if i == j else 0.0
    for k in range(1, 17):
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for q in range(n):
                    acc += term[i, q] * m[q, j]
                nxt[i, j] = acc * scale / k
        for i in range(n):
            for j in range(n):
                term[i, j] = nxt[i, j]
                out[i, j] += nxt[i, j]
    for _ in range(squarings):
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for q in range(n):
                    acc += out[i, q] * out[q, j]
                nxt[i, j] = acc
        for i in range(n):
            for j in range(n):
                out[i, j] = nxt[i, j]


# ---------------------------------------------------------------- the model's parameters
#
# theta = [log-factors of A(s) (stable by construction), DC gain K, c_1 .. c_nz] with
# B(s) = K a_0 (1 + c_1 s + ... + c_nz s^nz): the DC gain is a parameter, its sigma direct.
# The search's parameters are theta and, last, the speed y0 the plant rests at at the start.


def _model(theta: np.ndarray, n_poles: int) -> tuple[np.ndarray, np.ndarray]:
    den = _den_from_factors(theta[:n_poles])
    shape = np.r_[theta[:n_poles:-1], 1.0]  # c_nz .. c_1, 1
    return theta[n_poles] * den[-1] * shape, den


def _theta(num: np.ndarray, den: np.ndarray) -> np.ndarray | None:
    """theta of a model, or None if it is unstable or has no finite non-zero DC gain."""
    poles = np.roots(den)
    if len(poles) == 0 or np.any(poles.real >= 0) or den[-1] == 0 or num[-1] == 0:
        return None
    shape = num / num[-1]
    return np.r_[_factors_from_poles(poles), num[-1] / den[-1], shape[-2::-1]]


def _extended(theta1: np.ndarray, n_poles: int, n_zeros: int, dt_s: float) -> np.ndarray:
    """A start for the full orders from a first-order fit: its pole and gain, the further
    poles fast (they stand in for the loop's delay), the zeros' coefficients 0."""
    fast = FAST_POLE_OF_NYQUIST * np.pi / dt_s
    slow = -np.exp(theta1[0])
    den = np.real(np.poly(np.r_[slow, -fast * (1.0 + 0.1 * np.arange(n_poles - 1))]))
    theta = _theta(np.r_[np.zeros(n_zeros), theta1[1] * den[-1]], den)
    assert theta is not None
    return theta


@dataclass(frozen=True)
class _Fit:
    theta: np.ndarray
    y: np.ndarray
    u: np.ndarray
    cost: float
    jac: np.ndarray
    evaluations: int


def _refine(theta0: np.ndarray, n_poles: int, delay: int, loop: Loop, sp: np.ndarray,
            rpm: np.ndarray, split: int, u0: float) -> _Fit | None:
    from scipy.optimize import least_squares

    def sim(theta):
        num, den = _model(theta[:-1], n_poles)
        return simulate(num, den, delay, loop, sp, theta[-1], u0)

    def residual(theta):
        try:
            y, _ = sim(theta)
        except (ValueError, np.linalg.LinAlgError):
            return np.full(split, 1e6)
        r = y[:split] - rpm[:split]
        return np.where(np.isfinite(r), r, 1e6)

    with np.errstate(all="ignore"):
        res = least_squares(residual, theta0, method="lm", x_scale="jac", xtol=TOL,
                            ftol=TOL, max_nfev=MAX_ITERATIONS * (len(theta0) + 1))
    if not np.all(np.isfinite(res.x)):
        return None
    y, u = sim(res.x)
    return _Fit(res.x, y, u, float(np.sum(res.fun**2)), res.jac, int(res.nfev))


def _uncertainty(fit: _Fit, n_poles: int, split: int) -> Uncertainty | None:
    """One sigma from the Jacobian at the optimum (white noise: optimistic if coloured), for
    (den[1:], num) by the delta method through `_model`."""
    jac = fit.jac
    sigma2 = fit.cost / max(split - jac.shape[1], 1)
    gram = jac.T @ jac
    if not np.all(np.isfinite(gram)):
        return None
    cov_theta = (sigma2 * np.linalg.pinv(gram, rcond=1e-14))[:-1, :-1]  # without y0
    theta = fit.theta[:-1]
    num, den = _model(theta, n_poles)
    step = 1e-6 * np.maximum(np.abs(theta), 1e-3)
    grads = []
    for i in range(len(theta)):
        t = theta.copy()
        t[i] += step[i]
        n2, d2 = _model(t, n_poles)
        grads.append(np.r_[d2[1:] - den[1:], n2 - num] / step[i])
    g = np.array(grads).T
    cov = g @ cov_theta @ g.T
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    if not np.all(np.isfinite(std)):
        return None
    return Uncertainty(num_std=std[n_poles:], den_std=np.r_[0.0, std[:n_poles]],
                       dc_gain_std=float(np.sqrt(max(cov_theta[n_poles, n_poles], 0.0))),
                       covariance=cov)


def setpoint_on_grid(t_s: np.ndarray, setpoint_rpm: np.ndarray, record: Record) -> np.ndarray:
    """The logged setpoint on the record's uniform grid (held over lost frames, as the duty)."""
    index = np.round((np.asarray(t_s) - record.t_s[0]) / record.dt_s).astype(int)
    grid = np.arange(len(record.t_s))
    return np.asarray(setpoint_rpm, float)[np.searchsorted(index, grid, side="right") - 1]


def identify(record: Record, setpoint_rpm: np.ndarray, loop: Loop, y_start: float, u0: float,
             n_poles: int = 3, n_zeros: int = 1, max_delay: int = 10,
             estimation_fraction: float = ESTIMATION_FRACTION) -> Identification:
    """Fit G through the loop on the first part of ``record``, validate on the rest.

    ``setpoint_rpm`` is on the record's grid; u0 the duty the log starts from, y_start its
    speed there (where the search for `simulate`'s y0 starts); dead times 0..``max_delay``
    samples are scanned as `identify_dead_time` does, each search starting from the last
    one's optimum.
    """
    if not 0 <= n_zeros < n_poles:
        raise HostError(f"orders: need 0 <= zeros < poles, got {n_poles} poles, {n_zeros} zeros")
    rpm = record.rpm
    split = int(round(estimation_fraction * len(rpm)))
    if split < MIN_SAMPLES or len(rpm) - split < MIN_SAMPLES // 2:
        raise HostError(f"too short: {len(rpm)} samples")
    if np.ptp(setpoint_rpm[:split]) <= 0:
        raise HostError("the setpoint is constant in the estimation part: nothing excites the "
                        "loop")
    # the slow pole and the gain first, from first-order lags of START_TAU_S: cheap, and
    # a search of the full orders from a poor start can end on a local optimum
    gain = y_start / u0 if u0 > 0 else 1.0
    d1 = min(FIRST_ORDER_DELAY, max_delay)
    first = [_refine(np.array([np.log(1.0 / tau), gain, y_start]), 1, d1, loop, setpoint_rpm,
                     rpm, split, u0) for tau in START_TAU_S]
    first = [f for f in first if f is not None]
    if not first:
        raise ValueError("the closed-loop search found no first-order model")
    lag = min(first, key=lambda f: f.cost)
    if (n_poles, n_zeros) == (1, 0):
        thetas = [lag.theta]
    else:
        thetas = [np.r_[_extended(lag.theta, n_poles, n_zeros, record.dt_s), lag.theta[-1]]]
    fits: list[tuple[float, int, _Fit]] = []
    best, gained, theta_prev = -np.inf, 0, None
    for d in range(max_delay + 1):
        tries = thetas if theta_prev is None else [theta_prev]
        fit = None
        for t in tries:
            f = _refine(t, n_poles, d, loop, setpoint_rpm, rpm, split, u0)
            if f is not None and (fit is None or f.cost < fit.cost):
                fit = f
        if fit is None:
            break
        theta_prev = fit.theta
        val = fit_percent(rpm[split:], fit.y[split:])
        fits.append((val, d, fit))
        if val > best + 0.01:
            gained = d
        best = max(best, val)
        if val < best - DEAD_TIME_STOP_POINTS or d - gained >= DEAD_TIME_PATIENCE:
            break
    if not fits:
        raise ValueError("the closed-loop search found no model")
    val, delay, fit = max(fits, key=lambda f: f[0])
    num, den = _model(fit.theta[:-1], n_poles)
    est = Estimate(num=num, den=den, dt_s=record.dt_s, duty_ref=u0, rpm_ref=float(fit.theta[-1]),
                   initial_state="zero", fit_percent=fit_percent(rpm[:split], fit.y[:split]),
                   uncertainty=_uncertainty(fit, n_poles, split), evaluations=fit.evaluations,
                   coeffs=np.empty(0))
    candidates = tuple((n_poles, n_zeros, d, v) for v, d, _ in fits)
    return ClosedLoopIdentification(est, est.fit_percent, val, record, split, fit.y, candidates,
                                    delay, duty_sim=fit.u,
                                    duty_fit_percent=fit_percent(record.duty, fit.u))


@dataclass(frozen=True)
class ClosedLoopIdentification(Identification):
    """`Identification` whose ``rpm_sim`` is the simulated loop's speed, with its duty."""

    duty_sim: np.ndarray = None  # type: ignore[assignment]
    duty_fit_percent: float = 0.0  #: the simulated duty's fit to the logged duty, %


AUTO_ORDERS = [(1, 0), (2, 0), (2, 1), (3, 0), (3, 1)]  # --auto through the loop


def identify_log(meta: Mapping[str, str], t_s: np.ndarray, setpoint_rpm: np.ndarray,
                 record: Record, n_poles: int, n_zeros: int, auto_order: bool,
                 max_delay: int) -> tuple[Identification, dict]:
    """`identify` on a `host excite --closed-loop` log (its header ``meta``, its ``t_s`` and
    setpoint columns, ``record`` its duty and rpm on the grid), or with ``auto_order`` the
    order `identification.identify_auto` would choose among AUTO_ORDERS; and what model.json's
    ``source`` adds: the method, the loop it was fitted through, the duty's fit."""
    from host.identify.identification import AUTO_TOLERANCE_POINTS, _choose

    loop = Loop.from_meta(meta)
    try:
        y0, u0 = float(meta["operating_rpm"]), float(meta["offset_duty"])
    except (KeyError, ValueError):
        raise HostError("the header lacks operating_rpm and offset_duty: the steady start the "
                        "loop is simulated from") from None
    if abs(record.dt_s * loop.rate_hz - 1) > 1e-3:
        raise HostError(f"the log's rows are {record.dt_s * 1e3:.3g} ms apart, not the loop's "
                        f"{1e3 / loop.rate_hz:g} ms: a decimated log cannot re-simulate the loop")
    sp = setpoint_on_grid(t_s, setpoint_rpm, record)
    if auto_order:
        fits = [identify(record, sp, loop, y0, u0, p, z, max_delay) for p, z in AUTO_ORDERS]
        result = _choose(fits, AUTO_TOLERANCE_POINTS, key=lambda f: (
            -(f.model.n_poles + f.model.n_zeros), f.fit_validation_percent))
        chosen = next(f for f in fits if f.model is result.model)
        result = dataclasses.replace(chosen, candidates=result.candidates)
    else:
        result = identify(record, sp, loop, y0, u0, n_poles, n_zeros, max_delay)
    source = {"method": METHOD,
              "loop": {k: getattr(loop, k) for k in LOOP_KEYS},
              "duty_fit_percent": result.duty_fit_percent}
    return result, source
