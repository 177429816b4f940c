"""A serial port object whose far end is a scripted board, for `host.board.link.Link(ser=...)`.

The board decodes the host's commands with the real `firmware.protocol` and answers each with
what ``answer(ftype, seq, values)`` returns: a list of (delay_s, wire bytes), each delivered
that long after the command was written (late replies, replies for other seqs, raw text).
``line`` maps every byte the board sends to what the host receives (noise, a wrong baud rate).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from firmware import protocol_host as p

Answer = Callable[[int, int, tuple], list[tuple[float, bytes]]]


def ack(ftype: int, seq: int, values: tuple = ()) -> list[tuple[float, bytes]]:
    return [(0.0, p.pack_ack(ftype, seq, values))]


def board(ftype: int, seq: int, values: tuple) -> list[tuple[float, bytes]]:
    """A board that ACKs everything at once (ping, get_gains and get_table with fixed replies)."""
    if ftype == p.T_PING:
        return ack(ftype, seq, (p.VERSION, 0, 1, 0, 200, p.MAX_FRAME, 1))
    if ftype == p.T_GET_GAINS:
        return ack(ftype, seq, (1, 2, 3))
    if ftype == p.T_GET_TABLE:
        return ack(ftype, seq, (0, p.ENTRY_NONE, 0, 0, 0, 0))  # one gain set runs
    return ack(ftype, seq)


BANNER = (b"MicroPython v1.24.1 on 2024-11-29; Raspberry Pi Pico with RP2040\r\n"
          b'Type "help()" for more information.\r\n>>> ')


def micropython_repl(data: bytes) -> bytes:
    """What MicroPython's friendly REPL (pyexec) prints for these bytes: the control keys our
    frames contain select its raw (0x01) and paste (0x05) modes, 0x02 prints the banner, CR a
    prompt, printable bytes echo; the rest prints nothing."""
    out = bytearray()
    for b in data:
        if b == 0x01:
            out += b"raw REPL; CTRL-B to exit\r\n>"
        elif b == 0x02:
            out += b"\r\n" + BANNER
        elif b == 0x05:
            out += b"\r\npaste mode; Ctrl-C to cancel, Ctrl-D to finish\r\n=== "
        elif b == 0x0D:
            out += b"\r\n>>> "
        elif 32 <= b < 127:
            out.append(b)
    return bytes(out)


class FakePort:
    def __init__(self, answer: Answer = board, line: Callable[[bytes], bytes] | None = None,
                 timeout: float = 0.05, raw: Callable[[bytes], bytes] | None = None):
        self.answer = answer
        self.raw = raw  # instead of decoding: the board's answer to the bytes as they come
        self.line = line
        self.timeout = timeout
        self.written: list[tuple[int, int, tuple]] = []  # (type, seq, values) of each command
        self.writes = 0  # write calls: one per try
        self._due: list[tuple[float, bytes]] = []
        self._rx = bytearray()
        self._cond = threading.Condition()
        self._closed = False
        self._decoder = p.Decoder(self._on_command)

    def send(self, data: bytes, delay_s: float = 0.0) -> None:
        """Bytes from the board, delivered delay_s from now."""
        if self.line is not None:
            data = self.line(data)
        with self._cond:
            self._due.append((time.monotonic() + delay_s, data))
            self._due.sort(key=lambda d: d[0])
            self._cond.notify_all()

    def _on_command(self, ftype: int, seq: int, payload: memoryview) -> None:
        values = p.unpack_request(ftype, payload) if ftype in p.REQUEST else ()
        self.written.append((ftype, seq, values))
        for delay_s, data in self.answer(ftype, seq, values):
            self.send(data, delay_s)

    # ---- the part of pyserial's interface that Link uses ----

    def write(self, data: bytes) -> int:
        self.writes += 1
        if self.raw is not None:
            self.send(self.raw(data))
        else:
            self._decoder.feed(data)
        return len(data)

    def _move_due(self) -> None:
        now = time.monotonic()
        while self._due and self._due[0][0] <= now:
            self._rx += self._due.pop(0)[1]

    @property
    def in_waiting(self) -> int:
        with self._cond:
            self._move_due()
            return len(self._rx)

    def read(self, n: int = 1) -> bytes:
        deadline = time.monotonic() + self.timeout
        with self._cond:
            while True:
                self._move_due()
                if self._rx or self._closed:
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                wake = self._due[0][0] - time.monotonic() if self._due else left
                self._cond.wait(max(0.0, min(left, wake)))
            out = bytes(self._rx[:n])
            del self._rx[:n]
            return out

    def cancel_read(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def close(self) -> None:
        self.cancel_read()
