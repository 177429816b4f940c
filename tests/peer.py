"""A fake board on a pty that speaks the protocol: a test double for the host, not the firmware.

It answers every command (ACK, or NAK with the reason), streams telemetry paced to the wall
clock, and can misbehave on cue: drop or corrupt frames, vanish (close the pty) or reset (boot
frame, sequence restart, stream off) after a number of frames.

The motor: in closed loop the speed follows the setpoint as a first-order lag of 20 control
steps (ideal tracking, whatever the gains), at the duty ``rpm / motor_gain_rpm``.  Open loop
(step, PRBS, chirp on duty; the relay test) drives a first-order motor: ``motor_gain_rpm`` rpm
per unit duty, time constant ``tau_s``, the duty acting ``dead_steps`` control steps late --
so a relay oscillates with a known amplitude and period.  The relay is the firmware's own
`firmware.excite.Relay` with `Config`'s cycles and limits: it ends after its cycles and answers
``relay_result``.  Excitations on the setpoint add to
the setpoint.  ``stalled`` makes the open-loop motor ignore the duty (no relay oscillation).
Gains: set, read back, saved (refused with "motor running" unless stopped, and unless the save
names the gains running); a reset runs the saved ones.  ``repl`` leaves the protocol for good,
as the firmware does for ``host flash``, and MicroPython's REPL answers from then on.
``deaf_to`` loses the replies to some commands (acted on all the same).
"""

from __future__ import annotations

import math
import os
import select
import struct
import threading
import time
import tty

from firmware import protocol_host as p
from firmware.config import Config
from firmware.excite import Relay
from firmware.fixedpoint import DUTY_ONE, RPM_ONE
from tests.fakeport import BANNER, micropython_repl

FW_VERSION = (0, 1, 0)
DEFAULT_GAINS = (1 << 23, 1 << 22, 0)  # what it runs at boot without saved gains
# maximal-length Galois feedback masks by order (x^3+x^2+1 ... x^16+x^15+x^13+x^4+1)
_LFSR_TAPS = {3: 0x6, 4: 0xC, 5: 0x14, 6: 0x30, 7: 0x60, 8: 0xB8, 9: 0x110, 10: 0x240,
              11: 0x500, 12: 0xE08, 13: 0x1C80, 14: 0x3802, 15: 0x6000, 16: 0xD008}


