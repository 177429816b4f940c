"""firmware.app end to end through the real protocol bytes, on a fake board.

Plain functions and asserts only: tests/mp runs this very file in MicroPython (64-bit unix
port and the 32-bit WebAssembly port), where the allocation checks are real.
"""

import os
import struct

from fakeboard import Rig, read_file, rmdir_all, tmpdir, write_file
from firmware import protocol_host as p
from firmware.app import App
from firmware.config import Config, duty_limits_q27
from firmware.fixedpoint import DUTY_ONE, RPM_ONE
from firmware.fixedpoint_host import gain_to_q23
from firmware.protocol_host import (
    MODE_ESTOP,
    MODE_EXCITE,
    MODE_IDLE,
    MODE_RELAY,
    MODE_SPEED,
    R_CHATTER,
    R_EXCURSION,
    R_GROWING,
    R_HOST,
    R_NONE,
    R_OSCILLATION,
    R_SILENCE,
    R_STOPPED,
    R_TIMEOUT,
    RELAY_DONE,
    TRIAL_KEPT,
    TRIAL_REVERTED,
    TRIAL_RUNNING,
    relay_ultimate,
)
from firmware.store import CORRUPT, FILE_NAME, LOADED, MISSING, pack_record
from firmware.ticks import TICKS_MAX
from firmware.version import MAJOR, MINOR, PATCH
from heap import no_alloc

_GAINS = (gain_to_q23(0.002), gain_to_q23(0.01), 0)


def _rig(tag, motor_gain_rpm=0, **cfg):
    if "comm_timeout_ms" not in cfg:
        cfg["comm_timeout_ms"] = 60_000  # the tests are silent hosts
    if "default_gains_q23" not in cfg:
        cfg["default_gains_q23"] = _GAINS  # a well-tuned loop on the rig's motor
    root = tmpdir(tag)
    return Rig(lambda board: App(board, Config(**cfg)), root, motor_gain_rpm=motor_gain_rpm)


def _done(rig):
    rmdir_all(rig.board.fs_root)


def _status(rig):
    names = p.REPLY[p.T_STATUS][1]
    values = rig.ok(p.T_STATUS)
    return dict(zip(names, values))


def _counters(rig):
    return dict(zip(p.FAILSAFE_COUNTERS, rig.ok(p.T_COUNTERS)))


def test_boot_frame_then_duty_zero():
    rig = _rig("boot")
    try:
        assert rig.board.duty_u16 == 0
        rig.step()
        boot = [f for f in rig.frames if f[0] == p.T_BOOT]
        assert len(boot) == 1 and boot[0][1] == 0
        fields = p.unpack(p.MESSAGE[p.T_BOOT][0], boot[0][2])
        assert fields == (MAJOR, MINOR, PATCH, 200, 0)
        assert rig.board.duty_u16 == 0 and rig.app.mode == MODE_IDLE
        assert rig.app.liveness == 1
        rig.step(5)
        assert len([f for f in rig.frames if f[0] == p.T_BOOT]) == 1  # once only
    finally:
        _done(rig)


def test_a_watchdog_reset_is_reported_until_cleared():
    """board.wdt_reset (machine.reset_cause() on rp2 and esp32): the boot frame's reset
    cause and FAULT_WATCHDOG in status, which clear_faults clears."""
    def factory(board):
        board.wdt_reset = 1
        return App(board, Config(comm_timeout_ms=60_000))

    rig = Rig(factory, tmpdir("wdt"))
    try:
        rig.step()
        boot = [f for f in rig.frames if f[0] == p.T_BOOT]
        assert p.unpack(p.MESSAGE[p.T_BOOT][0], boot[0][2])[-1] == 1
        assert _status(rig)["faults"] & p.FAULT_WATCHDOG
        assert rig.ok(p.T_CLEAR_FAULTS) == (0,)  # nothing saved in this folder is no fault
        assert not _status(rig)["faults"] & p.FAULT_WATCHDOG
    finally:
        _done(rig)


def test_ping_reports_version_and_rate():
    rig = _rig("ping", rate_hz=500)
    try:
        reply = rig.ok(p.T_PING)
        assert reply == (p.VERSION, MAJOR, MINOR, PATCH, 500, p.MAX_FRAME, rig.app.conn_id)
    finally:
        _done(rig)


def test_set_gains_reads_back_exactly():
    rig = _rig("gains")
    try:
        gains = (gain_to_q23(0.0123), gain_to_q23(0.0456), gain_to_q23(0.000789))
        rig.ok(p.T_SET_GAINS, gains)
        assert rig.ok(p.T_GET_GAINS) == gains
        rig.ok(p.T_SET_SETPOINT, (100 * RPM_ONE,))
        rig.step(3)  # the staged gains are now in force in the Pid
        assert rig.ok(p.T_GET_GAINS) == gains
        assert (rig.app.pid.kp_q23, rig.app.pid.ki_q23, rig.app.pid.kd_q23) == gains
    finally:
        _done(rig)


def test_bad_crc_frame_is_counted_nakd_and_not_applied():
    rig = _rig("crc")
    try:
        before = rig.ok(p.T_GET_GAINS)
        seq = rig.next_seq()
        frame = bytearray(p.pack_command(p.T_SET_GAINS, seq, (1 << 23, 1 << 22, 0)))
        raw = bytearray(p.cobs_decode(bytes(frame[:-1])))
        raw[4] ^= 0x01  # a bit of kp: the CRC no longer matches
        rig.send(p.cobs_encode(bytes(raw)) + b"\x00")
        r = rig.reply(p.T_SET_GAINS, seq)
        assert r[0] == "nak" and r[1] == p.E_BAD_CRC
        assert rig.ok(p.T_GET_GAINS) == before
        assert _status(rig)["bad_crc"] == 1
    finally:
        _done(rig)


def test_garbage_and_unknown_type_counted_never_acted_on():
    rig = _rig("junk")
    try:
        rig.send(b"\x13\x37\x00\x00\xff\xfe\xfd\x00")  # COBS junk, idle fill, a broken frame
        rig.send(p.encode(0x1F, 9, b""))  # an unknown type
        rig.send(p.encode(p.T_TELEM, 10, bytes(8)))  # a board->host type
        rig.step(5)
        st = _status(rig)
        assert st["bad_length"] + st["bad_crc"] >= 1
        assert st["unknown_type"] == 1
        assert st["mode"] == MODE_IDLE and rig.board.duty_u16 == 0
        naks = [f for f in rig.frames if f[0] == p.T_NAK]
        assert (p.T_TELEM, p.E_NOT_RESPONSE) in [(f[2][0], f[2][1]) for f in naks]
    finally:
        _done(rig)


