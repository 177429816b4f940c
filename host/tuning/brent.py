"""Brent's root finder: scipy.optimize.brentq's steps, without importing scipy.optimize."""

from __future__ import annotations

import math
import sys

_RTOL = 4 * sys.float_info.epsilon  # scipy.optimize's least rtol, its default


def brentq(f, xa: float, xb: float, xtol: float, rtol: float = _RTOL,
           maxiter: int = 100) -> float:
    """The root of ``f`` in [xa, xb] by Brent's method, step for step as scipy.optimize.brentq
    takes them (its C loop: inverse quadratic or linear steps, bisection when they are not
    short enough, ``|step| >= (xtol + rtol |x|)/2``), so the same root to the bit without
    importing scipy.optimize.  ValueError when ``f`` does not change sign or is NaN,
    RuntimeError when ``maxiter`` steps do not converge."""

    def value(x: float) -> float:
        fx = float(f(x))
        if math.isnan(fx):
            raise ValueError(f"the function is NaN at x={x}")
        return fx

    x_prev, x_cur = float(xa), float(xb)
    f_prev, f_cur = value(x_prev), value(x_cur)
    if f_prev * f_cur > 0:
        raise ValueError("f(a) and f(b) must have different signs")
    if f_prev == 0:
        return x_prev
    if f_cur == 0:
        return x_cur
    x_blk = f_blk = s_prev = s_cur = 0.0
    for _ in range(maxiter):
        if f_prev != 0 and f_cur != 0 and (math.copysign(1.0, f_prev)
                                           != math.copysign(1.0, f_cur)):
            x_blk, f_blk = x_prev, f_prev  # the bracket's other end
            s_prev = s_cur = x_cur - x_prev
        if abs(f_blk) < abs(f_cur):  # keep the best estimate in x_cur
            x_prev, x_cur, x_blk = x_cur, x_blk, x_cur
            f_prev, f_cur, f_blk = f_cur, f_blk, f_cur
        delta = (xtol + rtol * abs(x_cur)) / 2
        s_bis = (x_blk - x_cur) / 2
        if f_cur == 0 or abs(s_bis) < delta:
            return x_cur
        if abs(s_prev) > delta and abs(f_cur) < abs(f_prev):
            if x_prev == x_blk:  # secant
                s_try = -f_cur * (x_cur - x_prev) / (f_cur - f_prev)
            else:  # inverse quadratic
                d_prev = (f_prev - f_cur) / (x_prev - x_cur)
                d_blk = (f_blk - f_cur) / (x_blk - x_cur)
                s_try = -f_cur * (f_blk * d_blk - f_prev * d_prev) / (d_blk * d_prev
                                                                       * (f_blk - f_prev))
            bound = abs(s_prev) if abs(s_prev) < 3 * abs(s_bis) - delta \
                else 3 * abs(s_bis) - delta
            if 2 * abs(s_try) < bound:
                s_prev, s_cur = s_cur, s_try
            else:
                s_prev = s_cur = s_bis
        else:
            s_prev = s_cur = s_bis
        x_prev, f_prev = x_cur, f_cur
        x_cur += s_cur if abs(s_cur) > delta else (delta if s_bis > 0 else -delta)
        f_cur = value(x_cur)
    raise RuntimeError(f"Brent's method did not converge in {maxiter} steps")
