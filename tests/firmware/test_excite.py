"""firmware.excite in CPython and MicroPython: signals exact, integer-only, allocation-free."""

import math

from firmware.excite import Chirp, Prbs, Relay, Step, sin_q14
from firmware.protocol_host import (
    RELAY_ABORT_AMPLITUDE,
    RELAY_ABORT_OVERSPEED,
    RELAY_ABORT_TIMEOUT,
    RELAY_DONE,
    RELAY_IDLE,
    RELAY_RUNNING,
    describing_ku,
    relay_ultimate,
)
from heap import BOARD_INT_MAX, no_alloc


def _raises(fn, *args):
    try:
        fn(*args)
    except ValueError:
        return True
    return False


def test_sin_table_is_accurate_everywhere_on_the_circle():
    worst = 0
    for k in range(0, 1 << 29, 1 << 17):  # 4096 phases
        exact = math.sin(2 * math.pi * k / (1 << 29)) * 16384
        worst = max(worst, abs(sin_q14(k) - exact))
    assert worst < 2.0, worst
    assert sin_q14(0) == 0 and sin_q14(1 << 27) == 16384 and sin_q14(3 << 27) == -16384
    assert sin_q14((1 << 29) - 1) <= 0


def test_step_holds_its_amplitude_for_its_duration():
    s = Step()
    s.configure(-1234, 5)
    s.start()
    out = [s.step() for _ in range(7)]
    assert out == [-1234] * 5 + [0, 0] and s.done
    s.configure(77, 0)  # until stopped
    s.start()
    assert [s.step() for _ in range(1000)] == [77] * 1000 and not s.done


def _prbs_bits(order, seed=1, bit_steps=1):
    g = Prbs()
    g.configure(100, order, seed, bit_steps)
    g.start()
    out = []
    while True:
        v = g.step()
        if g.done:
            return out
        out.append(v)


def test_prbs_is_maximal_length_for_every_order():
    for order in range(3, 17):
        bits = _prbs_bits(order)
        n = (1 << order) - 1
        assert len(bits) == n
        assert bits.count(100) == 1 << (order - 1)  # a maximal sequence: one more 1 than 0s
        assert bits.count(-100) == n - (1 << (order - 1))


def test_prbs_period_is_exact_and_seed_shifts_it():
    order = 7
    g = Prbs()
    g.configure(100, order, 1, 1, 2 * 127)
    g.start()
    two = [g.step() for _ in range(254)]
    assert two[:127] == two[127:]  # periodic with period 2**7 - 1 exactly
    other = _prbs_bits(order, seed=0x55)
    assert other != two[:127]
    assert any(other == two[k:k + 127] for k in range(127))  # the same sequence, shifted


def test_prbs_holds_each_bit():
    held = _prbs_bits(5, bit_steps=4)
    plain = _prbs_bits(5)
    assert held == [b for b in plain for _ in range(4)]


def test_prbs_and_chirp_refuse_bad_settings():
    g = Prbs()
    assert _raises(g.configure, 100, 2, 1, 1)
    assert _raises(g.configure, 100, 5, 0, 1)
    assert _raises(g.configure, 100, 5, 32, 1)
    assert _raises(g.configure, 40000, 5, 1, 1)
    c = Chirp()
    assert _raises(c.configure, 100, 100, 100_000, 100, 5000)  # 100 Hz at 200 Hz: Nyquist
    assert _raises(c.configure, 100, 100, 1000, 0, 5000)


def _zero_crossings(xs):
    return sum(1 for a, b in zip(xs, xs[1:]) if a < 0 <= b)


