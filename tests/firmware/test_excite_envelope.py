"""The speed envelope of a setpoint (closed-loop) excitation: the board ends the test and holds
the speed it started from once the measured speed leaves the test's setpoint +- 2 x amplitude
(or, for a speed that starts further off, that distance + the amplitude).

Plain functions and asserts only: tests/mp runs this file in both MicroPython ports too.
"""

from fakeboard import Rig, rmdir_all, tmpdir
from firmware import protocol_host as p
from firmware.app import App
from firmware.config import Config
from firmware.fixedpoint import RPM_ONE
from firmware.fixedpoint_host import gain_to_q23
from firmware.protocol_host import MODE_EXCITE, MODE_IDLE, MODE_SPEED
from heap import no_alloc

_GAINS = (gain_to_q23(0.002), gain_to_q23(0.01), 0)
_PRBS = (p.TARGET_SETPOINT, 20 * RPM_ONE, 7, 1, 10)  # +-20 rpm, 127 bits of 50 ms


def _rig(tag):
    cfg = Config(comm_timeout_ms=60_000, default_gains_q23=_GAINS)
    return Rig(lambda board: App(board, cfg), tmpdir(tag), motor_gain_rpm=400)


def _held(tag, rpm):
    rig = _rig(tag)
    rig.ok(p.T_SET_SETPOINT, (rpm * RPM_ONE,))
    rig.step(600)
    return rig


def test_a_loop_that_follows_stays_inside_and_completes():
    rig = _held("env_ok", 200)
    try:
        rig.ok(p.T_PRBS, _PRBS)
        lo = hi = rig.app.rpm_q4
        n = 0
        while rig.app.mode == MODE_EXCITE:
            rig.step()
            lo, hi, n = min(lo, rig.app.rpm_q4), max(hi, rig.app.rpm_q4), n + 1
            assert n <= 127 * 10 + 5
        assert n >= 127 * 10  # the whole sequence ran: the envelope never tripped
        assert 160 * RPM_ONE <= lo < 190 * RPM_ONE and 210 * RPM_ONE < hi <= 240 * RPM_ONE
        assert rig.app.mode == MODE_SPEED and rig.app.setpoint_q4 == 200 * RPM_ONE
    finally:
        rmdir_all(rig.board.fs_root)


def _trip(rig, rpm):
    """Hold the wheel at ``rpm`` (a hill it cannot climb, a hand on it): the speed the board
    measures no longer follows the duty."""
    rig.motor_gain_rpm = 0
    rig.set_rpm(rpm)


def test_leaving_the_envelope_ends_the_test_at_the_start_speed():
    for below in (1, 0):
        rig = _held("env_trip", 200)
        try:
            rig.ok(p.T_PRBS, _PRBS)
            rig.step(100)
            assert rig.app.mode == MODE_EXCITE
            _trip(rig, 200 - 45 if below else 200 + 45)  # 45 rpm off: past 2 x 20
            n = 0
            while rig.app.mode == MODE_EXCITE:
                rig.step()
                n += 1
                assert n < 30  # the hall average sees the new speed within a few edges
            # back to the speed the test started from, under the loop: not idle, not a fault
            assert rig.app.mode == MODE_SPEED and rig.app.target_q4 == 200 * RPM_ONE
            assert rig.app.setpoint_q4 == 200 * RPM_ONE and rig.app.faults() == 0
            if below:
                assert rig.app.duty_q27 > 0  # it drives on to regain the speed
        finally:
            rmdir_all(rig.board.fs_root)


def test_the_envelope_is_twice_the_amplitude():
    rig = _held("env_edge", 200)
    try:
        rig.ok(p.T_PRBS, _PRBS)
        rig.step(20)
        _trip(rig, 200 - 38)  # inside 2 x 20 rpm (the estimate lands within 1 rpm of it)
        rig.step(60)
        assert rig.app.mode == MODE_EXCITE
        _trip(rig, 200 - 42)
        rig.step(60)
        assert rig.app.mode == MODE_SPEED
    finally:
        rmdir_all(rig.board.fs_root)


def test_a_test_started_before_the_speed_settled_is_bounded_by_where_it_started():
    """A speed still on its way to the setpoint (the held loop slow, a step started early) is
    no excursion: the envelope is as wide as the start was off, plus the amplitude."""
    rig = _rig("env_late")
    try:
        rig.ok(p.T_SET_SETPOINT, (200 * RPM_ONE,))
        rig.step(2)
        _trip(rig, 100)  # far below 200 - 2 x 20
        rig.ok(p.T_PRBS, _PRBS)
        rig.step(60)
        assert rig.app.mode == MODE_EXCITE  # not ended at its start
        _trip(rig, 190)  # on its way up, and back to where it started: still inside
        rig.step(30)
        _trip(rig, 100)
        rig.step(30)
        assert rig.app.mode == MODE_EXCITE
        _trip(rig, 200 - 125)  # further off than it started + the amplitude: it ends
        rig.step(30)
        assert rig.app.mode == MODE_SPEED and rig.app.target_q4 == 200 * RPM_ONE
    finally:
        rmdir_all(rig.board.fs_root)


def test_a_step_from_rest_keeps_its_whole_range():
    """The host's step test starts at rest (centre 0): the envelope is -2A .. 2A."""
    rig = _rig("env_rest")
    try:
        rig.ok(p.T_STEP, (p.TARGET_SETPOINT, 150 * RPM_ONE, 3000))
        rig.step(400)
        assert rig.app.mode == MODE_EXCITE and rig.app.rpm_q4 > 140 * RPM_ONE
        _trip(rig, 305)
        rig.step(30)
        assert rig.app.mode == MODE_IDLE and rig.app.duty_q27 == 0  # back where it came from
    finally:
        rmdir_all(rig.board.fs_root)


def test_the_trip_allocates_nothing():
    rig = _held("env_heap", 200)
    try:
        rig.ok(p.T_PRBS, _PRBS)
        rig.step(50)
        _trip(rig, 140)
        no_alloc(lambda i: rig.tick(), 40, "envelope trip")
        assert rig.app.mode == MODE_SPEED
    finally:
        rmdir_all(rig.board.fs_root)
