"""firmware.protocol under CPython and MicroPython: the shared vectors, decoding, no allocation.

Plain functions and asserts only: tests/mp runs this very file in MicroPython.  The vectors are a
copy of entries in tests/vectors/protocol.json (tests/test_protocol.py checks they still match),
embedded because not every MicroPython port can read the repository's files.
"""

from firmware import protocol_host as p

# (wire hex, encode_telemetry_into args after the buffer)
TELEMETRY = (
    ("0272010101010101010103e03200", (0, 0, 0, 0, 0, 0)),
    ("097201e20440063e0604803f4600", (1, 1250, 1600, 1598, 67108864, 0)),
    ("0d72ff78560180ff7ff9ffe62800", (255, 305419896, -32767, 32767, 134217728, 33)),
    ("067207ffff6404fbff0403bbeb00", (7, 65535, 100, -5, -5, 4)),
    ("0472080309ff7f0180faff826c00", (8, 3, 40000, -40000, 268435456, 258)),
)
TELEMETRY_EXT = ("0c730988134006dc0509404101020203fe0303c38f00",
                 (9, 5000, 1600, 1500, 33554432, 65, 16777216, -16777216, 123456))
# (wire hex, type, seq, request values)
COMMANDS = (
    ("096202c0f95aa5549700", 2, 2, (-1600, 42330)),
    ("03630301028001010260036210010311e900", 3, 3, (8388608, 6291456, 4194)),
    ("056606010403193800", 6, 6, (1, 4)),
)
# protocol 2's keep (the keep byte only): a board of protocol 3 must say wrong version
OLD_KEEP = "065830012e4700"


class _Sink:
    def __init__(self):
        self.frames = []
        self.bad = []

    def frame(self, ftype, seq, payload):
        self.frames.append((ftype, seq, bytes(payload)))

    def on_bad(self, error, ftype, seq):
        self.bad.append(error)


def _decoder():
    sink = _Sink()
    return p.Decoder(sink.frame, sink.on_bad), sink


def test_crc16_check_value():
    assert p.crc16(b"123456789", 0, 9) == 0x29B1
    assert p.crc16(b"x123456789y", 1, 10) == 0x29B1


def test_cobs_round_trip():
    for raw in (b"", b"\x00", b"\x11\x22\x00\x33", bytes(range(256)) * 2):
        enc = p.cobs_encode(raw)
        assert 0 not in enc
        assert p.cobs_decode(enc) == raw


def test_telemetry_vectors():
    buf = bytearray(p.TELEM_WIRE)
    for wire, args in TELEMETRY:
        n = p.encode_telemetry_into(buf, *args)
        assert n == p.TELEM_WIRE
        assert bytes(buf[:n]) == bytes.fromhex(wire)


def test_telemetry_ext_vector():
    buf = bytearray(p.TELEM_EXT_WIRE)
    wire, args = TELEMETRY_EXT
    n = p.encode_telemetry_ext_into(buf, *args)
    assert bytes(buf[:n]) == bytes.fromhex(wire)


def test_command_vectors_encode_and_decode():
    dec, sink = _decoder()
    for wire, ftype, seq, values in COMMANDS:
        assert p.pack_command(ftype, seq, values) == bytes.fromhex(wire)
        dec.feed(bytes.fromhex(wire))
        got_type, got_seq, payload = sink.frames[-1]
        assert (got_type, got_seq) == (ftype, seq)
        assert p.unpack_request(ftype, payload) == values
    assert dec.frames_ok == len(COMMANDS) and dec.bad_frames() == 0


def test_the_previous_protocols_keep_is_wrong_version_not_bad_length():
    dec, sink = _decoder()
    dec.feed(bytes.fromhex(OLD_KEEP))
    assert sink.frames == [] and sink.bad == [p.E_WRONG_VERSION] and dec.wrong_version == 1


def test_decoder_split_and_concatenated():
    stream = b"".join(bytes.fromhex(w) for w, _ in TELEMETRY)
    for step in (1, 3, 14, 1000):
        dec, sink = _decoder()
        for i in range(0, len(stream), step):
            dec.feed(stream[i:i + step])
        assert [f[1] for f in sink.frames] == [0, 1, 255, 7, 8]
        assert dec.bad_frames() == 0


def test_every_single_bit_flip_is_rejected_and_counted():
    wire = bytes.fromhex(TELEMETRY[2][0])
    for bit in range((len(wire) - 1) * 8):
        frame = bytearray(wire)
        frame[bit // 8] ^= 1 << (bit % 8)
        dec, sink = _decoder()
        dec.feed(b"\x00" + bytes(frame) + b"\x00")
        assert sink.frames == [], bit
        assert dec.bad_frames() >= 1


def test_garbage_then_a_good_frame():
    dec, sink = _decoder()
    dec.feed(b"\x13\x37" * 50 + b"\x00" + bytes.fromhex(TELEMETRY[1][0]))
    assert dec.bad_length == 1  # longer than MAX_FRAME
    assert len(sink.frames) == 1 and sink.bad == [p.E_BAD_LENGTH]


def test_range_check_counts_out_of_range():
    dec, _ = _decoder()
    assert dec.check(p.T_SET_GAINS, (1 << 23, (32 << 23) + 1, 0)) == 1
    assert dec.check(p.T_STREAM, (1, 4)) == -1
    assert dec.check(p.T_PRBS, (0, 100, 5, 32, 1, 0)) == 3
    assert dec.out_of_range == 2


def test_telemetry_encoder_does_not_allocate():
    try:
        import micropython
    except ImportError:
        return  # CPython: nothing to prove
    buf = bytearray(p.TELEM_EXT_WIRE)
    p.encode_telemetry_into(buf, 1, 2, 3, 4, 5, 6)  # warm up
    micropython.heap_lock()
    try:
        for seq in range(300):
            p.encode_telemetry_into(buf, seq, seq * 1250, 1600, -1600, 1 << 26, 0x21)
            p.encode_telemetry_ext_into(buf, seq, seq * 1250, 1600, 16, 1 << 26, 3, 1, -1, 0)
    finally:
        micropython.heap_unlock()


def test_rejecting_bad_frames_does_not_allocate():
    """A flood of garbage must not churn the heap; a good frame costs one memoryview slice."""
    try:
        import micropython
    except ImportError:
        return
    sink = _Sink()
    dec = p.Decoder(sink.frame)  # no on_bad: the sink's list would allocate
    bad = bytearray(bytes.fromhex(TELEMETRY[1][0]))
    bad[4] ^= 1
    junk = bytearray(b"\x55" * 100 + b"\x00\x01\x00")
    dec.feed(bad)
    micropython.heap_lock()
    try:
        for _ in range(20):
            dec.feed(bad)
            dec.feed(junk)
    finally:
        micropython.heap_unlock()
    assert dec.bad_crc == 21 and dec.bad_length == 40 and sink.frames == []
