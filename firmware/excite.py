"""Identification excitation: step, PRBS, chirp and the relay (Astrom-Hagglund) test.

Step, Prbs and Chirp produce a signed offset in the units of their amplitude
(|offset| <= amplitude <= 32767); the application scales it to duty or rpm and
adds it to the operating point it started from.  The relay produces a duty.

Each generator has three halves: `configure(...)` from the main loop (validates,
precomputes, may allocate, raises ValueError), `start()` and `step()` from the
control step (integer only, allocation-free, every intermediate inside +-2**30).
After the last sample `done` is 1 and `step` returns 0.  A ValueError's message is the name of
the argument out of its range (a name the board has already: a sentence would cost its heap).
"""

from firmware.fixedpoint import const

_AMP_MAX = const(32767)

# sin(pi/2 * i/64) * 2**14, i = 0..64: a quarter wave, exact integers in every interpreter
_SIN_Q14 = (
    0, 402, 804, 1205, 1606, 2006, 2404, 2801, 3196, 3590, 3981, 4370, 4756, 5139, 5520, 5897,
    6270, 6639, 7005, 7366, 7723, 8076, 8423, 8765, 9102, 9434, 9760, 10080, 10394, 10702, 11003,
    11297, 11585, 11866, 12140, 12406, 12665, 12916, 13160, 13395, 13623, 13842, 14053, 14256,
    14449, 14635, 14811, 14978, 15137, 15286, 15426, 15557, 15679, 15791, 15893, 15986, 16069,
    16143, 16207, 16261, 16305, 16340, 16364, 16379, 16384,
)
_TURN = const(0x20000000)  # phase units per turn (2**29): phase + increment < 2**30
_PHASE_MASK = const(0x1FFFFFFF)
_HALF_TURN = const(0x10000000)  # the increment limit: below the Nyquist frequency

# Galois LFSR feedback masks (shift right, xor when the bit out is 1), maximal length for
# orders 3..16: x^3+x^2+1, x^4+x^3+1, ... x^16+x^15+x^13+x^4+1.
_TAPS = (0, 0, 0, 0x6, 0xC, 0x14, 0x30, 0x60, 0xB8, 0x110, 0x240, 0x500, 0xE08, 0x1C80,
         0x3802, 0x6000, 0xD008)

# Relay test states: the relay_result reply's `state` byte (named in firmware/protocol_host.py)
_RELAY_IDLE = const(0)
_RELAY_RUNNING = const(1)
_RELAY_DONE = const(2)
_RELAY_ABORT_OVERSPEED = const(3)
_RELAY_ABORT_TIMEOUT = const(4)
_RELAY_ABORT_AMPLITUDE = const(5)
_SETTLE_SWITCHES = const(8)  # relay switches ignored as the start transient (4 cycles)
_RPM_LIMIT = const(0x7FFF)


def sin_q14(phase):
    """sin(2 pi phase / 2**29) * 2**14 for phase in [0, 2**29), linear between table points."""
    quad = phase >> 27
    x = (phase >> 13) & 0x3FFF  # position in the quadrant: 64 table steps of 256
    if quad & 1:
        x = 0x4000 - x
    i = x >> 8
    s = _SIN_Q14[i]
    if i < 64:
        s += ((_SIN_Q14[i + 1] - s) * (x & 0xFF) + 128) >> 8
    return -s if quad & 2 else s


def _check_amp(amp):
    if not -_AMP_MAX <= amp <= _AMP_MAX:
        raise ValueError("amp")  # within +-32767


class Step:
    """amplitude for n_steps control periods (0: until stopped)."""

    def __init__(self):
        self.configure(0, 0)
        self.start()

    def configure(self, amp, n_steps):
        _check_amp(amp)
        if not 0 <= n_steps < 0x40000000:
            raise ValueError("n_steps")
        self.amp = amp
        self.n_steps = n_steps

    def start(self):
        self._k = 0
        self.done = 0

    def step(self):
        if self.n_steps:
            if self._k >= self.n_steps:
                self.done = 1
                return 0
            self._k += 1
        return self.amp


