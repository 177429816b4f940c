"""A gain table by speed through the real protocol bytes, on a fake board: load, run, refuse,
try, revert, save, reboot; the entries the control step runs; no allocation.

Plain functions and asserts only: tests/mp runs this very file in MicroPython (both ports),
where the allocation checks are real.
"""

import os
import struct

from fakeboard import Rig, rmdir_all, tmpdir
from firmware import protocol_host as p
from firmware.app import App
from firmware.config import Config
from firmware.fixedpoint import RPM_ONE
from firmware.fixedpoint_host import gain_to_q23
from firmware.protocol_host import (
    MODE_EXCITE,
    MODE_SPEED,
    R_HOST,
    R_SILENCE,
    TRIAL_KEPT,
    TRIAL_REVERTED,
    TRIAL_RUNNING,
)
from firmware.schedule import grid, index, steps
from firmware.store import FILE_NAME, LOADED
from firmware.table import pack
from heap import no_alloc

_GAINS = (gain_to_q23(0.002), gain_to_q23(0.01), 0)
# 100, 150, 200 rpm: stable on the rig's motor, each point its own gains
_TABLE = ((100 * RPM_ONE, gain_to_q23(0.0015), gain_to_q23(0.008), 0),
          (150 * RPM_ONE, gain_to_q23(0.002), gain_to_q23(0.01), gain_to_q23(0.00002)),
          (200 * RPM_ONE, gain_to_q23(0.003), gain_to_q23(0.012), 0))
_OTHER = ((120 * RPM_ONE, gain_to_q23(0.001), gain_to_q23(0.006), 0),
          (180 * RPM_ONE, gain_to_q23(0.0025), gain_to_q23(0.011), 0))


def _rig(tag, root=None, d_filter_hz=20, comm_timeout_ms=60_000):
    cfg = Config(comm_timeout_ms=comm_timeout_ms, default_gains_q23=_GAINS,
                 d_filter_hz=d_filter_hz)
    return Rig(lambda board: App(board, cfg), root or tmpdir(tag), motor_gain_rpm=400)


def _done(rig):
    rmdir_all(rig.board.fs_root)


def _load(rig, table, run=1):
    for i in range(len(table)):
        rig.ok(p.T_TABLE, (run, i, len(table)) + tuple(table[i]))


def _running(rig):
    """(points, entry) of the table the board runs, read back point by point; None if none."""
    first = rig.ok(p.T_GET_TABLE, (0,))
    if first[0] == 0:
        return None
    rows = [first] + [rig.ok(p.T_GET_TABLE, (i,)) for i in range(1, first[0])]
    return tuple(tuple(r[2:]) for r in rows), first[1]


def _raw(rig, ftype, values):
    """Send a command the host's packer would refuse (outside the wire's ranges): its reply."""
    seq = rig.next_seq()
    rig.send(p.encode(ftype, seq, struct.pack(p.REQUEST[ftype][0], *values)))
    return rig.reply(ftype, seq)


def _entry(table, rpm):
    return index(tuple(pt[0] for pt in table), steps(len(table)), rpm * RPM_ONE)


