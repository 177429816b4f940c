"""Ziegler–Nichols tuning from the ultimate gain and period of the loop the board runs.

The ultimate gain Ku is the proportional gain at which the loop starts to oscillate, Pu the
period of that oscillation: the phase crossover (-180 deg) of the open loop.  A continuous
model of relative degree <= 2 never reaches -180 deg and has no Ku (its gain margin is
infinite: the paper's model is one); the sampled loop -- zero-order hold, one or more periods
of delay -- always has one.  `discrete_ultimate` finds it; `continuous_ultimate` says plainly
when the continuous model has none; `relay_ultimate` is the Åström–Hägglund relay estimate
``Ku = 4 d / (pi sqrt(a**2 - eps**2))`` for ``host autotune``, `relay_cycles` and `relay_fit`
measure the oscillation it needs from a recorded test.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware.protocol_host import describing_ku
from host.tuning import brent
from host.tuning.discrete import DiscretePlant, frequency_grid, plant_response


@dataclass(frozen=True)
class Ultimate:
    """Ultimate gain ``ku`` (duty/rpm) and period ``pu_s``; ``finite`` False when there is none.

    ``w180_rad_s`` is the phase-crossover frequency; ``source`` says which loop it belongs to.
    """

    ku: float
    pu_s: float
    w180_rad_s: float
    source: str

    @property
    def finite(self) -> bool:
        return math.isfinite(self.ku)


@dataclass(frozen=True)
class ZnGains:
    """One row of a Ziegler–Nichols table, in the parallel form the firmware runs."""

    rule: str
    kp: float
    ki: float
    kd: float
    ti_s: float
    td_s: float


# rule -> (Kp/Ku, Ti/Pu, Td/Pu); Ti = inf means no integral action
RULES = {
    "p": (0.5, math.inf, 0.0),
    "pi": (0.45, 1.0 / 1.2, 0.0),
    "pid": (0.6, 0.5, 0.125),
    "pid-some-overshoot": (0.33, 0.5, 1.0 / 3.0),
    "pid-no-overshoot": (0.2, 0.5, 1.0 / 3.0),
}


def discrete_ultimate(plant: DiscretePlant, delay_samples: int) -> Ultimate:
    """Ku and Pu of the sampled loop ``Ku * z**-delay * G_zoh(z)`` (its first phase crossover)."""

    def phase_deg(w):
        return np.degrees(np.unwrap(np.angle(plant_response(plant, w, delay_samples))))

    w = frequency_grid(plant.dt_s)
    ph = phase_deg(w)
    below = np.nonzero(ph <= -180.0)[0]
    source = f"discrete loop (ZOH, {delay_samples} sample delay, {1 / plant.dt_s:g} Hz)"
    if below.size == 0:
        w180 = np.pi / plant.dt_s  # the phase reaches -180 deg only at Nyquist (z = -1)
        if ph[-1] > -179.0:
            return Ultimate(math.inf, math.nan, math.nan, source)
    elif below[0] == 0:
        raise ValueError("the loop's phase is below -180 deg at the lowest frequency")
    else:
        k = below[0]
        w_lo, w_hi = w[k - 1], w[k]
        offset = ph[k - 1] + 180.0  # keep the unwrapping of the grid inside the bracket

        def crossing(x):
            seg = phase_deg(np.array([w_lo, x]))
            return seg[1] - seg[0] + offset

        w180 = brent.brentq(crossing, w_lo, w_hi, xtol=1e-12 * w_hi)
    gain = abs(plant_response(plant, np.array([w180]), delay_samples)[0])
    return Ultimate(1.0 / gain, 2.0 * np.pi / w180, float(w180), source)


def continuous_ultimate(num, den) -> Ultimate:
    """Ku and Pu of the continuous model under P control, or an infinite Ku when it has none."""
    gm, w180 = _gain_margin(np.asarray(num, float), np.asarray(den, float))
    if not (np.isfinite(gm) and np.isfinite(w180) and w180 > 0):
        return Ultimate(math.inf, math.nan, math.nan, "continuous model: infinite gain margin")
    return Ultimate(float(gm), 2.0 * np.pi / float(w180), float(w180), "continuous model")


def _gain_margin(num: np.ndarray, den: np.ndarray) -> tuple[float, float]:
    """(gain margin, its phase-crossover frequency rad/s) of ``num/den``: python-control's
    ``margin`` (its polynomial method for a continuous transfer function, the crossing of the
    negative real axis whose gain margin is nearest 1 in log) step by step, in numpy, so the
    values are the same without importing python-control; (inf, nan) where it has none."""
    num, den = (p[np.flatnonzero(p)[0]:] if np.any(p) else np.zeros(1) for p in (num, den))
    num_iw = 1j ** np.arange(len(num) - 1, -1, -1) * num  # the polynomials at s = i w
    den_iw = 1j ** np.arange(len(den) - 1, -1, -1) * den
    im_h = np.polysub(np.polymul(num_iw.imag, den_iw.real), np.polymul(num_iw.real, den_iw.imag))
    w = np.roots(im_h)  # Im H(iw) = 0
    w = np.real(w[np.isreal(w)])
    w = w[w >= 0.0]
    s = np.atleast_1d(1j * w).astype(complex, copy=False)
    with np.errstate(all="ignore"):
        resp = np.polyval(num, s) / np.polyval(den, s)
    w, resp = w[resp <= 0.0], resp[resp <= 0.0]  # the negative real axis only
    order = np.argsort(w)
    w, resp = w[order], resp[order]
    with np.errstate(all="ignore"):
        gm = 1.0 / np.abs(resp)
    if not gm.shape[0] or np.isinf(gm).all():
        return math.inf, math.nan
    with np.errstate(all="ignore"):
        nearest = np.where(np.abs(np.log(gm)) == np.min(np.abs(np.log(gm))))
    return gm[nearest][0], w[nearest][0]


def relay_ultimate(relay_amplitude: float, oscillation_amplitude: float, period_s: float,
                   hysteresis: float = 0.0) -> Ultimate:
    """Åström–Hägglund relay test: a relay of amplitude ``d`` (duty) with hysteresis ``eps``
    (rpm) makes the speed oscillate with amplitude ``a`` (rpm) and period ``period_s``:
    ``Ku = 4 d / (pi sqrt(a**2 - eps**2))`` (the describing function, the firmware's
    `firmware.protocol_host.describing_ku`), ``Pu = period``.  ValueError when ``a <= eps``.
    """
    if not (relay_amplitude > 0 and oscillation_amplitude > 0 and period_s > 0
            and hysteresis >= 0):
        raise ValueError("relay amplitude, oscillation amplitude and period must be > 0")
    ku = describing_ku(relay_amplitude, oscillation_amplitude, hysteresis)
    if ku is None:
        raise ValueError(f"the oscillation ({oscillation_amplitude:.3g} rpm) is not above the "
                         f"hysteresis ({hysteresis:.3g} rpm): no Ku")
    return Ultimate(ku, period_s, 2.0 * math.pi / period_s, "relay test")


@dataclass(frozen=True)
class RelayCycles:
    """The full cycles of a relay oscillation: each from one upward crossing of the centre to
    the next, the crossing instants interpolated linearly between samples (so the period is
    resolved far finer than a control period); amplitude (max - min) / 2 of the samples."""

    periods_s: np.ndarray
    amplitudes_rpm: np.ndarray


def relay_cycles(t_s, rpm, center_rpm: float, arm_rpm: float) -> RelayCycles:
    """The cycles of ``rpm`` around ``center_rpm``; an upward crossing counts once the speed has
    been below ``center_rpm - arm_rpm`` since the last one (so noise at the centre is one)."""
    t, y = np.asarray(t_s, float), np.asarray(rpm, float) - center_rpm
    ups: list[tuple[float, int]] = []
    armed = False
    for k in range(1, y.size):
        if y[k - 1] < -arm_rpm:
            armed = True
        if armed and y[k - 1] < 0 <= y[k]:
            ups.append((t[k - 1] + (t[k] - t[k - 1]) * -y[k - 1] / (y[k] - y[k - 1]), k))
            armed = False
    periods, amps = [], []
    for (t0, k0), (t1, k1) in zip(ups, ups[1:], strict=False):
        periods.append(t1 - t0)
        seg = y[k0 - 1:k1 + 1]
        amps.append((seg.max() - seg.min()) / 2)
    return RelayCycles(np.array(periods), np.array(amps))


def relay_fit(cycles: RelayCycles, n: int, drift: float) -> tuple[float, float]:
    """(amplitude_rpm, period_s): the means of the last ``n`` cycles; ValueError when there are
    fewer, or the means of their first and second halves differ by more than ``drift`` (a
    fraction): the oscillation is still growing or shrinking (single cycles jitter by a sample,
    a drift is what makes the means wrong)."""
    if cycles.periods_s.size < n:
        raise ValueError(f"{cycles.periods_s.size} full cycles measured, {n} needed")
    for name, v in (("period", cycles.periods_s[-n:]), ("amplitude", cycles.amplitudes_rpm[-n:])):
        half = n // 2
        first, second = float(np.mean(v[:half])), float(np.mean(v[n - half:]))
        if not first > 0 or abs(second - first) > drift * first:
            raise ValueError(f"the oscillation's {name} drifts from {first:.4g} to {second:.4g} "
                             f"over the last {n} cycles (more than {drift:.0%})")
    return float(np.mean(cycles.amplitudes_rpm[-n:])), float(np.mean(cycles.periods_s[-n:]))


def table(ultimate: Ultimate) -> list[ZnGains]:
    """Every rule of `RULES` applied to ``ultimate``; ValueError if Ku is not finite."""
    if not ultimate.finite:
        raise ValueError(f"no Ziegler–Nichols tuning: {ultimate.source} has no finite Ku")
    rows = []
    for rule, (kp_ku, ti_pu, td_pu) in RULES.items():
        kp = kp_ku * ultimate.ku
        ti, td = ti_pu * ultimate.pu_s, td_pu * ultimate.pu_s
        rows.append(ZnGains(rule, kp, 0.0 if math.isinf(ti) else kp / ti, kp * td, ti, td))
    return rows


def tune(ultimate: Ultimate, rule: str = "pid") -> ZnGains:
    """The row ``rule`` of the table."""
    for row in table(ultimate):
        if row.rule == rule:
            return row
    raise ValueError(f"unknown Ziegler–Nichols rule {rule!r} (have: {', '.join(RULES)})")
