"""firmware.schedule and the scheduled Pid, in CPython and both MicroPython ports.

The grid's gains and the rpm -> entry rule against independent integer references, the
table checks, and the scheduled step: the entries it runs, bumpless swaps, the hold, a
single set clearing the table, and no allocation (heap-locked in MicroPython).
Plain functions and asserts only: tests/mp runs this very file in MicroPython.
"""

from firmware.fixedpoint import DUTY_ONE, KD_MAX, KI_MAX, KP_MAX, RPM_MAX_Q4
from firmware.pid import Pid, step_coefficients
from firmware.schedule import Schedule, check, grid, index, steps
from heap import BOARD_INT_MAX, no_alloc

_RATE = 200
_DF = 20
# 100, 200, 300 rpm in rpm_q4; gains that rise, fall and stay
_TABLE = ((1600, 8389, 4194, 0), (3200, 16777, 12583, 839), (4800, 16777, 6291, 1677))


def _raises(fn):
    try:
        fn()
    except ValueError:
        return True
    return False


def test_steps_keep_the_grid_at_most_16_entries():
    for n in range(2, 9):
        k = steps(n)
        assert k >= 2 and (n - 1) * k + 1 <= 16
        assert (n - 1) * (k + 1) + 1 > 16  # one step more would pass 16


def test_grid_is_exact_at_the_points_and_rounds_between_them():
    g = grid(_TABLE)
    k = steps(3)
    assert k == 7 and len(g) == 15
    for j in range(3):
        assert g[j * k] == _TABLE[j][1:]
    # entry m of segment j: a + round((b - a) * m / k), half up, checked by cross-multiplying
    for j in range(2):
        for m in range(k + 1):
            for f in range(3):
                a = _TABLE[j][f + 1]
                b = _TABLE[j + 1][f + 1]
                v = g[j * k + m][f]
                # |v - (a + (b - a) m / k)| <= 1/2, with ties going up
                twice = 2 * (v - a) * k - 2 * (b - a) * m
                assert -k < twice <= k, (j, m, f, v)


