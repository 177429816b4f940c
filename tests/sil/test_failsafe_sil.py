"""The firmware's failsafes on the emulator: inject each fault, measure the reaction.

The real firmware runs in the unix MicroPython port in simulated time (tests/sil_safety.py).
Reaction times are measured from the emulator's trace (t_s, true rpm, duty_u16 held from t_s)
and the board's telemetry against the simulated time of the injection; docs/safety.md quotes
them (`pytest tests/sil/test_failsafe_sil.py -s` prints each).
"""

from __future__ import annotations

import time

import pytest
from sil_safety import Session, first

from firmware import protocol_host as p
from firmware.config import Config, duty_limits_q27
from firmware.fixedpoint import q27_to_u16
from firmware.fixedpoint_host import gain_to_q23
from host.board import link as linkmod
from host.board import motion

CFG = Config()
PERIOD_S = 1.0 / CFG.rate_hz
HOLD_RPM = 200.0


def report(name: str, value: float, unit: str) -> None:
    print(f"\n[safety] {name}: {value:.4g} {unit}")


def held_session(**kw) -> Session:
    s = Session(**kw)
    s.stream_and_hold(HOLD_RPM)
    s.run(2.0)
    return s


def test_brake_cuts_the_duty_within_one_control_period():
    with held_session() as s:
        assert s.sim.duty_u16 > 0
        brake_s = round(s.sim.t_s, 6)  # at a period boundary: just after a control step
        s.sim.set_brake(True, at_s=brake_s)
        s.run(0.5)
        s.sim.set_brake(False)
        s.run(1.0)
    trace = s.sim.trace
    cut = first(trace, lambda e: e[2] == 0, brake_s)
    reaction_s = cut[0] - brake_s
    report("brake -> duty 0", reaction_s * 1e3, "ms")
    assert 0 < reaction_s <= PERIOD_S + 1e-9
    held = [e[2] for e in trace if cut[0] <= e[0] < brake_s + 0.5]
    assert held and max(held) == 0  # 0 for as long as the brake is held
    assert any(r.faults & p.FAULT_BRAKE for r in s.telemetry())
    assert trace[-1][2] > 0  # released: back in control at the setpoint the host holds


@pytest.mark.parametrize("how", ["silent host", "host->board wire cut"])
def test_host_silence_ramps_the_setpoint_to_zero(how):
    with Session() as s:
        s.stream_and_hold(HOLD_RPM)
        s.run(0.005, heartbeat=False)  # the period whose service hears the setpoint
        if how != "silent host":  # every byte to the board lost; telemetry still arrives
            s.run(2.0)  # pings every 0.25 s, as host/board/link.py sends them
            s.sim.serial_faults(drop_rate=1.0, direction="to_board")
        last_heard_s = _last_heard(s, how)
        s.run(2.0 + HOLD_RPM / CFG.comm_ramp_rpm_per_s + 3.0, heartbeat=how != "silent host")
    rows = s.telemetry()
    start = first(rows, lambda r: r.setpoint_rpm < HOLD_RPM, last_heard_s)
    zero = first(rows, lambda r: r.setpoint_rpm == 0, start.t_s)
    timeout_s = start.t_s - last_heard_s
    ramp_rpm_per_s = (HOLD_RPM - zero.setpoint_rpm) / (zero.t_s - start.t_s + PERIOD_S)
    report(f"{how}: last frame heard -> ramp starts", timeout_s, "s")
    report(f"{how}: ramp rate", ramp_rpm_per_s, "rpm/s")
    assert timeout_s == pytest.approx(CFG.comm_timeout_ms / 1000, abs=2 * PERIOD_S)
    assert ramp_rpm_per_s == pytest.approx(CFG.comm_ramp_rpm_per_s, rel=0.02)
    assert all(r.faults & p.FAULT_COMM_TIMEOUT for r in rows if r.t_s >= start.t_s)
    idle = first(s.sim.trace, lambda e: e[2] == 0, zero.t_s)  # the Pid's output reaches 0
    report(f"{how}: setpoint 0 -> duty 0", idle[0] - zero.t_s, "s")
    assert max(e[2] for e in s.sim.trace if e[0] >= idle[0]) == 0  # and stays: idle


