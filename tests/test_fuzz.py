"""Fuzzing the protocol decoders: hypothesis frames for the host's decoder (CPython), a seeded
corpus for the firmware's decoder and App in MicroPython.  No crash, no false accept (the
accepted frames are exactly the ones tests/fuzzframes.py's independent oracle accepts), every
rejected frame counted under its reason, and the App answers each frame once.  `python -m
bench safety` feeds >= 10^6 frames."""

from __future__ import annotations

import random
import struct

import pytest
from fuzzframes import (
    COUNTERS,
    MESSAGE_BYTES,
    REPLY_BYTES,
    REQUEST_BYTES,
    SIZES,
    VERSION,
    accepted_frames,
    classify,
    cobs,
    corpus,
    crc16,
)
from fuzzrun import MICROPYTHON, feed, python
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware import protocol as p
from firmware import protocol_host as h

N_FRAMES_CI = 20_000


@st.composite
def raw_frames(draw) -> bytes:
    ftype = draw(st.integers(0, 31))
    version = draw(st.sampled_from([VERSION, VERSION, VERSION, 0, VERSION - 1, 7]))
    size = draw(st.integers(0, 60))
    body = bytes((version << 5 | ftype, draw(st.integers(0, 255)))) + draw(
        st.binary(min_size=size, max_size=size))
    return body + crc16(body).to_bytes(2, "big")


@st.composite
def chunks(draw) -> bytes:
    wire = cobs(draw(raw_frames())) + b"\x00"
    how = draw(st.sampled_from(["valid", "flip", "truncate", "concat", "junk"]))
    if how == "flip":
        buf = bytearray(wire)
        for i, bit in draw(st.lists(st.tuples(st.integers(0, len(buf) - 1), st.integers(0, 7)),
                                    min_size=1, max_size=3)):
            buf[i] ^= 1 << bit
        return bytes(buf) + b"\x00"
    if how == "truncate":
        return wire[:draw(st.integers(1, len(wire) - 1))] + b"\x00"
    if how == "concat":
        return wire[:-1] + cobs(draw(raw_frames())) + b"\x00"
    if how == "junk":
        return draw(st.binary(min_size=1, max_size=100)) + b"\x00"
    return wire


@settings(max_examples=300, deadline=None)
@given(st.lists(chunks(), min_size=1, max_size=20), st.integers(1, 64))
def test_host_decoder_accepts_exactly_the_valid_frames(parts, feed_size):
    stream = b"".join(parts)
    got: list[tuple] = []
    dec = p.Decoder(lambda ftype, seq, payload: got.append((ftype, seq, bytes(payload))))
    for i in range(0, len(stream), feed_size):  # as a serial port hands it over
        dec.feed(stream[i:i + feed_size])
    assert got == accepted_frames(stream)
    expected = classify(stream)
    assert {k: getattr(dec, k) for k in COUNTERS} == {k: expected[k] for k in COUNTERS}


@pytest.fixture(scope="module")
def ci_corpus() -> tuple[bytes, dict]:
    stream = corpus(random.Random(6), N_FRAMES_CI)
    return stream, classify(stream)


def _check(got: dict, expected: dict, app: bool) -> None:
    names = COUNTERS + ("accepted",)
    assert {k: got[k] for k in names} == {k: expected[k] for k in names}
    if app:  # one ACK or NAK per accepted frame, a NAK for each bad one with a readable header
        assert got["acks"] + got["naks"] == expected["frames_ok"] + expected["nakable"]


@pytest.mark.skipif(not MICROPYTHON.exists(), reason="no unix MicroPython in .venv")
@pytest.mark.parametrize("mode", ["decoder", "app"])
def test_firmware_parser_in_micropython(ci_corpus, mode):
    stream, expected = ci_corpus
    _check(feed(stream, mode), expected, mode == "app")


def test_firmware_app_in_cpython(ci_corpus):
    stream = ci_corpus[0]
    part = stream[: stream.rindex(b"\x00", 0, len(stream) // 4) + 1]  # CPython is slower
    _check(feed(part, "app", python()), classify(part), True)


def test_the_oracles_sizes_from_the_docs_agree_with_the_firmwares_formats():
    """The oracle's payload sizes are docs/protocol.md's, summed by hand; the firmware's come
    from its struct formats.  Before, the oracle computed its table from those same formats,
    so a wrong format passed both sides."""
    def sizes(table: dict) -> dict:
        return {t: struct.calcsize(fmt) for t, fmt in table.items()}

    assert sizes(p.REQUEST) == REQUEST_BYTES
    assert sizes(p.REPLY) == REPLY_BYTES
    assert sizes(p.MESSAGE) == MESSAGE_BYTES
    decoder = {t: (p._MIN_LEN[t], p._MAX_LEN[t]) for t in range(32) if p._MIN_LEN[t] != 0xFF}
    assert decoder == SIZES  # what the decoder enforces, ACK's range included
    assert h.TELEM_WIRE == 2 + MESSAGE_BYTES[h.T_TELEM] + 2 + 2  # header, CRC, COBS, delimiter
    assert p.TELEM_EXT_WIRE == 2 + MESSAGE_BYTES[h.T_TELEM_EXT] + 2 + 2
