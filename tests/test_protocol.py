"""firmware.protocol on the host: the shared vectors, and a fuzzed decoder that never lies."""

from __future__ import annotations

import json
import pathlib
import struct

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware import protocol_host as p
from firmware.protocol import _MIN_LEN
from tests.firmware import test_protocol_mp as mp

VECTORS = json.loads((pathlib.Path(__file__).parent / "vectors" / "protocol.json").read_text())
FUZZ = settings(max_examples=300, derandomize=True, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])


def _decode_all(data: bytes):
    frames, bad = [], []
    dec = p.Decoder(lambda t, s, pl: frames.append((t, s, bytes(pl))),
                    lambda e, t, s: bad.append(e))
    dec.feed(data)
    return dec, frames, bad


def _wire(ftype: int, seq: int, payload: bytes) -> bytes:
    return p.encode(ftype, seq, payload)


def test_vectors_crc_and_cobs():
    for v in VECTORS["crc16_ccitt_false"]:
        data = bytes.fromhex(v["data"])
        assert p.crc16(data, 0, len(data)) == v["crc"]
    for v in VECTORS["cobs"]:
        assert p.cobs_encode(bytes.fromhex(v["raw"])).hex() == v["encoded"]
        assert p.cobs_decode(bytes.fromhex(v["encoded"])).hex() == v["raw"]


def test_vectors_frames_encode_exactly():
    for v in VECTORS["telemetry"]:
        buf = bytearray(p.TELEM_WIRE)
        n = p.encode_telemetry_into(buf, *v["args"].values())
        assert buf[:n].hex() == v["wire"]
    for v in VECTORS["commands"]:
        assert p.pack_command(v["type"], v["seq"], tuple(v["values"])).hex() == v["wire"]
    for v in VECTORS["acks"]:
        assert p.pack_ack(v["command"], v["seq"], tuple(v["values"])).hex() == v["wire"]
        _, frames, _ = _decode_all(bytes.fromhex(v["wire"]))
        assert p.unpack_reply(v["command"], frames[0][2]) == tuple(v["values"])


def test_vectors_bad_frames_give_their_reason():
    for v in VECTORS["bad_frames"]:
        dec, frames, bad = _decode_all(bytes.fromhex(v["wire"]))
        assert frames == [] and bad == [v["error"]], v["why"]
    for v in VECTORS["out_of_range"]:
        assert p.check_fields(v["type"], v["values"]) == v["field"]


def test_embedded_micropython_vectors_match_the_json():
    wires = {v["wire"] for v in VECTORS["telemetry"]}
    assert {w for w, _ in mp.TELEMETRY} == wires
    assert mp.TELEMETRY_EXT[0] == VECTORS["telemetry_ext"][0]["wire"]
    assert {w for w, *_ in mp.COMMANDS} <= {v["wire"] for v in VECTORS["commands"]}
    assert mp.OLD_KEEP in {v["wire"] for v in VECTORS["bad_frames"] if v["error"] == 4}


def test_basic_telemetry_meets_the_rate_budget():
    assert p.TELEM_WIRE <= 14  # 11520 B/s / 14 B = 822 frames/s at 115200 baud
    assert 11520 // p.TELEM_WIRE >= 800


def test_every_payload_layout_fits_a_frame():
    for fmt, _ in list(p.REQUEST.values()) + list(p.MESSAGE.values()):
        assert struct.calcsize(fmt or "<") <= p.MAX_PAYLOAD
    for fmt, _ in p.REPLY.values():
        assert 1 + struct.calcsize(fmt) <= p.MAX_PAYLOAD


frames_st = st.lists(st.tuples(st.sampled_from(sorted(p.REQUEST)), st.integers(0, 255)),
                     min_size=1, max_size=8)


def _command_stream(cmds):
    wires, expected = [], []
    for ftype, seq in cmds:
        size = _MIN_LEN[ftype]
        payload = bytes((seq + i) & 0xFF for i in range(size))
        wires.append(_wire(ftype, seq, payload))
        expected.append((ftype, seq, payload))
    return wires, expected


