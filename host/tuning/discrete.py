"""The sampled speed loop as the board runs it: ZOH plant, loop delay, the firmware's PID.

Everything here is linear analysis of the discrete loop (no saturation, no quantisation);
`host.tuning.closedloop` simulates the same loop with both.  The loop is

    L(z) = C(z) * z**-delay * G(z)

with ``G(z)`` the continuous duty -> rpm model under a zero-order hold at the control period,
``delay`` whole control periods between the speed the plant has and the duty that answers it
(measurement and computation delay together: the two are the same ``z**-1`` in the loop), and
``C(z)`` the firmware's controller on its quantised per-step coefficients::

    C(z) = kp + ki_dt / (z - 1) + b (z - 1) / (z - a)

(the integral uses the error of the previous steps, the derivative acts on the measurement with
the filter pole ``a``; for the loop gain the sign of the measurement path is folded in).
"""

from __future__ import annotations

import cmath
import functools
import math
from dataclasses import dataclass

import numpy as np

from host import jit

_GRID_POINTS = 800
_GRID_DECADES = 5.0
_RHO = 1.0 - 1e-9  # "stable": every closed-loop pole inside |z| < _RHO


@dataclass(frozen=True)
class DiscretePlant:
    """A strictly proper plant under a zero-order hold at ``dt_s``: x+ = A x + B u, y = C x.

    ``u`` is duty (fraction), ``y`` rpm; ``num``/``den`` are the same plant as polynomials in z
    (highest power first).
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    num_z: np.ndarray
    den_z: np.ndarray
    dt_s: float

    @property
    def order(self) -> int:
        return self.a.shape[0]


def discretise(num, den, rate_hz: float) -> DiscretePlant:
    """Exact ZOH discretisation of the continuous plant ``num/den`` (duty -> rpm) at ``rate_hz``.

    Raises ValueError unless the plant is strictly proper (a motor's speed cannot answer a
    duty step within the same instant) and finite.
    """
    num = np.trim_zeros(np.atleast_1d(np.asarray(num, dtype=float)), "f")
    den = np.trim_zeros(np.atleast_1d(np.asarray(den, dtype=float)), "f")
    if num.size == 0 or den.size == 0 or not (np.all(np.isfinite(num))
                                              and np.all(np.isfinite(den))):
        raise ValueError("the model's num and den must be finite, non-zero polynomials")
    if num.size >= den.size:
        raise ValueError("the model must be strictly proper (more poles than zeros)")
    from scipy.linalg import expm  # not at import: autotune and push never discretise

    dt_s = 1.0 / rate_hz
    a, b, c = _controllable_form(num, den)
    n = a.shape[0]
    em = np.vstack((np.hstack((a, b)), np.zeros((1, n + 1))))
    ms = expm(dt_s * em)[:n, :]  # the zero-order hold: exp([[A, B], [0, 0]] dt)
    ad, bd = ms[:, :n], ms[:, n:]
    den_z = np.poly(ad)
    num_z = np.poly(ad - np.dot(bd, np.atleast_2d(c[0, :]))) + (np.zeros(1) - 1) * den_z
    return DiscretePlant(ad, bd, c, num_z, den_z, dt_s)


def _controllable_form(num: np.ndarray, den: np.ndarray):
    """(A, B, C) of ``num/den`` in controllable canonical form: scipy.signal's tf2ss step by
    step (its normalisation, padding and products), so the matrices are the same bits without
    importing scipy.signal; the plant is strictly proper, so D = 0."""
    num, den = np.atleast_2d(num / den[0]), den / den[0]
    lead = 0
    while lead < num.shape[1] - 1 and abs(num[0, lead]) <= 1e-14:
        lead += 1  # scipy's normalize drops near-zero leading numerator terms
    num = num[:, lead:]
    k = den.size
    num = np.hstack((np.zeros((1, k - num.shape[1])), num))
    a = np.r_[-np.array([den[1:]]), np.eye(k - 2, k - 1)]
    b = np.eye(k - 1, 1)
    c = num[:, 1:] - np.outer(num[:, 0], den[1:])
    return a, b, c


def with_input_delay(plant: DiscretePlant, samples: int) -> DiscretePlant:
    """``plant`` behind ``samples`` control periods of dead time at its input (a motor's dead
    time: the duty acts that much later), as extra states that shift the duty along.

    Exact in floating point: the new rows and columns are 0 and 1, so the original states
    update to the same bits.  The transfer function gains the factor z**-samples.
    """
    if samples < 0:
        raise ValueError("the plant's dead time must be >= 0 samples")
    if samples == 0:
        return plant
    n = plant.order
    a = np.zeros((n + samples, n + samples))
    a[:n, :n] = plant.a
    a[:n, n + samples - 1] = plant.b[:, 0]  # the oldest duty drives the plant
    for i in range(1, samples):
        a[n + i, n + i - 1] = 1.0  # each held duty moves one slot older
    b = np.zeros((n + samples, 1))
    b[n, 0] = 1.0
    c = np.zeros((1, n + samples))
    c[0, :n] = plant.c[0]
    den_z = np.r_[plant.den_z, np.zeros(samples)]
    return DiscretePlant(a, b, c, np.asarray(plant.num_z), den_z, plant.dt_s)


def frequency_grid(dt_s: float, points: int = _GRID_POINTS) -> np.ndarray:
    """Log-spaced angular frequencies (rad/s) from Nyquist/10**5 up to just below Nyquist."""
    w_nyq = np.pi / dt_s
    return np.logspace(np.log10(w_nyq) - _GRID_DECADES, np.log10(w_nyq * 0.9999), points)


def plant_response(plant: DiscretePlant, w_rad_s: np.ndarray, delay_samples: int) -> np.ndarray:
    """``z**-delay G(z)`` at ``z = exp(j w dt)``."""
    return _response(plant.num_z, plant.den_z, plant.dt_s, w_rad_s, delay_samples)


def _response(num_z, den_z, dt_s, w_rad_s, delay_samples) -> np.ndarray:
    z = np.exp(1j * np.asarray(w_rad_s) * dt_s)
    return np.polyval(num_z, z) / np.polyval(den_z, z) * z ** (-delay_samples)


@dataclass(frozen=True)
class ControllerTf:
    """The firmware controller's linear coefficients per candidate (arrays, physical units).

    ``kp`` duty/rpm, ``ki_dt`` duty/rpm per step, ``b`` duty/rpm (Kd/(Tf+dt)), ``a`` the
    derivative filter pole (one value: it depends on rate and filter only).
    """

    kp: np.ndarray
    ki_dt: np.ndarray
    b: np.ndarray
    a: float

    def response(self, w_rad_s: np.ndarray, dt_s: float) -> np.ndarray:
        """C(z) on the grid: shape (candidates, frequencies)."""
        z = np.exp(1j * np.asarray(w_rad_s) * dt_s)[None, :]
        return (self.kp[:, None] + self.ki_dt[:, None] / (z - 1.0)
                + self.b[:, None] * (z - 1.0) / (z - self.a))


@dataclass(frozen=True)
class Margins:
    """Stability margins of the discrete loop, one value per candidate.

    ``gain_margin_db`` is inf where the phase never crosses -180 deg below Nyquist;
    ``phase_margin_deg`` is inf where the loop gain never crosses 1; both are -inf where the
    closed loop is unstable (then no margin is meaningful).  ``stable`` from the closed-loop
    poles.  ``ms`` is the peak sensitivity max |1/(1 + L)| on the grid (inf where unstable):
    Ms <= 1.7 guarantees a gain margin >= 7.7 dB and a phase margin >= 34 deg.
    """

    gain_margin_db: np.ndarray
    phase_margin_deg: np.ndarray
    stable: np.ndarray
    ms: np.ndarray


@dataclass(frozen=True)
class _LoopParts:
    """What the margins of every candidate share, for one plant, delay and filter pole.

    ``g_p``, ``g_i``, ``g_d``: ``z**-delay G(z)`` times 1, 1/(z - 1) and (z - 1)/(z - a) on the
    default grid, so that ``L = kp g_p + ki_dt g_i + b g_d``; ``char``: the closed loop's
    characteristic polynomial as rows (highest power first) for 1, kp, ki_dt and b.
    """

    g_p: np.ndarray
    g_i: np.ndarray
    g_d: np.ndarray
    char: np.ndarray


def _loop_parts(plant: DiscretePlant, delay_samples: int, a: float) -> _LoopParts:
    """`_LoopParts`, computed once per plant (by value), delay and pole: a tuning run scores
    thousands of candidates on the same loop."""
    num, den = (np.ascontiguousarray(p, dtype=float).tobytes()
                for p in (plant.num_z, plant.den_z))
    return _loop_parts_of(num, den, float(plant.dt_s), int(delay_samples), float(a))


@functools.lru_cache(maxsize=16)
def _loop_parts_of(num_z: bytes, den_z: bytes, dt_s: float, delay_samples: int,
                   a: float) -> _LoopParts:
    num, den = np.frombuffer(num_z), np.frombuffer(den_z)
    w = frequency_grid(dt_s)
    z = np.exp(1j * w * dt_s)
    g = _response(num, den, dt_s, w, delay_samples)
    # np.convolve, not np.polymul: the same product, without poly1d's cost
    p_int = np.array([1.0, -1.0])
    p_filt = np.array([1.0, -a])
    dc = np.convolve(p_int, p_filt)
    nc = [dc, np.r_[0.0, p_filt], np.convolve(p_int, p_int)]
    q0 = np.convolve(np.convolve(dc, den), np.r_[1.0, np.zeros(delay_samples)])
    qs = [np.convolve(p, num) for p in nc]
    width = max(q0.size, *(q.size for q in qs))
    char = np.array([np.r_[np.zeros(width - q.size), q] for q in (q0, *qs)])
    return _LoopParts(g, g / (z - 1.0), g * (z - 1.0) / (z - a), char)


def closed_loop_stable(plant: DiscretePlant, ctl: ControllerTf, delay_samples: int) -> np.ndarray:
    """True where every pole of the closed loop lies strictly inside |z| < 1 - 1e-9."""
    pad = _loop_parts(plant, delay_samples, ctl.a).char
    char = (pad[0][None, :] + ctl.kp[:, None] * pad[1] + ctl.ki_dt[:, None] * pad[2]
            + ctl.b[:, None] * pad[3])
    stable = np.zeros(char.shape[0], dtype=np.bool_)
    # without integral action the integrator's pole z = 1 cancels (it is not in the loop)
    jit.call(_schur_cohn, char.size, np.ascontiguousarray(char), np.asarray(ctl.ki_dt == 0),
             stable)
    return stable


@jit.kernel
def _schur_cohn(char, drop_one, stable):
    """Schur–Cohn step-down test per row of ``char`` (coefficients, highest power first);
    where ``drop_one``, the factor (z - 1) is divided out first (the pole z = 1 cancels)."""
    width = char.shape[1]
    p = np.empty(width)
    scale = np.empty(width)
    for i in range(width):
        scale[i] = 1.0 / _power(_RHO, i)  # numba's _RHO ** -i; CPython's pow() differs
    for j in range(char.shape[0]):
        deg = width - 1
        for i in range(width):
            p[i] = char[j, i]
        if drop_one[j]:  # synthetic division by (z - 1); the remainder is ~0
            for i in range(1, deg):
                p[i] += p[i - 1]
            deg -= 1
        for i in range(deg + 1):  # |z| < rho  <=>  the roots of p(rho w) are in |w| < 1
            p[i] *= scale[i]
        stable[j] = _inside_unit_circle(p, deg)


@jit.kernel
def _power(x, n):
    """``x ** n`` for ``n >= 0`` by repeated squaring, as numba computes it."""
    r = 1.0
    while n:
        if n & 1:
            r *= x
        n >>= 1
        x *= x
    return r


@jit.kernel
def _inside_unit_circle(p, deg):
    """All roots of ``p[0] z**deg + ... + p[deg]`` inside |z| < 1 (``p`` is overwritten)."""
    if p[0] == 0.0:
        return False
    while deg > 0:
        k = p[deg] / p[0]
        if not abs(k) < 1.0:
            return False
        scale = 1.0 / (1.0 - k * k)
        for i in range(deg // 2 + 1):  # p <- (p - k p_reversed) / (1 - k^2), degree - 1
            lo, hi = p[i], p[deg - i]
            p[i], p[deg - i] = (lo - k * hi) * scale, (hi - k * lo) * scale
        deg -= 1
    return True


def margins(plant: DiscretePlant, ctl: ControllerTf, delay_samples: int,
            w_rad_s: np.ndarray | None = None) -> Margins:
    """Gain and phase margins of ``C(z) z**-delay G(z)`` for every candidate, from a grid
    (`frequency_grid` by default)."""
    # L = kp g + ki_dt g/(z - 1) + b g (z - 1)/(z - a): three candidate-independent curves
    if w_rad_s is None:
        parts = _loop_parts(plant, delay_samples, ctl.a)
        g_p, g_i, g_d = parts.g_p, parts.g_i, parts.g_d
    else:
        z = np.exp(1j * np.asarray(w_rad_s) * plant.dt_s)
        g_p = plant_response(plant, w_rad_s, delay_samples)
        g_i, g_d = g_p / (z - 1.0), g_p * (z - 1.0) / (z - ctl.a)
    n = ctl.kp.size
    gm, pm, ms = np.empty(n), np.empty(n), np.empty(n)
    jit.call(_margins_kernel, n * g_p.size, g_p, g_i, g_d, np.asarray(ctl.kp, float),
             np.asarray(ctl.ki_dt, float), np.asarray(ctl.b, float), gm, pm, ms)
    stable = closed_loop_stable(plant, ctl, delay_samples)
    return Margins(np.where(stable, gm, -np.inf), np.where(stable, pm, -np.inf), stable,
                   np.where(stable, ms, np.inf))


_NOISE_POINTS = 512


def duty_noise_gain(plant: DiscretePlant, ctl: ControllerTf, delay_samples: int) -> np.ndarray:
    """Duty std per rpm of white measurement noise: the H2 norm of ``C/(1 + L)``.

    Noise ``n`` on the measured speed reaches the duty as ``u = -C/(1 + L) n`` (the loop's
    delay changes the phase, not the gain, of that path).  For white noise of std ``s`` rpm
    per sample, ``std(u) = s sqrt(1/pi integral_0^pi |C/(1 + L)|^2 dtheta)`` (Parseval),
    summed here by the midpoint rule on a uniform grid of ``theta = w dt`` (duty per rpm; inf
    where the closed loop is unstable).
    """
    f_i, f_d, g = _noise_parts(plant, delay_samples, ctl.a)
    kp, ki, b = (np.ascontiguousarray(v, dtype=float) for v in (ctl.kp, ctl.ki_dt, ctl.b))
    gain = np.empty(kp.size)
    jit.call(_noise_kernel, kp.size * g.size, f_i, f_d, g, kp, ki, b, gain)
    return np.where(closed_loop_stable(plant, ctl, delay_samples), gain, np.inf)


@jit.kernel
def _noise_kernel(f_i, f_d, g, kp, ki_dt, b, gain):
    """Per candidate, the rms over the grid of |C/(1 + C g)|, C = kp + ki_dt f_i + b f_d."""
    points = len(g)
    for j in range(len(kp)):
        total = 0.0
        for k in range(points):
            c = kp[j] + ki_dt[j] * f_i[k] + b[j] * f_d[k]
            h = c / (1.0 + c * g[k])
            total += h.real * h.real + h.imag * h.imag
        gain[j] = math.sqrt(total / points)


def _noise_parts(plant: DiscretePlant, delay_samples: int, a: float):
    """1/(z - 1), (z - 1)/(z - a) and z**-delay G(z) on the noise grid, once per loop."""
    num, den = (np.ascontiguousarray(p, dtype=float).tobytes()
                for p in (plant.num_z, plant.den_z))
    return _noise_parts_of(num, den, float(plant.dt_s), int(delay_samples), float(a))


@functools.lru_cache(maxsize=16)
def _noise_parts_of(num_z: bytes, den_z: bytes, dt_s: float, delay_samples: int, a: float):
    theta = (np.arange(_NOISE_POINTS) + 0.5) * (np.pi / _NOISE_POINTS)
    z = np.exp(1j * theta)
    g = _response(np.frombuffer(num_z), np.frombuffer(den_z), dt_s, theta / dt_s,
                  delay_samples)
    return 1.0 / (z - 1.0), (z - 1.0) / (z - a), g


@jit.kernel
def _margins_kernel(g_p, g_i, g_d, kp, ki_dt, b, gm_db, pm_deg, ms):
    """Per candidate, the smallest margin over the grid's crossings, linearly interpolated
    between samples: -180 deg (Im L changes sign where Re L < 0) and |L| = 1; and the peak
    sensitivity Ms = 1 / min |1 + L| over the grid's samples.

    The loop gain on the whole grid first, then where it may cross, then the crossings
    themselves: the first two are loops over the grid that LLVM vectorises."""
    points = len(g_p)
    re, im, mag = np.empty(points), np.empty(points), np.empty(points)
    near = np.empty(points, dtype=np.bool_)
    for j in range(len(kp)):
        kp_j, ki_j, b_j = kp[j], ki_dt[j], b[j]
        closest = math.inf
        for k in range(points):
            l1 = kp_j * g_p[k] + ki_j * g_i[k] + b_j * g_d[k]
            re[k], im[k] = l1.real, l1.imag
            mag[k] = l1.real * l1.real + l1.imag * l1.imag - 1.0  # |L|^2 - 1: no sqrt
            r1 = 1.0 + l1.real
            closest = min(closest, r1 * r1 + l1.imag * l1.imag)  # |1 + L|^2
        ms[j] = 1.0 / math.sqrt(closest)
        near[0] = False
        for k in range(1, points):
            near[k] = ((im[k - 1] * im[k] <= 0.0 and im[k - 1] != im[k])
                       or (mag[k - 1] * mag[k] <= 0.0 and mag[k - 1] != mag[k]))
        gm, pm = math.inf, math.inf
        for k in range(1, points):
            if near[k]:
                gm, pm = _crossing(complex(re[k - 1], im[k - 1]), complex(re[k], im[k]),
                                   mag[k - 1], mag[k], gm, pm)
        gm_db[j], pm_deg[j] = gm, pm


@jit.kernel
def _crossing(l0, l1, m0, m1, gm, pm):
    """The margins so far, ``gm`` and ``pm``, lowered by what lies between the samples ``l0``
    and ``l1`` of the loop gain (``m0``, ``m1``: their |L|^2 - 1)."""
    if l0.imag * l1.imag <= 0.0 and l0.imag != l1.imag:
        f = l0.imag / (l0.imag - l1.imag)
        if l0.real + f * (l1.real - l0.real) < 0.0:
            gm = min(gm, -_db_between(l0, l1, f))
    if m0 * m1 <= 0.0 and m0 != m1:
        db0, db1 = _db(l0), _db(l1)
        f = db0 / (db0 - db1)
        at = math.degrees(cmath.phase(l0) + f * cmath.phase(l1 / l0)) + 180.0
        pm = min(pm, at - 360.0 * math.floor(at / 360.0 + 0.5))
    return gm, pm


@jit.kernel
def _db(x):
    return 20.0 * math.log10(abs(x))


@jit.kernel
def _db_between(l0, l1, f):
    return _db(l0) + f * (_db(l1) - _db(l0))