def _last_heard(s: Session, how: str) -> float:
    """Board time of the last frame the firmware heard: bytes sent at t ride in the T of the
    next period, whose service (after that period's control step) hears them."""
    if how == "silent host":
        return s.sim.t_s
    return max(t for t in s.pings_s if t < s.sim.t_s) + PERIOD_S


# (mode, the command that starts it after a held setpoint, or None): every mode of the board
SILENT_MODES = (
    ("idle", None),
    ("speed (held setpoint)", ()),
    ("duty step", (p.T_STEP, (p.TARGET_DUTY, round(0.1 * 2**15), 60_000))),
    ("duty step until stop", (p.T_STEP, (p.TARGET_DUTY, round(0.1 * 2**15), 0))),
    ("duty prbs", (p.T_PRBS, (p.TARGET_DUTY, round(0.05 * 2**15), 10, 1, 10))),
    ("duty chirp", (p.T_CHIRP, (p.TARGET_DUTY, round(0.05 * 2**15), 100, 5000, 60_000))),
    ("setpoint step", (p.T_STEP, (p.TARGET_SETPOINT, 20 * 16, 60_000))),
    ("setpoint prbs", (p.T_PRBS, (p.TARGET_SETPOINT, 20 * 16, 10, 1, 10))),
    ("setpoint chirp", (p.T_CHIRP, (p.TARGET_SETPOINT, 20 * 16, 100, 5000, 60_000))),
    ("load step (hill)", (p.T_STEP, (p.TARGET_LOAD, -round(0.05 * 2**15), 60_000))),
    ("relay", (p.T_RELAY, (round(0.1 * 2**15), 5 * 16))),
    ("estop", (p.T_ESTOP, ())),
)
SILENT_MARGIN_S = 2 * PERIOD_S  # the period that hears the last frame, the step that acts


@pytest.mark.parametrize("mode,start", SILENT_MODES, ids=[m for m, _ in SILENT_MODES])
def test_a_silent_host_leaves_every_mode_at_rest(mode, start):
    """The host goes silent (a crashed laptop) in each mode: the board ends at rest, duty 0
    and setpoint 0, within the comm timeout of the last frame it heard (a held setpoint
    within the timeout plus its ramp)."""
    timeout_s = CFG.comm_timeout_ms / 1000
    with Session() as s:
        if start is not None:
            s.stream_and_hold(HOLD_RPM)
            s.run(2.0)
            if start:
                s.send(*start)
            if start and start[0] == p.T_ESTOP:
                s.run(0.1)  # latched: then the host goes silent
        else:
            s.send(p.T_STREAM, (p.STREAM_EXT, 1))
        s.run(0.005, heartbeat=False)  # the period whose service hears the last frame
        last_heard_s = s.sim.t_s
        driven = s.sim.duty_u16 > 0
        s.run(timeout_s + HOLD_RPM / CFG.comm_ramp_rpm_per_s + 1.0, heartbeat=False)
    trace = s.sim.trace
    rest = first(trace, lambda e: e[2] == 0, last_heard_s)
    assert max(e[2] for e in trace if e[0] >= rest[0]) == 0  # and stays at rest
    reaction_s = rest[0] - last_heard_s if driven else 0.0
    report(f"silent host, {mode}: last frame -> duty 0", reaction_s, "s")
    rows = [r for r in s.telemetry() if r.t_s >= rest[0] + PERIOD_S]
    assert rows and all(r.setpoint_rpm == 0 and r.duty_u12 == 0 for r in rows)
    if not driven:  # idle and e-stop: nothing to stop
        assert mode in ("idle", "estop")
    elif start == ():  # the held setpoint ramps down first
        ramp_s = HOLD_RPM / CFG.comm_ramp_rpm_per_s
        assert timeout_s < reaction_s <= timeout_s + ramp_s + SILENT_MARGIN_S
    else:  # a test ends at once
        assert timeout_s - SILENT_MARGIN_S <= reaction_s <= timeout_s + SILENT_MARGIN_S
        assert rows[0].faults & p.FAULT_COMM_TIMEOUT


SPEED = 6.0