def test_out_of_range_is_refused_and_nothing_half_applied():
    rig = _rig("range")
    try:
        before = rig.ok(p.T_GET_GAINS)
        # kp one past the largest accepted (sent raw: the host would refuse): field 0, nothing
        seq = rig.next_seq()
        rig.send(p.encode(p.T_SET_GAINS, seq, struct.pack("<iii", 64 << 23, 1000, 0)))
        assert rig.reply(p.T_SET_GAINS, seq) == ("nak", p.E_OUT_OF_RANGE, 0)
        assert rig.ok(p.T_GET_GAINS) == before
        # a frame whose field is out of the wire's range (sent raw: the host would refuse)
        seq = rig.next_seq()
        rig.send(p.encode(p.T_STREAM, seq, bytes((7, 1, 0))))
        assert rig.reply(p.T_STREAM, seq) == ("nak", p.E_OUT_OF_RANGE, 0)
        # within the wire's range but above this board's setpoint limit
        r = rig.request(p.T_SET_SETPOINT, (460 * RPM_ONE,))
        assert r == ("nak", p.E_OUT_OF_RANGE, 0)
        r = rig.request(p.T_SET_SETPOINT, (-10 * RPM_ONE,))
        assert r == ("nak", p.E_OUT_OF_RANGE, 0)
        rig.step(3)
        assert rig.app.mode == MODE_IDLE and rig.app.target_q4 == 0
        assert _status(rig)["out_of_range"] == 4
    finally:
        _done(rig)


def test_a_retry_gets_the_same_reply_and_acts_once():
    rig = _rig("retry", motor_gain_rpm=400)
    try:
        rig.ok(p.T_SET_SETPOINT, (200 * RPM_ONE,))
        rig.step(100)
        seq = rig.next_seq()
        frame = p.pack_command(p.T_STEP, seq,
                               rig.with_conn_id(p.T_STEP, (p.TARGET_SETPOINT, 20 * RPM_ONE, 0)))
        rig.send(frame)
        first = rig.reply(p.T_STEP, seq)
        assert first[0] == "ack" and rig.app.mode == MODE_EXCITE
        rig.send(frame)  # the host did not see the ACK and retries: no E_BUSY, no restart
        assert rig.reply(p.T_STEP, seq) == first
        assert rig.app.mode == MODE_EXCITE
        # a new command with a new seq is acted on: the step is running, so busy
        r = rig.request(p.T_STEP, (p.TARGET_SETPOINT, 20 * RPM_ONE, 0))
        assert r == ("nak", p.E_BUSY, p.NO_FIELD)
    finally:
        _done(rig)


def test_save_refused_while_running_then_written_when_stopped():
    rig = _rig("save", motor_gain_rpm=400)
    try:
        gains = (gain_to_q23(0.002), gain_to_q23(0.01), 0)
        rig.ok(p.T_SET_GAINS, gains)
        rig.ok(p.T_SET_SETPOINT, (150 * RPM_ONE,))
        rig.step(50)
        assert rig.request(p.T_SAVE_GAINS, gains) == ("nak", p.E_RUNNING, p.NO_FIELD)
        path = rig.board.fs_root + "/" + FILE_NAME
        assert FILE_NAME not in os.listdir(rig.board.fs_root)
        rig.ok(p.T_SET_SETPOINT, (0,))
        rig.step(300)  # coasts down: duty 0 at once, rpm 0 after the hall timeout
        assert rig.app.mode == MODE_IDLE and rig.app.rpm_q4 == 0
        st = _status(rig)  # no file at boot: the defaults run, and a new board has no fault
        assert st["store"] == MISSING and not st["faults"] & p.FAULT_STORE
        other = (gains[0] + 1, gains[1], gains[2])  # a host that set these before a reset
        assert rig.request(p.T_SAVE_GAINS, other) == ("nak", p.E_GAINS_DIFFER, p.NO_FIELD)
        assert FILE_NAME not in os.listdir(rig.board.fs_root)
        rig.ok(p.T_SAVE_GAINS, gains)
        assert read_file(path) == pack_record(*gains)
        st = _status(rig)
        assert st["store"] == LOADED and not st["faults"] & p.FAULT_STORE
        assert sorted(os.listdir(rig.board.fs_root)) == [FILE_NAME]  # no temporary left
        # a reboot runs the saved gains, without the store fault
        rig2 = Rig(lambda board: App(board), rig.board.fs_root)
        assert rig2.ok(p.T_GET_GAINS) == gains
        assert _status(rig2)["faults"] == 0
    finally:
        _done(rig)


def test_corrupt_gains_file_gives_defaults_and_a_fault():
    root = tmpdir("corrupt")
    try:
        record = bytearray(pack_record(gain_to_q23(0.5), gain_to_q23(0.5), 0))
        record[7] ^= 0x40
        write_file(root + "/" + FILE_NAME, record)
        rig = Rig(lambda board: App(board), root)
        assert rig.ok(p.T_GET_GAINS) == Config.default_gains_q23
        st = _status(rig)
        assert st["faults"] == p.FAULT_STORE and st["store"] == CORRUPT
        # clear_faults does not hide it: only a good save does
        assert rig.ok(p.T_CLEAR_FAULTS) == (p.FAULT_STORE,)
    finally:
        rmdir_all(root)


def test_brake_cuts_duty_in_the_same_control_step():
    rig = _rig("brake", motor_gain_rpm=400)
    try:
        rig.ok(p.T_SET_SETPOINT, (200 * RPM_ONE,))
        rig.step(200)
        assert rig.board.duty_u16 > 10000
        rig.board.brake = 1
        rig.tick()  # one control step, nothing else
        assert rig.board.duty_u16 == 0
        assert rig.app.fs.faults & p.FAULT_BRAKE
        rig.step(20)
        assert rig.board.duty_u16 == 0 and rig.app.mode == MODE_SPEED
        rig.board.brake = 0
        rig.step(1)
        # back under control from duty 0, slew-limited: at most one slew step up
        assert 0 < rig.app.duty_q27 <= rig.app.fs.duty_slew_q27
        assert not rig.app.fs.faults & p.FAULT_BRAKE
        rig.step(600)
        assert abs(rig.app.rpm_q4 - 200 * RPM_ONE) < 3 * RPM_ONE
    finally:
        _done(rig)


def test_host_silence_ramps_the_setpoint_to_zero():
    rig = _rig("comm", motor_gain_rpm=400, comm_timeout_ms=500, comm_ramp_rpm_per_s=200)
    try:
        rig.ok(p.T_SET_SETPOINT, (200 * RPM_ONE,))
        rig.step(90)  # 450 ms of silence: not yet
        assert rig.app.setpoint_q4 == 200 * RPM_ONE
        assert not rig.app.faults() & p.FAULT_COMM_TIMEOUT
        rig.step(12)
        assert rig.app.faults() & p.FAULT_COMM_TIMEOUT
        sp = rig.app.setpoint_q4
        assert 190 * RPM_ONE < sp < 200 * RPM_ONE  # a ramp, not a jump
        rig.step(100)  # 0.5 s at 200 rpm/s: 100 rpm less
        assert abs(rig.app.setpoint_q4 - (sp - 100 * RPM_ONE)) <= 2 * RPM_ONE
        rig.step(300)
        assert rig.app.setpoint_q4 == 0 and rig.app.mode == MODE_IDLE
        assert rig.board.duty_u16 == 0
    finally:
        _done(rig)