@FUZZ
@given(st.binary(max_size=400))
def test_random_bytes_never_crash_and_accepts_are_genuine(data):
    dec, frames, bad = _decode_all(data)
    chunks = [c for c in data.split(b"\0")[:-1] if c] if b"\0" in data else []
    assert dec.frames_ok + dec.bad_frames() == len(chunks)  # every delimited chunk judged
    for ftype, seq, payload in frames:  # an accept must be a frame we would have sent
        assert _wire(ftype, seq, payload)[:-1] in chunks


@FUZZ
@given(frames_st, st.data())
def test_split_anywhere_decodes_the_same(cmds, data):
    wires, expected = _command_stream(cmds)
    stream = b"".join(wires)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    got = []
    dec = p.Decoder(lambda t, s, pl: got.append((t, s, bytes(pl))))
    for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True):
        dec.feed(stream[a:b])
    assert got == expected and dec.bad_frames() == 0


@FUZZ
@given(frames_st, st.data())
def test_bit_flips_are_never_accepted_and_always_counted(cmds, data):
    wires, expected = _command_stream(cmds)
    victim = data.draw(st.integers(0, len(wires) - 1))
    frame = bytearray(wires[victim])
    n_flips = data.draw(st.integers(1, 3))
    for bit in data.draw(st.lists(st.integers(0, (len(frame) - 1) * 8 - 1), min_size=n_flips,
                                  max_size=n_flips, unique=True)):
        frame[bit // 8] ^= 1 << (bit % 8)
    wires[victim] = bytes(frame)
    dec, got, bad = _decode_all(b"".join(wires))
    others = expected[:victim] + expected[victim + 1:]
    assert got == others  # the damaged frame is gone and no neighbour was harmed; a flip
    assert dec.bad_frames() >= 1  # made a 0x00, splitting it: each part is counted


@FUZZ
@given(frames_st, st.data())
def test_truncated_frames_are_counted_not_accepted(cmds, data):
    wires, expected = _command_stream(cmds)
    victim = data.draw(st.integers(0, len(wires) - 1))
    cut = data.draw(st.integers(1, len(wires[victim]) - 2))  # the last byte is the 0x00
    wires[victim] = wires[victim][:cut] + b"\0"  # the sender died mid-frame
    dec, got, _ = _decode_all(b"".join(wires))
    assert got == expected[:victim] + expected[victim + 1:]
    assert dec.bad_frames() == 1


def test_overlong_garbage_is_one_bad_length_then_resync():
    good = _wire(p.T_PING, 1, b"")
    dec, frames, bad = _decode_all(b"\x07" * 1000 + b"\0" + good)
    assert bad == [p.E_BAD_LENGTH] and frames == [(p.T_PING, 1, b"")]


def test_idle_zeros_are_not_errors():
    dec, frames, bad = _decode_all(b"\0\0\0" + _wire(p.T_STOP, 9, b"") + b"\0\0")
    assert len(frames) == 1 and dec.bad_frames() == 0


def test_pack_command_refuses_out_of_range():
    try:
        p.pack_command(p.T_SET_GAINS, 1, (0, 0, (1 << 23) + 1))
    except ValueError as exc:
        assert "kd_q23" in str(exc)
    else:
        raise AssertionError("accepted kd above KD_MAX")


def test_duty_and_faults_round_trip_in_telemetry():
    buf = bytearray(p.TELEM_WIRE)
    for duty_q27, faults in [(0, 0), (1 << 27, 0xFFFF), (12345678, p.FAULT_HALL)]:
        n = p.encode_telemetry_into(buf, 1, 0, 0, 0, duty_q27, faults)
        _, frames, _ = _decode_all(bytes(buf[:n]))
        duty, nibble = p.telemetry_duty(p.unpack("<HhhH", frames[0][2])[3])
        assert abs(duty - duty_q27 / (1 << 27)) <= 1 / 4095
        assert nibble == p.fault_nibble(faults)