def test_the_real_host_link_heartbeat_holds_and_a_cut_ramps(tmp_path):
    """Through the pty with host.board.link: its pings keep a held setpoint alive; a cut cable
    does not (simulated time at 6x the wall clock: pings every 1.5 s of board time, and the
    board's comm timeout is 6 x 2 s of board time, the 2 s of wall time a real board gives)."""
    from hil_sim.emulator import Emulator

    with Emulator(seed=2, speed=SPEED, record=True) as sim, \
            linkmod.Link(sim.port, timeout_s=0.5) as lnk:
        timeout_s = motion.board_config(lnk)["comm_timeout_ms"] / 1000
        lnk.request(p.T_SET_SETPOINT, (round(HOLD_RPM * 16),))
        time.sleep(0.75)  # 4.5 s of board time
        faults_held = linkmod.status(lnk)["faults"]
        cut_s = sim.t_s
        sim.link_cut(True)
        sim.wait_until(cut_s + timeout_s + HOLD_RPM / CFG.comm_ramp_rpm_per_s + 3.0)
    assert timeout_s == SPEED * CFG.comm_timeout_ms / 1000
    assert not faults_held & p.FAULT_COMM_TIMEOUT
    assert min(d for t, _, d in sim.trace if 1.0 < t < cut_s) > 0  # held all along
    stopped = first(sim.trace, lambda e: e[2] == 0, cut_s)
    ramp_s = timeout_s + HOLD_RPM / CFG.comm_ramp_rpm_per_s
    heartbeat_s = SPEED * 0.25  # in board time
    report("real host link cut -> duty 0", stopped[0] - cut_s, "s")
    assert ramp_s - heartbeat_s < stopped[0] - cut_s < ramp_s + 3.0


@pytest.mark.parametrize("speed", [4.0, 8.0])
def test_a_paced_board_waits_the_comm_timeout_in_wall_time(speed):
    """The host heartbeats on the wall clock; the emulated board runs at ``speed`` x wall.  A
    host silent for half the comm timeout of *wall* time (a stalled process) keeps its held
    setpoint at any speed; one that stays silent is stopped by the real firmware's failsafe,
    the comm timeout of wall time after the last frame heard, then the ramp."""
    from hil_sim.emulator import Emulator

    wall_timeout_s = CFG.comm_timeout_ms / 1000
    with Emulator(seed=2, speed=speed, record=True) as sim, \
            linkmod.Link(sim.port, timeout_s=0.5, heartbeat_s=None) as lnk:
        lnk.request(p.T_SET_SETPOINT, (round(HOLD_RPM * 16),))
        time.sleep(wall_timeout_s / 2)  # silent: speed x 1 s of board time
        faults_stalled = linkmod.status(lnk)["faults"]
        stalled_s = sim.t_s
        before_s = sim.t_s
        lnk.request(p.T_PING)  # the last frame the board hears
        after_s = sim.t_s
        board_timeout_s = speed * wall_timeout_s
        ramp_s = HOLD_RPM / CFG.comm_ramp_rpm_per_s
        sim.wait_until(after_s + board_timeout_s + ramp_s + 1.0, timeout_s=30)
    assert not faults_stalled & p.FAULT_COMM_TIMEOUT
    assert min(d for t, _, d in sim.trace if 1.0 < t < stalled_s) > 0  # held through it
    stopped = first(sim.trace, lambda e: e[2] == 0, after_s)
    report(f"{speed:g}x: last frame -> duty 0", stopped[0] - after_s, "board s")
    assert before_s + board_timeout_s < stopped[0] <= after_s + board_timeout_s + ramp_s + 0.5


@pytest.mark.parametrize("level", [0, 1])
def test_dead_hall_sensor_latches_a_fault_until_cleared(level):
    with held_session() as s:
        inject_s = round(s.sim.t_s, 6)
        s.sim.hall_dead_sensor(0, level, at_s=inject_s)
        s.run(0.5)
        refused = s.send(p.T_SET_SETPOINT, (round(HOLD_RPM * 16),))
        s.run(0.5)
        s.sim.hall_dead_sensor(None)  # the sensor works again: the fault stays latched
        s.run(0.5)
        still_zero = s.sim.duty_u16
        cleared = s.send(p.T_CLEAR_FAULTS)
        s.run(0.1)
        again = s.send(p.T_SET_SETPOINT, (round(HOLD_RPM * 16),))
        s.run(1.0)
    cut = first(s.sim.trace, lambda e: e[2] == 0, inject_s)
    report(f"hall sensor stuck at {level} -> duty 0", (cut[0] - inject_s) * 1e3, "ms")
    electrical_cycle_s = 60 / (HOLD_RPM * CFG.pole_pairs)
    assert cut[0] - inject_s <= electrical_cycle_s + 2 * PERIOD_S
    assert max(e[2] for e in s.sim.trace if cut[0] <= e[0] < s.sim.t_s - 1.1) == 0
    assert s.reply(refused) == (p.T_NAK, (p.T_SET_SETPOINT, p.E_FAULT_ACTIVE, p.NO_FIELD))
    assert still_zero == 0
    assert s.reply(cleared)[0] == p.T_ACK and s.reply(again)[0] == p.T_ACK
    assert s.sim.trace[-1][2] > 0