def test_heartbeat_keeps_the_setpoint():
    rig = _rig("beat", motor_gain_rpm=400, comm_timeout_ms=500)
    try:
        rig.ok(p.T_SET_SETPOINT, (200 * RPM_ONE,))
        for _ in range(10):
            rig.step(60)
            rig.ok(p.T_PING)
        assert rig.app.setpoint_q4 == 200 * RPM_ONE
        assert not rig.app.faults() & p.FAULT_COMM_TIMEOUT
    finally:
        _done(rig)


def _hold(rig, sp_rpm, n_steps):
    """Hold a setpoint for n_steps with a ping every 50 steps (a live host)."""
    rig.ok(p.T_SET_SETPOINT, (sp_rpm * RPM_ONE,))
    for _ in range(n_steps // 50):
        rig.step(50)
        rig.ok(p.T_PING)


# every test the board runs, each longer than the 0.5 s comm timeout the rig sets
_LONG_TESTS = (
    (p.T_STEP, (p.TARGET_DUTY, 1638, 10_000)),
    (p.T_STEP, (p.TARGET_DUTY, 1638, 0)),  # until stopped
    (p.T_PRBS, (p.TARGET_DUTY, 1638, 7, 1, 10)),
    (p.T_CHIRP, (p.TARGET_DUTY, 1638, 100, 2000, 5000)),
    (p.T_STEP, (p.TARGET_SETPOINT, 20 * RPM_ONE, 10_000)),
    (p.T_PRBS, (p.TARGET_SETPOINT, 20 * RPM_ONE, 7, 1, 10)),
    (p.T_CHIRP, (p.TARGET_SETPOINT, 20 * RPM_ONE, 100, 2000, 5000)),
    (p.T_STEP, (p.TARGET_LOAD, -1638, 10_000)),
    (p.T_RELAY, (3277, 16)),
)


def test_a_silent_host_ends_every_test_within_the_comm_timeout():
    """A crashed host or a pulled cable during a test: duty 0, setpoint 0, idle, within the
    comm timeout of the last frame heard (the command that started the test)."""
    for ftype, values in _LONG_TESTS:
        rig = _rig("silent", motor_gain_rpm=400, comm_timeout_ms=500, relay_cycles=100)
        try:
            rig.tau_steps = 20
            _hold(rig, 200, 300)
            rig.ok(ftype, values)
            assert rig.app.mode in (MODE_EXCITE, MODE_RELAY)
            n = 0
            while rig.app.mode != MODE_IDLE:
                rig.step()
                n += 1
                assert n <= 101, (ftype, values, rig.app.mode)
            assert n >= 95, (ftype, values, n)  # not the test's own end
            assert rig.board.duty_u16 == 0 and rig.app.duty_q27 == 0
            assert rig.app.setpoint_q4 == 0 and rig.app.target_q4 == 0
            assert rig.app.faults() & p.FAULT_COMM_TIMEOUT
            rig.step(20)
            assert rig.board.duty_u16 == 0 and rig.app.mode == MODE_IDLE
        finally:
            _done(rig)


def test_a_test_that_ends_does_not_restart_the_silence_count():
    """A short test back to the held setpoint: the comm timeout still counts from the last
    frame, not from the test's end."""
    rig = _rig("silent2", motor_gain_rpm=400, comm_timeout_ms=500)
    try:
        _hold(rig, 200, 300)
        rig.ok(p.T_PRBS, (p.TARGET_DUTY, 655, 5, 1, 2))  # 62 steps, then back to speed
        n = 0
        while not rig.app.faults() & p.FAULT_COMM_TIMEOUT:
            rig.step()
            n += 1
            assert n <= 101, rig.app.mode
        assert rig.app.mode == MODE_SPEED  # the held setpoint ramps down from here
        assert rig.app.setpoint_q4 < 200 * RPM_ONE
    finally:
        _done(rig)


def test_a_test_longer_than_the_cap_is_refused_naming_the_field():
    rig = _rig("cap", motor_gain_rpm=400, test_max_s=60)
    try:
        _hold(rig, 200, 300)
        # 60 s at 200 Hz = 12 000 steps
        too_long = (((p.T_PRBS, (p.TARGET_DUTY, 655, 16, 1, 1)), 2),  # 65 535 bits: the order
                    ((p.T_PRBS, (p.TARGET_DUTY, 655, 10, 1, 12)), 4),  # 1023 x 12: bit_steps
                    ((p.T_CHIRP, (p.TARGET_DUTY, 655, 100, 2000, 60_005)), 4),
                    ((p.T_STEP, (p.TARGET_DUTY, 655, 60_005)), 2),
                    ((p.T_STEP, (p.TARGET_SETPOINT, 20 * RPM_ONE, 600_000)), 2))
        for cmd, field in too_long:
            assert rig.request(*cmd) == ("nak", p.E_OUT_OF_RANGE, field), cmd
            assert rig.app.mode == MODE_SPEED
        for cmd in ((p.T_PRBS, (p.TARGET_DUTY, 655, 10, 1, 11)),
                    (p.T_STEP, (p.TARGET_DUTY, 655, 60_000)),
                    (p.T_CHIRP, (p.TARGET_DUTY, 655, 100, 2000, 60_000))):
            rig.ok(*cmd)  # up to the cap
            assert rig.app.mode == MODE_EXCITE
            rig.ok(p.T_STOP)
    finally:
        _done(rig)


def _replay(rig, frame, ftype):
    """Send recorded command bytes again (same seq, same CRC) after a heartbeat ping (right
    after the original they are a retry: answered again, not acted on): the board's reply."""
    rig.ok(p.T_PING)
    rig.send(frame)
    return rig.reply(ftype, frame_seq(frame))


def frame_seq(frame):
    return p.cobs_decode(frame[:-1])[1]


def _recorded(rig, ftype, values):
    """Send a command with the present connection id; its wire bytes, once ACKed."""
    seq = rig.next_seq()
    frame = p.pack_command(ftype, seq, rig.with_conn_id(ftype, values))
    rig.send(frame)
    assert rig.reply(ftype, seq)[0] == "ack"
    return frame


def test_a_replayed_command_cannot_restart_the_motor():
    """An old valid frame (a crashed or second host, a late USB buffer) sent again after the
    motor came to rest is refused as stale, naming the field, and the motor stays at rest."""
    rig = _rig("replay", motor_gain_rpm=400, comm_timeout_ms=500)
    try:
        sp = _recorded(rig, p.T_SET_SETPOINT, (200 * RPM_ONE,))
        rig.step(100)
        stale = ("nak", p.E_STALE, 1)
        rests = (lambda: rig.ok(p.T_SET_SETPOINT, (0,)),  # the host's stop
                 lambda: (rig.ok(p.T_ESTOP), rig.ok(p.T_CLEAR_FAULTS)),
                 lambda: rig.step(600))  # the comm timeout and its ramp
        for rest in rests:
            _hold(rig, 200, 100)
            rest()
            rig.step(5)
            assert rig.app.mode == MODE_IDLE and rig.board.duty_u16 == 0
            assert _replay(rig, sp, p.T_SET_SETPOINT) == stale
            rig.step(50)
            assert rig.app.mode == MODE_IDLE and rig.board.duty_u16 == 0
        # a test's frame after its end, and after a stop that kept the motor at speed
        _hold(rig, 200, 300)
        prbs = _recorded(rig, p.T_PRBS, (p.TARGET_DUTY, 655, 5, 1, 2))
        rig.step(80)
        assert rig.app.mode == MODE_SPEED
        assert _replay(rig, prbs, p.T_PRBS) == ("nak", p.E_STALE, 5)
        relay = _recorded(rig, p.T_RELAY, (3277, 16))
        rig.ok(p.T_STOP)
        assert rig.app.mode == MODE_SPEED
        assert _replay(rig, relay, p.T_RELAY) == ("nak", p.E_STALE, 2)
        assert rig.app.mode == MODE_SPEED
        # a setpoint of 0 is a stop: it needs no fresh id; the live host's commands still work
        assert rig.request(p.T_SET_SETPOINT, (0, rig.app.conn_id ^ 1))[0] == "ack"
        rig.ok(p.T_SET_SETPOINT, (100 * RPM_ONE,))
        assert rig.app.mode == MODE_SPEED
    finally:
        _done(rig)


def test_stall_latches_a_hall_fault_until_cleared():
    rig = _rig("stall", stall_ms=300)
    try:  # no motor: the wheel never turns, whatever the duty
        rig.ok(p.T_SET_SETPOINT, (100 * RPM_ONE,))
        steps = 0
        while not rig.app.faults() & p.FAULT_HALL:
            rig.step()
            steps += 1
            assert steps < 400, "no stall detected"
        assert rig.board.duty_u16 == 0 and rig.app.mode == MODE_IDLE
        r = rig.request(p.T_SET_SETPOINT, (100 * RPM_ONE,))
        assert r == ("nak", p.E_FAULT_ACTIVE, p.NO_FIELD)
        rig.step(50)
        assert rig.board.duty_u16 == 0
        assert _counters(rig)["stalls"] == 1  # counted, and reported
        assert rig.ok(p.T_CLEAR_FAULTS) == (0,)  # nothing still active (a new board's store)
        rig.ok(p.T_SET_SETPOINT, (100 * RPM_ONE,))
        rig.step(2)
        assert rig.board.duty_u16 > 0
    finally:
        _done(rig)


def test_invalid_hall_state_latches_and_cuts():
    rig = _rig("dead", motor_gain_rpm=400)
    try:
        rig.ok(p.T_SET_SETPOINT, (200 * RPM_ONE,))
        rig.step(100)
        assert rig.board.duty_u16 > 0
        rig.hall_state_override = 0b111  # a disconnected connector reads all ones
        rig.step(3)
        assert rig.app.faults() & p.FAULT_HALL
        assert rig.board.duty_u16 == 0 and rig.app.mode == MODE_IDLE
        assert _counters(rig)["hall_invalid"] == rig.app.hall.invalid > 0
    finally:
        _done(rig)


def test_overspeed_cuts_until_the_speed_is_back_down():
    rig = _rig("over")
    try:
        rig.ok(p.T_SET_SETPOINT, (350 * RPM_ONE,))  # the wheel lags: the Pid drives
        rig.set_rpm(300)
        rig.step(100)
        assert rig.board.duty_u16 > 0
        rig.set_rpm(520)  # downhill
        rig.step(10)
        assert rig.app.faults() & p.FAULT_OVERSPEED and rig.board.duty_u16 == 0
        rig.set_rpm(460)  # below the cut, above the release
        rig.step(10)
        assert rig.board.duty_u16 == 0
        rig.set_rpm(300)
        rig.step(10)
        assert rig.board.duty_u16 > 0 and rig.app.mode == MODE_SPEED
        assert rig.app.faults() & p.FAULT_OVERSPEED  # sticky, for status
        assert rig.app.fs.overspeed_cuts == 1 and _counters(rig)["overspeed_cuts"] == 1
    finally:
        _done(rig)


def test_estop_latches_until_clear_faults():
    rig = _rig("estop", motor_gain_rpm=400)
    try:
        rig.ok(p.T_SET_SETPOINT, (200 * RPM_ONE,))
        rig.step(100)
        rig.ok(p.T_ESTOP)
        assert rig.board.duty_u16 == 0 and rig.app.mode == MODE_ESTOP
        r = rig.request(p.T_PRBS, (p.TARGET_DUTY, 1000, 5, 1, 2))
        assert r == ("nak", p.E_FAULT_ACTIVE, p.NO_FIELD)
        rig.step(10)
        assert rig.board.duty_u16 == 0
        rig.ok(p.T_CLEAR_FAULTS)
        assert rig.app.mode == MODE_IDLE
    finally:
        _done(rig)


def test_closed_loop_holds_the_setpoint():
    rig = _rig("loop", motor_gain_rpm=400)
    try:
        rig.ok(p.T_SET_GAINS, (gain_to_q23(0.002), gain_to_q23(0.01), 0))
        rig.ok(p.T_SET_SETPOINT, (250 * RPM_ONE,))
        rig.step(600)
        assert abs(rig.app.rpm_q4 - 250 * RPM_ONE) < 3 * RPM_ONE
        duty = rig.app.duty_q27 / DUTY_ONE
        assert 0.6 < duty < 0.66, duty  # 250 of 400 rpm at full duty
    finally:
        _done(rig)


def test_duty_limits_are_the_published_ones_and_speed_mode_runs_them():
    assert duty_limits_q27(95, 1000, 200) == (DUTY_ONE * 95 // 100, DUTY_ONE // 100 * 5)
    assert duty_limits_q27(100, 1000, 1000) == (DUTY_ONE, DUTY_ONE // 100)
    assert duty_limits_q27(50, 0, 200)[1] == 1  # at least one LSB per step
    rig = _rig("limits", motor_gain_rpm=400, default_gains_q23=(gain_to_q23(0.05), 0, 0))
    try:
        cfg = rig.app.config
        duty_max, slew = duty_limits_q27(cfg.duty_max_pct, cfg.duty_slew_pct_per_s,
                                         cfg.rate_hz)
        rig.ok(p.T_SET_SETPOINT, (440 * RPM_ONE,))  # above 400 rpm at full duty: P saturates
        duties = [rig.app.duty_q27]
        for _ in range(30):
            rig.step()
            duties.append(rig.app.duty_q27)
        steps = [b - a for a, b in zip(duties, duties[1:])]
        ramp = steps.index(0)  # steps until the limit holds
        assert duties[-1] == duty_max and max(duties) == duty_max
        assert ramp >= duty_max // slew - duties[0] // slew  # as slow as the slew says ...
        assert all(d == slew for d in steps[:ramp - 1])  # ... by the slew every step ...
        assert all(d == 0 for d in steps[ramp:])  # ... then at the limit
    finally:
        _done(rig)


def test_prbs_on_duty_from_an_operating_point_and_back():
    rig = _rig("prbs", motor_gain_rpm=400)
    try:
        rig.ok(p.T_SET_SETPOINT, (200 * RPM_ONE,))
        rig.step(400)
        center = rig.app.duty_q27
        rig.ok(p.T_STREAM, (p.STREAM_BASIC, 1))
        amp_q15 = 655  # 2 % duty: a 4 % jump, inside one step of the 5 %-per-step slew limit
        rig.ok(p.T_PRBS, (p.TARGET_DUTY, amp_q15, 5, 1, 3))
        assert rig.app.mode == MODE_EXCITE
        rig.step(31 * 3 + 5)  # one period of 31 bits, 3 steps each, then back
        assert rig.app.mode == MODE_SPEED
        duties = [p.telemetry_duty(f[1][3])[0] for f in rig.telemetry()]
        hi = (center + (amp_q15 << 12)) / DUTY_ONE
        lo = (center - (amp_q15 << 12)) / DUTY_ONE
        n_hi = len([d for d in duties if abs(d - hi) < 0.001])
        n_lo = len([d for d in duties if abs(d - lo) < 0.001])
        assert n_hi == 16 * 3 and n_lo == 15 * 3, (n_hi, n_lo)  # 16 ones, 15 zeros
    finally:
        _done(rig)


def test_duty_excitation_that_would_clip_is_refused():
    rig = _rig("clip")
    try:  # from idle the duty is 0: a PRBS around it would be half clipped
        r = rig.request(p.T_PRBS, (p.TARGET_DUTY, 1000, 5, 1, 2))
        assert r == ("nak", p.E_OUT_OF_RANGE, 1)
        # a one-sided step from 0 is fine
        rig.ok(p.T_STEP, (p.TARGET_DUTY, 3277, 100))
        rig.step(2)
        assert rig.app.mode == MODE_EXCITE and rig.board.duty_u16 > 0
        rig.step(30)
        assert rig.app.mode == MODE_IDLE and rig.board.duty_u16 == 0
    finally:
        _done(rig)


def test_a_load_step_is_a_hill_the_loop_holds_its_speed_against():
    """target load: the loop keeps its setpoint and the duty load goes to the power stage
    beside its output (the failsafe's limit and slew on the sum); the speed dips and
    recovers, and the test ends back in speed mode at the duty that holds the speed."""
    rig = _rig("hill", motor_gain_rpm=400)
    try:
        rig.tau_steps = 20
        _hold(rig, 200, 600)
        u0 = rig.app.duty_q27
        assert abs(rig.app.rpm_q4 - 200 * RPM_ONE) <= RPM_ONE
        load = -1638  # -0.05 duty
        rig.ok(p.T_STEP, (p.TARGET_LOAD, load, 2000))
        assert rig.app.mode == MODE_EXCITE
        pid_out = rig.app.pid.p_q27 + rig.app.pid.i_q27 + rig.app.pid.d_q27
        assert rig.app.duty_q27 == pid_out + (load << 12)  # the load, at once
        low = rig.app.rpm_q4
        for _ in range(380):
            rig.step()
            low = min(low, rig.app.rpm_q4)
            assert rig.app.setpoint_q4 == 200 * RPM_ONE
        assert low < 197 * RPM_ONE  # it dipped ...
        assert abs(rig.app.rpm_q4 - 200 * RPM_ONE) <= RPM_ONE  # ... and recovered
        assert abs(rig.app.duty_q27 - u0) < DUTY_ONE // 200  # the loop made up the load
        assert rig.app.pid.i_q27 - (load << 12) > u0 - DUTY_ONE // 200
        rig.step(30)
        assert rig.app.mode == MODE_SPEED and abs(rig.app.duty_q27 - u0) < DUTY_ONE // 200
    finally:
        _done(rig)


def test_a_load_step_needs_a_held_speed_and_room_in_the_duty():
    rig = _rig("hillno", motor_gain_rpm=400)
    try:
        r = rig.request(p.T_STEP, (p.TARGET_LOAD, -1638, 2000))  # idle: nothing to hold
        assert r == ("nak", p.E_OUT_OF_RANGE, p.NO_FIELD)
        assert rig.app.mode == MODE_IDLE and rig.board.duty_u16 == 0
        _hold(rig, 200, 600)  # at duty 0.5
        for amp in (-round(0.51 * 32768), round(0.46 * 32768)):  # below 0, above 95 %
            assert rig.request(p.T_STEP, (p.TARGET_LOAD, amp, 2000)) == (
                "nak", p.E_OUT_OF_RANGE, 1)
        # a step only (both sides check this table; the wire's vectors hold the refusal)
        assert p.check_fields(p.T_PRBS, (p.TARGET_LOAD, 1638, 5, 1, 2, 0)) == 0
        assert rig.app.mode == MODE_SPEED
    finally:
        _done(rig)


def test_setpoint_step_and_chirp_run_closed_loop():
    rig = _rig("chirp", motor_gain_rpm=400)
    try:
        rig.ok(p.T_STEP, (p.TARGET_SETPOINT, 150 * RPM_ONE, 2000))  # the host's step test
        rig.step(300)
        assert rig.app.mode == MODE_EXCITE and abs(rig.app.rpm_q4 - 150 * RPM_ONE) < 8 * RPM_ONE
        r = rig.request(p.T_CHIRP, (p.TARGET_SETPOINT, 20 * RPM_ONE, 100, 2000, 1000))
        assert r == ("nak", p.E_BUSY, p.NO_FIELD)
        rig.ok(p.T_STOP)
        assert rig.app.mode == MODE_IDLE
        rig.ok(p.T_SET_SETPOINT, (200 * RPM_ONE,))
        rig.step(200)
        rig.ok(p.T_CHIRP, (p.TARGET_SETPOINT, 20 * RPM_ONE, 100, 2000, 1000))
        lo = hi = rig.app.setpoint_q4
        for _ in range(205):
            rig.step()
            lo = min(lo, rig.app.setpoint_q4)
            hi = max(hi, rig.app.setpoint_q4)
        assert rig.app.mode == MODE_SPEED and rig.app.setpoint_q4 == 200 * RPM_ONE
        assert lo == 180 * RPM_ONE and hi >= 219 * RPM_ONE
    finally:
        _done(rig)


def test_relay_test_oscillates_and_measures():
    rig = _rig("relay", motor_gain_rpm=400, relay_cycles=3)
    try:
        rig.tau_steps = 20
        rig.ok(p.T_SET_SETPOINT, (200 * RPM_ONE,))
        rig.step(300)
        r = rig.request(p.T_RELAY, (32767, 0))
        assert r == ("nak", p.E_OUT_OF_RANGE, 0)  # +-100 % around 50 % would clip
        bias = rig.app.duty_q27
        rig.ok(p.T_RELAY, (3277, 1 * RPM_ONE))  # +-10 % duty
        assert rig.app.mode == MODE_RELAY
        n = 0
        while rig.app.mode == MODE_RELAY:
            rig.step()
            n += 1
            assert n < 3000
        assert rig.app.mode == MODE_SPEED
        # the loop takes over from the operating point's duty, not from the last relay edge
        rig.step(2)  # the duty slews back from the edge at 5 % a step
        assert abs(rig.app.duty_q27 - bias) < (3277 << 12) // 4, (rig.app.duty_q27, bias)
        relay = rig.app.relay
        assert relay.state == RELAY_DONE and relay.cycles_done == 3
        ku, pu_s = relay_ultimate(relay.result(), rig.app.period_us)
        # hall averaging delays the measurement: a finite oscillation with Ku of order 4d/(pi a)
        assert 0.001 < ku < 1 and 0.02 < pu_s < 2, (ku, pu_s)
        # the same measurement over the wire, raw: the host computes the board's Ku from it
        reply = rig.ok(p.T_RELAY_RESULT)
        assert reply == relay.result() and reply[:4] == (RELAY_DONE, 3, 3277, RPM_ONE)
    finally:
        _done(rig)


def test_chirp_above_half_the_rate_is_refused():
    rig = _rig("nyq", rate_hz=100)
    try:
        rig.ok(p.T_SET_SETPOINT, (200 * RPM_ONE,))
        rig.step(5)
        r = rig.request(p.T_CHIRP, (p.TARGET_SETPOINT, 20 * RPM_ONE, 100, 50_000, 1000))
        assert r == ("nak", p.E_OUT_OF_RANGE, 3)
        r = rig.request(p.T_CHIRP, (p.TARGET_SETPOINT, 20 * RPM_ONE, 60_000, 100, 1000))
        assert r == ("nak", p.E_OUT_OF_RANGE, 2)
        rig.ok(p.T_CHIRP, (p.TARGET_SETPOINT, 20 * RPM_ONE, 100, 49_000, 1000))
    finally:
        _done(rig)


def test_relay_needs_an_operating_point():
    rig = _rig("relay0")
    try:
        r = rig.request(p.T_RELAY, (1000, 16))
        assert r == ("nak", p.E_OUT_OF_RANGE, p.NO_FIELD)
    finally:
        _done(rig)


def test_telemetry_decimation_and_sequence():
    rig = _rig("telem", motor_gain_rpm=400)
    try:
        rig.ok(p.T_SET_SETPOINT, (100 * RPM_ONE,))
        rig.ok(p.T_STREAM, (p.STREAM_EXT, 4))
        rig.telemetry()
        rig.step(400)
        frames = rig.telemetry()
        assert 99 <= len(frames) <= 101
        seqs = [f[0] for f in frames]
        for a, b in zip(seqs, seqs[1:]):
            assert b == (a + 1) & 0xFF
        t16 = [f[1][0] for f in frames]
        for a, b in zip(t16, t16[1:]):
            assert (b - a) & 0xFFFF == 4 * 5000
        last = frames[-1][1]
        assert last[1] == 100 * RPM_ONE and abs(last[2] - 100 * RPM_ONE) < 3 * RPM_ONE
        assert last[4] == rig.app.faults()
        rig.ok(p.T_STREAM, (p.STREAM_OFF, 1))
        rig.telemetry()
        rig.step(20)
        assert rig.telemetry() == []
    finally:
        _done(rig)


def test_telemetry_overflow_is_counted_and_seen_as_a_gap():
    rig = _rig("drop", telemetry_slots=4)
    try:
        rig.ok(p.T_STREAM, (p.STREAM_BASIC, 1))
        rig.telemetry()
        for _ in range(10):
            rig.tick()  # no main loop: the ring fills
        rig.step()
        frames = rig.telemetry()
        assert [f[0] for f in frames] == [1, 2, 3]  # one slot stays free
        assert rig.app.tx_dropped == 8
        rig.step()
        frames = rig.telemetry()
        assert [f[0] for f in frames] == [12]  # seq 4..11 dropped: the host counts 8 lost
    finally:
        _done(rig)


def test_status_counters_and_uptime():
    rig = _rig("status")
    try:
        rig.step(200)  # 1 s
        st = _status(rig)
        assert st["mode"] == MODE_IDLE and st["rate_hz"] == 200
        assert 995 <= st["uptime_ms"] <= 1020
        assert st["frames_rx"] == 1
        assert (st["fw_major"], st["fw_minor"], st["fw_patch"]) == (MAJOR, MINOR, PATCH)
    finally:
        _done(rig)


def test_liveness_wraps_inside_small_ints():
    rig = _rig("live")
    try:
        rig.app.liveness = (1 << 30) - 1
        rig.tick()
        assert rig.app.liveness == 0
    finally:
        _done(rig)


# ---- allocation: every mode, worst cases, the heap locked ----


def _locked_ticks(rig, n, what):
    no_alloc(lambda i: rig.tick(), n, what)


def test_control_step_allocates_nothing_in_any_mode():
    cfg = {"motor_gain_rpm": 400, "rate_hz": 1000, "stall_ms": 100_000}
    rig = _rig("heap", **cfg)
    try:
        rig.t_us = TICKS_MAX - 2000  # the ticks wrap inside the locked runs
        rig._next_edge = rig.t_us
        rig.ok(p.T_STREAM, (p.STREAM_EXT, 1))
        kmax = (64 << 23) - 1
        rig.ok(p.T_SET_GAINS, (kmax, (32 << 23) - 1, gain_to_q23(0.002)))  # extreme gains
        rig.ok(p.T_SET_SETPOINT, (450 * RPM_ONE,))  # saturates the output for long
        _locked_ticks(rig, 3000, "closed loop, saturated")
        rig.step()
        rig.ok(p.T_SET_GAINS, (gain_to_q23(0.002), gain_to_q23(0.01), 0))
        rig.ok(p.T_SET_SETPOINT, (200 * RPM_ONE,))
        rig.step(500)
        for cmd in ((p.T_PRBS, (p.TARGET_DUTY, 1638, 16, 0xACE1, 1)),
                    (p.T_CHIRP, (p.TARGET_DUTY, 1638, 1, 65535, 60_000)),
                    (p.T_STEP, (p.TARGET_SETPOINT, -100 * RPM_ONE, 0)),
                    (p.T_PRBS, (p.TARGET_SETPOINT, 50 * RPM_ONE, 9, 3, 7)),
                    (p.T_STEP, (p.TARGET_LOAD, -1638, 0)),
                    (p.T_RELAY, (3277, 16))):
            rig.ok(*cmd)
            _locked_ticks(rig, 1500, "mode %d" % rig.app.mode)
            rig.ok(p.T_STOP)
            rig.step(300)
        rig.ok(p.T_RELAY, (3277, 16))
        n = 0
        while rig.app.mode == MODE_RELAY:  # to the end of the test, and back, locked
            _locked_ticks(rig, 50, "relay")
            n += 1
            assert n < 200
        rig.board.brake = 1
        _locked_ticks(rig, 100, "brake")
        rig.board.brake = 0
        rig.set_rpm(2047)  # the estimator's maximum: over-speed
        rig.motor_gain_rpm = 0
        _locked_ticks(rig, 500, "over-speed")
        rig.hall_state_override = 0
        _locked_ticks(rig, 100, "hall fault")
        rig.set_rpm(0)
        rig.step()
        rig.ok(p.T_ESTOP)
        _locked_ticks(rig, 100, "estop")
        no_alloc(lambda i: rig.app.hall_edge(i * 700, 1 + i % 6), 200, "hall_edge")
    finally:
        _done(rig)


def test_repl_stops_the_motor_then_leaves_after_the_ack():
    rig = _rig("repl", motor_gain_rpm=400)
    try:
        rig.ok(p.T_SET_GAINS, (gain_to_q23(0.002), gain_to_q23(0.01), 0))
        rig.ok(p.T_SET_SETPOINT, (150 * RPM_ONE,))
        rig.step(50)
        assert rig.board.duty_u16 > 0 and not rig.app.quit
        rig.ok(p.T_REPL)
        assert rig.app.quit == 1
        assert rig.app.mode == MODE_IDLE
        rig.step(1)
        assert rig.board.duty_u16 == 0
    finally:
        _done(rig)


def test_status_reports_the_hall_state_and_direction_the_wheel_gives():
    rig = _rig("hallstate", motor_gain_rpm=400)
    try:
        st = _status(rig)
        assert st["hall_state"] == 0xFF and st["direction"] == 0  # no edge since boot
        rig.ok(p.T_SET_SETPOINT, (100 * RPM_ONE,))
        rig.step(100)
        st = _status(rig)
        assert st["direction"] == 1 and 1 <= st["hall_state"] <= 6  # forward, a valid state
        rig.hall_state_override = 0b111  # a disconnected connector reads all ones
        rig.step(3)
        assert _status(rig)["hall_state"] == 0b111
    finally:
        _done(rig)


def test_config_reports_the_boards_limits_in_their_units():
    rig = _rig("config", setpoint_max_rpm=300, comm_timeout_ms=1500)
    cfg = rig.app.config
    try:
        got = dict(zip(p.CONFIG_FIELDS, rig.ok(p.T_CONFIG)))
        assert got["setpoint_max_rpm"] == 300 and got["comm_timeout_ms"] == 1500
        assert got["hall_timeout_ms"] * 1000 == Config.hall_timeout_us
        for name in p.CONFIG_FIELDS:
            if name != "hall_timeout_ms":
                assert got[name] == getattr(cfg, name), name
    finally:
        _done(rig)


def test_setpoint_zero_is_a_stop_never_refused():
    rig = _rig("stop0", motor_gain_rpm=400)
    try:  # a test running: setpoint 0 ends it at once, duty 0
        rig.ok(p.T_SET_SETPOINT, (150 * RPM_ONE,))
        rig.step(100)
        rig.ok(p.T_STEP, (p.TARGET_SETPOINT, 20 * RPM_ONE, 0))
        rig.step(5)
        assert rig.app.mode == MODE_EXCITE
        rig.ok(p.T_SET_SETPOINT, (0,))
        rig.step(1)
        assert rig.app.mode == MODE_IDLE and rig.board.duty_u16 == 0
        # a latched fault: other setpoints are refused, a stop is acknowledged
        rig.ok(p.T_SET_SETPOINT, (100 * RPM_ONE,))
        rig.hall_state_override = 0b111
        rig.step(20)
        assert rig.app.faults() & p.FAULT_HALL
        assert rig.request(p.T_SET_SETPOINT, (100 * RPM_ONE,)) == (
            "nak", p.E_FAULT_ACTIVE, p.NO_FIELD)
        rig.ok(p.T_SET_SETPOINT, (0,))
        assert rig.app.mode == MODE_IDLE and rig.board.duty_u16 == 0
    finally:
        _done(rig)


def _trial_rig(tag, **cfg):
    rig = _rig(tag, motor_gain_rpm=400, **cfg)
    rig.ok(p.T_SET_SETPOINT, (150 * RPM_ONE,))
    for _ in range(12):  # steady at 150 rpm on the default gains, the host alive
        rig.step(50)
        rig.ok(p.T_PING)
    return rig


def _trial_state(rig):
    st = _status(rig)
    return st["trial"], st["trial_reason"]


def test_a_kept_trial_keeps_its_gains():
    rig = _trial_rig("trialkeep")
    try:
        trial = (gain_to_q23(0.003), gain_to_q23(0.015), 0)
        (conn,) = rig.ok(p.T_TRIAL, trial + (5000, 3 * RPM_ONE, 60 * RPM_ONE, 0))
        rig.step(100)
        assert _trial_state(rig) == (TRIAL_RUNNING, R_NONE)
        assert rig.ok(p.T_GET_GAINS) == trial
        assert rig.request(p.T_SET_GAINS, _GAINS) == ("nak", p.E_BUSY, p.NO_FIELD)
        rig.ok(p.T_KEEP, (1, conn))
        rig.step(2000)  # past the window: nothing reverts a kept trial
        assert _trial_state(rig) == (TRIAL_KEPT, R_NONE) and rig.ok(p.T_GET_GAINS) == trial
        assert rig.request(p.T_KEEP, (1, conn)) == ("nak", p.E_NO_TRIAL, p.NO_FIELD)
    finally:
        _done(rig)


def test_unstable_trial_gains_are_reverted_by_the_board_itself():
    rig = _trial_rig("trialbad")
    try:
        rig.ok(p.T_TRIAL, (gain_to_q23(0.5), gain_to_q23(0.5), 0, 20000, 3 * RPM_ONE,
                           100 * RPM_ONE, 0))
        rig.ok(p.T_SET_SETPOINT, (160 * RPM_ONE,))  # the host's small step
        steps = 0
        while _trial_state(rig)[0] == TRIAL_RUNNING:
            rig.step(10)
            steps += 10
            assert steps <= 80, "not reverted within 0.4 s: four periods of its 0.1 s cycle"
        state, why = _trial_state(rig)
        assert state == TRIAL_REVERTED and why in (R_OSCILLATION, R_GROWING, R_CHATTER,
                                                   R_EXCURSION), why
        assert rig.ok(p.T_GET_GAINS) == _GAINS  # the gains that ran before
        rig.step(1500)
        assert abs(rig.app.rpm_q4 - 160 * RPM_ONE) < 3 * RPM_ONE  # holding again, calmly
    finally:
        _done(rig)


def test_a_trial_reverts_when_nobody_keeps_it_or_the_run_stops():
    rig = _trial_rig("trialend", comm_timeout_ms=60_000)
    try:
        trial = (gain_to_q23(0.003), gain_to_q23(0.012), 0)
        rig.ok(p.T_TRIAL, trial + (1000, 3 * RPM_ONE, 60 * RPM_ONE, 0))  # a 1 s window
        rig.step(250)
        assert _trial_state(rig) == (TRIAL_REVERTED, R_TIMEOUT)
        assert rig.ok(p.T_GET_GAINS) == _GAINS
        rig.ok(p.T_TRIAL, trial + (60000, 3 * RPM_ONE, 60 * RPM_ONE, 0))
        rig.step(10)
        rig.ok(p.T_SET_SETPOINT, (0,))  # a stop ends the run the gains were tried in
        assert _trial_state(rig) == (TRIAL_REVERTED, R_STOPPED)
        assert rig.ok(p.T_GET_GAINS) == _GAINS
        assert rig.request(p.T_TRIAL, trial + (5000, 48, 960, 0)) == (
            "nak", p.E_OUT_OF_RANGE, p.NO_FIELD)  # no speed held
    finally:
        _done(rig)


def test_a_silent_host_reverts_a_trial():
    rig = _trial_rig("trialsilent", comm_timeout_ms=500)
    try:
        trial = (gain_to_q23(0.003), gain_to_q23(0.012), 0)
        rig.ok(p.T_TRIAL, trial + (60000, 3 * RPM_ONE, 60 * RPM_ONE, 0))
        rig.step(150)  # 0.75 s without a frame
        assert _trial_state(rig) == (TRIAL_REVERTED, R_SILENCE)
        assert rig.app.pid.gains_q23() == _GAINS
    finally:
        _done(rig)


def _sent(rig, ftype, values):
    """Send a command (with the present connection id if it carries one): (its wire bytes,
    the board's reply), so a test can deliver the same bytes again later."""
    seq = rig.next_seq()
    frame = p.pack_command(ftype, seq, rig.with_conn_id(ftype, values))
    rig.send(frame)
    return frame, rig.reply(ftype, seq)


def test_a_trial_frame_starts_one_trial_and_a_keep_is_for_its_own_trial_only():
    """A trial frame delivered again (a retry, a late copy) never starts its trial a second
    time, and a keep (or revert) applies only to the trial whose ACK gave its id: in every
    state after the trial (running, kept, reverted by the host or by the board)."""
    rig = _trial_rig("trialreplay")
    try:
        first = (gain_to_q23(0.003), gain_to_q23(0.015), 0)
        frame1, (ack, (conn1,)) = _sent(rig, p.T_TRIAL, first + (60000, 3 * RPM_ONE,
                                                                 60 * RPM_ONE, 0))
        rig.step(100)
        rig.send(frame1)  # a retry at once: the same ACK again, the trial not restarted
        assert rig.reply(p.T_TRIAL, frame_seq(frame1)) == ("ack", (conn1,))
        assert ack == "ack" and conn1 == rig.ok(p.T_PING)[-1]  # the id the trial runs under
        assert rig.app.trial.steps > 100
        assert _replay(rig, frame1, p.T_TRIAL) == ("nak", p.E_BUSY, p.NO_FIELD)  # running
        stale_keep = ("nak", p.E_STALE, 1)
        assert rig.request(p.T_KEEP, (1, (conn1 - 1) & 0xFFFF)) == stale_keep  # made before
        assert _trial_state(rig) == (TRIAL_RUNNING, R_NONE)
        keep1, reply = _sent(rig, p.T_KEEP, (1, conn1))
        assert reply == ("ack", ())
        assert _trial_state(rig) == (TRIAL_KEPT, R_NONE) and rig.ok(p.T_GET_GAINS) == first
        # kept: the trial frame again starts nothing
        assert _replay(rig, frame1, p.T_TRIAL) == ("nak", p.E_STALE, 7)
        assert _trial_state(rig) == (TRIAL_KEPT, R_NONE)
        # a second trial: the first one's keep, delivered late, does not keep it
        second = (gain_to_q23(0.004), gain_to_q23(0.02), 0)
        frame2, (_, (conn2,)) = _sent(rig, p.T_TRIAL, second + (60000, 3 * RPM_ONE,
                                                                60 * RPM_ONE, 0))
        assert conn2 != conn1
        assert _replay(rig, keep1, p.T_KEEP) == stale_keep
        assert _trial_state(rig) == (TRIAL_RUNNING, R_NONE) and rig.ok(p.T_GET_GAINS) == second
        rig.ok(p.T_KEEP, (0, conn2))  # the host's revert, for its own trial
        assert _trial_state(rig) == (TRIAL_REVERTED, R_HOST) and rig.ok(p.T_GET_GAINS) == first
        assert _replay(rig, frame2, p.T_TRIAL) == ("nak", p.E_STALE, 7)
        assert _trial_state(rig) == (TRIAL_REVERTED, R_HOST) and rig.ok(p.T_GET_GAINS) == first
        # reverted by the board (its window ended): its frame again does not try them again
        frame3, (_, (conn3,)) = _sent(rig, p.T_TRIAL, second + (1000, 3 * RPM_ONE,
                                                                60 * RPM_ONE, 0))
        rig.step(520)
        assert _trial_state(rig) == (TRIAL_REVERTED, R_TIMEOUT)
        assert _replay(rig, frame3, p.T_TRIAL) == ("nak", p.E_STALE, 7)
        assert rig.request(p.T_KEEP, (1, conn3)) == ("nak", p.E_NO_TRIAL, p.NO_FIELD)
        assert _trial_state(rig) == (TRIAL_REVERTED, R_TIMEOUT)
        assert rig.ok(p.T_GET_GAINS) == first and rig.app.mode == MODE_SPEED
    finally:
        _done(rig)


def test_a_vanished_hosts_late_trial_and_keep_do_nothing_under_the_next_hosts_speed():
    """Host A tries gains and vanishes; the board reverts (silence), ramps down and rests.
    Host B then holds a speed: A's trial frame and A's keep, delivered late, are refused as
    stale and B's wheel runs B's gains, no trial; so are they on the comm timeout's ramp."""
    rig = _trial_rig("trialvanish", comm_timeout_ms=500)
    try:
        trial = (gain_to_q23(0.003), gain_to_q23(0.015), 0)
        frame, (_, (conn,)) = _sent(rig, p.T_TRIAL, trial + (60000, 3 * RPM_ONE,
                                                             60 * RPM_ONE, 0))
        keep = p.pack_command(p.T_KEEP, rig.next_seq(), (1, conn))  # made, never delivered
        rig.step(150)  # A is gone: 0.6 s without a frame
        assert _trial_state(rig) == (TRIAL_REVERTED, R_SILENCE)
        assert rig.app.target_q4 > 0 and not rig.app.speed_held()  # on the ramp down
        rig.send(keep)
        assert rig.reply(p.T_KEEP, frame_seq(keep)) == ("nak", p.E_STALE, 1)
        assert _replay(rig, frame, p.T_TRIAL)[0] == "nak"
        assert _trial_state(rig) == (TRIAL_REVERTED, R_SILENCE)
        for _ in range(40):  # the ramp to rest
            rig.step(50)
        assert rig.app.mode == MODE_IDLE and rig.app.pid.gains_q23() == _GAINS
        rig.ok(p.T_CLEAR_FAULTS)
        _hold(rig, 150, 300)  # host B
        assert _replay(rig, frame, p.T_TRIAL) == ("nak", p.E_STALE, 7)
        rig.send(keep)
        assert rig.reply(p.T_KEEP, frame_seq(keep)) == ("nak", p.E_STALE, 1)
        assert _trial_state(rig) == (TRIAL_REVERTED, R_SILENCE)
        assert rig.ok(p.T_GET_GAINS) == _GAINS and rig.app.mode == MODE_SPEED
    finally:
        _done(rig)


def test_the_control_step_with_a_trial_running_allocates_nothing():
    rig = _trial_rig("trialalloc")
    try:
        rig.ok(p.T_TRIAL, (gain_to_q23(0.003), gain_to_q23(0.012), 0, 60000, 3 * RPM_ONE,
                           60 * RPM_ONE, 0))
        rig.step(2)
        _locked_ticks(rig, 300, "control step in a trial")
        assert _trial_state(rig)[0] == TRIAL_RUNNING
    finally:
        _done(rig)
