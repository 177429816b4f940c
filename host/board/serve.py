"""One board, many programs: own the serial port and share it on loopback (`host serve`).

Each client connects to ``socket://127.0.0.1:N`` and speaks the board's own protocol, so every
``host`` command works through it unchanged (its `host.board.link.Link` opens the URL).  The server:

- relays each client's command under its own sequence number (`Link.forward`, one command on
  the wire at a time) and answers the client with the client's seq, so the board's retry rule
  (a repeated seq+type+payload within 2 s) never merges two clients' commands; a client's own
  retry of its last command gets the cached answer, as the board would give it;
- owns the stream: each client's ``stream`` request is kept per client and the board streams the
  most any client asks (extended over basic) at the greatest common divisor of the clients'
  decimations; a basic client gets the extended frames cut to basic, and each client every
  k-th board frame with a frame counter of its own (a lost frame stays a gap; a client that
  starts at the board's decimation starts at the board's numbers), so a client asking a finer
  decimation than the others lowers the board's without a jump in theirs, and the board's
  rises again when it goes;
- fans telemetry and ``boot`` out to every client through a queue each, so a slow client can
  only drop itself;
- keeps the board's comm-timeout failsafe truthful: it pings the board while clients are
  connected, but the client whose command last set the motor going (its *owner*) must be heard
  within the board's own comm timeout or the server stops the motor, as the board would have
  for that client alone; the owner disconnecting, or the last client leaving, stops the motor
  (setpoint 0 ends any test) and the stream.  If the server itself dies its pings stop and the
  board's comm timeout brings the wheel to rest.
"""

from __future__ import annotations

import contextlib
import math
import queue
import socket
import struct
import threading
import time

from firmware import protocol_host as protocol
from host.board import link as linkmod
from host.errors import HostError

PING_PERIOD_S = 0.25  # as a direct Link's heartbeat
BACKLOG_FRAMES = 8192  # a client this far behind (~10 s at 800 frames/s) is dropped
RETRY_S = 2.0  # the board's retry window (firmware/service.py _RETRY_US)
_STOP_PAYLOAD = struct.pack(protocol.REQUEST[protocol.T_SET_SETPOINT][0], 0, 0)
_STREAM_OFF = struct.pack(protocol.REQUEST[protocol.T_STREAM][0], protocol.STREAM_OFF, 1)
_OWNER_CLEARS = (protocol.T_ESTOP, protocol.T_REPL)


class Client:
    """One connected program: its socket, decoder, stream wish and outgoing queue."""

    def __init__(self, server: Server, sock: socket.socket, name: str):
        self.server = server
        self.sock = sock
        self.name = name
        self.heard = time.monotonic()
        self.mode = protocol.STREAM_OFF
        self.decimation = 1  # the client's own wish
        self.k = 1  # every k-th board frame
        self.phase: int | None = None  # board frames since the last one sent (None: send next)
        self.seq = 0xFF  # this client's frame counter, as the board's own: it never restarts
        self.out: queue.Queue[bytes | None] = queue.Queue()
        self.closed = False
        self._last_key: tuple | None = None
        self._last_reply = b""
        self._last_t = 0.0
        self.decoder = protocol.Decoder(self._on_frame, self._on_bad)
        self._writer = threading.Thread(target=self._write_loop, name=f"serve out {name}",
                                        daemon=True)
        self._writer.start()

    def send(self, data: bytes) -> None:
        if self.out.qsize() > BACKLOG_FRAMES:
            self.close()
            return
        self.out.put(data)

    def _write_loop(self) -> None:
        while True:
            data = self.out.get()
            if data is None:
                return
            try:
                self.sock.sendall(data)
            except OSError:
                self.close()
                return

    def read_loop(self) -> None:
        try:
            while not self.closed:
                try:
                    data = self.sock.recv(4096)
                except OSError:
                    break
                if not data:
                    break
                self.decoder.feed(data)
        finally:
            self.close()
            self.server.dropped(self)

    def _on_frame(self, ftype: int, seq: int, payload: memoryview) -> None:
        now = time.monotonic()
        self.heard = now
        key = (ftype, seq, bytes(payload))
        if key == self._last_key and now - self._last_t < RETRY_S:
            self.send(self._last_reply)  # the client's retry: answer again, do not act again
            return
        reply = self.server.handle(self, ftype, key[2])
        if reply is None:
            return  # the board did not answer: the client times out as it would direct
        frame = protocol.encode(reply[0], seq, reply[1])
        self._last_key, self._last_reply, self._last_t = key, frame, now
        self.send(frame)

    def _on_bad(self, error: int, ftype: int, seq: int) -> None:
        if ftype >= 0 and seq >= 0:  # as the board: the client retries at once
            self.send(protocol.pack_nak(ftype, seq, error))

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.out.put(None)
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        with contextlib.suppress(OSError):
            self.sock.close()