def test_stall_latches_a_hall_fault():
    """Every hall edge lost while driving (a dead sensor cable): rpm reads 0 after the
    estimator's timeout, and the stall rule cuts after stall_ms at a high duty."""
    with held_session() as s:
        inject_s = round(s.sim.t_s, 6)
        s.sim.hall_dropout(1.0, at_s=inject_s)
        s.run(2.0)
        s.sim.hall_dropout(0.0)
        s.run(1.0)
    rows = s.telemetry()
    reads_zero = first(rows, lambda r: r.rpm == 0, inject_s)
    cut = first(s.sim.trace, lambda e: e[2] == 0, inject_s)
    report("stall: edges lost -> rpm reads 0", reads_zero.t_s - inject_s, "s")
    report("stall: edges lost -> duty 0", cut[0] - inject_s, "s")
    assert reads_zero.t_s - inject_s == pytest.approx(CFG.hall_timeout_us / 1e6, abs=0.03)
    assert cut[0] - reads_zero.t_s == pytest.approx(CFG.stall_ms / 1000, abs=2 * PERIOD_S)
    assert first(rows, lambda r: r.faults & p.FAULT_HALL, inject_s).t_s == pytest.approx(cut[0])
    assert max(e[2] for e in s.sim.trace if e[0] >= cut[0]) == 0  # edges back: still latched


def test_duty_limit_and_slew_limit():
    duty_max_q27, slew_q27 = duty_limits_q27(CFG.duty_max_pct, CFG.duty_slew_pct_per_s,
                                             CFG.rate_hz)
    top_u16, slew_u16 = q27_to_u16(duty_max_q27), q27_to_u16(slew_q27)
    with Session() as s:
        # gains that ask for more than the limit at once, so the limit and the slew show
        s.send(p.T_SET_GAINS, (gain_to_q23(0.05), gain_to_q23(0.05), 0))
        s.stream_and_hold(CFG.setpoint_max_rpm)  # beyond the bench motor's no-load speed
        s.run(1.5)
    duties = [d for _, _, d in s.sim.trace]
    rises = [b - a for a, b in zip(duties, duties[1:], strict=False)]
    to_top = duties.index(top_u16) - duties.index(next(d for d in duties if d))
    report("duty 0 -> limit", (to_top + 1) * PERIOD_S * 1e3, "ms")
    assert max(duties) == top_u16 and duties[-1] == top_u16  # saturated, at the limit
    assert max(rises) <= slew_u16 + 1 and rises.count(max(rises)) > 5  # the slew is what limits
    assert to_top + 1 >= duty_max_q27 // slew_q27


def test_overspeed_cuts_the_duty_in_the_same_step():
    """Downhill on a -25 % grade, the host holding the highest setpoint: gravity drives the
    wheel past the over-speed limit while the loop still asks for duty."""
    with Session(plant="road", plant_options={"grade_percent": -25.0}) as s:
        s.stream_and_hold(CFG.setpoint_max_rpm)
        s.run(12.0)
    rows = s.telemetry()
    i = next(k for k, r in enumerate(rows) if r.faults & p.FAULT_OVERSPEED)
    before, at = rows[i - 1], rows[i]
    over_true = first(s.sim.trace, lambda e: e[1] > CFG.overspeed_rpm)
    report("over-speed: true rpm > limit -> duty 0", at.t_s - over_true[0], "s")
    assert before.duty_u12 > 0 and before.rpm <= CFG.overspeed_rpm
    assert at.rpm > CFG.overspeed_rpm and at.duty_u12 == 0  # the step that measured it
    assert all(r.duty_u12 == 0 for r in rows[i:] if r.rpm > CFG.overspeed_release_rpm)


