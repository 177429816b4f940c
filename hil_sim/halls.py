"""Hall sensors: the 3-bit state from the rotor's electrical angle, and the edges a board sees.

Three sensors 120 electrical degrees apart, each high for 180 degrees.  The state sequence for
increasing electrical angle is the firmware's own `firmware.hall.FORWARD_SEQUENCE` (one
definition); sector j of the healthy sensors spans [60 j, 60 j + 60) electrical degrees.

Faults, each off by default:

* ``offsets_deg``: each sensor's placement error in electrical degrees (its two edges move).
* ``dead_sensor``/``dead_level``: one sensor stuck at 0 or 1 (its edges vanish, and the
  states 0b000 or 0b111 appear).
* ``glitch_hz``/``glitch_us``: spurious pulses, a Poisson process of ``glitch_hz`` per second,
  each toggling a random sensor for ``glitch_us``.
* ``jitter_us``: the standard deviation of each time stamp's latency (IRQ latency; never
  early, stamps stay in order): late by a uniform random 0..sqrt(12) jitter_us, whose std is
  jitter_us.  The same meaning as the tuner's ``--edge-jitter-us``
  (`host.tuning.engine.hall_noise_rpm`), so a plant jittered by J is what a tuning for J
  expects.  A stamp pushed past the end of a period is delivered in the next.

Time stamps are integer microseconds, the reading of a free-running 1 us counter (floor).
"""

from __future__ import annotations

import bisect
import math
import random

from firmware.hall import FORWARD_SEQUENCE

TWO_PI = 2.0 * math.pi
JITTER_RANGE_PER_STD = math.sqrt(12.0)  # a uniform latency 0..R has std R / sqrt(12)
_SECTOR_RAD = TWO_PI / 6


def _rise_sectors():
    """For each sensor bit, the healthy sector at whose start it turns on."""
    seq = FORWARD_SEQUENCE
    rises = []
    for bit in range(3):
        m = 1 << bit
        rises.append(next(j for j in range(6) if seq[j] & m and not seq[j - 1] & m))
    return rises


