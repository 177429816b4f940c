"""host.board.link against scripted boards (tests/fakeport.py): replies matched to the command in
flight only, and failure messages that say what the line shows (noise, baud rate, the REPL)."""

from __future__ import annotations

import random
import time

import pytest

from firmware import protocol_host as p
from host.board.link import Link
from host.errors import HostError, NoAnswer
from tests.fakeport import BANNER, FakePort, ack, board, micropython_repl


def _link(port: FakePort, **kw) -> Link:
    kw = {"timeout_s": 0.1, "retries": 2, "heartbeat_s": None, **kw}
    return Link("fake", ser=port, **kw)


# ---- issue 11 item 3: a late reply must not answer a later command ----

def test_a_late_reply_does_not_answer_the_command_that_reuses_its_seq():
    def answer(ftype, seq, values):
        if ftype == p.T_SET_SETPOINT and values[0] == 0:
            return [(0.25, p.pack_ack(ftype, seq))]  # after the 0.1 s timeout of each try
        if ftype == p.T_SET_SETPOINT:
            return [(0.0, p.pack_nak(ftype, seq, p.E_OUT_OF_RANGE, 0))]  # the board refuses
        return board(ftype, seq, values)

    port = FakePort(answer)
    with _link(port) as lnk:
        with pytest.raises(NoAnswer, match="does not answer set_setpoint"):
            lnk.request(p.T_SET_SETPOINT, (0,))
        first_seq = port.written[-1][1]
        time.sleep(0.4)  # both late ACKs arrive: nobody waits for them
        for _ in range(254):  # + the ping for the connection id before set_setpoint: 255
            lnk.request(p.T_PING)
        with pytest.raises(HostError, match="refused set_setpoint: value out of range"):
            lnk.request(p.T_SET_SETPOINT, (1600,))
        assert port.written[-1][1] == first_seq  # the seq came round: its old ACK was gone
        assert lnk.late_replies == 2


def test_a_reply_for_another_command_with_the_seq_in_flight_is_dropped():
    def answer(ftype, seq, values):
        if ftype == p.T_GET_GAINS:  # a stale ping ACK of this seq first, then the real reply
            return [(0.0, p.pack_ack(p.T_PING, seq, (p.VERSION, 0, 1, 0, 200, 64, 1))),
                    (0.03, p.pack_ack(ftype, seq, (4, 5, 6)))]
        return board(ftype, seq, values)

    with _link(FakePort(answer)) as lnk:
        assert lnk.request(p.T_GET_GAINS) == (4, 5, 6)
        assert lnk.late_replies == 1


def test_a_late_reply_to_a_retried_command_still_answers_it():
    def answer(ftype, seq, values):
        return [(0.15, p.pack_ack(ftype, seq, (7, 8, 9)))]  # try 1's reply during try 2

    port = FakePort(answer)
    with _link(port) as lnk:
        assert lnk.request(p.T_GET_GAINS) == (7, 8, 9)
        time.sleep(0.2)  # try 2's own reply comes after the request returned: dropped
        assert lnk.late_replies == 1 and len(port.written) == 2


def test_a_board_that_always_answers_late_is_told_so():
    port = FakePort(lambda ftype, seq, values: [(0.15, p.pack_ack(ftype, seq))])
    with _link(port, retries=1) as lnk:
        with pytest.raises(NoAnswer):
            lnk.request(p.T_STOP)
        time.sleep(0.1)
        with pytest.raises(NoAnswer, match="1 replies came after their 0.1 s timeout"):
            lnk.request(p.T_STOP)


# ---- issue 11 item 8: noise is not a wrong baud rate ----

def uart(data: bytes, tx_baud: int, rx_baud: int) -> bytes:
    """What a UART at rx_baud reads from 8N1 bytes sent back to back at tx_baud.

    It waits for a falling edge, samples the 8 data bits and the stop bit at their middles by
    its own clock, and hunts for the next start bit after the stop bit (framing errors
    deliver the byte as sampled, as Linux does without INPCK)."""
    bits = []
    for b in data:
        bits += [0] + [(b >> i) & 1 for i in range(8)] + [1]

    def level(t_s: float) -> int:
        i = int(t_s * tx_baud)
        return bits[i] if i < len(bits) else 1

    out, i = bytearray(), 0
    while True:
        while i < len(bits) and not (bits[i] == 0 and (i == 0 or bits[i - 1] == 1)):
            i += 1
        if i >= len(bits):
            return bytes(out)
        t0 = i / tx_baud
        out.append(sum(level(t0 + (1.5 + k) / rx_baud) << k for k in range(8)))
        i = max(i + 1, int((t0 + 9.5 / rx_baud) * tx_baud))


def _telemetry(n: int) -> bytes:
    out, buf = bytearray(), bytearray(p.TELEM_WIRE)
    for k in range(n):
        size = p.encode_telemetry_into(buf, k, 5000 * k, 1600 + k, 1590 + k % 7, 1 << 26, 0)
        out += buf[:size]
    return bytes(out)


