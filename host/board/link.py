"""The serial link to a board: open a port, send commands, match their replies, collect telemetry.

The wire format is ``firmware.protocol``, which knows nothing of ports; this module is the port side
(as in ``serial.threaded``): a reader thread feeds a ``protocol.Decoder`` and sorts its frames into
replies (matched by sequence number) and a telemetry queue.  Every failure is a ``HostError`` that
names the port.
"""

from __future__ import annotations

import errno
import queue
import threading
import time
from typing import NamedTuple

import serial

from firmware import protocol_host as protocol
from host import faults
from host.board import ports
from host.errors import HostError, NoAnswer, Refused

BUSY_ERRNOS = {errno.EBUSY, errno.EACCES, errno.EPERM, errno.EAGAIN, errno.EWOULDBLOCK}


class Frame(NamedTuple):
    """A board -> host frame other than a reply, in arrival order."""

    ftype: int
    seq: int
    payload: bytes
    rx_s: float  # host monotonic time of arrival
    # a boot frame before the board's first reply on this link: the board starting up as the
    # port opened (every command answered came after it), not a reset that lost what it held
    at_open: bool = False


# What MicroPython prints when its REPL takes the serial line (the banner when main.py returns,
# the prompts of its paste and raw modes, which our frames' 0x05 and 0x01 bytes select); a
# prompt ending the input counts too once a command went unanswered (`_no_answer`).  None
# contains a 0x00, which ends every frame, so the bytes since the last 0x00 are searched.
REPL_MARKERS = (b"MicroPython v", b'Type "help()" for more information', b"paste mode; Ctrl-C",
                b"raw REPL; CTRL-B to exit")
REPL_PROMPT = b">>> "
REPL_TEXT_KEEP = 256

# The header byte of every board-to-host frame: the second raw byte of a frame on the wire.
_BOARD_HEADERS = [bytes([protocol.VERSION << 5 | t]) for t in (
    protocol.T_ACK, protocol.T_NAK, protocol.T_TELEM, protocol.T_TELEM_EXT, protocol.T_BOOT)]

# What the telemetry queue yields when the port is gone; its payload holds the reason.
T_PORT_GONE = -1


def open_port(port: str, baud: int, read_timeout_s: float = 0.05) -> serial.SerialBase:
    """A device path, ``auto`` (the one likely board, `host.board.ports`) or any pyserial URL
    (loop://, socket://, rfc2217://), locked for us alone."""
    port = ports.resolve(port)
    try:
        return serial.serial_for_url(port, baudrate=baud, timeout=read_timeout_s,
                                     write_timeout=1.0, exclusive=True)
    except serial.SerialException as exc:
        raise HostError(_open_failure(port, exc)) from exc
    except ValueError as exc:  # an unknown URL scheme or a bad baud rate
        raise HostError(f"cannot open port {port}: {exc}") from exc


def _open_failure(port: str, exc: serial.SerialException) -> str:
    code = exc.errno if isinstance(exc.errno, int) else None
    if code == errno.ENOENT:
        found = ports.ports()
        here = (f"serial ports here: {ports.describe(found)}" if found
                else "no serial port is attached")
        return f"port {port} does not exist ({here}; `host ports` lists them)"
    if code in BUSY_ERRNOS:
        return f"port {port} is busy or not permitted (another program has it open?)"
    if code is not None:
        return f"cannot open port {port}: {errno.errorcode.get(code, code)}"
    return f"cannot open port {port}: {exc}"


