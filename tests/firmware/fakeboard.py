"""A board double and a test rig for firmware.app; valid in CPython and MicroPython.

FakeBoard records the duty, holds the brake input, feeds host bytes to read_serial and
collects write_serial.  Rig drives an App in simulated time: hall edges for a wheel speed
(integers only, so `Rig.tick` can run with the heap locked), an optional first-order motor,
and commands through the real protocol encoder and decoder.
"""

import os
import sys
import time

from firmware import protocol_host as p
from firmware.hall import FORWARD_SEQUENCE
from firmware.ticks import ticks_add

_made = [0]


def tmpdir(tag):
    """A new empty folder for one test (the caller removes it with rmdir_all)."""
    base = "/tmp" if _isdir("/tmp") else "."
    stamp = time.ticks_us() if hasattr(time, "ticks_us") else time.time_ns() // 1000
    impl = sys.implementation.name + str(sys.maxsize > (1 << 32))
    while True:
        _made[0] += 1
        path = "%s/ebt-%s-%s-%d-%d" % (base, tag, impl, stamp, _made[0])
        try:
            os.mkdir(path)
            return path
        except OSError:
            if _made[0] > 1000:
                raise


def _isdir(path):
    try:
        return os.stat(path)[0] & 0x4000 != 0
    except OSError:
        return False


def rmdir_all(path):
    """Remove a test folder and the files in it (one level: the store makes no subfolders)."""
    for name in os.listdir(path):
        os.remove(path + "/" + name)
    os.rmdir(path)


def write_file(path, data):
    with open(path, "wb") as f:
        f.write(data)


def read_file(path):
    with open(path, "rb") as f:
        return f.read()


class FakeBoard:
    def __init__(self, fs_root):
        self.fs_root = fs_root
        self.duty_u16 = 0
        self.duty_writes = 0
        self.brake = 0
        self.wdt_reset = 0
        self.rx = bytearray()
        self.tx = bytearray()

    def set_duty_u16(self, duty_u16):
        self.duty_u16 = duty_u16
        self.duty_writes += 1

    def brake_pressed(self):
        return self.brake

    def read_serial(self, buf):
        n = len(self.rx)
        if n > len(buf):
            n = len(buf)
        buf[0:n] = self.rx[0:n]
        self.rx = self.rx[n:]
        return n

    def write_serial(self, data):
        self.tx += data


