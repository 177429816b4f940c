"""Hall-sensor rpm estimator: edge time stamps in, signed rpm_q4 out.

Two halves, so the interrupt does almost nothing:

* `edge(t_us, state)` runs in the pin IRQ: it stores the time stamp and the
  3-bit hall state in preallocated rings and returns.
* `update(now_us)` runs in the control step: it drains the rings, filters
  glitches, follows the 6-state sequence for direction, and turns the span of
  the last `n_avg` edges into rpm.

Averaging over 6 edges (one electrical cycle, the default) cancels the unequal
sector widths of misplaced sensors.  Without edges the estimate decays as the
bound "the next edge has not come yet" allows, and is 0 after `timeout_us`.
Both halves allocate nothing and keep every intermediate inside +-2**30.
"""

from array import array

from firmware.fixedpoint import RPM_MAX_Q4, const
from firmware.ticks import ticks_diff

# Forward sequence for increasing electrical angle (120 degree sensors):
# 0b001 -> 0b011 -> 0b010 -> 0b110 -> 0b100 -> 0b101 -> 0b001.
FORWARD_SEQUENCE = (0b001, 0b011, 0b010, 0b110, 0b100, 0b101)
_INVALID = const(0xFF)
# state -> position in FORWARD_SEQUENCE; 0b000 and 0b111 cannot occur when healthy
_SECTOR = bytes((_INVALID, 0, 2, 1, 4, 5, 3, _INVALID))

_RING = const(64)  # raw edges buffered between two control steps (power of two)
_RING_MASK = const(63)
_Q4_RPM_US = const(160_000_000)  # rpm_q4 * us per edge-per-rev: 60e6 us/min * 16 / 6 edges

# fault bits of `fault`
FAULT_INVALID_STATE = const(1)  # 0b000 or 0b111 seen: a dead or disconnected sensor
FAULT_SKIPPED_STATE = const(2)  # a state jumped by 2 or 3 positions: missed edges