def test_chirp_sweeps_from_f0_to_f1():
    c = Chirp()
    rate = 1000
    n = 10 * rate  # 10 s from 1 Hz to 21 Hz: 110 cycles in all
    c.configure(10000, 1000, 21000, n, 1_000_000 // rate)
    c.start()
    xs = [c.step() for _ in range(n)]
    assert c.step() == 0 and c.done
    assert xs[0] == 0 and max(xs) <= 10000 and min(xs) >= -10000
    assert max(xs) >= 9990
    assert abs(_zero_crossings(xs) - 110) <= 1
    first = _zero_crossings(xs[:rate])  # about 2 Hz mean over the first second
    last = _zero_crossings(xs[-rate:])  # about 20 Hz over the last
    assert abs(first - 2) <= 1 and abs(last - 20) <= 1, (first, last)


def test_chirp_down_and_constant():
    c = Chirp()
    c.configure(5000, 5000, 5000, 2000, 1000)  # 5 Hz for 2 s at 1 kHz
    c.start()
    xs = [c.step() for _ in range(2000)]
    assert _zero_crossings(xs) in (9, 10)
    c.configure(5000, 20000, 1000, 2000, 1000)  # down-chirp: the phase still advances
    c.start()
    xs = [c.step() for _ in range(2000)]
    assert abs(_zero_crossings(xs) - 21) <= 1


class _Plant:
    """Integrating plant with a dead time of `delay` steps: the relay oscillates."""

    def __init__(self, delay, gain_q4_per_step, rpm0_q4):
        self.buf = [0] * delay
        self.k = 0
        self.rpm_q4 = rpm0_q4
        self.gain = gain_q4_per_step

    def step(self, duty_q27, bias_q27):
        self.buf[self.k] = duty_q27 - bias_q27
        self.k = (self.k + 1) % len(self.buf)
        self.rpm_q4 += (self.buf[self.k] * self.gain) >> 27


def test_relay_measures_a_known_oscillation():
    # integrator + dead time L, relay +-d, no hysteresis: the limit cycle has period 4L and a
    # triangle wave of amplitude a = gain * d * L, whatever the start
    r = Relay()
    amp_q27 = 1 << 24  # d = 1/8 duty
    r.configure(amp_q27, 0, 4, 100_000, 4000, 32000)
    plant = _Plant(10, 64, 3200)  # L = 10 steps; 64 rpm_q4 per step at full duty offset
    bias = 1 << 26
    r.start(3200, plant.rpm_q4, bias)
    n = 0
    while r.state == RELAY_RUNNING:
        plant.step(r.step(plant.rpm_q4), bias)
        n += 1
        assert n < 10_000
    assert r.state == RELAY_DONE and r.cycles_done == 4
    period = (r.high_steps + r.low_steps) / 4
    assert abs(period - 40) <= 1, period  # 4 L
    a_q4 = r.pp_sum_q4 / 8
    assert abs(a_q4 - 64 / 8 * 10) <= 9, a_q4  # gain * d * L = 80 rpm_q4 (a triangle)
    ku, pu_s = relay_ultimate(r.result(), 5000)
    assert abs(pu_s - 0.2) < 0.01
    assert abs(ku - 4 * 0.125 / (math.pi * a_q4 / 16)) < 1e-9


def test_relay_ku_is_the_describing_function_with_hysteresis():
    # integrator + dead time, hysteresis h: the triangle overshoots the switching levels +-h by
    # gain * d * L, so a = gain d L + h; Ku = 4 d / (pi sqrt(a^2 - h^2)), not 4 d / (pi a)
    r = Relay()
    amp_q27, hyst_q4 = 1 << 24, 40
    r.configure(amp_q27, hyst_q4, 6, 100_000, 4000, 32000)
    plant = _Plant(10, 64, 3200)
    r.start(3200, plant.rpm_q4, 1 << 26)
    while r.state == RELAY_RUNNING:
        plant.step(r.step(plant.rpm_q4), 1 << 26)
    res = r.result()
    assert res[:4] == (RELAY_DONE, 6, amp_q27 >> 12, hyst_q4)
    assert res[4:] == (r.high_steps, r.low_steps, r.pp_sum_q4)
    a = r.pp_sum_q4 / (2 * 16 * 6)
    assert abs(a - (80 + 40) / 16) <= 9 / 16, a
    ku, pu_s = relay_ultimate(r.result(), 5000)
    d, h = 0.125, 40 / 16
    assert abs(ku - 4 * d / (math.pi * math.sqrt(a * a - h * h))) < 1e-12
    assert ku > 1.05 * 4 * d / (math.pi * a)  # 1/sqrt(1 - (h/a)^2) = 1.06
    assert abs(describing_ku(d, a, 0) - 4 * d / (math.pi * a)) < 1e-12
    assert describing_ku(d, h, h) is None  # the hysteresis, not the loop, set the amplitude
    assert relay_ultimate((RELAY_DONE, 3, 4096, 32, 30, 30, 6 * 32), 5000) is None  # a = h


def test_relay_aborts():
    r = Relay()
    assert r.step(1600) == 0 and r.state == RELAY_IDLE  # not started: no duty, no crash
    r.configure(1 << 24, 0, 4, 50, 4000, 32000)
    r.start(1600, 1600, 1 << 26)
    for _ in range(51):
        r.step(1600)  # no oscillation at all: the timeout ends it
    assert r.state == RELAY_ABORT_TIMEOUT
    assert r.step(1600) == 1 << 26  # finished: the bias, no relay
    r.configure(1 << 24, 0, 4, 1000, 100, 32000)
    r.start(1600, 1600, 1 << 26)
    r.step(1600 + 101)
    assert r.state == RELAY_ABORT_AMPLITUDE
    r.configure(1 << 24, 0, 4, 1000, 4000, 2000)
    r.start(1600, 1600, 1 << 26)
    r.step(2001)
    assert r.state == RELAY_ABORT_OVERSPEED
    assert relay_ultimate(r.result(), 5000) is None


def test_generators_allocate_nothing_and_stay_small():
    c = Chirp()
    c.configure(32767, 65535, 1, 600_000, 1000)  # 65 Hz down to 1 mHz, 10 minutes at 1 kHz
    c.start()
    out = [0]

    def chirp(i):
        out[0] = c.step()

    no_alloc(chirp, 20_000, "Chirp.step")
    assert c._phase <= BOARD_INT_MAX and c._inc <= BOARD_INT_MAX and c._rem < c.n_steps
    g = Prbs()
    g.configure(32767, 16, 0xFFFF, 1)
    g.start()
    no_alloc(lambda i: g.step(), 70_000, "Prbs.step")
    assert g.done
    s = Step()
    s.configure(-32767, 100)
    s.start()
    no_alloc(lambda i: s.step(), 200, "Step.step")
    r = Relay()
    r.configure(1 << 27, 3200, 100, (1 << 28) - 1, 32767, 32767)
    r.start(16000, 16000, 1 << 27)
    no_alloc(lambda i: r.step(19300 if i & 8 else 12700), 2000, "Relay.step")
    assert r.state == RELAY_DONE and r.cycles_done == 100