class Rig:
    """An App on a FakeBoard in simulated time, with a wheel that makes hall edges."""

    def __init__(self, app_factory, fs_root, t0_us=1_000_000, motor_gain_rpm=0, tau_steps=40):
        self.board = FakeBoard(fs_root)
        self.app = app_factory(self.board)
        self.t_us = t0_us
        self.period_us = self.app.period_us
        self.pp = self.app.hall.pole_pairs
        self.rpm = 0  # wheel speed, whole rpm (or the motor model's)
        self._rpm_q8 = 0
        self.motor_gain_rpm = motor_gain_rpm  # rpm at full duty; 0: the test sets self.rpm
        self.tau_steps = tau_steps
        self.edge_us = 0  # interval between edges for self.rpm, 0 when stopped
        self._next_edge = t0_us
        self._sector = 0
        self.hall_state_override = -1  # >= 0: every edge reports this state (a broken sensor)
        self.seq = 0
        self.frames = []  # (type, seq, payload) the board sent, in order
        self.bad = []
        self.decoder = p.Decoder(self._frame, self._bad_frame)

    # -- simulated time: allocation-free --

    def set_rpm(self, rpm):
        self.rpm = rpm
        self._rpm_q8 = rpm << 8
        self._set_interval()

    def _set_interval(self):
        rpm = self.rpm
        if rpm <= 0:
            self.edge_us = 0
            return
        # 6 edges per electrical revolution, pp electrical revolutions per turn
        edge_us = 10_000_000 // (rpm * self.pp)
        soonest = ticks_add(self.t_us, edge_us)
        if self.edge_us == 0 or _before_eq(soonest, self._next_edge):
            self._next_edge = soonest  # a faster wheel: the next edge comes sooner
        self.edge_us = edge_us

    def tick(self):
        """One control period: edges up to now, the control step, the motor model."""
        t = ticks_add(self.t_us, self.period_us)
        if self.edge_us:
            while _before_eq(self._next_edge, t):
                self._sector = self._sector + 1 if self._sector < 5 else 0
                state = self.hall_state_override
                if state < 0:
                    state = FORWARD_SEQUENCE[self._sector]
                self.app.hall_edge(self._next_edge, state)
                self._next_edge = ticks_add(self._next_edge, self.edge_us)
        self.t_us = t
        self.app.control_step(t)
        if self.motor_gain_rpm:
            # first order: rpm -> gain * duty with a time constant of tau_steps periods
            target_q8 = (self.app.duty_q27 >> 11) * self.motor_gain_rpm >> 8  # duty_u16*gain/256
            self._rpm_q8 += (target_q8 - self._rpm_q8) // self.tau_steps
            rpm = self._rpm_q8 >> 8
            if rpm != self.rpm:
                self.rpm = rpm
                self._set_interval()

    def step(self, n=1):
        """n periods, each with the main loop's service after the control step."""
        for _ in range(n):
            self.tick()
            self.app.service(self.t_us)
            self._collect()

    # -- the serial line --

    def _collect(self):
        if self.board.tx:
            data = bytes(self.board.tx)
            self.board.tx = bytearray()
            self.decoder.feed(data)

    def _frame(self, ftype, seq, payload):
        self.frames.append((ftype, seq, bytes(payload)))

    def _bad_frame(self, error, ftype, seq):
        self.bad.append(error)

    def send(self, data):
        self.board.rx += data

    def next_seq(self):
        self.seq = (self.seq + 1) & 0xFF
        return self.seq

    def request(self, ftype, values=(), max_steps=10):
        """Send a command, run until its reply: ('ack', reply fields) or ('nak', error, field)."""
        values = self.with_conn_id(ftype, values)
        seq = self.next_seq()
        self.send(p.pack_command(ftype, seq, values))
        return self.reply(ftype, seq, max_steps)

    def with_conn_id(self, ftype, values):
        """values + the board's connection id from a ping, as host/board/link.py adds it, for a
        command that carries one and was given without it."""
        if ftype not in p.CONN_COMMANDS or len(values) == len(p.REQUEST[ftype][1]):
            return values
        return tuple(values) + (self.ok(p.T_PING)[-1],)

    def reply(self, ftype, seq, max_steps=10):
        for _ in range(max_steps):
            self.step()
            for i in range(len(self.frames)):
                rtype, rseq, payload = self.frames[i]
                if rseq == seq and rtype in (p.T_ACK, p.T_NAK):
                    del self.frames[i]
                    if rtype == p.T_ACK:
                        return ("ack", p.unpack_reply(ftype, payload))
                    command, error, field = p.unpack(p.MESSAGE[p.T_NAK][0], payload)
                    assert command == ftype, (command, ftype)
                    return ("nak", error, field)
        raise AssertionError("no reply to type %d seq %d" % (ftype, seq))

    def ok(self, ftype, values=()):
        r = self.request(ftype, values)
        assert r[0] == "ack", (ftype, r)
        return r[1]

    def telemetry(self):
        """The telemetry frames received so far (and forget them): [(seq, fields)]."""
        out = []
        keep = []
        for f in self.frames:
            if f[0] == p.T_TELEM or f[0] == p.T_TELEM_EXT:
                out.append((f[1], p.unpack(p.MESSAGE[f[0]][0], f[2])))
            else:
                keep.append(f)
        self.frames = keep
        return out


def _before_eq(a, b):
    # a <= b on the 2**30 ticks circle
    d = a - b
    if d >= 0x20000000:
        d -= 0x40000000
    elif d < -0x20000000:
        d += 0x40000000
    return d <= 0