@pytest.mark.parametrize("board_baud", [9600, 38400, 57600, 230400, 460800])
def test_a_wrong_baud_rate_is_named(board_baud):
    port = FakePort(lambda ftype, seq, values: [],  # our bytes are garbage to it too
                    line=lambda data: uart(data, board_baud, 115200))
    port.send(_telemetry(300))  # the stream a capture left on
    with _link(port) as lnk, pytest.raises(NoAnswer) as err:
        lnk.request(p.T_PING)
    assert "wrong baud rate" in str(err.value) and "noisy" not in str(err.value)


def test_a_noisy_line_at_the_right_baud_is_not_called_a_wrong_baud_rate():
    rng = random.Random(5)

    def noise(data: bytes) -> bytes:  # a third of the bytes get one bit flipped
        return bytes(b ^ (1 << rng.randrange(8)) if rng.random() < 0.3 else b for b in data)

    assert uart(_telemetry(5), 115200, 115200) == _telemetry(5)  # the model of the line
    port = FakePort(board, line=noise)
    port.send(_telemetry(300))
    with _link(port, retries=3) as lnk:
        for _ in range(20):  # until a ping's every try came back damaged
            try:
                lnk.request(p.T_PING)
            except NoAnswer as exc:
                message = str(exc)
                break
        else:
            pytest.fail("no ping failed")
    assert "noisy line?" in message and "baud rate?" not in message


def test_bytes_without_any_delimiter_are_named():
    port = FakePort(lambda ftype, seq, values: [])
    port.send(b"\xff\xfe" * 50)
    with _link(port) as lnk, pytest.raises(NoAnswer, match="100 bytes arrived and not one "
                                                          "frame in them: wrong baud rate"):
        lnk.request(p.T_PING)


# ---- issue 11 item 8: a board in the MicroPython REPL says so ----

def test_a_repl_frame_is_reported_as_the_repl_and_no_frame_is_typed_into_it():
    def answer(ftype, seq, values):
        if ftype == p.T_REPL:  # as the firmware: ACK, leave run(), MicroPython prints its REPL
            return ack(ftype, seq) + [(0.01, b"\r\n" + BANNER)]
        return board(ftype, seq, values)

    port = FakePort(answer)
    with _link(port) as lnk:
        lnk.request(p.T_REPL)
        time.sleep(0.1)
        for ftype in (p.T_PING, p.T_SET_SETPOINT):
            with pytest.raises(NoAnswer, match="is in the MicroPython REPL.*reset or power-cycle"
                                               ".*host flash fake"):
                lnk.request(ftype, (0,) if ftype == p.T_SET_SETPOINT else ())
    assert [w[0] for w in port.written] == [p.T_REPL]  # nothing reached the REPL after it


def test_a_board_found_in_the_repl_is_reported_as_the_repl():
    port = FakePort(raw=micropython_repl)  # our frames' control bytes make it print modes
    with _link(port, timeout_s=2.0) as lnk, pytest.raises(NoAnswer, match="in the MicroPython "
                                                                          "REPL"):
        t0 = time.monotonic()
        lnk.request(p.T_PING)
    assert port.writes == 1 and time.monotonic() - t0 < 1.0  # gave up at its text, no retry


def test_a_prompt_at_the_end_of_the_input_is_the_repl():
    port = FakePort(lambda ftype, seq, values: [])
    port.send(b"\x00\r\n>>> ")
    with _link(port) as lnk, pytest.raises(NoAnswer, match="in the MicroPython REPL"):
        lnk.request(p.T_PING)


def test_a_board_back_from_the_repl_answers_again():
    port = FakePort()
    port.send(b"\r\n" + BANNER)
    with _link(port) as lnk:
        time.sleep(0.1)
        assert lnk.repl
        port.send(b"\x00" + p.encode(p.T_BOOT, 0, bytes([0, 1, 0, 200, 0, 0])))  # reset
        time.sleep(0.1)
        assert not lnk.repl and lnk.boots == 1
        assert lnk.request(p.T_GET_GAINS) == (1, 2, 3)


_BOOT = b"\x00" + p.encode(p.T_BOOT, 0, bytes([0, 1, 0, 200, 0, 0]))


def test_a_boot_before_the_first_reply_is_the_start_up_not_a_reset(tmp_path):
    """The port opened as the board booted (a host quicker than the board's first period): its
    boot frame precedes every reply, so nothing the host set was lost and a capture or settle
    goes on; one after a reply is a reset and ends the capture."""
    from host.board.capture import Capture

    port = FakePort()
    port.send(_BOOT)
    with _link(port) as lnk:
        time.sleep(0.1)
        lnk.request(p.T_PING)
        port.send(_BOOT)
        time.sleep(0.1)
        first, second = lnk.telemetry.get(timeout=1.0), lnk.telemetry.get(timeout=1.0)
        assert lnk.boots == 2 and (first.at_open, second.at_open) == (True, False)
        capture = Capture(lnk, None, 5000.0, ext=False)
        assert capture._take(first) and capture.stop_reason == "completed"
        assert not capture._take(second) and "reset" in capture.stop_reason