HANGING_MAIN = """
from firmware.boards.sil import Board
from firmware.app import App


class HangingApp(App):
    def control_step(self, now_us):
        if self.liveness >= {steps}:
            return  # a hard IRQ that raised: MicroPython disables it, the duty stays
        App.control_step(self, now_us)


board = Board()
try:
    board.run(HangingApp(board))
finally:
    board.stop()
"""


def test_a_hung_control_loop_is_detected_and_the_watchdog_resets(tmp_path):
    main_py = tmp_path / "main.py"
    main_py.write_text(HANGING_MAIN.format(steps=300))  # the control step stops at 1.5 s
    with Session(main_py=main_py, hang_after_s=0.1, watchdog_s=0.25) as s:
        s.stream_and_hold(HOLD_RPM)
        s.run(2.5)
        status = s.send(p.T_STATUS)
        s.run(0.05)
        rtype, fields = s.reply(status)
    assert s.boot_wdt == [0, 1]  # the board after the reset says why, as rp2 and esp32 do
    assert rtype == p.T_ACK and fields[0] & p.FAULT_WATCHDOG
    kinds = [k for _, k, _ in s.sim.events]
    hang_s = s.sim.hangs[0]
    reset_s = next(t for t, k, _ in s.sim.events if k == "watchdog")
    report("liveness stops -> hang detected", hang_s - 1.5, "s")
    report("liveness stops -> watchdog reset (duty 0)", reset_s - 1.5, "s")
    assert kinds[:4] == ["boot", "hang", "watchdog", "boot"]
    assert hang_s == pytest.approx(1.5 + 0.1, abs=2 * PERIOD_S)
    assert reset_s == pytest.approx(1.5 + 0.25, abs=2 * PERIOD_S)
    stuck = [d for t, _, d in s.sim.trace if 1.51 < t < reset_s]
    assert stuck and min(stuck) > 0  # hung with the duty on: what the watchdog is for
    assert first(s.sim.trace, lambda e: True, reset_s + PERIOD_S)[2] == 0


def test_bad_commands_are_refused_whole_through_the_pty(tmp_path):
    """The real host CLI and raw frames on the emulator's pty: each bad command is refused
    with its error code and counted, nothing of it is applied, and no output is overwritten."""
    import serial
    from hosttools import one_line_error, run

    step_csv = tmp_path / "step.csv"
    step_csv.write_text("known content\n")
    kd_too_big = p.RANGES[p.T_SET_GAINS][2][1] + 1  # kp and ki in range: none may apply
    ping = bytes([(p.VERSION << 5) | p.T_PING, 1])
    crc = p.crc16(ping, 0, 2)
    old = bytes([((p.VERSION - 1) << 5) | p.T_PING, 2])  # the previous protocol
    bad = [_wire(ping + bytes([crc >> 8, (crc & 0xFF) ^ 1])),  # bad CRC
           _wire(ping[:1]),  # too short
           p.encode(0x1F, 3),  # unknown type (0x1C..0x1F are free)
           _wire(old + p.crc16(old, 0, 2).to_bytes(2, "big")),  # wrong version
           p.encode(p.T_SET_GAINS, 4, (1000).to_bytes(4, "little") * 2
                    + kd_too_big.to_bytes(4, "little"))]
    with threaded_sim() as sim:
        before = _status(run, sim.port)
        r = run("step", sim.port, "--rpm", str(CFG.setpoint_max_rpm + 10), "--settle-s", "0.1",
                "-o", str(step_csv))
        with serial.Serial(sim.port, 115200, timeout=0.5) as port:
            port.write(b"".join(bad))
            time.sleep(0.3)
            replies = port.read(4096)
        after = _status(run, sim.port)
    # the host refuses it first, in rpm against the board's own limit (T_CONFIG); the board's
    # own range check of set_setpoint is tests/firmware/test_app.py's
    one_line_error(r, f"setpoint {CFG.setpoint_max_rpm + 10} rpm is above the board's limit")
    assert step_csv.read_text() == "known content\n"
    naks = _naks(replies)
    assert (p.T_SET_GAINS, p.E_OUT_OF_RANGE, 2) in naks  # kd, and kp/ki were not applied
    assert after["gains"] == before["gains"] and after["mode"] == before["mode"] == 0
    assert (p.T_PING, p.E_BAD_CRC, p.NO_FIELD) in naks
    assert (p.T_PING, p.E_WRONG_VERSION, p.NO_FIELD) in naks
    assert (0x1F, p.E_UNKNOWN_TYPE, p.NO_FIELD) in naks
    names = ("bad_crc", "bad_length", "unknown_type", "wrong_version", "out_of_range")
    grew = {k: after["counters"][k] - before["counters"][k] for k in names}
    assert grew == dict(zip(names, (1, 1, 1, 1, 1), strict=True))


