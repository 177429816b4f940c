"""firmware.trial in CPython and MicroPython: each reason to revert, and none for a good loop."""

from firmware.fixedpoint import DUTY_ONE
from firmware.protocol import FAULT_BRAKE, FAULT_HALL
from firmware.protocol_host import (
    R_CHATTER,
    R_EXCURSION,
    R_FAULT,
    R_GROWING,
    R_HOST,
    R_NONE,
    R_OSCILLATION,
    R_SILENCE,
    R_STOPPED,
    R_TIMEOUT,
    TRIAL_KEPT,
    TRIAL_REVERTED,
    TRIAL_RUNNING,
)
from firmware.trial import Trial
from heap import no_alloc

_MAX = DUTY_ONE * 95 // 100
_HALF = DUTY_ONE // 2
_BAND = 3 * 16  # 3 rpm
_LIMIT = 100 * 16


def _trial(window=2000, faults=0):
    t = Trial(600)  # 3 s at 200 Hz
    t.start(("fallback",), window, _BAND, _LIMIT, faults, _HALF)
    return t


def _wave(t, amp_q4, period, steps, growth_num=1, growth_den=1, offset=0):
    """A triangle wave of error (integer), its amplitude scaled each half period; the first
    non-zero reason and the step it came at."""
    amp = amp_q4
    for k in range(steps):
        ph = k % period
        if k and ph % (period // 2) == period // 4:  # at a zero crossing
            amp = amp * growth_num // growth_den
        q = period // 4
        if ph < q:
            e = amp * ph // q
        elif ph < 3 * q:
            e = amp - amp * (ph - q) // q
        else:
            e = -amp + amp * (ph - 3 * q) // q
        r = t.check(e + offset, _HALF, _MAX, 0, 0)
        if r:
            return r, k
    return R_NONE, steps


def test_a_damped_step_response_is_not_a_limit_cycle_and_the_window_ends_it():
    t = _trial(window=1000)
    r = R_NONE
    for k in range(1000):  # 10 rpm step error decaying with one 20 % overshoot
        e = 160 if k < 40 else -32 if k < 80 else 6 if k < 120 else 0
        r = t.check(e, _HALF, _MAX, 0, 0)
        if r:
            break
    assert (r, k) == (R_TIMEOUT, 999)  # only the window: nobody kept it
    assert t.stop(r) == 1 and t.state == TRIAL_REVERTED and t.reason == R_TIMEOUT  # calm
    assert t.peak_q4 == 160 and t.steps == 1000


def test_a_sustained_oscillation_beyond_the_band_reverts_in_three_periods():
    t = _trial()
    r, k = _wave(t, 10 * 16, 40, 2000)  # +-10 rpm at 5 Hz: a limit cycle
    assert r == R_OSCILLATION
    assert 100 <= k <= 130  # six crossings: the third period
    assert t.stop(r) == 2 and t.duty_q27 == _HALF  # restart from the duty before the trial


def test_noise_inside_the_band_is_no_oscillation():
    t = _trial(window=3000)
    r, _ = _wave(t, 2 * 16, 10, 2500)  # +-2 rpm of ripple, band 3 rpm
    assert r == R_NONE and t.state == TRIAL_RUNNING


def test_a_growing_envelope_reverts_before_the_limit_cycle_count():
    t = _trial()
    r, k = _wave(t, 4 * 16, 200, 2000, growth_num=5, growth_den=4)  # slow, growing
    assert r == R_GROWING, (r, k)
    assert k < 5 * 100  # before six crossings of this 1 s period


def test_duty_chattering_between_its_limits_reverts():
    t = _trial()
    r = R_NONE
    for k in range(2000):
        duty = 0 if (k // 5) % 2 else _MAX
        r = t.check(0, duty, _MAX, 0, 0)
        if r:
            break
    assert r == R_CHATTER and k < 30


def test_excursion_fault_and_silence_revert_at_once():
    t = _trial()
    assert t.check(_LIMIT + 1, _HALF, _MAX, 0, 0) == R_EXCURSION
    t = _trial(faults=FAULT_HALL)  # a flag already set when the trial began is not news
    assert t.check(0, _HALF, _MAX, FAULT_HALL, 0) == R_NONE
    assert t.check(0, _HALF, _MAX, FAULT_HALL | FAULT_BRAKE, 0) == R_FAULT
    t = _trial()
    assert t.check(0, _HALF, _MAX, 0, 1) == R_SILENCE


def test_keep_ends_the_supervision():
    t = _trial(window=10)
    assert t.running() == 1
    assert t.keep(1) == 0 and t.state == TRIAL_KEPT and t.running() == 0
    assert t.keep(1) == -1 and t.keep(0) == -1  # nothing to keep or revert any more
    for _ in range(20):
        assert t.check(_LIMIT * 2, 0, _MAX, 0xFF, 1) == R_NONE
    assert t.stop(R_TIMEOUT) == 0 and t.state == TRIAL_KEPT


def test_the_hosts_revert_and_a_stop_name_their_reason():
    t = _trial(window=10)
    assert t.keep(0) == 1 and t.state == TRIAL_REVERTED and t.reason == R_HOST
    t = _trial(window=10)
    assert t.stop() == 1 and t.state == TRIAL_REVERTED and t.reason == R_STOPPED


def test_check_allocates_nothing():
    t = _trial(window=100000)
    no_alloc(lambda i: t.check(((i % 40) - 20) * 16, (i % 7) * (DUTY_ONE // 7), _MAX, 0, 0),
             3000, "Trial.check")