def _ack(ftype: int) -> tuple[int, bytes]:
    return protocol.T_ACK, bytes((ftype,))


def _nak(ftype: int, error: int, field: int = protocol.NO_FIELD) -> tuple[int, bytes]:
    return protocol.T_NAK, bytes((ftype, error, field))


class Server:
    """The board on ``port`` shared on 127.0.0.1:``listen_port`` (0: any free port)."""

    def __init__(self, port: str, baud: int = 115200, listen_port: int = 0,
                 ser=None):
        self.link = linkmod.Link(port, baud, ser=ser, heartbeat_s=None)
        try:
            info = linkmod.hello(self.link)
            names = protocol.REPLY[protocol.T_CONFIG][1]
            config = dict(zip(names, self.link.request(protocol.T_CONFIG), strict=True))
        except HostError:
            self.link.close()
            raise
        self.rate_hz = info.rate_hz
        self.comm_timeout_s = config["comm_timeout_ms"] / 1000
        self.link.keep_telemetry = True
        self.clients: list[Client] = []
        self.owner: Client | None = None
        self.gone: str | None = None
        self._lock = threading.RLock()
        self._board_stream = (protocol.STREAM_OFF, 1)
        self._last_seq: int | None = None
        self._stop = threading.Event()
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listener.bind(("127.0.0.1", listen_port))
        except OSError as exc:
            self.link.close()
            raise HostError(f"cannot listen on 127.0.0.1:{listen_port}: {exc.strerror}") from exc
        self._listener.listen(16)
        self.url = f"socket://127.0.0.1:{self._listener.getsockname()[1]}"
        self._threads = [threading.Thread(target=f, name=f"serve {f.__name__}", daemon=True)
                         for f in (self._accept_loop, self._telemetry_loop, self._ping_loop)]
        for t in self._threads:
            t.start()

    # ---- commands ----

    def handle(self, client: Client, ftype: int, payload: bytes) -> tuple[int, bytes] | None:
        """A client's command -> the reply it gets (None: the board did not answer)."""
        if ftype == protocol.T_STREAM:
            return self._stream(client, *protocol.unpack_request(ftype, payload))
        if ftype == protocol.T_REPL:  # the REPL would take the line from every client
            return _nak(ftype, protocol.E_BUSY)
        try:
            reply = self.link.forward(ftype, payload)
        except HostError:
            return None
        if reply is not None and reply[0] == protocol.T_ACK:
            with self._lock:
                if ftype in protocol.CONN_COMMANDS:
                    moving = not (ftype == protocol.T_SET_SETPOINT
                                  and protocol.unpack_request(ftype, payload)[0] == 0)
                    self.owner = client if moving else None
                elif ftype in _OWNER_CLEARS:
                    self.owner = None
        return reply

    def _stream(self, client: Client, mode: int, decimation: int) -> tuple[int, bytes] | None:
        with self._lock:
            was = (client.mode, client.decimation, client.k, client.phase)
            if not (client.mode and client.decimation == decimation):
                client.phase = None  # (re)started: the next frame goes out
            client.mode, client.decimation = mode, decimation
            reply = self._set_board_stream()
            if reply is None or reply[0] != protocol.T_ACK:
                client.mode, client.decimation, client.k, client.phase = was
                return reply
        return _ack(protocol.T_STREAM)

    @property
    def board_stream(self) -> tuple[int, int]:
        """(mode, decimation) the board streams at."""
        return self._board_stream

    def _set_board_stream(self) -> tuple[int, bytes] | None:
        """Stream the most any client asks for, at the greatest common divisor of their
        decimations; each client's k follows, its phase rescaled to the new board frames.  The
        board's reply (an ACK if nothing changed)."""
        streaming = [c for c in self.clients if c.mode]
        want = ((max(c.mode for c in streaming), math.gcd(*(c.decimation for c in streaming)))
                if streaming else (protocol.STREAM_OFF, 1))
        old = self._board_stream[1]
        reply = _ack(protocol.T_STREAM)
        if want != self._board_stream:
            payload = struct.pack(protocol.REQUEST[protocol.T_STREAM][0], *want)
            try:
                reply = self.link.forward(protocol.T_STREAM, payload)
            except HostError:
                return None
            if reply is None or reply[0] != protocol.T_ACK:
                return reply
            if not self._board_stream[0]:
                self._last_seq = None  # a new stream: no gap to its first frame
            self._board_stream = want
        board = self._board_stream[1]
        for c in streaming:
            if c.phase is not None and board != old:
                c.phase = c.phase * old // board
            c.k = c.decimation // board
        return reply

    def stop_motor(self) -> None:
        """Setpoint 0: ends any test and idles (never refused, any connection id)."""
        with contextlib.suppress(HostError):
            self.link.forward(protocol.T_SET_SETPOINT, _STOP_PAYLOAD)
        self.owner = None

    # ---- clients ----

    def _accept_loop(self) -> None:
        n = 0
        while not self._stop.is_set():
            try:
                sock, addr = self._listener.accept()
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            n += 1
            client = Client(self, sock, f"{n} {addr[0]}:{addr[1]}")
            with self._lock:
                if self._stop.is_set() or self.gone:
                    client.close()
                    continue
                self.clients.append(client)
            threading.Thread(target=client.read_loop, name=f"serve in {client.name}",
                             daemon=True).start()

    def dropped(self, client: Client) -> None:
        """A client went: its stream wish with it; the motor stops if it moved it or was last."""
        with self._lock:
            if client not in self.clients:
                return
            self.clients.remove(client)
            client.mode = protocol.STREAM_OFF
            if self.gone:
                return
            if self.owner is client or not self.clients:
                self.stop_motor()
            self._set_board_stream()

    # ---- telemetry ----

    def _telemetry_loop(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self.link.telemetry.get(timeout=0.1)
            except queue.Empty:
                continue
            if frame.ftype == linkmod.T_PORT_GONE:
                self._board_gone(frame.payload.decode())
                return
            if frame.ftype == protocol.T_BOOT:
                self._boot(frame)
            else:
                self._fan_out(frame)

    def _fan_out(self, frame: linkmod.Frame) -> None:
        basic = None
        with self._lock:
            gap = 1 if self._last_seq is None else (frame.seq - self._last_seq) & 0xFF or 256
            self._last_seq = frame.seq
            for c in self.clients:
                if not c.mode:
                    continue
                if c.phase is None:  # its first frame: at k 1, the board's own numbers
                    c.phase, c.seq = 0, frame.seq if c.k == 1 else (c.seq + 1) & 0xFF
                else:
                    c.phase += gap
                    if c.phase % c.k:
                        continue  # not this client's frame (or its frame was lost)
                    c.seq = (c.seq + c.phase // c.k) & 0xFF
                    c.phase = 0
                seq = c.seq
                if c.mode == protocol.STREAM_BASIC and frame.ftype == protocol.T_TELEM_EXT:
                    if basic is None:
                        basic = frame.payload[:8]
                    c.send(protocol.encode(protocol.T_TELEM, seq, basic))
                else:
                    c.send(protocol.encode(frame.ftype, seq, frame.payload))

    def _boot(self, frame: linkmod.Frame) -> None:
        """The board reset: its stream is off and nothing moves; every client hears of it."""
        with self._lock:
            self._board_stream = (protocol.STREAM_OFF, 1)
            self._last_seq = None
            self.owner = None
            data = protocol.encode(protocol.T_BOOT, frame.seq, frame.payload)
            for c in self.clients:
                c.mode = protocol.STREAM_OFF
                c.send(data)

    def _board_gone(self, reason: str) -> None:
        self.gone = reason
        with self._lock:
            clients = list(self.clients)
        for c in clients:
            c.close()
        self._stop.set()

    # ---- liveness ----

    def _ping_loop(self) -> None:
        """Ping while anyone is here; stop the motor when the program that moves it is silent."""
        while not self._stop.wait(PING_PERIOD_S):
            with self._lock:
                owner, anyone = self.owner, bool(self.clients)
            if owner is not None and time.monotonic() - owner.heard > self.comm_timeout_s:
                with self._lock:
                    if self.owner is owner:
                        self.stop_motor()
            if anyone:
                with contextlib.suppress(HostError):
                    self.link.forward(protocol.T_PING, b"")

    # ---- lifetime ----

    def wait(self, timeout_s: float | None = None) -> bool:
        """Until the board's port is gone (True) or timeout_s passes (False)."""
        return self._stop.wait(timeout_s)

    def close(self) -> None:
        """Leave the board safe (motor stopped, stream off), then close every client and port."""
        self._stop.set()
        with contextlib.suppress(OSError):
            self._listener.close()
        with self._lock:
            clients = list(self.clients)
            self.clients.clear()
        for c in clients:
            c.close()
        if not self.gone:
            self.stop_motor()
            with contextlib.suppress(HostError):
                self.link.forward(protocol.T_STREAM, _STREAM_OFF)
        for t in self._threads:
            t.join(timeout=1.0)
        self.link.close()

    def __enter__(self) -> Server:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
