"""The software-in-the-loop board: the MicroPython unix port in lockstep with hil_sim.

No hardware and no clock: stdin/stdout carry one binary exchange per control period
(docs/architecture.md, "The SIL lockstep link"; docs/sil.md has the timing):

    in   b"T" u32 now_us, u8 brake, u8 n_edges, n x (u32 t_us, u8 state), u16 n_rx, rx bytes
    out  b"D" u16 duty_u16, u32 liveness, u16 n_tx, tx bytes
    in   b"Q": leave run() (main.py's finally sets duty 0)

For each T the board delivers the edges to `app.hall_edge` (the edge IRQ of a real board),
runs `app.control_step` when a period is due, then `app.service`, whose `read_serial` drains
the rx bytes and whose `write_serial` fills the tx part of the D message.  Little-endian
throughout; all buffers are allocated once here.
"""

import os
import struct
import sys

from firmware.fixedpoint import const
from firmware.ticks import ticks_add, ticks_diff

EDGES_MAX = const(255)  # per T: n_edges is a u8
RX_MAX = const(2048)  # host bytes the emulator sends in one T, at most
# bytes write_serial accepts per period; more are dropped and counted. A period writes at most
# the telemetry ring (16 x 22 B), a reply (66 B) and a NAK per bad frame in the 256 bytes one
# service call decodes (<= 64 x 9 B): about 1 KB.
TX_MAX = const(2048)
_RX_BUF = const(4096)  # unread rx bytes carry over, as in a UART's receive buffer
_T_HEAD = const(6)  # after the type byte: u32 now_us, u8 brake, u8 n_edges
_EDGE = const(5)  # u32 t_us, u8 state
_D_HEAD = const(9)  # b"D", u16 duty_u16, u32 liveness, u16 n_tx
_MSG_T = const(0x54)  # b"T"
_MSG_Q = const(0x51)  # b"Q"
# The emulator starts the interpreter with this set to "wdt" after its watchdog reset the
# board, as machine.reset_cause() tells a real one.
RESET_CAUSE_ENV = "EBIKE_SIL_RESET_CAUSE"
# The emulator sets this to the board's comm timeout in board ms when it runs faster or slower
# than the wall clock (docs/sil.md, "Speed and the comm timeout"): the host heartbeats in wall
# time, so the board must wait as long in wall time as a real board does.
COMM_TIMEOUT_ENV = "EBIKE_SIL_COMM_TIMEOUT_MS"
_PROMPT = b"\r\n>>> "  # the REPL's prompt: what a host sees once the board left the protocol


class LockstepError(Exception):
    """The emulator sent something that is not a lockstep message."""