class HallRpm:
    """rpm estimator for 3 hall sensors; see the module docstring."""

    def __init__(self, pole_pairs=23, n_avg=6, timeout_us=250_000, min_edge_us=100):
        if not 1 <= pole_pairs <= 100:
            raise ValueError("pole_pairs")
        self._k_q4 = _Q4_RPM_US // pole_pairs  # rpm_q4 * us for one edge interval
        # rpm_q4 = (n * k + span / 2) // span with span < n * timeout: keep it a small int
        if not 1 <= n_avg <= 48 or n_avg * (self._k_q4 + timeout_us) > 0x3FFFFFFF:
            raise ValueError("n_avg")  # 1..48, n_avg * (1.6e8 / pole_pairs + timeout_us) < 2**30
        if not 1000 <= timeout_us <= 5_000_000:
            raise ValueError("timeout_us")
        if not 0 <= min_edge_us < 10_000:
            raise ValueError("min_edge_us")
        self.pole_pairs = pole_pairs
        self.n_avg = n_avg
        self.timeout_us = timeout_us
        self.min_edge_us = min_edge_us
        self._raw_t = array("i", [0] * _RING)
        self._raw_s = bytearray(_RING)
        self._head = 0  # written by edge() only
        self._tail = 0  # written by update() only
        self._hist = array("i", [0] * (n_avg + 1))  # accepted edge times, a ring
        self.glitches = 0
        self.invalid = 0
        self.skipped = 0
        self.overruns = 0
        self.fault = 0
        self.reset()

    def reset(self):
        """Forget the motion history (keeps the counters and the latched fault)."""
        self._tail = self._head
        self._pending = 0
        self._pend_t = 0
        self._pend_s = 0
        self._sector = _INVALID
        self.state = _INVALID  # the last hall state seen, 3 bits (0xFF: none since reset)
        self._last_t = 0
        self._n = 0  # edges in the averaging window
        self._k = 0  # next slot in _hist
        self.direction = 0
        self._hold_q4 = 0
        self.rpm_q4 = 0

    def clear_fault(self):
        self.fault = 0

    def edge(self, t_us, state):
        """Pin IRQ: record one edge.  A full ring drops the edge and counts an overrun."""
        h = self._head
        nxt = (h + 1) & _RING_MASK
        if nxt == self._tail:
            self.overruns += 1
            return
        self._raw_t[h] = t_us
        self._raw_s[h] = state
        self._head = nxt

    def update(self, now_us):
        """Control step: consume the new edges and return the signed speed in rpm_q4."""
        t = self._tail
        head = self._head
        while t != head:
            self._raw(self._raw_t[t], self._raw_s[t])
            t = (t + 1) & _RING_MASK
        self._tail = t
        if self._pending and ticks_diff(now_us, self._pend_t) >= self.min_edge_us:
            self._pending = 0
            self._accept(self._pend_t, self._pend_s)
        self.rpm_q4 = self._speed(now_us)
        return self.rpm_q4

    def _raw(self, t_us, state):
        # An edge is confirmed once the next one is at least min_edge_us later;
        # two edges closer than that are a glitch pulse and both are dropped.
        if self._pending:
            self._pending = 0
            if ticks_diff(t_us, self._pend_t) < self.min_edge_us:
                self.glitches += 1
                return
            self._accept(self._pend_t, self._pend_s)
        self._pending = 1
        self._pend_t = t_us
        self._pend_s = state

    def _accept(self, t_us, state):
        self.state = state & 7
        sector = _SECTOR[state & 7]
        if sector == _INVALID:
            self.invalid += 1
            self.fault |= FAULT_INVALID_STATE
            return
        last = self._sector
        self._sector = sector
        if last == _INVALID:  # first edge after a reset: a position, not yet a speed
            self._restart(t_us, 0)
            return
        step = (sector - last) % 6
        if step == 0:
            self.glitches += 1
            return
        if step != 1 and step != 5:
            self.skipped += 1
            self.fault |= FAULT_SKIPPED_STATE
            self._restart(t_us, self.rpm_q4 if self.rpm_q4 >= 0 else -self.rpm_q4)
            return
        direction = 1 if step == 1 else -1
        if direction != self.direction:  # reversal: the old intervals say nothing now
            self.direction = direction
            self._restart(t_us, 0)
            return
        self._push(t_us)

    def _restart(self, t_us, hold_q4):
        # hold_q4: the speed to report until the new window has an interval (a
        # missed edge says nothing about the speed, a reversal says it crossed 0)
        self._hold_q4 = hold_q4
        self._n = 0
        self._k = 0
        self._push(t_us)

    def _push(self, t_us):
        k = self._k
        self._hist[k] = t_us
        self._k = k + 1 if k < self.n_avg else 0
        if self._n < self.n_avg + 1:
            self._n += 1
        self._last_t = t_us

    def _speed(self, now_us):
        n = self._n - 1  # intervals in the window
        if n < 0:
            return 0
        since_us = ticks_diff(now_us, self._last_t)
        if since_us >= self.timeout_us:  # stopped: the next edge starts a new window
            self._n = 0
            self._k = 0
            return 0
        if n == 0:  # no interval yet
            return self._hold_q4 if self.direction >= 0 else -self._hold_q4
        h = self._hist
        full = self._n > self.n_avg  # oldest edge: slot _k once the ring is full, else 0
        oldest = self._k if full else 0
        span_us = ticks_diff(self._last_t, h[oldest])
        if span_us <= 0:
            return 0
        # If the next edge is later than the interval it replaces would have been,
        # the speed is at most what an edge arriving right now would give: this
        # decays smoothly to 0 and is exact again when the edge comes.
        if not self._pending:
            second = oldest + 1 if oldest < self.n_avg else 0
            late_us = span_us - ticks_diff(h[second], h[oldest]) + since_us
            if late_us > span_us:
                span_us = late_us
        rpm_q4 = (n * self._k_q4 + (span_us >> 1)) // span_us
        if rpm_q4 > RPM_MAX_Q4:
            rpm_q4 = RPM_MAX_Q4
        return rpm_q4 if self.direction >= 0 else -rpm_q4