class HallSensors:
    """The hall sensors of one motor; see the module docstring.

    Parameters
    ----------
    offsets_deg : 3 floats
        Placement error of sensors (bit 0, 1, 2), electrical degrees.
    dead_sensor : int or None
        Index (bit) of a stuck sensor; ``dead_level`` (0 or 1) is what it reads.
    jitter_us : float
        Standard deviation of the time-stamp latency, us (uniform over 0..sqrt(12) jitter_us).
    glitch_hz, glitch_us : float
        Mean glitch rate (1/s) and glitch width (us).
    seed : int
        Seeds the jitter and glitch draws (nothing else is random).
    """

    def __init__(self, offsets_deg=(0.0, 0.0, 0.0), dead_sensor=None, dead_level=0,
                 jitter_us=0.0, glitch_hz=0.0, glitch_us=2.0, seed=0):
        if len(offsets_deg) != 3:
            raise ValueError("offsets_deg needs one offset per sensor (3)")
        if not (0 <= jitter_us < math.inf and glitch_hz >= 0 and glitch_us > 0):
            raise ValueError("jitter_us and glitch_hz must be >= 0 (jitter_us finite), "
                             "glitch_us > 0")
        self._rng = random.Random(seed)
        self._build_table(offsets_deg)
        self.jitter_us = float(jitter_us)
        self.glitch_us = float(glitch_us)
        self.set_dead_sensor(dead_sensor, dead_level)
        self.set_glitch_rate(glitch_hz, 0.0)
        self._true = self._obs = self.state_at(0.0)
        self._mask = 0  # sensors inside a glitch pulse now
        self._pending = []  # (t_us float, kind, value) beyond the last period's end
        self._late = []  # (t_us int, state) stamped beyond the last period's end
        self._last_stamp_us = -1

    # -- geometry ------------------------------------------------------------------------

    def _build_table(self, offsets_deg):
        edges = []
        for bit, sector in enumerate(_rise_sectors()):
            rise_rad = sector * _SECTOR_RAD + math.radians(offsets_deg[bit])
            edges += [rise_rad % TWO_PI, (rise_rad + math.pi) % TWO_PI]
        self._rise_rad = [(s * _SECTOR_RAD + math.radians(o)) for s, o in
                          zip(_rise_sectors(), offsets_deg, strict=True)]
        self._edge_rad = sorted(edges)
        nxt = self._edge_rad[1:] + [self._edge_rad[0] + TWO_PI]
        self._sector_state = [self._geometric_state(0.5 * (a + b))
                              for a, b in zip(self._edge_rad, nxt, strict=True)]

    def _geometric_state(self, theta_e_rad):
        state = 0
        for bit, rise in enumerate(self._rise_rad):
            if (theta_e_rad - rise) % TWO_PI < math.pi:
                state |= 1 << bit
        return state

    def _count(self, theta_e_rad):
        """Index + 1 of the last edge at or below theta_e_rad (edges numbered over all turns)."""
        turns = math.floor(theta_e_rad / TWO_PI)
        return 6 * turns + bisect.bisect_right(self._edge_rad, theta_e_rad - turns * TWO_PI)

    def state_at(self, theta_e_rad):
        """The true (fault-free timing, placement included) state at an electrical angle."""
        return self._sector_state[(self._count(theta_e_rad) - 1) % 6]

    def crossings(self, theta_e_a_rad, theta_e_b_rad):
        """Edges passed moving monotonically from angle a to b (electrical rad).

        Returns a list of (edge angle - a in rad, true state after the edge), in the order
        they are passed.
        """
        na, nb = self._count(theta_e_a_rad), self._count(theta_e_b_rad)
        out = []
        edge, state = self._edge_rad, self._sector_state
        if nb > na:
            for n in range(na, nb):
                out.append((TWO_PI * (n // 6) + edge[n % 6] - theta_e_a_rad, state[n % 6]))
        else:
            for n in range(na - 1, nb - 1, -1):
                out.append((TWO_PI * (n // 6) + edge[n % 6] - theta_e_a_rad,
                            state[(n - 1) % 6]))
        return out

    def segment_edges(self, theta_e_rad, pole_pairs, theta_fun, dtheta_rad, t_s, t_run_s, out,
                      crossings=None):
        """Solve the times of the edges passed in one monotone segment of motion.

        Parameters
        ----------
        theta_e_rad : float
            Electrical angle at the segment start (rad).
        pole_pairs : int
        theta_fun : ExpSum
            Mechanical angle moved since the segment start (rad) against time (s), monotone.
        dtheta_rad : float
            ``theta_fun.at(t_run_s)``.
        t_s, t_run_s : float
            Segment start after the period start, and its length (s).
        out : list
            Receives (time after the period start in us, true state after the edge).
        crossings : list, optional
            ``self.crossings(...)`` of the segment, if the caller has it.
        """
        if crossings is None:
            crossings = self.crossings(theta_e_rad, theta_e_rad + pole_pairs * dtheta_rad)
        t_lo, f_lo = 0.0, 0.0
        for dphi, state in crossings:
            level = dphi / pole_pairs
            t_lo = theta_fun.solve(level, t_lo, t_run_s, f_lo, dtheta_rad)
            f_lo = level
            out.append(((t_s + t_lo) * 1e6, state))

    # -- faults --------------------------------------------------------------------------

    def set_dead_sensor(self, sensor, level=0):
        """Stick sensor ``sensor`` (0..2) at ``level`` (0/1); None revives all sensors."""
        if sensor is None:
            self._keep, self._force = 0b111, 0
            return
        if sensor not in (0, 1, 2) or level not in (0, 1):
            raise ValueError("dead_sensor must be 0..2 and dead_level 0 or 1")
        self._keep = 0b111 & ~(1 << sensor)
        self._force = level << sensor

    def set_glitch_rate(self, glitch_hz, now_us):
        """Change the glitch rate (1/s) from ``now_us`` on."""
        if glitch_hz < 0:
            raise ValueError("glitch_hz must be >= 0")
        self.glitch_hz = float(glitch_hz)
        self._next_glitch_us = now_us + self._gap_us()

    def _gap_us(self):
        if self.glitch_hz == 0.0:
            return math.inf
        return self._rng.expovariate(self.glitch_hz) * 1e6

    @property
    def faulty(self):
        return (self.jitter_us > 0 or self.glitch_hz > 0 or self._keep != 0b111
                or bool(self._pending) or bool(self._late))

    # -- edges ---------------------------------------------------------------------------

    @property
    def state(self):
        """The observed state now (after faults)."""
        return self._obs

    def start(self, theta_e_rad):
        """Set the sensors at a rotor angle without producing edges."""
        self._true = self.state_at(theta_e_rad)
        self._obs = (self._true & self._keep) | self._force

    def observe(self, true_edges, t0_us, dt_us):
        """The edges a board stamps in the period (t0_us, t0_us + dt_us].

        Parameters
        ----------
        true_edges : list of (float, int)
            (time after t0_us in us, true state after the edge), in time order.
        t0_us, dt_us : int
            Period start and length, us.

        Returns
        -------
        list of (int, int)
            (t_us, observed state), t_us the integer microsecond stamp.
        """
        if not self.faulty:
            out = [(t0_us + int(t_rel), s) for t_rel, s in true_edges]
            if true_edges:
                self._true = self._obs = true_edges[-1][1]
            return out
        return self._observe_faulty(true_edges, t0_us, t0_us + dt_us)

    def _observe_faulty(self, true_edges, t0_us, t_end_us):
        events = self._pending + [(t0_us + t, 0, s) for t, s in true_edges]
        while self._next_glitch_us <= t_end_us:
            bit = 1 << self._rng.randrange(3)
            events += [(self._next_glitch_us, 1, bit),
                       (self._next_glitch_us + self.glitch_us, 1, bit)]
            self._next_glitch_us += self._gap_us()
        events.sort(key=lambda e: e[0])
        self._pending = [e for e in events if e[0] > t_end_us]
        late, self._late = self._late, []
        out = [e for e in late if e[0] <= t_end_us]
        self._late = [e for e in late if e[0] > t_end_us]
        for t_us, kind, value in events:
            if t_us > t_end_us:
                break
            if kind == 0:
                self._true = value
            else:
                self._mask ^= value
            state = ((self._true ^ self._mask) & self._keep) | self._force
            self._emit(t_us, state, t_end_us, out)
        return out

    def _emit(self, t_us, state, t_end_us, out):
        if state == self._obs:
            return
        self._obs = state
        if self.jitter_us:  # no draw without jitter: the glitches' sequence stays the seed's
            t_us += self._rng.random() * JITTER_RANGE_PER_STD * self.jitter_us
        stamp = math.floor(t_us)
        stamp = max(stamp, self._last_stamp_us)
        self._last_stamp_us = stamp
        (out if stamp <= t_end_us else self._late).append((stamp, state))