class Board:
    """The sil board; `fs_root` is the working directory, which the emulator makes the board
    folder (the saved gains live there and survive a restart, as in a board's flash)."""

    def __init__(self, stdin=None, stdout=None):
        self._duty_u16 = 0  # duty 0 before anything else
        self._brake = 0
        self._in = stdin or sys.stdin.buffer
        self._out_stream = stdout or sys.stdout.buffer
        self._kind = bytearray(1)
        self._head = bytearray(_T_HEAD)
        self._edges = bytearray(EDGES_MAX * _EDGE + 2)  # the edges, then u16 n_rx
        self._rx = bytearray(_RX_BUF)
        self._rx_mv = memoryview(self._rx)
        self._rx_n = 0  # valid bytes in _rx
        self._rx_pos = 0  # next byte read_serial hands out
        self._out = bytearray(_D_HEAD + TX_MAX)
        self._out[0] = ord("D")
        self._tx_n = 0
        self.fs_root = os.getcwd()
        self.wdt_reset = 1 if os.getenv(RESET_CAUSE_ENV) == "wdt" else 0
        comm_timeout_ms = os.getenv(COMM_TIMEOUT_ENV)
        if comm_timeout_ms:  # before main.py imports the App, which reads Config's defaults
            from firmware.config import Config

            Config.comm_timeout_ms = int(comm_timeout_ms)
        self.now_us = 0  # the last T's time: the sil board's clock, for diagnostics
        self.overruns = 0  # control steps that came later than one period after their due time
        self.rx_dropped = 0  # host bytes lost because the receive buffer was full
        self.tx_dropped = 0  # bytes beyond TX_MAX in one period

    # -- the hardware API ----------------------------------------------------------------

    def set_duty_u16(self, duty_u16):
        self._duty_u16 = duty_u16

    def brake_pressed(self):
        return self._brake

    def read_serial(self, buf):
        """Copy up to len(buf) received bytes into buf; return how many (0: none waiting)."""
        n = self._rx_n - self._rx_pos
        if n <= 0:
            return 0
        if n > len(buf):
            n = len(buf)
        pos = self._rx_pos
        buf[0:n] = self._rx_mv[pos:pos + n]
        self._rx_pos = pos + n
        return n

    def write_serial(self, data):
        n = len(data)
        room = TX_MAX - self._tx_n
        if n > room:
            self.tx_dropped += n - room
            n = room
        start = _D_HEAD + self._tx_n
        self._out[start:start + n] = data if n == len(data) else memoryview(data)[0:n]
        self._tx_n += n

    def stop(self):
        self._duty_u16 = 0

    # -- the lockstep loop ---------------------------------------------------------------

    def run(self, app):
        """Serve T messages until Q or the end of stdin (the emulator went away)."""
        period_us = app.period_us
        due_us = -1  # the first T is due at once
        while self._read_exact(self._kind, 1):
            kind = self._kind[0]
            if kind == _MSG_Q:
                return
            if kind != _MSG_T:
                raise LockstepError(f"sil: message type 0x{kind:02x}, expected T or Q")
            if not self._read_t(app):
                return
            now_us = self.now_us
            if due_us < 0 or ticks_diff(now_us, due_us) >= 0:
                due_us = self._schedule(now_us, due_us, period_us)
                app.control_step(now_us)
            app.service(now_us)
            self._write_d(app.liveness)
            if app.quit:  # T_REPL: duty 0, then the REPL, as a board shows once main.py ends
                self.stop()
                self._repl(app.liveness)
                return

    def _schedule(self, now_us, due_us, period_us):
        """The next due time: one period on, or from now if this step came a period late."""
        if due_us < 0:
            return ticks_add(now_us, period_us)
        if ticks_diff(now_us, due_us) >= period_us:
            self.overruns += 1
            return ticks_add(now_us, period_us)
        return ticks_add(due_us, period_us)

    def _repl(self, liveness):
        """The MicroPython REPL as a board shows it once `run` returned: the banner and the
        prompt b"\\r\\n>>> " on the serial line (docs/protocol.md, "repl"), typed bytes
        echoed, a prompt after each return.  No control loop: duty 0, hall edges dropped, and
        the liveness the emulator watches advances as if fed (the boards switch their watchdog
        off in `stop`).  Q, the end of stdin or Ctrl-D (soft reset) leaves."""
        impl = sys.implementation
        version = ".".join(str(n) for n in impl.version[:3])
        machine = getattr(impl, "_machine", "unix")
        self.write_serial(b"MicroPython v" + version.encode() + b"; ebike-tune sil board with "
                          + machine.encode() + b"\r\n" + _PROMPT)
        self._write_d(liveness)
        typed = bytearray(_RX_BUF)
        while self._read_exact(self._kind, 1):
            if self._kind[0] != _MSG_T:
                return
            if not self._read_t(None):
                return
            n = self.read_serial(typed)
            for i in range(n):
                b = typed[i]
                if b == 4:  # Ctrl-D
                    self.write_serial(b"\r\nMPY: soft reboot\r\n")
                    self._write_d(liveness)
                    return
                if b == 13 or b == 3:  # return, Ctrl-C
                    self.write_serial(_PROMPT)
                elif 32 <= b < 127:
                    self.write_serial(typed[i:i + 1])
            liveness = (liveness + 1) & 0x3FFFFFFF
            self._write_d(liveness)

    def _read_t(self, app):
        head = self._head
        if not self._read_exact(head, _T_HEAD):
            return False
        self.now_us, self._brake, n_edges = struct.unpack_from("<IBB", head, 0)
        e = self._edges
        if not self._read_exact(e, n_edges * _EDGE + 2):
            return False
        for i in range(0, n_edges * _EDGE if app is not None else 0, _EDGE):
            t_us = e[i] | (e[i + 1] << 8) | (e[i + 2] << 16) | (e[i + 3] << 24)
            app.hall_edge(t_us, e[i + 4])
        i = n_edges * _EDGE
        return self._read_rx(e[i] | (e[i + 1] << 8))

    def _read_rx(self, n_rx):
        if n_rx == 0:
            return True
        self._compact_rx()
        room = _RX_BUF - self._rx_n
        take = n_rx if n_rx <= room else room
        if take and not self._read_into_rx(take):
            return False
        if take < n_rx:  # a full receive buffer loses the rest, as a UART FIFO would
            self.rx_dropped += n_rx - take
            return self._discard(n_rx - take)
        return True

    def _compact_rx(self):
        pos, n = self._rx_pos, self._rx_n
        if pos == 0:
            return
        if pos < n:
            self._rx[0:n - pos] = self._rx_mv[pos:n]
        self._rx_n = n - pos if pos < n else 0
        self._rx_pos = 0

    def _read_into_rx(self, n):
        got = self._rx_n
        end = got + n
        while got < end:
            k = self._in.readinto(self._rx_mv[got:end])
            if not k:
                return False
            got += k
        self._rx_n = end
        return True

    def _discard(self, n):
        scratch = self._edges
        while n > 0:
            k = n if n < len(scratch) else len(scratch)
            if not self._read_exact(scratch, k):
                return False
            n -= k
        return True

    def _read_exact(self, buf, n):
        """Fill buf[0:n]; False at the end of stdin."""
        if n == 0:
            return True
        k = self._in.readinto(buf, n)  # a blocking MicroPython stream fills all n or hits EOF
        if k == n:
            return True
        got = k or 0
        mv = memoryview(buf)
        while got < n:
            k = self._in.readinto(mv[got:n])
            if not k:
                return False
            got += k
        return True

    def _write_d(self, liveness):
        n = self._tx_n
        struct.pack_into("<HIH", self._out, 1, self._duty_u16, liveness & 0xFFFFFFFF, n)
        self._out_stream.write(self._out, 0, _D_HEAD + n)
        self._tx_n = 0
