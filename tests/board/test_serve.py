"""`host serve`: one emulated board shared by several host commands at once (issue 13).

Against the real firmware on the emulator's pty: commands through the server behave as direct
ones, telemetry reaches every client without loss, two clients' commands are never merged by
the board's retry rule, and the motor is stopped when the program that moves it goes.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from firmware import protocol_host as protocol
from host.board import link as linkmod
from host.board import serve
from tests.hosttools import host, one_line_error

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@contextlib.contextmanager
def proc(*args: str, first_line: str = ""):
    """`host ARGS` running; yields (process, its first stdout line if first_line names it)."""
    p = subprocess.Popen([sys.executable, "-m", "host", *args], cwd=ROOT, text=True,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        line = p.stdout.readline().strip() if first_line else ""
        assert line.startswith(first_line), p.stderr.read() if p.poll() is not None else line
        yield p, line
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
        try:
            p.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.communicate()


@contextlib.contextmanager
def sim_and_serve(*sim_args: str):
    with proc("sim", "--fresh", *sim_args, first_line="/dev/") as (_, port), \
            proc("serve", port, first_line="socket://127.0.0.1:") as (server, url):
        yield port, server, url


def seqs_continuous(path: str) -> tuple[int, int]:
    """(rows, frames missing by their seq column) of a run log."""
    with open(path) as f:
        rows = [r for r in csv.reader(line for line in f if not line.startswith("#"))]
    seqs = [int(r[1]) for r in rows[1:]]
    missing = sum(((b - a) & 0xFF) - 1 for a, b in zip(seqs, seqs[1:], strict=False))
    return len(seqs), missing


def watch(url: str) -> linkmod.Link:
    """A client that only listens (its heartbeat on, as any host command's)."""
    lnk = linkmod.Link(url)
    lnk.keep_telemetry = True
    lnk.request(protocol.T_STREAM, (protocol.STREAM_BASIC, 1))
    return lnk


def setpoints(lnk: linkmod.Link, seconds: float) -> list[tuple[float, float]]:
    """(arrival time, setpoint rpm) of the frames lnk receives for `seconds` from now."""
    while not lnk.telemetry.empty():  # what came before
        lnk.telemetry.get()
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        with contextlib.suppress(Exception):
            f = lnk.telemetry.get(timeout=0.1)
            if f.ftype in (protocol.T_TELEM, protocol.T_TELEM_EXT):
                out.append((f.rx_s, protocol.unpack("<HhhH", f.payload)[1] / 16))
    return out


def test_capture_step_and_status_at_once_lose_nothing_and_get_their_own_replies(tmp_path):
    """The issue's "Done when": commands and a capture at the same time on one board."""
    cap_csv, fast_csv, step_csv = (str(tmp_path / n) for n in ("cap.csv", "d4.csv", "step.csv"))
    with sim_and_serve() as (_, _, url):
        with proc("capture", url, "--seconds", "9", "-o", cap_csv, "--json") as (cap, _):
            time.sleep(1.0)
            with proc("capture", url, "--seconds", "6", "--decimation", "4", "-o", fast_csv,
                      "--json") as (dec4, _):
                step = host("step", url, "--rpm", "120", "--seconds", "3", "-o", step_csv,
                            "--json", timeout=60)
                st = host("status", url)
                gains = host("push", url, "--help")  # the command set is the same
                out4, err4 = dec4.communicate(timeout=30)
            out, err = cap.communicate(timeout=30)
    assert cap.returncode == 0, err
    summary = json.loads(out)
    assert summary["lost"] == 0 and summary["damaged"] == 0 and summary["frames"] > 1500
    rows, missing = seqs_continuous(cap_csv)
    assert missing == 0 and rows == summary["frames"]
    assert dec4.returncode == 0, err4
    s4 = json.loads(out4)
    assert s4["lost"] == 0 and abs(s4["frame_rate_hz"] - 50) < 5  # every 4th of 200/s
    assert seqs_continuous(fast_csv)[1] == 0
    assert step.returncode == 0, step.stderr
    fig = json.loads(step.stdout)
    assert fig["lost_frames"] == 0 and fig["setpoint_rpm"] == 120.0
    assert fig["samples"] >= 590 and fig["peak_duty"] > 0.05  # the step drove the motor
    assert st.returncode == 0 and "mode      idle" in st.stdout, st.stderr
    assert gains.returncode == 0


def _raw(url: str) -> socket.socket:
    host_, port = url.removeprefix("socket://").split(":")
    return socket.create_connection((host_, int(port)), timeout=5)


def _ask(sock: socket.socket, ftype: int, seq: int) -> tuple[int, int, bytes]:
    """Send a command frame by hand; its reply (type, seq, payload)."""
    got: list[tuple[int, int, bytes]] = []
    dec = protocol.Decoder(lambda t, s, p: got.append((t, s, bytes(p))))
    sock.sendall(protocol.pack_command(ftype, seq, ()))
    while not any(t in (protocol.T_ACK, protocol.T_NAK) for t, _, _ in got):
        dec.feed(sock.recv(256))
    return next(g for g in got if g[0] in (protocol.T_ACK, protocol.T_NAK))


def _uptime(reply: tuple[int, int, bytes]) -> int:
    names = protocol.REPLY[protocol.T_STATUS][1]
    return protocol.unpack_reply(protocol.T_STATUS, reply[2])[names.index("uptime_ms")]


def test_two_clients_with_the_same_seq_are_not_a_retry_but_a_clients_repeat_is(monkeypatch):
    """The board answers a repeated (seq, type, payload) from its cache: the server must give
    each client's command its own seq, and answer a client's own retry as the board would."""
    monkeypatch.setattr(serve, "PING_PERIOD_S", 60.0)  # no ping between the two: a bare board
    with proc("sim", "--fresh", first_line="/dev/") as (_, port), serve.Server(port) as srv:
        a, b = _raw(srv.url), _raw(srv.url)
        first = _ask(a, protocol.T_STATUS, 7)
        time.sleep(0.3)
        again = _ask(a, protocol.T_STATUS, 7)  # a's retry: the same answer, not a new status
        other = _ask(b, protocol.T_STATUS, 7)  # b's own command: a fresh status
        a.close()
        b.close()
    assert first[1] == again[1] == other[1] == 7  # each client sees its own seq
    assert first == again
    assert _uptime(other) >= _uptime(first) + 250


def test_the_repl_is_refused_through_the_server():
    with sim_and_serve() as (_, _, url), linkmod.Link(url) as lnk:
        with pytest.raises(Exception, match="busy"):
            lnk.request(protocol.T_REPL)  # would take the line from every client


def _frames(links: list[linkmod.Link], seconds: float) -> list[list[linkmod.Frame]]:
    """The telemetry frames each link receives for ``seconds`` from now."""
    got: list[list[linkmod.Frame]] = [[] for _ in links]
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for lnk, out in zip(links, got, strict=True):
            while not lnk.telemetry.empty():
                f = lnk.telemetry.get()
                if f.ftype in (protocol.T_TELEM, protocol.T_TELEM_EXT):
                    out.append(f)
        time.sleep(0.02)
    return got


def _steps(frames: list[linkmod.Frame]) -> set[int]:
    return {(b.seq - a.seq) & 0xFF for a, b in zip(frames, frames[1:], strict=False)}


def _rate(frames: list[linkmod.Frame]) -> float:
    return (len(frames) - 1) / (frames[-1].rx_s - frames[0].rx_s)


def test_a_finer_decimation_lowers_the_boards_without_a_jump_in_the_others_counters():
    """Client a streams every 4th period; b then asks for every period, c for every 6th: the
    board streams at their greatest common divisor, each gets its own rate with a counter
    that never jumps, and the board's decimation rises again when b goes."""
    with proc("sim", "--fresh", first_line="/dev/") as (_, port), serve.Server(port) as srv:
        a, b, c = (linkmod.Link(srv.url) for _ in range(3))
        for lnk in (a, b, c):
            lnk.keep_telemetry = True
        a.request(protocol.T_STREAM, (protocol.STREAM_BASIC, 4))
        (before,) = _frames([a], 1.5)
        assert srv.board_stream == (protocol.STREAM_BASIC, 4)
        b.request(protocol.T_STREAM, (protocol.STREAM_BASIC, 1))
        c.request(protocol.T_STREAM, (protocol.STREAM_BASIC, 6))
        assert srv.board_stream == (protocol.STREAM_BASIC, 1)
        during = _frames([a, b, c], 2.5)
        b.close()
        time.sleep(0.5)
        board_after = srv.board_stream
        after, c_after = _frames([a, c], 1.5)
        a.close()
        c.close()
    assert board_after == (protocol.STREAM_BASIC, 2)  # gcd(4, 6) once b went
    a_all = before + during[0] + after
    assert _steps(a_all) == {1}, "a's counter jumped or lost a frame"
    assert _steps(during[1]) == {1} and _steps(during[2] + c_after) == {1}
    for frames, hz in ((before, 50), (during[0], 50), (during[1], 200), (during[2], 200 / 6),
                       (after, 50), (c_after, 200 / 6)):
        assert abs(_rate(frames) - hz) < 0.2 * hz, (_rate(frames), hz)


def test_the_motor_stops_when_the_program_that_moves_it_is_killed():
    """Direct, the board would ramp down 2 s after the host went; through the server another
    client's heartbeat must not keep it going: the server stops it at once."""
    with sim_and_serve() as (_, _, url):
        lnk = watch(url)
        with proc("setpoint", url, "150") as (holder, _):
            time.sleep(4.0)
            held = setpoints(lnk, 0.5)
            holder.kill()
            holder.communicate()
            killed = time.monotonic()
            after = setpoints(lnk, 2.0)
        lnk.close()
    assert held and all(sp == 150 for _, sp in held)
    zero = next(t for t, sp in after if sp == 0) - killed
    assert zero < 0.6, zero  # well before the board's own 2 s comm timeout


def test_a_silent_owner_is_stopped_after_the_boards_comm_timeout():
    """A client that set the motor going and hangs (socket open, nothing sent)."""
    with sim_and_serve() as (_, _, url):
        lnk = watch(url)
        sock = _raw(url)
        conn = protocol.REPLY[protocol.T_PING][1].index("conn_id")
        ping = _ask(sock, protocol.T_PING, 1)
        conn_id = protocol.unpack_reply(protocol.T_PING, ping[2])[conn]
        sock.sendall(protocol.pack_command(protocol.T_SET_SETPOINT, 2, (100 * 16, conn_id)))
        t0 = time.monotonic()
        seen = setpoints(lnk, 4.0)
        sock.close()
        lnk.close()
    moving = [t - t0 for t, sp in seen if sp == 100]
    stopped = [t - t0 for t, sp in seen if t - t0 > 0.5 and sp == 0]
    assert moving and stopped, seen[-5:]
    assert 1.8 < stopped[0] < 3.0, stopped[0]  # the board's comm timeout is 2000 ms


def test_if_the_server_dies_the_boards_comm_timeout_stops_the_motor():
    with proc("sim", "--fresh", first_line="/dev/") as (_, port):
        with proc("serve", port, first_line="socket://") as (server, url):
            with linkmod.Link(url) as lnk:
                lnk.request(protocol.T_STREAM, (protocol.STREAM_BASIC, 1))
                lnk.request(protocol.T_SET_SETPOINT, (100 * 16,))
                time.sleep(1.0)
                server.kill()  # SIGKILL: no goodbye to the board
                server.communicate()
        killed = time.monotonic()
        # Listen on the pty without a word to the board (a Link would ping it alive).
        listener = linkmod.Link(port, heartbeat_s=None)
        listener.keep_telemetry = True
        seen = setpoints(listener, 4.0)
        listener.close()
    assert seen and seen[0][1] == 100, seen[:3]
    down = next(t for t, sp in seen if sp < 100) - killed
    assert 1.0 < down < 2.6, down


def test_the_last_client_leaving_stops_the_motor_and_the_stream():
    with proc("sim", "--fresh", first_line="/dev/") as (_, port), serve.Server(port) as srv:
        with linkmod.Link(srv.url) as lnk:
            lnk.request(protocol.T_STREAM, (protocol.STREAM_EXT, 1))
            lnk.request(protocol.T_SET_SETPOINT, (80 * 16,))
            time.sleep(0.5)
            assert srv._board_stream == (protocol.STREAM_EXT, 1)
        deadline = time.monotonic() + 2
        while srv.clients and time.monotonic() < deadline:
            time.sleep(0.05)
        assert srv._board_stream == (protocol.STREAM_OFF, 1)
        with linkmod.Link(srv.url) as lnk:
            st = linkmod.status(lnk)
    assert st["mode"] == 0  # idle: setpoint 0 ended the hold at once


def test_serve_errors_are_one_line():
    r = host("serve", "/dev/no-such-board")
    one_line_error(r, "/dev/no-such-board", "does not exist")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        with proc("sim", "--fresh", first_line="/dev/") as (_, port):
            one_line_error(host("serve", port, "--listen", str(taken)),
                           f"cannot listen on 127.0.0.1:{taken}")