class Prbs:
    """Maximal-length PRBS: +-amplitude, each bit held bit_steps periods, n_bits bits.

    n_bits 0 means one full period of the sequence, 2**order - 1 bits.
    """

    def __init__(self):
        self.configure(1, 3, 1, 1)
        self.start()

    def configure(self, amp, order, seed, bit_steps, n_bits=0):
        _check_amp(amp)
        if not 3 <= order <= 16:
            raise ValueError("order")
        if not 1 <= seed < (1 << order):
            raise ValueError("seed")  # a nonzero state of the order-bit register
        if not 1 <= bit_steps <= 10_000 or not 0 <= n_bits <= 0x3FFFFFFF // bit_steps:
            raise ValueError("bit_steps")  # and n_bits * bit_steps < 2**30
        self.amp = amp
        self.order = order
        self.seed = seed
        self.bit_steps = bit_steps
        self.n_bits = n_bits or (1 << order) - 1
        self._taps = _TAPS[order]

    def length_steps(self):
        return self.n_bits * self.bit_steps

    def start(self):
        self._state = self.seed
        self._hold = 0
        self._bits = 0
        self._out = 0
        self.done = 0

    def step(self):
        if self._hold == 0:
            if self._bits >= self.n_bits:
                self.done = 1
                return 0
            s = self._state
            bit = s & 1
            s >>= 1
            if bit:
                s ^= self._taps
            self._state = s
            self._out = self.amp if bit else -self.amp
            self._bits += 1
            self._hold = self.bit_steps
        self._hold -= 1
        return self._out


def _increment(f_mhz, period_us):
    """Phase advance per control period for f_mhz millihertz, in 2**-29 turns."""
    return (f_mhz * period_us * _TURN + 500_000_000) // 1_000_000_000


class Chirp:
    """amplitude * sin(phase), frequency linear from f0 to f1 over n_steps (a linear chirp).

    The per-step phase increment ramps exactly (quotient and remainder, Bresenham
    style), so the last step runs at f1 and no rounding error accumulates.
    """

    def __init__(self):
        self.configure(0, 1000, 1000, 1, 5000)
        self.start()

    def configure(self, amp, f0_mhz, f1_mhz, n_steps, period_us):
        """ValueError("f0_mhz") or ("f1_mhz") if a frequency reaches half the rate."""
        _check_amp(amp)
        if not 1 <= n_steps < 0x20000000:
            raise ValueError("n_steps")
        inc0 = _increment(f0_mhz, period_us)
        inc1 = _increment(f1_mhz, period_us)
        if not 0 <= inc0 < _HALF_TURN:
            raise ValueError("f0_mhz")
        if not 0 <= inc1 < _HALF_TURN:
            raise ValueError("f1_mhz")
        self.amp = amp
        self.n_steps = n_steps
        self._inc0 = inc0
        d = inc1 - inc0
        self._dq = d // n_steps  # floor division: the remainder is in [0, n_steps)
        self._dr = d - self._dq * n_steps

    def start(self):
        self._phase = 0
        self._inc = self._inc0
        self._rem = 0
        self._k = 0
        self.done = 0

    def step(self):
        if self._k >= self.n_steps:
            self.done = 1
            return 0
        out = (self.amp * sin_q14(self._phase) + 8192) >> 14
        self._phase = (self._phase + self._inc) & _PHASE_MASK
        inc = self._inc + self._dq
        rem = self._rem + self._dr
        if rem >= self.n_steps:
            rem -= self.n_steps
            inc += 1
        self._inc = inc
        self._rem = rem
        self._k += 1
        return out


