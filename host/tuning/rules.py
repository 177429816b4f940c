"""Textbook PID rules from the identified model: Skogestad's SIMC and Åström–Hägglund's AMIGO.

Both reduce the plant to a low-order model with dead time, then read the gains off a formula:

* SIMC (Skogestad, "Simple analytic rules for model reduction and PID controller tuning",
  J. Process Control 13, 2003): the *half rule* reduces the model to a first order (for PI)
  or second order (for PID) plus dead time: the largest neglected time constant is split
  half to the smallest kept one and half to the dead time, smaller ones and the inverse
  response time of right-half-plane zeros go to the dead time, and a left-half-plane zero
  cancels against the closest larger time constant.  With the closed-loop time constant
  ``tau_c = theta`` ("tight control")::

      Kc = tau1 / (k (tau_c + theta)),  tauI = min(tau1, 4 (tau_c + theta)),  tauD = tau2

  (series form for the PID; `simc_pid` converts it to the firmware's parallel form).
* AMIGO (Åström and Hägglund, "Revisiting the Ziegler–Nichols step response method for PID
  control", J. Process Control 14, 2004; "Advanced PID Control", 2006, eqs. 7.5 and 7.6): from
  a first-order-plus-dead-time fit (K, T, L), robust (Ms ~ 1.4) PI and PID gains.

Every gain here is in the firmware's parallel form ``kp + ki/s + kd s`` and its units: duty/rpm,
duty/(rpm s), duty s/rpm.  The dead time always includes the loop's own: a zero-order hold and
``delay`` control periods act as ``(delay + 1/2) / rate_hz`` of dead time (`loop_dead_time_s`).
Pure functions, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Fopdt:
    """``k exp(-theta s) / (tau s + 1)``: gain ``k`` (rpm/duty), ``tau_s`` and ``theta_s``
    in s; ``source`` says how it was obtained ("half rule" or "step-response fit")."""

    k: float
    tau_s: float
    theta_s: float
    source: str = "half rule"


@dataclass(frozen=True)
class Sopdt:
    """``k exp(-theta s) / ((tau1 s + 1)(tau2 s + 1))``, ``tau1_s >= tau2_s`` (s)."""

    k: float
    tau1_s: float
    tau2_s: float
    theta_s: float
    source: str = "half rule"


@dataclass(frozen=True)
class RuleGains:
    """One rule's gains in the firmware's parallel form (duty/rpm, duty/(rpm s), duty s/rpm),
    with the reduced model they came from."""

    rule: str
    kp: float
    ki: float
    kd: float
    model: Fopdt | Sopdt


def loop_dead_time_s(delay_samples: int, rate_hz: float) -> float:
    """The dead time the sampled loop adds: ``delay`` periods plus half a period of hold."""
    return (delay_samples + 0.5) / rate_hz


def half_rule(num, den, dead_time_s: float = 0.0, order: int = 1) -> Fopdt | Sopdt:
    """Skogestad's half rule: ``num/den`` times ``exp(-dead_time_s s)`` reduced to a first
    (``order`` 1) or second (2) order plus dead time.

    Parameters
    ----------
    num, den : array_like
        The plant in powers of s, highest first (duty -> rpm).
    dead_time_s : float
        Dead time already known (the plant's and the loop's), s.
    order : {1, 2}

    Raises
    ------
    ValueError
        When the rule does not apply: a pole that is not real and stable, a DC gain that is not
        finite and non-zero, or a left-half-plane zero with no larger time constant to cancel.
    """
    num = np.trim_zeros(np.atleast_1d(np.asarray(num, float)), "f")
    den = np.trim_zeros(np.atleast_1d(np.asarray(den, float)), "f")
    if order not in (1, 2):
        raise ValueError("the half rule reduces to order 1 or 2")
    poles, zeros = np.roots(den), np.roots(num) if num.size > 1 else np.array([])
    # repeated roots come out of np.roots split by ~eps**(1/m): 1e-4 is real enough
    if np.any(np.abs(poles.imag) > 1e-4 * np.abs(poles)) or np.any(poles.real >= 0):
        raise ValueError("the half rule needs real, stable poles")
    if np.any(np.abs(zeros.imag) > 1e-4 * np.abs(zeros)) or np.any(zeros.real == 0):
        raise ValueError("the half rule needs real, non-zero zeros")
    k = float(np.polyval(num, 0.0) / np.polyval(den, 0.0))
    if not (math.isfinite(k) and k != 0):
        raise ValueError("the half rule needs a finite, non-zero DC gain")
    taus = sorted((-1.0 / p.real for p in poles), reverse=True)
    theta = float(dead_time_s)
    for z in zeros.real:
        t0 = -1.0 / z  # the zero as (t0 s + 1): t0 < 0 is a right-half-plane zero
        if t0 < 0:
            theta += -t0  # inverse response: dead time
            continue
        larger = [t for t in taus if t >= t0]
        if not larger:
            raise ValueError("a left-half-plane zero has no larger time constant to cancel")
        near = min(larger)
        taus.remove(near)
        taus.append(near - t0)
        taus.sort(reverse=True)
    taus += [0.0] * (order + 1 - len(taus))  # a first-order plant has nothing to split
    kept, split, rest = taus[:order], taus[order], taus[order + 1:]
    kept[-1] += split / 2.0
    theta += split / 2.0 + sum(rest)
    if order == 1:
        return Fopdt(k, kept[0], theta)
    return Sopdt(k, kept[0], kept[1], theta)


def fit_step(num, den, dead_time_s: float = 0.0, order: int = 1) -> Fopdt | Sopdt:
    """A first or second order plus dead time fitted to the model's unit-step response by
    least squares (the DC gain kept exact), for models the half rule does not take (complex
    poles, a zero faster than every pole).  ``dead_time_s`` is added to the fitted one."""
    from scipy import optimize, signal

    num = np.atleast_1d(np.asarray(num, float))
    den = np.atleast_1d(np.asarray(den, float))
    poles = np.roots(den)
    if poles.size == 0 or np.any(poles.real >= 0):
        raise ValueError("a step-response fit needs a stable model")
    k = float(np.polyval(num, 0.0) / np.polyval(den, 0.0))
    if not (math.isfinite(k) and k != 0):
        raise ValueError("a step-response fit needs a finite, non-zero DC gain")
    t_end = 10.0 / float(np.min(-poles.real))
    t = np.linspace(0.0, t_end, 2000)
    _, y = signal.step((num, den), T=t)
    y = y / k
    t63 = float(t[np.argmax(y >= 0.632)]) if np.any(y >= 0.632) else t_end / 5

    def model(p):
        theta, taus = p[0], p[1:]
        s = np.maximum(t - theta, 0.0)
        if order == 1:
            return 1.0 - np.exp(-s / taus[0])
        t1, t2 = max(taus), min(taus)
        if t1 - t2 < 1e-9 * t1:
            return 1.0 - (1.0 + s / t1) * np.exp(-s / t1)
        return 1.0 - (t1 * np.exp(-s / t1) - t2 * np.exp(-s / t2)) / (t1 - t2)

    start = [0.1 * t63, 0.9 * t63] if order == 1 else [0.1 * t63, 0.6 * t63, 0.2 * t63]
    floor = t_end * 1e-6
    fit = optimize.least_squares(lambda p: model(p) - y, start,
                                 bounds=([0.0] + [floor] * order, [t_end] * (order + 1)))
    theta = float(fit.x[0]) + float(dead_time_s)
    if order == 1:
        return Fopdt(k, float(fit.x[1]), theta, "step-response fit")
    t1, t2 = sorted((float(v) for v in fit.x[1:]), reverse=True)
    return Sopdt(k, t1, t2, theta, "step-response fit")


def reduce(num, den, dead_time_s: float = 0.0, order: int = 1) -> Fopdt | Sopdt:
    """The half rule where it applies, else the step-response fit (`fit_step`)."""
    try:
        return half_rule(num, den, dead_time_s, order)
    except ValueError:
        return fit_step(num, den, dead_time_s, order)


def simc_pi(m: Fopdt, tau_c_s: float | None = None) -> RuleGains:
    """SIMC PI: ``Kc = tau/(k (tau_c + theta))``, ``tauI = min(tau, 4 (tau_c + theta))``;
    ``tau_c`` defaults to ``theta`` (tight control)."""
    tau_c = m.theta_s if tau_c_s is None else tau_c_s
    _check_delay(tau_c + m.theta_s)
    kc = m.tau_s / (m.k * (tau_c + m.theta_s))
    ti = min(m.tau_s, 4.0 * (tau_c + m.theta_s))
    return RuleGains("simc-pi", kc, kc / ti, 0.0, m)


def simc_pid(m: Sopdt, tau_c_s: float | None = None) -> RuleGains:
    """SIMC PID on a second order plus dead time, in series form ``Kc (1 + 1/(tauI s))
    (1 + tauD s)`` with ``tauD = tau2``, converted to parallel: ``kp = Kc (1 + tauD/tauI)``,
    ``ki = Kc/tauI``, ``kd = Kc tauD``."""
    tau_c = m.theta_s if tau_c_s is None else tau_c_s
    _check_delay(tau_c + m.theta_s)
    kc = m.tau1_s / (m.k * (tau_c + m.theta_s))
    ti = min(m.tau1_s, 4.0 * (tau_c + m.theta_s))
    td = m.tau2_s
    return RuleGains("simc-pid", kc * (1.0 + td / ti), kc / ti, kc * td, m)


def amigo_pi(m: Fopdt) -> RuleGains:
    """AMIGO PI: ``K = 0.15/Kp + (0.35 - L T/(L + T)^2) T/(Kp L)``,
    ``Ti = 0.35 L + 13 L T^2 / (T^2 + 12 L T + 7 L^2)``."""
    kp_, t, lag = m.k, m.tau_s, m.theta_s
    _check_delay(lag)
    k = 0.15 / kp_ + (0.35 - lag * t / (lag + t) ** 2) * t / (kp_ * lag)
    ti = 0.35 * lag + 13.0 * lag * t * t / (t * t + 12.0 * lag * t + 7.0 * lag * lag)
    return RuleGains("amigo-pi", k, k / ti, 0.0, m)


def amigo_pid(m: Fopdt) -> RuleGains:
    """AMIGO PID: ``K = (0.2 + 0.45 T/L)/Kp``, ``Ti = (0.4 L + 0.8 T) L / (L + 0.1 T)``,
    ``Td = 0.5 L T / (0.3 L + T)``."""
    kp_, t, lag = m.k, m.tau_s, m.theta_s
    _check_delay(lag)
    k = (0.2 + 0.45 * t / lag) / kp_
    ti = (0.4 * lag + 0.8 * t) * lag / (lag + 0.1 * t)
    td = 0.5 * lag * t / (0.3 * lag + t)
    return RuleGains("amigo-pid", k, k / ti, k * td, m)


def _check_delay(theta_s: float) -> None:
    if not theta_s > 0:
        raise ValueError("the rule needs a dead time > 0 (the loop's own is always there)")


def baselines(num, den, dead_time_s: float) -> list[RuleGains]:
    """SIMC PI and PID, AMIGO PI and PID for the plant ``num/den`` with ``dead_time_s`` of
    dead time in all (the plant's and the loop's: `loop_dead_time_s`)."""
    first = reduce(num, den, dead_time_s, 1)
    second = reduce(num, den, dead_time_s, 2)
    fit = first if first.source == "step-response fit" else fit_step(num, den, dead_time_s, 1)
    return [simc_pi(first), simc_pid(second), amigo_pi(fit), amigo_pid(fit)]