class Peer:
    def __init__(self, rate_hz: int = 800, drop_every: int = 0, corrupt_every: int = 0,
                 vanish_after: int = 0, reset_after: int = 0, motor_gain_rpm: float = 400.0,
                 tau_s: float = 0.1, dead_steps: int = 4, stalled: bool = False,
                 gains_readback: tuple | None = None, mute: bool = False,
                 coast: bool = False, deaf_to: tuple = (), exact: bool = False):
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.path = os.ttyname(self._slave)
        self.rate_hz = rate_hz
        self.heap_free = 64 * 1024  # status: a board with room to spare
        self.drop_every, self.corrupt_every = drop_every, corrupt_every
        self.vanish_after, self.reset_after = vanish_after, reset_after
        self.decoder = p.Decoder(self._on_frame, self._on_bad)
        self.gains = DEFAULT_GAINS
        self.saved_gains: tuple | None = None
        self.gains_readback = gains_readback  # a board that reports other gains than it got
        self.mute = mute  # receives, never answers
        self.deaf_to = deaf_to  # command types it acts on but whose reply is lost
        self.motor_gain_rpm, self.tau_s = motor_gain_rpm, tau_s
        self.stalled = stalled
        self.coast = coast  # closed loop: the speed stays wherever it is (rolling downhill)
        self.mode = "closed"  # closed, duty (open-loop excitation), setpoint, relay, repl
        self.tests: list[tuple] = []  # (type, values) of every excitation started
        self.repl_bytes = bytearray()
        self.trial = 0  # the gain trial's state, as status reports it
        self.exact = exact  # closed loop: the speed reaches the setpoint exactly
        self._rpm = 0.0  # the open-loop motor's speed (rpm)
        self._duty_q27 = 0
        self._dead = [0] * dead_steps  # duty delay line
        self._excite: dict = {}
        self.relay = Relay()
        self.setpoint_q4 = 100 * RPM_ONE
        self.rpm_q4 = 0
        self.stream_mode, self.decimation = p.STREAM_OFF, 1
        self.faults = 0
        self.conn_id = 0x1234  # as the firmware: ping reports it, a stop changes it
        self.frames_tx = 0
        self.commands: list[int] = []
        self._seq = 0
        self._t_us = 123_456_789  # any start: the host must not care
        self._last = (-1, -1, b"")  # seq, type, reply: a repeated command gets the same reply
        self._buf = bytearray(p.MAX_WIRE)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self.closed = False

    def start(self) -> Peer:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self._close_pty()

    def __enter__(self) -> Peer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- the loop: read commands, emit telemetry due by the wall clock ----

    def _loop(self) -> None:
        period_s = 1 / self.rate_hz
        next_s = time.monotonic()
        while not self._stop.is_set() and not self.closed:
            ready, _, _ = select.select([self.master], [], [], 0.002)
            if ready:
                try:
                    data = os.read(self.master, 4096)
                except OSError:
                    return  # the host closed its side
                if self.mode == "repl":
                    self.repl_bytes += data
                    self._send(micropython_repl(data))
                elif not self.mute:
                    self.decoder.feed(data)
            now = time.monotonic()
            while next_s <= now and not self.closed:
                self._control_step()
                next_s += period_s

    def _control_step(self) -> None:
        self._t_us += 1_000_000 // self.rate_hz
        if self.mode in ("closed", "setpoint"):
            offset = self._excitation() if self.mode == "setpoint" else 0
            target = max(-p.RPM_MAX_Q4, min(p.RPM_MAX_Q4, self.setpoint_q4 + offset))
            if not self.coast:  # a first-order lag (its floor division stops up to 19/16
                d = target - self.rpm_q4  # rpm short, unless `exact`)
                self.rpm_q4 += d // 20 if abs(d) >= 20 or not self.exact else (d > 0) - (d < 0)
            self._duty_q27 = min(DUTY_ONE, max(0, self.rpm_q4 * DUTY_ONE
                                               // int(self.motor_gain_rpm * RPM_ONE)))
            self._rpm = self.rpm_q4 / RPM_ONE
            self._dead = [self._duty_q27] * len(self._dead)
        elif self.mode in ("duty", "relay"):
            if self.mode == "relay":
                self._duty_q27 = self._relay()
            else:
                offset = self._excitation()
                self._duty_q27 = min(DUTY_ONE, max(0, self._excite["base"] + (offset << 12)))
            self._motor()
        if self.stream_mode == p.STREAM_OFF or self.mode == "repl":
            return
        self._tick = getattr(self, "_tick", 0) + 1
        if self._tick % self.decimation:
            return
        self._telemetry()

    def _telemetry(self) -> None:
        self._seq = (self._seq + 1) & 0xFF
        self.frames_tx += 1
        n = self.frames_tx
        if self.vanish_after and n > self.vanish_after:
            self._close_pty()
            return
        if self.reset_after and n == self.reset_after:
            self._reset()
            return
        duty_q27 = self._duty_q27
        if self.stream_mode == p.STREAM_EXT:
            size = p.encode_telemetry_ext_into(self._buf, self._seq, self._t_us, self.setpoint_q4,
                                               self.rpm_q4, duty_q27, self.faults,
                                               duty_q27 // 2, duty_q27 // 2, -1000)
        else:
            size = p.encode_telemetry_into(self._buf, self._seq, self._t_us, self.setpoint_q4,
                                           self.rpm_q4, duty_q27, self.faults)
        frame = bytearray(self._buf[:size])
        if self.drop_every and n % self.drop_every == 0:
            return
        if self.corrupt_every and n % self.corrupt_every == 0:
            frame[3] ^= 0x10
        self._send(bytes(frame))

    def _motor(self) -> None:
        """The open-loop motor: exact first-order step at the duty of dead_steps ago."""
        self._dead.append(self._duty_q27)
        duty = self._dead.pop(0) / DUTY_ONE
        a = math.exp(-1.0 / (self.rate_hz * self.tau_s))
        if not self.stalled:
            self._rpm = a * self._rpm + (1 - a) * self.motor_gain_rpm * duty
        self.rpm_q4 = max(-p.RPM_MAX_Q4, min(p.RPM_MAX_Q4, round(self._rpm * RPM_ONE)))

    def _excitation(self) -> int:
        """This step's offset of the running step, PRBS or chirp; back to closed loop at its end."""
        ex = self._excite
        k = ex["k"]
        ex["k"] += 1
        if ex["steps"] and k >= ex["steps"]:
            self.mode = "closed"
            return 0
        if ex["type"] == p.T_STEP:
            return ex["amp"]
        if ex["type"] == p.T_CHIRP:
            t_s, dur_s = k / self.rate_hz, ex["steps"] / self.rate_hz
            f0, f1 = ex["f0_hz"], ex["f1_hz"]
            return round(ex["amp"] * math.sin(2 * math.pi * (f0 * t_s + (f1 - f0) * t_s * t_s
                                                            / (2 * dur_s))))
        if k % ex["bit_steps"] == 0:  # PRBS: a maximal Galois LFSR, one bit per bit_steps
            bit = ex["state"] & 1
            ex["state"] = (ex["state"] >> 1) ^ (_LFSR_TAPS[ex["order"]] if bit else 0)
            ex["out"] = ex["amp"] if bit else -ex["amp"]
        return ex["out"]

    def _relay(self) -> int:
        if self.relay.state == p.RELAY_IDLE:  # relay mode set by a test (a busy board): hold
            return self._duty_q27
        duty = self.relay.step(self.rpm_q4)
        if not self.relay.running():
            self.mode = "closed"
        return min(DUTY_ONE, max(0, duty))

    def _within(self, values: tuple) -> bool:
        """As the firmware: a duty excitation stays inside 0..95 % duty around the present one."""
        if values[0] != p.TARGET_DUTY:
            return True
        amp_q27 = abs(values[1]) << 12
        return 0 <= self._duty_q27 - amp_q27 and self._duty_q27 + amp_q27 <= DUTY_ONE * 95 // 100

    def _start_test(self, ftype: int, values: tuple) -> None:
        self.tests.append((ftype, values))
        ex = {"type": ftype, "k": 0, "steps": 0, "base": self._duty_q27}
        if ftype == p.T_RELAY:
            cfg = Config()
            self.relay.configure(values[0] << 12, values[1], cfg.relay_cycles,
                                 cfg.relay_timeout_ms * self.rate_hz // 1000,
                                 cfg.relay_limit_rpm * RPM_ONE, cfg.overspeed_rpm * RPM_ONE)
            self.relay.start(self.setpoint_q4, self.rpm_q4, self._duty_q27)
            self.mode = "relay"
        else:
            target, amp = values[0], values[1]
            ex["amp"] = amp
            if ftype == p.T_STEP:
                ex["steps"] = values[2] * self.rate_hz // 1000
            elif ftype == p.T_PRBS:
                order, seed, bit_steps = values[2:]
                ex.update(order=order, state=seed, bit_steps=bit_steps, out=0,
                          steps=((1 << order) - 1) * bit_steps)
            else:
                ex.update(f0_hz=values[2] / 1000, f1_hz=values[3] / 1000,
                          steps=values[4] * self.rate_hz // 1000)
            self.mode = "duty" if target == p.TARGET_DUTY else "setpoint"
        self._excite = ex

    def power_cycle(self) -> None:
        """As `host sim` does on a reboot request: the board starts over (a boot frame)."""
        self.mode = "closed"
        self._reset()

    def _reset(self) -> None:
        """As a real board after a reset: new clock, seq from 0, stream off, a boot frame."""
        self._seq = 0
        self._t_us = 7
        self.gains = self.saved_gains or DEFAULT_GAINS
        self._last = (-1, -1, b"")
        self.stream_mode = p.STREAM_OFF
        self.reset_after = 0
        self._send(p.encode(p.T_BOOT, 0, struct.pack("<BBBHB", *FW_VERSION, self.rate_hz, 1)))

    def _send(self, data: bytes) -> None:
        if self.closed:
            return
        try:
            os.write(self.master, data)
        except OSError:
            pass  # nobody listening: a real UART would not care either

    def _close_pty(self) -> None:
        if not self.closed:
            self.closed = True
            os.close(self.master)
            os.close(self._slave)

    # ---- commands ----

    def _on_bad(self, error: int, ftype: int, seq: int) -> None:
        if seq >= 0:  # the header may be wrong, but a NAK tells the host not to wait
            self._send(p.pack_nak(ftype, seq, error))

    def _on_frame(self, ftype: int, seq: int, payload: memoryview) -> None:
        repeated = (seq, ftype) == self._last[:2]
        if not repeated:
            self._last = (seq, ftype, self._answer(ftype, seq, payload))
        if ftype in self.deaf_to:
            return  # acted on, the reply lost
        self._send(self._last[2])
        if ftype == p.T_REPL and not repeated:
            self._send(b"\r\n" + BANNER)  # main.py returned: MicroPython's REPL starts

    def _answer(self, ftype: int, seq: int, payload: memoryview) -> bytes:
        if ftype not in p.REQUEST:
            return p.pack_nak(ftype, seq, p.E_NOT_RESPONSE)
        values = p.unpack_request(ftype, payload)
        bad = self.decoder.check(ftype, values)
        if bad >= 0:
            return p.pack_nak(ftype, seq, p.E_OUT_OF_RANGE, bad)
        self.commands.append(ftype)
        if ftype in p.CONN_COMMANDS:  # as the firmware: refuse a stale id, record without it
            conn, values = values[-1], values[:-1]
            if conn != self.conn_id and (ftype != p.T_SET_SETPOINT or values[0] > 0):
                return p.pack_nak(ftype, seq, p.E_STALE, len(values))
        testing = self.mode not in ("closed", "repl")
        if ftype in (p.T_STEP, p.T_PRBS, p.T_CHIRP, p.T_RELAY, p.T_SET_SETPOINT) and testing:
            return p.pack_nak(ftype, seq, p.E_BUSY)  # as the firmware: stop the test first
        if ftype in (p.T_STEP, p.T_PRBS, p.T_CHIRP) and not self._within(values):
            return p.pack_nak(ftype, seq, p.E_OUT_OF_RANGE, 1)  # the excitation would clip
        if ftype == p.T_RELAY and (self.setpoint_q4 <= 0 or not self._within((0, values[0]))):
            return p.pack_nak(ftype, seq, p.E_OUT_OF_RANGE, 0)
        if ftype == p.T_SAVE_GAINS and values != self.gains:
            return p.pack_nak(ftype, seq, p.E_GAINS_DIFFER)  # as the firmware: save what runs
        if ftype == p.T_SAVE_GAINS and (self.mode != "closed" or abs(self.rpm_q4) > RPM_ONE):
            return p.pack_nak(ftype, seq, p.E_RUNNING)
        return self._apply(ftype, seq, values)

    def _apply(self, ftype: int, seq: int, values: tuple) -> bytes:
        reply: tuple = ()
        if ftype == p.T_PING:
            reply = (p.VERSION, *FW_VERSION, self.rate_hz, p.MAX_FRAME, self.conn_id)
        elif ftype == p.T_SET_SETPOINT:
            self.setpoint_q4 = values[0]
            if values[0] <= 0:
                self.conn_id = (self.conn_id + 1) & 0xFFFF
        elif ftype == p.T_SET_GAINS:
            self.gains = values
        elif ftype == p.T_GET_GAINS:
            reply = self.gains_readback or self.gains
        elif ftype == p.T_SAVE_GAINS:
            self.saved_gains = self.gains
        elif ftype in (p.T_STEP, p.T_PRBS, p.T_CHIRP, p.T_RELAY):
            self._start_test(ftype, values)
        elif ftype == p.T_STOP:
            self.mode = "closed"
            self.conn_id = (self.conn_id + 1) & 0xFFFF
        elif ftype == p.T_REPL:
            self.mode = "repl"  # after this ACK: duty 0, the protocol is gone
            self.stream_mode = p.STREAM_OFF
            self._duty_q27 = 0
        elif ftype == p.T_STREAM:
            self.stream_mode, self.decimation = values
        elif ftype == p.T_ESTOP:
            self.faults |= p.FAULT_ESTOP
            self.conn_id = (self.conn_id + 1) & 0xFFFF
        elif ftype == p.T_CLEAR_FAULTS:
            self.faults = 0
            reply = (0,)
        elif ftype == p.T_RELAY_RESULT:
            reply = self.relay.result()
        elif ftype == p.T_STATUS:
            d = self.decoder
            reply = (self.faults, 0, *FW_VERSION, self.rate_hz, 1234, d.frames_ok, d.bad_crc,
                     d.bad_length, d.unknown_type, d.wrong_version, d.out_of_range,
                     self.frames_tx, 0, 0xFF, 0, 1, self.trial, 0, self.heap_free)
        elif ftype == p.T_TRIAL:
            self.trial = 1  # running (the fake has no supervisor: it keeps or reverts on KEEP)
            self.gains = values[:3]
            self.conn_id = (self.conn_id + 1) & 0xFFFF  # as the firmware: keep carries this id
            reply = (self.conn_id,)
        elif ftype == p.T_KEEP:  # its own trial's id, checked above as the firmware does
            self.trial = 2 if values[0] else 3
        elif ftype == p.T_GET_TABLE:
            reply = (0, p.ENTRY_NONE, 0, 0, 0, 0)  # the fake runs one gain set
        elif ftype == p.T_COUNTERS:
            reply = (0,) * len(p.FAILSAFE_COUNTERS)
        elif ftype == p.T_CONFIG:
            from firmware.config import Config

            cfg = Config()
            reply = tuple(cfg.hall_timeout_us // 1000 if name == "hall_timeout_ms"
                          else getattr(cfg, name) for name in p.CONFIG_FIELDS)
        return p.pack_ack(ftype, seq, reply)
