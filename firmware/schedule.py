"""Gain scheduling: a table of gains by speed, run as a grid of precomputed coefficient sets.

A table is 2..8 points ``(rpm_q4, kp_q23, ki_q23, kd_q23)``, rpm strictly increasing.  Each
segment between two points is cut into ``k = 15 // (n - 1)`` equal steps, so the grid has
``(n - 1) * k + 1`` entries (at most 16) and every table point is an entry.  Entry ``m`` of
segment ``j`` has the gains ``g[j] + floor(((g[j+1] - g[j]) * 2m + k) / 2k)`` (each gain
linearly interpolated in q23 integers, rounded to nearest, half up); `grid` computes them.

The running rule (`index`, allocation-free, every intermediate < 2**21): the scheduling speed
``x_q4`` at or below the first point gives entry 0, at or above the last the last entry; in
between, in the segment ``r[j] <= x < r[j+1]``, the nearest entry (half up):
``j*k + ((x - r[j]) * 2k + d) // 2d`` with ``d = r[j+1] - r[j]``.

`Schedule` holds the table and each entry's `firmware.pid.step_coefficients` tuple, made when
the table arrives (main loop, allocates); `Pid.step` picks the entry for its slewed setpoint
and, when it changes, swaps its tuple in bumplessly (docs/firmware.md, "Gain scheduling").
The host's tuner imports this module for the very same integers.
"""

from firmware.fixedpoint import RPM_MAX_Q4, const
from firmware.pid import step_coefficients

_POINTS_MAX = const(8)
_STEPS = const(15)  # grid steps over the whole table: at most 16 entries


def steps(n):
    """Grid steps per segment of an n-point table."""
    return _STEPS // (n - 1)


def check(points, rate_hz, d_filter_hz):
    """The first bad value of a table (or of its first points) as ``(point, field)``, field 0
    rpm (not above the point before, or outside 0..RPM_MAX_Q4), 1 kp, 2 ki, 3 kd (out of
    range, or kd too large for this rate and filter); ``(8, 0)`` for more than 8 points; None
    if good.  A complete table also needs at least 2 points."""
    if len(points) > _POINTS_MAX:
        return _POINTS_MAX, 0
    prev = -1
    for i in range(len(points)):
        pt = points[i]
        if not prev < pt[0] <= RPM_MAX_Q4:
            return i, 0
        prev = pt[0]
        for f in range(1, 4):
            try:
                g = [0, 0, 0]
                g[f - 1] = pt[f]
                step_coefficients(g[0], g[1], g[2], rate_hz, d_filter_hz)
            except ValueError:
                return i, f
    return None


def grid(points):
    """The grid's gains: a list of ``(kp_q23, ki_q23, kd_q23)``, entry by entry (module
    docstring)."""
    n = len(points)
    k = steps(n)
    out = []
    for j in range(n - 1):
        a = points[j]
        b = points[j + 1]
        for m in range(k):
            out.append(tuple(a[f] + ((b[f] - a[f]) * 2 * m + k) // (2 * k) for f in (1, 2, 3)))
    last = points[n - 1]
    out.append((last[1], last[2], last[3]))
    return out


def index(rpm_q4, k, x_q4):
    """The grid entry for the scheduling speed ``x_q4`` (module docstring): ``rpm_q4`` the
    table's speeds, ``k`` its steps per segment.  Allocation-free."""
    n = len(rpm_q4)
    if x_q4 <= rpm_q4[0]:
        return 0
    if x_q4 >= rpm_q4[n - 1]:
        return (n - 1) * k
    j = 0
    while x_q4 >= rpm_q4[j + 1]:
        j += 1
    r = rpm_q4[j]
    d = rpm_q4[j + 1] - r
    return j * k + ((x_q4 - r) * 2 * k + d) // (2 * d)


class Schedule:
    """A table ready to run: ``points`` as given (tuples), ``rpm_q4`` their speeds, ``k`` the
    steps per segment, ``coeffs`` each grid entry's step coefficients, ``at`` the entry last
    picked.  ValueError for a table `check` refuses or of fewer than 2 points."""

    def __init__(self, points, rate_hz, d_filter_hz):
        if len(points) < 2 or check(points, rate_hz, d_filter_hz) is not None:
            raise ValueError("table")
        self.points = tuple(tuple(pt) for pt in points)
        self.rpm_q4 = tuple(pt[0] for pt in points)
        self.k = steps(len(points))
        self.coeffs = [step_coefficients(g[0], g[1], g[2], rate_hz, d_filter_hz)
                       for g in grid(points)]
        self.at = 0
        self._x = 1 << 20  # the speed last picked for (none yet: outside every rpm_q4)

    def pick(self, x_q4):
        """The coefficients of the entry for ``x_q4`` (allocation-free; the control step).  A
        speed held since the last pick costs one comparison."""
        if x_q4 != self._x:  # the entry first, then the speed: a pick the control IRQ
            i = index(self.rpm_q4, self.k, x_q4)  # interrupts is done again there
            self.at = i
            self._x = x_q4
            return self.coeffs[i]
        return self.coeffs[self.at]