class Link:
    """One open port speaking the protocol; use as a context manager."""

    def __init__(self, port: str, baud: int = 115200, timeout_s: float = 0.3, retries: int = 3,
                 ser: serial.SerialBase | None = None, heartbeat_s: float | None = 0.25):
        self.port = port
        self.baud = baud
        self.timeout_s = timeout_s
        self.retries = retries
        self.ser = ser if ser is not None else open_port(port, baud)
        self.decoder = protocol.Decoder(self._on_frame, self._on_bad)
        self.telemetry: queue.Queue[Frame] = queue.Queue()
        self.keep_telemetry = False
        self.gone: str | None = None  # why the port stopped working, once it has
        self.boots = 0  # boot frames seen since the link opened
        self._answered = False  # a reply came: later boot frames are resets (Frame.at_open)
        self.late_replies = 0  # replies no request waited for (late or stale): dropped
        self.rx_bytes = 0
        self.repl = False  # the board printed MicroPython's REPL, and no frame since
        self.chunks = 0  # non-empty runs of bytes between delimiters, frames or not
        self.shaped_chunks = 0  # of them, those starting like a board's frame (`_sniff`)
        self._chunk = bytearray()  # the bytes since the last 0x00: REPL text has none
        self._chunk_bytes = 0  # its length, uncapped
        self._head = b""  # its first two bytes
        self._seq = 0
        self._waiting: tuple[int, int] | None = None  # (seq, type) of the command in flight
        self._reply: tuple[int, bytes] | None = None  # its reply, once it came
        self._cond = threading.Condition()
        self._write_lock = threading.Lock()
        self._stop = threading.Event()
        self._request_lock = threading.Lock()  # one command in flight: replies match by seq
        self._reader = threading.Thread(target=self._read_loop, name=f"link {port}", daemon=True)
        self._reader.start()
        # The board ramps a held setpoint to 0 after ~2 s without a frame from the host (its
        # comm-timeout failsafe): while the link is open, a ping every heartbeat_s says we are here.
        self._heartbeat = None
        if heartbeat_s:
            self._heartbeat = threading.Thread(target=self._heartbeat_loop, args=(heartbeat_s,),
                                               name=f"heartbeat {port}", daemon=True)
            self._heartbeat.start()

    # ---- commands ----

    def request(self, ftype: int, values: tuple = ()) -> tuple:
        """Send a command, wait for its ACK (retrying on timeout or bad CRC); return its fields.

        A NAK raises HostError naming the command and the board's reason.  The board answers a
        repeated sequence number with its earlier reply, so a retry never applies a command twice.
        """
        with self._request_lock:
            if (ftype in protocol.CONN_COMMANDS
                    and len(values) < len(protocol.REQUEST[ftype][1])):
                values = self._with_conn_id(values)
            return self._request(ftype, values)

    def _with_conn_id(self, values: tuple) -> tuple:
        """`values` and the board's present connection id, from a ping just before.

        Commands that can start the motor carry it and the board refuses an old one, so a
        stale or replayed copy cannot restart a stopped motor (docs/safety.md); callers never
        see it, but for keep, which carries the id its trial's ACK gave (a keep is for that
        trial only, however late it comes)."""
        names = protocol.REPLY[protocol.T_PING][1]
        return (*values, self._request(protocol.T_PING, ())[names.index("conn_id")])

    def forward(self, ftype: int, payload: bytes) -> tuple[int, bytes] | None:
        """Send a command's raw payload under our own seq: its raw ACK/NAK, None if unanswered.

        For `host serve`, which relays other programs' commands: they see the board's reply as
        it is (a NAK included); a timeout or a bad-CRC NAK is retried like any command."""
        with self._request_lock:
            self._seq = (self._seq + 1) & 0xFF
            frame = protocol.encode(ftype, self._seq, payload)
            with self._cond:
                self._waiting, self._reply = (self._seq, ftype), None
            try:
                for _ in range(self.retries):
                    self._write(frame)
                    reply = self._wait_reply(self.timeout_s)
                    if reply is not None and not (
                            reply[0] == protocol.T_NAK
                            and reply[1][1:2] == bytes((protocol.E_BAD_CRC,))):
                        return reply
                return None
            finally:
                with self._cond:
                    self._waiting, self._reply = None, None

    def _request(self, ftype: int, values: tuple) -> tuple:
        try:
            self._seq = (self._seq + 1) & 0xFF
            frame = protocol.pack_command(ftype, self._seq, values)
        except ValueError as exc:
            raise HostError(f"{protocol.TYPE_NAMES[ftype]}: {exc}") from exc
        name = protocol.TYPE_NAMES[ftype]
        with self._cond:
            self._waiting, self._reply = (self._seq, ftype), None
        try:
            return self._tries(ftype, frame, name)
        finally:
            with self._cond:
                self._waiting, self._reply = None, None

    def _tries(self, ftype: int, frame: bytes, name: str) -> tuple:
        for _ in range(self.retries):
            if self.repl:  # our frames would be typed into the REPL (0x01 raw mode, 0x04 runs)
                break
            self._write(frame)
            reply = self._wait_reply(self.timeout_s)
            if reply is None:
                continue
            rtype, payload = reply
            if rtype == protocol.T_ACK:
                return self._parse_ack(ftype, payload)
            command, error, field = protocol.unpack(protocol.MESSAGE[protocol.T_NAK][0], payload)
            if error == protocol.E_FAULT_ACTIVE:
                raise Refused(self._nak_message(ftype, error, field) + self._latched(), error)
            if error != protocol.E_BAD_CRC:
                raise Refused(self._nak_message(ftype, error, field), error)
        raise NoAnswer(self._no_answer(name))

    def _parse_ack(self, ftype: int, payload: bytes) -> tuple:
        try:
            return protocol.unpack_reply(ftype, payload)
        except ValueError as exc:
            raise HostError(f"board on {self.port} sent a bad reply to "
                            f"{protocol.TYPE_NAMES[ftype]}: {exc}") from exc

    def _nak_message(self, ftype: int, error: int, field: int) -> str:
        reason = protocol.ERROR_NAMES.get(error, f"error {error}")
        names = protocol.REQUEST[ftype][1]
        which = f" ({names[field]})" if field < len(names) else ""
        return f"board on {self.port} refused {protocol.TYPE_NAMES[ftype]}: {reason}{which}"

    def _latched(self) -> str:
        """': hall (...: what clears it)' for the faults the board latched, if it says."""
        try:
            names = protocol.REPLY[protocol.T_STATUS][1]
            mask = dict(zip(names, self._request(protocol.T_STATUS, ()), strict=True))["faults"]
        except HostError:
            return ""
        return f": {faults.explain(faults.blocking(mask) or mask, self.port)}" if mask else ""

    def _no_answer(self, name: str) -> str:
        if self.gone:
            return f"port {self.port}: {self.gone}"
        if self.repl or self._chunk.endswith(REPL_PROMPT):
            return (f"board on {self.port} is in the MicroPython REPL, not running the firmware, "
                    f"so {name} cannot run: reset or power-cycle it to restart the firmware, or "
                    f"reinstall it with `host flash {self.port}`")
        return (f"device on {self.port} does not answer {name} "
                f"({self.retries} tries, {self.baud} baud){self._line_hint()}")

    def _line_hint(self) -> str:
        """What the bytes that did arrive say about the line: nothing, a wrong baud rate (no
        frame ever whole), a noisy line (frames whole but damaged), replies too late, or another
        protocol version."""
        d = self.decoder
        bad = d.bad_frames()
        if d.wrong_version:
            return (f"; {d.wrong_version} frames spoke another protocol version: "
                    "update the firmware or the host")
        if self.rx_bytes and not self.chunks:  # no delimiter, or nothing but 0x00
            return (f"; {self.rx_bytes} bytes arrived and not one frame in them: "
                    "wrong baud rate, or not this firmware?")
        if bad and (d.frames_ok or 2 * self.shaped_chunks >= self.chunks):
            return (f"; {bad} damaged frames, {d.frames_ok} good, most shaped like frames: "
                    "a noisy line? (cable, ground, motor wires near the data lines)")
        if bad:
            return (f"; {bad} damaged frames, not one good, few shaped like frames: "
                    "wrong baud rate?")
        if self.late_replies:
            return (f"; {self.late_replies} replies came after their {self.timeout_s:g} s "
                    "timeout: a slow or congested link?")
        return ""

    def _wait_reply(self, timeout_s: float) -> tuple[int, bytes] | None:
        """The reply to the command in flight within timeout_s (taken: a retry waits anew)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._reply is None:
                left = deadline - time.monotonic()
                if left <= 0 or self.gone or self.repl:
                    return None
                self._cond.wait(left)
            reply, self._reply = self._reply, None
            return reply

    def _write(self, data: bytes) -> None:
        if self.gone:
            raise HostError(f"port {self.port}: {self.gone}")
        try:
            with self._write_lock:
                self.ser.write(data)
        except (serial.SerialException, OSError) as exc:
            self._lost(f"write failed ({exc})")
            raise HostError(f"port {self.port}: {self.gone}") from exc

    def _heartbeat_loop(self, period_s: float) -> None:
        while not self._stop.wait(period_s) and not self.gone:
            if not self._request_lock.acquire(blocking=False):
                continue  # a command is in flight: that is a sign of life already
            try:
                self._request(protocol.T_PING, ())
            except HostError:
                pass  # the next command the user's code sends reports the failure
            finally:
                self._request_lock.release()

    # ---- reading ----

    def _read_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.ser.read(max(1, self.ser.in_waiting))
            except (serial.SerialException, OSError, TypeError, AttributeError):
                # TypeError/AttributeError: pyserial on a port closed under it
                if not self._stop.is_set():
                    self._lost("the device vanished (unplugged or reset?)")
                return
            if data:
                self.rx_bytes += len(data)
                self.decoder.feed(data)
                self._sniff(data)  # after the frames: the REPL's text is what came last

    def _sniff(self, data: bytes) -> None:
        """Judge the raw chunks between delimiters (a frame's shape; MicroPython's REPL text).

        A chunk is frame-shaped when its second byte is a board-to-host header: on a noisy
        line most damaged frames keep it, at a wrong baud rate almost none does (`_line_hint`).
        The bytes since the last delimiter are kept: REPL text has no 0x00, so it stays there.
        """
        start = 0
        end = data.find(0)
        while end >= 0:
            self._chunk_start(data[start:end])
            self._chunk_bytes += end - start
            if self._chunk_bytes:
                self.chunks += 1
                self.shaped_chunks += self._head[1:2] in _BOARD_HEADERS
            self._chunk.clear()
            self._chunk_bytes = 0
            start = end + 1
            end = data.find(0, start)
        self._chunk_start(data[start:])
        self._chunk_bytes += len(data) - start
        self._chunk += data[start:]
        del self._chunk[:-REPL_TEXT_KEEP]
        if not self.repl and any(marker in self._chunk for marker in REPL_MARKERS):
            self.repl = True
            with self._cond:
                self._cond.notify_all()  # a request waiting for its reply gives up now

    def _chunk_start(self, part: bytes) -> None:
        if self._chunk_bytes < 2:
            self._head = (self._head if self._chunk_bytes else b"") + part[:2 - self._chunk_bytes]

    def _lost(self, reason: str) -> None:
        if self.gone is None:
            self.gone = reason
            self.telemetry.put(Frame(T_PORT_GONE, 0, reason.encode(), time.monotonic()))
        with self._cond:
            self._cond.notify_all()

    def _on_frame(self, ftype: int, seq: int, payload: memoryview) -> None:
        self.repl = False  # a frame: the firmware runs (again)
        if ftype in (protocol.T_ACK, protocol.T_NAK):
            self._answered = True
            with self._cond:
                if self._expected(ftype, seq, payload):
                    self._reply = (ftype, bytes(payload))
                    self._cond.notify_all()
                else:
                    self.late_replies += 1
            return
        if ftype == protocol.T_BOOT:
            self.boots += 1
            self.telemetry.put(Frame(ftype, seq, bytes(payload), time.monotonic(),
                                     not self._answered))
        elif ftype in (protocol.T_TELEM, protocol.T_TELEM_EXT) and self.keep_telemetry:
            self.telemetry.put(Frame(ftype, seq, bytes(payload), time.monotonic()))

    def _expected(self, ftype: int, seq: int, payload: memoryview) -> bool:
        """Whether a reply answers the command in flight: its seq and its command type.

        A reply after its request gave up, or one from 256 commands ago, answers nothing and is
        dropped.  A bad-CRC NAK needs only the seq: the damage may have hit the type, and all
        it does is make the request retry at once."""
        if self._waiting is None or self._reply is not None or seq != self._waiting[0]:
            return False
        if ftype == protocol.T_NAK and payload[1] == protocol.E_BAD_CRC:
            return True
        return payload[0] == self._waiting[1]

    def _on_bad(self, error: int, ftype: int, seq: int) -> None:
        pass  # counted by the decoder; a damaged reply is retried after its timeout

    # ---- lifetime ----

    def close(self) -> None:
        self._stop.set()
        try:
            self.ser.cancel_read()
        except (AttributeError, NotImplementedError, OSError, serial.SerialException):
            pass
        self._reader.join(timeout=1.0)
        if self._heartbeat is not None:
            self._heartbeat.join(timeout=1.0)
        try:
            self.ser.close()
        except (OSError, serial.SerialException):
            pass

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class BoardInfo(NamedTuple):
    firmware_version: str
    protocol_version: int
    rate_hz: int


def hello(link: Link) -> BoardInfo:
    """Ping the board: its firmware version and control rate, or HostError if it does not answer."""
    fields = dict(zip(protocol.REPLY[protocol.T_PING][1], link.request(protocol.T_PING),
                      strict=True))
    version = f"{fields['fw_major']}.{fields['fw_minor']}.{fields['fw_patch']}"
    return BoardInfo(version, fields["protocol_version"], fields["rate_hz"])


def status(link: Link) -> dict[str, int]:
    names = protocol.REPLY[protocol.T_STATUS][1]
    return dict(zip(names, link.request(protocol.T_STATUS), strict=True))


def gains(link: Link) -> tuple[int, int, int]:
    kp, ki, kd = link.request(protocol.T_GET_GAINS)
    return kp, ki, kd