def _wire(raw: bytes) -> bytes:
    return p.cobs_encode(raw) + b"\x00"


def threaded_sim():
    from hil_sim.emulator import Emulator

    return Emulator(seed=3, speed=4.0)


def _status(run, port: str) -> dict:
    import json

    r = run("status", port, "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def _naks(data: bytes) -> list[tuple]:
    out: list[tuple] = []
    dec = p.Decoder(lambda t, seq, pl: out.append(p.unpack(p.MESSAGE[p.T_NAK][0], pl))
                    if t == p.T_NAK else None)
    dec.feed(data)
    return out


def test_a_replayed_setpoint_after_host_stop_leaves_the_motor_at_rest(tmp_path):
    """The real host's own set_setpoint frame, recorded off the wire during `host step`,
    arrives again after the step put the motor back to rest (a USB buffer delivered late, a
    crashed host's queue, a second program on the port): refused as stale, duty stays 0."""
    from hosttools import run

    from hil_sim.emulator import Emulator

    sent = bytearray()
    sim = Emulator(seed=3, speed=4.0, record=True)
    read_host = sim._host_bytes

    def recording() -> bytes:
        data = read_host()
        sent.extend(data)
        return data

    sim._host_bytes = recording  # type: ignore[method-assign]
    with sim:
        r = run("step", sim.port, "--rpm", "200", "--seconds", "1", "--settle-s", "0.1",
                "-o", str(tmp_path / "step.csv"))
        assert r.returncode == 0, r.stderr
        starts = [f for f in sent.split(b"\x00") if f and _setpoint_of(f) > 0]
        assert starts, "host step sent no setpoint"
        replay_s = sim.t_s
        seen = len(sim.tx_log)
        sim.host_send(starts[-1] + b"\x00")
        sim.wait_until(replay_s + 2.0)
        naks = _naks(bytes(sim.tx_log[seen:]))
    assert (p.T_SET_SETPOINT, p.E_STALE, 1) in naks
    assert max(e[2] for e in sim.trace if e[0] >= replay_s) == 0


def _setpoint_of(chunk: bytes) -> int:
    """The setpoint of a set_setpoint frame's COBS chunk, else -1."""
    try:
        raw = p.cobs_decode(chunk)
    except ValueError:
        return -1
    if len(raw) < 4 or raw[0] & 0x1F != p.T_SET_SETPOINT:
        return -1
    return p.unpack_request(p.T_SET_SETPOINT, raw[2:-2])[0]


def test_repl_leaves_the_protocol_with_the_micropython_prompt():
    """One valid T_REPL frame: the ACK, the motor at rest, then what a board at the REPL
    prints (the banner and b"\\r\\n>>> ", the signal a host looks for); the firmware keeps
    running at the REPL (no "firmware exited") and frames get no protocol answer."""
    with held_session() as s:
        seen = len(s.sim.tx_log)
        repl = s.send(p.T_REPL)
        s.run(0.1, heartbeat=False)
        after_ack = bytes(s.sim.tx_log[seen:])
        s.sim.host_send(b"1+1\r")
        s.run(0.05, heartbeat=False)
        typed = bytes(s.sim.tx_log[seen + len(after_ack):])
        ping = s.send(p.T_PING)
        s.run(0.1, heartbeat=False)
        assert s.reply(repl)[0] == p.T_ACK
        assert ping not in s.replies
        kinds = [k for _, k, _ in s.sim.events]
    assert after_ack.index(b"MicroPython v") < after_ack.index(b"\r\n>>> ")
    assert after_ack.endswith(b"\r\n>>> ") and typed == b"1+1\r\n>>> "
    assert kinds == ["boot"]  # neither exited nor hung
    assert max(e[2] for e in s.sim.trace if e[0] >= s.sim.t_s - 0.2) == 0