def test_grid_of_falling_gains_rounds_half_up_too():
    g = grid(((0, 10, 0, 0), (16, 0, 0, 0)))  # 15 steps over a fall of 10
    assert [e[0] for e in g] == [10 + (-10 * 2 * m + 15) // 30 for m in range(16)]
    assert g[0][0] == 10 and g[15][0] == 0
    assert g[3][0] == 8  # 10 - 2 exactly
    assert g[12][0] == 2


def _nearest(rpm, k, x):
    """Reference: the entry whose position is nearest x (ties to the higher), by scanning."""
    n = len(rpm)
    if x <= rpm[0]:
        return 0
    if x >= rpm[n - 1]:
        return (n - 1) * k
    best = -1
    best_d = 0
    # entry j*k+m sits at rpm[j] + (rpm[j+1]-rpm[j]) m / k: compare distances times k; the
    # scan goes up, so "<=" leaves a tie to the higher entry
    for j in range(n - 1):
        for m in range(k + 1):
            d = x * k - rpm[j] * k - (rpm[j + 1] - rpm[j]) * m
            d = d if d >= 0 else -d
            if best < 0 or d <= best_d:
                best, best_d = j * k + m, d
    return best


def test_index_is_the_nearest_entry_and_clamps_at_the_ends():
    tables = ((100, 3300, 4800), (16, 17), (0, 5, 1000, 1001, 20000, 20100, 30000, 32767),
              (1600, 8000))
    for rpm in tables:
        k = steps(len(rpm))
        for x in list(range(rpm[0] - 40, rpm[0] + 200)) + list(range(-RPM_MAX_Q4, RPM_MAX_Q4 + 1,
                                                                     97)):
            assert index(rpm, k, x) == _nearest(rpm, k, x), (rpm, x)
        assert index(rpm, k, rpm[-1] + 1) == (len(rpm) - 1) * k


def test_index_products_stay_small_for_the_widest_table():
    # the largest product is (x - r) * 2k with x - r < d <= RPM_MAX_Q4 and k = 15
    assert RPM_MAX_Q4 * 2 * steps(2) + RPM_MAX_Q4 < (1 << 21) <= BOARD_INT_MAX
    assert index((0, RPM_MAX_Q4), 15, RPM_MAX_Q4 - 1) == 15


def test_check_names_the_first_bad_value():
    assert check(_TABLE, _RATE, _DF) is None
    assert check(((1600, 0, 0, 0), (1600, 0, 0, 0)), _RATE, _DF) == (1, 0)  # not increasing
    assert check(((1600, 0, 0, 0), (800, 0, 0, 0)), _RATE, _DF) == (1, 0)
    assert check(((-1, 0, 0, 0),), _RATE, _DF) == (0, 0)
    assert check(((RPM_MAX_Q4 + 1, 0, 0, 0),), _RATE, _DF) == (0, 0)
    assert check(tuple((16 * i, 0, 0, 0) for i in range(9)), _RATE, _DF) == (8, 0)
    assert check(((16, KP_MAX << 23, 0, 0),), _RATE, _DF) == (0, 1)
    assert check(((16, 0, -1, 0),), _RATE, _DF) == (0, 2)
    assert check(((16, 0, KI_MAX << 23, 0),), _RATE, _DF) == (0, 2)
    assert check(((16, 0, 0, KD_MAX << 23),), _RATE, _DF) == (0, 3)
    kd = (KD_MAX << 23) - 1  # in range, but too large without a filter at 1 kHz
    assert _raises(lambda: step_coefficients(0, 0, kd, 1000, 0))
    assert check(((16, 0, 0, 0), (32, 0, 0, kd)), 1000, 0) == (1, 3)
    assert check(((16, 0, 0, 0), (32, 0, 0, kd)), _RATE, _DF) is None


def test_schedule_refuses_what_check_refuses_and_short_tables():
    assert _raises(lambda: Schedule(_TABLE[:1], _RATE, _DF))
    assert _raises(lambda: Schedule((_TABLE[1], _TABLE[0]), _RATE, _DF))
    s = Schedule(_TABLE, _RATE, _DF)
    assert s.points == _TABLE and s.rpm_q4 == (1600, 3200, 4800) and s.k == 7
    g = grid(_TABLE)
    for i in range(len(g)):
        assert s.coeffs[i] == step_coefficients(g[i][0], g[i][1], g[i][2], _RATE, _DF)


def test_pick_allocates_nothing():
    s = Schedule(_TABLE, _RATE, _DF)
    seen = [0] * 15

    def run(i):
        x = -RPM_MAX_Q4 + i * 7
        c = s.pick(x)
        seen[s.at] += 1
        if c is not s.coeffs[s.at]:
            raise AssertionError("pick")

    no_alloc(run, 9362, "Schedule.pick")
    assert min(seen) > 0


def _scheduled(slew=0):
    pid = Pid(rate_hz=_RATE, d_filter_hz=_DF, slew_rpm_per_s=slew)
    pid.stage(Schedule(_TABLE, _RATE, _DF))
    return pid


def test_the_step_runs_the_entry_of_its_setpoint():
    pid = _scheduled()
    g = grid(_TABLE)
    for sp in (0, 1600, 2000, 2400, 3200, 4000, 4800, 9000):
        pid.step(sp, sp - 16)
        assert pid.gains_q23() == g[index((1600, 3200, 4800), 7, sp)]
        assert (pid.kp_q23, pid.ki_q23, pid.kd_q23) == pid.gains_q23()
    assert pid.schedule.at == 14


def test_a_scheduled_pid_equals_one_given_each_entry_by_hand():
    """Bit-exact: the schedule's swaps are the very bumpless stage of a single set."""
    sched = _scheduled()
    ref = Pid(rate_hz=_RATE, d_filter_hz=_DF)
    table = Schedule(_TABLE, _RATE, _DF)
    y = 1000
    at = -1
    for k in range(1200):
        sp = 1200 + (k // 40) * 97 % 4000  # walks across and beyond the table
        i = index(table.rpm_q4, table.k, sp)
        if i != at:
            ref.stage(table.coeffs[i])
            at = i
        u = sched.step(sp, y)
        assert u == ref.step(sp, y), k
        assert (sched.p_q27, sched.i_q27, sched.d_q27) == (ref.p_q27, ref.i_q27, ref.d_q27)
        y += (sp - y) // 8 + (k % 5) - 2  # a loose stand-in for a plant


def test_an_entry_swap_is_bumpless():
    pid = _scheduled()
    pid.sched_hold_q4 = 1600
    pid.step(2000, 1900)
    pid.reset(1900, DUTY_ONE // 2)
    for _ in range(50):
        pid.step(2000, 1900)
    u = pid.step(2000, 1900)
    i = pid.i_q27
    pid.sched_hold_q4 = 3200  # another entry at the same error: Kp doubles
    v = pid.step(2000, 1900)
    assert pid.gains_q23() == _TABLE[1][1:]
    dp = (_TABLE[1][1] - _TABLE[0][1]) * 100  # the change of P at this error
    # the P difference went into I, so the output moved by one step's integration only
    assert v - u == pid.i_q27 - i + dp
    assert 0 < v - u < dp // 100


def test_the_slewed_setpoint_schedules_and_a_hold_freezes_it():
    pid = _scheduled(slew=200)  # 1 rpm a step at 200 Hz
    pid.reset(1600, 0)
    pid.step(4800, 1600)
    assert pid.schedule.at == 0  # the slewed setpoint has moved 1 rpm, not 200
    for _ in range(100):
        pid.step(4800, 1600)
    assert pid.schedule.at == 7  # 101 rpm on
    pid.sched_hold_q4 = 1600
    for _ in range(300):
        pid.step(4800, 4700)
    assert pid.schedule.at == 0 and pid.gains_q23() == _TABLE[0][1:]
    pid.sched_hold_q4 = -1
    pid.step(4800, 4700)
    assert pid.schedule.at == 14


def test_a_single_set_clears_the_schedule_and_source_says_what_runs():
    pid = _scheduled()
    s = pid.source()
    assert isinstance(s, Schedule) and pid.schedule is None  # staged, not yet in force
    pid.step(3200, 3200)
    assert pid.schedule is s and pid.source() is s
    pid.set_gains(1, 2, 3)
    assert pid.gains_q23() == (1, 2, 3)
    pid.step(3200, 3200)
    assert pid.schedule is None and pid.gains_q23() == (1, 2, 3)
    assert isinstance(pid.source(), tuple)
    pid.stage(s)  # a trial's revert to a table: one store
    pid.step(1600, 1600)
    assert pid.schedule is s and pid.gains_q23() == _TABLE[0][1:]


def test_the_scheduled_step_allocates_nothing_across_entries_and_swaps():
    pid = Pid(rate_hz=1000, d_filter_hz=0, slew_rpm_per_s=100_000)
    kd = (KD_MAX << 23) - 1
    while check(((0, 0, 0, kd),), 1000, 0) is not None:
        kd = kd * 3 // 4
    big = ((0, (KP_MAX << 23) - 1, (KI_MAX << 23) - 1, kd), (RPM_MAX_Q4, 0, 0, 0))
    table = Schedule(big, 1000, 0)
    other = Schedule(_TABLE, 1000, 0)
    single = step_coefficients(5, 5, 5, 1000, 0)
    out = [0]

    def run(i, pid=pid, table=table, other=other, single=single, out=out):  # no closure cells
        if i % 500 == 0:
            pid.stage(table if i % 1500 == 0 else other if i % 1500 == 500 else single)
        sp = (i * 131) % (2 * RPM_MAX_Q4 + 1) - RPM_MAX_Q4
        u = pid.step(sp, -sp)
        if u > out[0]:
            out[0] = u
        if i == 1200:
            pid.sched_hold_q4 = 3000
        if i == 1400:
            pid.sched_hold_q4 = -1

    no_alloc(run, 6000, "scheduled Pid.step")
    assert out[0] > 0