class Relay:
    """Astrom-Hagglund relay: duty = bias +- amp on the sign of (setpoint - rpm), hysteresis.

    After the start transient (the first 8 switches: a lightly damped loop's oscillation
    still grows over its first cycles) it measures `cycles` full
    oscillations, from one switch up to the next: the time high and low (in
    control periods) and the peak-to-peak rpm of each cycle.  `result()` gives
    these raw sums for the wire (the host's relay_result reply; the host computes Ku
    and Pu from them, firmware/protocol_host.py `relay_ultimate`).  Aborts on over-speed, on
    |setpoint - rpm| above the amplitude limit, and on the timeout; `state` says
    which.  The period's resolution is one control period over `cycles`: the
    sums are exact integers, so more cycles resolve it finer.
    """

    def __init__(self):
        self.state = _RELAY_IDLE
        self.configure(1, 0, 1, 1, _RPM_LIMIT, _RPM_LIMIT)
        self.setpoint_q4 = 0
        self.bias_q27 = 0  # what step() returns until start()
        self.high_steps = 0
        self.low_steps = 0
        self.pp_sum_q4 = 0
        self.cycles_done = 0

    def configure(self, amp_q27, hyst_q4, cycles, timeout_steps, limit_q4, overspeed_q4):
        if not 0 < amp_q27 <= 0x8000000:  # full duty
            raise ValueError("amp_q27")
        if not 0 <= hyst_q4 < limit_q4:
            raise ValueError("hyst_q4")
        if not 1 <= cycles <= 100:
            raise ValueError("cycles")
        if not 1 <= timeout_steps < 0x10000000:
            raise ValueError("timeout_steps")
        if not 0 < limit_q4 <= 0x7FFF:
            raise ValueError("limit_q4")
        if not 0 < overspeed_q4 <= 0x7FFF:
            raise ValueError("overspeed_q4")
        self.amp_q27 = amp_q27
        self.hyst_q4 = hyst_q4
        self.cycles = cycles
        self.timeout_steps = timeout_steps
        self.limit_q4 = limit_q4
        self.overspeed_q4 = overspeed_q4

    def start(self, setpoint_q4, rpm_q4, bias_q27):
        self.setpoint_q4 = setpoint_q4
        self.bias_q27 = bias_q27
        self._high = 1 if setpoint_q4 >= rpm_q4 else 0
        self._since = 0
        self._steps = 0
        self._switches = 0
        self._armed = 0
        self._max_q4 = rpm_q4
        self._min_q4 = rpm_q4
        self.high_steps = 0
        self.low_steps = 0
        self.pp_sum_q4 = 0
        self.cycles_done = 0
        self.state = _RELAY_RUNNING

    def running(self):
        """1 while the relay test runs."""
        return 1 if self.state == _RELAY_RUNNING else 0

    def step(self, rpm_q4):
        """One period: the measured speed -> the duty to apply (bias once finished)."""
        if self.state != _RELAY_RUNNING:
            return self.bias_q27
        self._steps += 1
        self._since += 1
        if rpm_q4 > self._max_q4:
            self._max_q4 = rpm_q4
        if rpm_q4 < self._min_q4:
            self._min_q4 = rpm_q4
        e = self.setpoint_q4 - rpm_q4
        a = rpm_q4 if rpm_q4 >= 0 else -rpm_q4
        if a > self.overspeed_q4:
            self.state = _RELAY_ABORT_OVERSPEED
        elif e > self.limit_q4 or e < -self.limit_q4:
            self.state = _RELAY_ABORT_AMPLITUDE
        elif self._steps > self.timeout_steps:
            self.state = _RELAY_ABORT_TIMEOUT
        elif self._high and e < -self.hyst_q4:
            self._switch(0, rpm_q4)
        elif not self._high and e > self.hyst_q4:
            self._switch(1, rpm_q4)
        if self.state != _RELAY_RUNNING:
            return self.bias_q27
        return self.bias_q27 + self.amp_q27 if self._high else self.bias_q27 - self.amp_q27

    def _switch(self, high, rpm_q4):
        self._switches += 1
        if self._armed:
            if high:  # the low half ends: a full cycle since the last switch up
                self.low_steps += self._since
                self.pp_sum_q4 += self._max_q4 - self._min_q4
                self.cycles_done += 1
                if self.cycles_done >= self.cycles:
                    self.state = _RELAY_DONE
            else:
                self.high_steps += self._since
        if high:
            if self._switches > _SETTLE_SWITCHES:
                self._armed = 1
            self._max_q4 = rpm_q4
            self._min_q4 = rpm_q4
        self._high = high
        self._since = 0

    # -- the result: main loop only (allocates) --

    def result(self):
        """(state, cycles, amplitude duty_q15, hysteresis rpm_q4, high_steps, low_steps,
        pp_sum rpm_q4): the raw measurement, as protocol.REPLY[T_RELAY_RESULT] sends it."""
        return (self.state, self.cycles_done, self.amp_q27 >> 12, self.hyst_q4,
                self.high_steps, self.low_steps, self.pp_sum_q4)
