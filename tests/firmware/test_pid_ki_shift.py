"""`coefficients`' ki-shift search against the linear scan it replaced, on every rate.

Plain functions and asserts only: tests/mp runs this very file in MicroPython (64-bit unix
port and 32-bit WebAssembly port, where the search's products are big ints).
"""

from firmware.fixedpoint import KI_MAX
from firmware.pid import coefficients, period_us
from lcg import Lcg

_KI_TOP = (KI_MAX << 23) - 1  # the largest ki_q23 the firmware accepts
_RATES = [r for r in range(50, 1001) if 1_000_000 % r == 0]  # 50, 64, 80, ..., 1000 Hz


def _linear_ki_shift(ki_q23, rate_hz):
    """The reference: the scan down from shift 29 that `coefficients` ran before."""
    dt_us = period_us(rate_hz)
    ki_shift = 29
    while True:
        ki_step = (ki_q23 * dt_us * (1 << ki_shift) + 500_000) // 1_000_000
        if ki_shift == 0 or ki_step * 65535 <= 1 << 29:
            return ki_step, ki_shift
        ki_shift -= 1


def _check(ki_q23, rate_hz, kp_q23=0, kd_q23=0):
    c = coefficients(kp_q23, ki_q23, kd_q23, rate_hz, 20)
    assert (c[1], c[2]) == _linear_ki_shift(ki_q23, rate_hz), (ki_q23, rate_hz, c)


def test_rates_are_the_firmwares():
    assert len(_RATES) == 14 and _RATES[0] == 50 and _RATES[-1] == 1000


def test_edges_give_the_linear_scans_shift():
    for rate_hz in _RATES:
        for ki_q23 in (0, 1, 2, 3, 1000, 1 << 23, _KI_TOP - 1, _KI_TOP):
            _check(ki_q23, rate_hz)
        assert coefficients(0, 0, 0, rate_hz, 20)[1:3] == (0, 29)  # ki 0: the finest scale
        assert coefficients(0, _KI_TOP, 0, rate_hz, 20)[2] == 0  # max ki: shift 0


def test_every_shift_boundary_gives_the_linear_scans_shift():
    # ki_step(s) <= 8192 (= 2**29 // 65535) exactly while ki * dt * 2**s < 8192.5e6: around
    # each s's threshold the answer moves from s to s - 1.
    seen = [0] * 30
    for rate_hz in _RATES:
        dt_us = period_us(rate_hz)
        for s in range(1, 30):
            edge = 8_192_500_000 // (dt_us << s)
            for ki_q23 in range(edge - 2, edge + 3):
                if 0 <= ki_q23 <= _KI_TOP:
                    _check(ki_q23, rate_hz)
                    seen[coefficients(0, ki_q23, 0, rate_hz, 20)[2]] += 1
    # every shift a gain of at least 1 can get was an answer somewhere: ki_q23 = 1 at 1 kHz
    # gets 22 (2**22 * 1000 < 8192.5e6 < 2**23 * 1000); only ki 0 gets more (29)
    assert all(seen[:23]) and not any(seen[23:29]) and seen[29], seen


def test_random_gains_give_the_linear_scans_shift():
    rnd = Lcg(7)
    for rate_hz in _RATES:
        for _ in range(150):  # log-spread over 1 .. 2**28
            ki_q23 = rnd.below(1 << (1 + rnd.below(23))) << rnd.below(6)
            _check(ki_q23, rate_hz, kp_q23=rnd.below(1 << 23), kd_q23=rnd.below(1 << 16))