def _hold(rig, rpm, steps_n=300):
    rig.ok(p.T_SET_SETPOINT, (rpm * RPM_ONE,))
    for _ in range(steps_n // 50):
        rig.step(50)
        rig.ok(p.T_PING)  # the host alive


def test_a_table_runs_the_grid_entry_of_each_held_speed():
    rig = _rig("tabrun")
    try:
        assert _running(rig) is None
        _load(rig, _TABLE)
        points, entry = _running(rig)
        assert points == _TABLE and entry == p.ENTRY_NONE  # staged: no step has picked yet
        g = grid(_TABLE)
        for rpm in (100, 125, 150, 160, 175, 200, 80, 230):  # at, between and beyond points
            _hold(rig, rpm)
            points, entry = _running(rig)
            assert entry == _entry(_TABLE, rpm), (rpm, entry)
            assert rig.ok(p.T_GET_GAINS) == g[entry]
            assert (rig.app.pid.kp_q23, rig.app.pid.ki_q23, rig.app.pid.kd_q23) == g[entry]
            assert abs(rig.app.rpm_q4 - rpm * RPM_ONE) < 4 * RPM_ONE, rpm  # held, calmly
        assert _running(rig)[0] == _TABLE
    finally:
        _done(rig)


def test_single_gains_clear_the_table():
    rig = _rig("tabclear")
    try:
        _load(rig, _TABLE)
        _hold(rig, 150, 100)
        rig.ok(p.T_SET_GAINS, _GAINS)
        assert _running(rig) is None and rig.ok(p.T_GET_GAINS) == _GAINS
        rig.step(2)
        assert rig.app.pid.schedule is None and rig.app.pid.kp_q23 == _GAINS[0]
    finally:
        _done(rig)


def test_a_bad_point_is_refused_by_field_and_voids_the_table():
    rig = _rig("tabbad", d_filter_hz=0)
    try:
        pt = _TABLE[0]
        nak = "nak", p.E_OUT_OF_RANGE
        assert _raw(rig, p.T_TABLE, (1, 0, 9) + pt) == nak + (2,)  # too many points
        assert _raw(rig, p.T_TABLE, (1, 2, 2) + pt) == nak + (1,)  # index >= count
        assert rig.request(p.T_TABLE, (1, 1, 3) + pt)[:3] == nak + (1,)  # not from point 0
        rig.ok(p.T_TABLE, (1, 0, 3) + _TABLE[1])
        assert rig.request(p.T_TABLE, (1, 1, 3) + _TABLE[0])[:3] == nak + (3,)  # unsorted
        # the refusal voided the table: point 1 now comes out of order
        assert rig.request(p.T_TABLE, (1, 1, 3) + _TABLE[2])[:3] == nak + (1,)
        rig.ok(p.T_TABLE, (1, 0, 2) + _TABLE[0])
        assert rig.request(p.T_TABLE, (1, 1, 3) + _TABLE[1])[:3] == nak + (1,)  # another count
        kd = (1 << 23) - 1  # in the wire's range, too large without a filter: Kd/dt >= 128
        rig.ok(p.T_TABLE, (1, 0, 2) + _TABLE[0])
        assert rig.request(p.T_TABLE, (1, 1, 2, 200 * RPM_ONE, 0, 0, kd))[:3] == nak + (6,)
        assert _raw(rig, p.T_TABLE, (1, 0, 2, 100 * RPM_ONE, 1 << 29, 0, 0)) == nak + (4,)
        assert _running(rig) is None and rig.ok(p.T_GET_GAINS) == _GAINS  # nothing ran
    finally:
        _done(rig)


def test_a_table_trial_runs_it_and_a_revert_restores_the_table_before_whole():
    rig = _rig("tabtrial")
    try:
        _load(rig, _OTHER)
        _hold(rig, 150)
        before = rig.app.pid.source()
        _load(rig, _TABLE, run=0)  # held for the trial: nothing changes yet
        assert _running(rig)[0] == _OTHER and rig.app.pid.source() is before
        window = (60_000, 3 * RPM_ONE, 60 * RPM_ONE, 1)
        (conn,) = rig.ok(p.T_TRIAL, _GAINS + window)
        _hold(rig, 150, 100)
        st = dict(zip(p.REPLY[p.T_STATUS][1], rig.ok(p.T_STATUS)))
        assert st["trial"] == TRIAL_RUNNING
        points, entry = _running(rig)
        assert points == _TABLE and rig.ok(p.T_GET_GAINS) == grid(_TABLE)[entry]
        rig.ok(p.T_KEEP, (0, conn))  # the host's verdict: revert
        rig.step(2)
        st = dict(zip(p.REPLY[p.T_STATUS][1], rig.ok(p.T_STATUS)))
        assert (st["trial"], st["trial_reason"]) == (TRIAL_REVERTED, R_HOST)
        assert rig.app.pid.source() is before and _running(rig)[0] == _OTHER
        assert rig.ok(p.T_GET_GAINS) == grid(_OTHER)[_entry(_OTHER, 150)]
        # the held table went with its trial: another needs a table loaded first
        assert rig.request(p.T_TRIAL, _GAINS + window) == ("nak", p.E_OUT_OF_RANGE, 6)
        # a table tried over a single set, kept
        rig.ok(p.T_SET_GAINS, _GAINS)
        _load(rig, _TABLE, run=0)
        (conn,) = rig.ok(p.T_TRIAL, _GAINS + window)
        rig.step(20)
        rig.ok(p.T_KEEP, (1, conn))
        rig.step(20)
        st = dict(zip(p.REPLY[p.T_STATUS][1], rig.ok(p.T_STATUS)))
        assert st["trial"] == TRIAL_KEPT and _running(rig)[0] == _TABLE
        # and a single set tried over a table, reverted: the table comes back
        (conn,) = rig.ok(p.T_TRIAL, (gain_to_q23(0.004), gain_to_q23(0.01), 0) + window[:3]
                         + (0,))
        rig.step(20)
        rig.ok(p.T_KEEP, (0, conn))
        rig.step(2)
        assert _running(rig)[0] == _TABLE
        assert rig.ok(p.T_GET_GAINS) == grid(_TABLE)[_entry(_TABLE, 150)]
    finally:
        _done(rig)


def test_a_table_trial_reverts_on_silence_and_no_trial_starts_on_the_comm_timeouts_ramp():
    """The host goes silent in a table trial: the step that sees the silence restores the
    table before whole, then the held speed ramps down; the dead host's table and trial frames
    arriving late, on that ramp, start nothing (no host holds the speed), nor a hill."""
    rig = _rig("tabsilent", comm_timeout_ms=200)  # 40 control steps
    try:
        _load(rig, _OTHER)
        rig.ok(p.T_SET_SETPOINT, (150 * RPM_ONE,))
        for _ in range(10):
            rig.step(30)
            rig.ok(p.T_PING)  # the host alive
        before = rig.app.pid.source()
        _load(rig, _TABLE, run=0)
        rig.ok(p.T_TRIAL, _GAINS + (60_000, 3 * RPM_ONE, 60 * RPM_ONE, 1))
        rig.step(30)  # silent, not yet for the comm timeout
        assert rig.app.trial.running() and rig.app.pid.source().points == _TABLE
        rig.step(15)
        st = dict(zip(p.REPLY[p.T_STATUS][1], rig.ok(p.T_STATUS)))
        assert (st["trial"], st["trial_reason"]) == (TRIAL_REVERTED, R_SILENCE)
        assert rig.app.pid.source() is before and st["mode"] == MODE_SPEED
        assert 0 < rig.app.target_q4 < 150 * RPM_ONE  # ramping down, on the table before
        _load(rig, _TABLE, run=0)  # late: the dead host's frames
        assert rig.request(p.T_TRIAL, _GAINS + (60_000, 3 * RPM_ONE, 60 * RPM_ONE, 1)) == (
            "nak", p.E_OUT_OF_RANGE, p.NO_FIELD)
        hill = (p.TARGET_LOAD, -round(0.05 * 2**15), 1000)
        assert rig.request(p.T_STEP, hill)[:2] == ("nak", p.E_OUT_OF_RANGE)
        assert rig.app.pid.source() is before and not rig.app.trial.running()
        rig.step(400)
        assert rig.app.mode == 0 and rig.app.pid.source() is before
    finally:
        _done(rig)


def test_a_table_held_before_the_motor_rested_is_no_later_trials():
    """A table held for a trial (run 0) whose trial frame comes only after the motor rested
    and a speed is held again (a late copy, from a host that since went: another may hold
    the wheel now) is refused; the same frames in one run try it."""
    rig = _rig("tablate")
    try:
        window = (60_000, 3 * RPM_ONE, 60 * RPM_ONE, 1)
        _hold(rig, 150)
        _load(rig, _TABLE, run=0)
        rig.ok(p.T_SET_SETPOINT, (0,))  # at rest: a new connection id
        rig.step(2)
        _hold(rig, 150)
        before = rig.app.pid.source()
        assert rig.request(p.T_TRIAL, _GAINS + window) == ("nak", p.E_OUT_OF_RANGE, 6)
        assert rig.app.pid.source() is before and not rig.app.trial.running()
        _load(rig, _TABLE, run=0)  # held in this run: its trial runs it
        rig.ok(p.T_TRIAL, _GAINS + window)
        rig.step(2)
        assert rig.app.trial.running() and _running(rig)[0] == _TABLE
    finally:
        _done(rig)


def test_a_running_trial_refuses_a_table_that_would_replace_its_fallback():
    rig = _rig("tabbusy")
    try:
        _hold(rig, 150)
        rig.ok(p.T_TRIAL, _GAINS + (60_000, 3 * RPM_ONE, 60 * RPM_ONE, 0))
        assert rig.request(p.T_TABLE, (1, 0, 2) + _OTHER[0]) == ("nak", p.E_BUSY, p.NO_FIELD)
        rig.ok(p.T_TABLE, (0, 0, 2) + _OTHER[0])  # held for a later trial: allowed
    finally:
        _done(rig)


def test_a_saved_table_survives_a_reboot():
    rig = _rig("tabsave")
    try:
        _load(rig, _TABLE)
        assert rig.request(p.T_SAVE_GAINS, _GAINS) == ("nak", p.E_GAINS_DIFFER, p.NO_FIELD)
        rig.ok(p.T_SAVE_GAINS, _TABLE[0][1:])  # a table is named by its first point's gains
        with open(rig.board.fs_root + "/" + FILE_NAME, "rb") as f:
            assert f.read() == pack(_TABLE)
        rig2 = _rig("", rig.board.fs_root)
        assert _running(rig2) == (_TABLE, p.ENTRY_NONE)
        st = dict(zip(p.REPLY[p.T_STATUS][1], rig2.ok(p.T_STATUS)))
        assert st["store"] == LOADED and st["faults"] == 0
        _hold(rig2, 200)
        assert rig2.ok(p.T_GET_GAINS) == _TABLE[2][1:]
        # single gains saved over it replace the table
        rig2.ok(p.T_SET_SETPOINT, (0,))
        rig2.step(300)
        rig2.ok(p.T_SET_GAINS, _GAINS)
        rig2.ok(p.T_SAVE_GAINS, _GAINS)
        rig3 = _rig("", rig.board.fs_root)
        assert _running(rig3) is None and rig3.ok(p.T_GET_GAINS) == _GAINS
        assert sorted(os.listdir(rig.board.fs_root)) == [FILE_NAME]
    finally:
        _done(rig)


def test_a_setpoint_test_holds_the_entry_of_its_operating_point():
    rig = _rig("tabtest")
    try:
        _load(rig, _TABLE)
        _hold(rig, 150)
        held = _running(rig)[1]
        # +-30 rpm around 150 crosses several entries; the loop identified has one controller
        rig.ok(p.T_PRBS, (p.TARGET_SETPOINT, 30 * RPM_ONE, 5, 1, 40))
        seen = set()
        for _ in range(20):
            rig.step(10)
            assert rig.app.mode == MODE_EXCITE
            seen.add(rig.app.pid.schedule.at)
        assert seen == {held}
        rig.ok(p.T_STOP)
        _hold(rig, 170, 100)
        assert rig.app.mode == MODE_SPEED and _running(rig)[1] == _entry(_TABLE, 170) != held
    finally:
        _done(rig)


def test_the_control_step_with_a_table_allocates_nothing():
    rig = _rig("tabheap")
    try:
        rig.ok(p.T_STREAM, (p.STREAM_EXT, 1))
        _load(rig, _TABLE)
        _hold(rig, 120)
        for rpm in (190, 100, 160):  # setpoint steps: entry swaps inside the locked steps
            rig.ok(p.T_SET_SETPOINT, (rpm * RPM_ONE,))
            no_alloc(lambda i: rig.tick(), 200, "control step, table at %d rpm" % rpm)
            rig.step()
        assert rig.app.pid.schedule.at == _entry(_TABLE, 160)
        rig.ok(p.T_STEP, (p.TARGET_SETPOINT, 20 * RPM_ONE, 500))
        no_alloc(lambda i: rig.tick(), 150, "control step, table, setpoint test")
        rig.step(5)
        _load(rig, _OTHER, run=0)
        rig.ok(p.T_TRIAL, _GAINS + (60_000, 3 * RPM_ONE, 60 * RPM_ONE, 1))
        rig.step(2)
        rig.ok(p.T_SET_SETPOINT, (0,))  # the stop ends the trial in the control step
        no_alloc(lambda i: rig.tick(), 50, "control step, a table trial reverting")
        rig.step()
        assert rig.app.pid.source().points == _TABLE
    finally:
        _done(rig)
