"""The wire format between board and host: the one definition, imported by both.

A frame on the wire is COBS(raw) + 0x00.  raw = header, seq, payload, CRC-16:

    header   1 byte   version (bits 7..5) | message type (bits 4..0)
    seq      1 byte   telemetry: the board's frame counter; command and reply: the host's
    payload  0..60 bytes, little-endian, layout fixed per type (REQUEST, REPLY, MESSAGE)
    crc      2 bytes  CRC-16/CCITT-FALSE of header..payload, big-endian

docs/protocol.md has every layout, the error codes, the rate table and the loss counting.
Runs under MicroPython: the telemetry encoders write into a caller's buffer and allocate nothing,
the Decoder works in one preallocated bytearray.
"""

import struct
from array import array

from firmware.fixedpoint import GAIN_Q, KD_MAX, KI_MAX, KP_MAX, RPM_MAX_Q4, const

# 2: commands that can start the motor carry the connection id; 3: trial carries it too and its
# start changes it, keep carries the id its trial's ACK gave (both payloads grew)
VERSION = const(3)
MAX_FRAME = const(64)  # raw bytes, header to CRC; < 254 so COBS adds exactly one byte
_MAX_PAYLOAD = const(60)  # MAX_FRAME - header - seq - crc
TELEM_EXT_WIRE = const(22)  # wire bytes of one extended telemetry frame

# Message types (5 bits).  Commands, host -> board:
T_PING = const(0x01)
T_SET_SETPOINT = const(0x02)
T_SET_GAINS = const(0x03)
T_GET_GAINS = const(0x04)
T_SAVE_GAINS = const(0x05)
T_STREAM = const(0x06)
T_STEP = const(0x07)
T_PRBS = const(0x08)
T_CHIRP = const(0x09)
T_RELAY = const(0x0A)
T_STOP = const(0x0B)
T_ESTOP = const(0x0C)
T_STATUS = const(0x0D)
T_CLEAR_FAULTS = const(0x0E)
T_REPL = const(0x0F)  # leave the control loop, motor stopped, and give the REPL back
T_RELAY_RESULT = const(0x19)  # the relay test's own measurement (firmware.excite.Relay.result)
# Board -> host:
_T_ACK = const(0x10)  # payload: command type, then the command's reply fields
_T_NAK = const(0x11)  # payload: command type, error code, index of the bad field (0xFF: none)
_T_TELEM = const(0x12)
_T_TELEM_EXT = const(0x13)
T_BOOT = const(0x14)  # sent once after reset: the host sees a board reset at once
T_CONFIG = const(0x15)  # the board's limits and failsafe settings (backup, errors in rpm)
T_COUNTERS = const(0x16)  # what the failsafes and the hall estimator counted
T_TRIAL = const(0x17)  # run untried gains under the board's supervisor; reverted unless kept
T_KEEP = const(0x18)  # the host's verdict on the running trial: 1 keep, 0 revert now
T_TABLE = const(0x1A)  # one point of a gain table by speed (firmware/schedule.py)
T_GET_TABLE = const(0x1B)  # one point of the table that runs

# Error codes in a NAK (and the reason a Decoder gives its on_bad callback).
_E_BAD_CRC = const(1)
_E_BAD_LENGTH = const(2)  # COBS broken, too short, too long, or wrong payload size for the type
_E_UNKNOWN_TYPE = const(3)
_E_WRONG_VERSION = const(4)
E_OUT_OF_RANGE = const(5)
E_BUSY = const(6)  # an excitation or relay test is running: stop it first
E_FAULT_ACTIVE = const(7)  # a latched fault (emergency stop, ...) forbids it; clear faults first
E_STORE_FAILED = const(8)  # writing the gains to flash failed
E_NOT_RESPONSE = const(9)  # a board->host type sent to the board
E_RUNNING = const(10)  # save_gains while the motor turns: stop it first
E_STALE = const(11)  # a command that can start the motor carries an old connection id
E_NO_TRIAL = const(12)  # keep/revert with no trial running (it ended: see status)
E_GAINS_DIFFER = const(13)  # save_gains names other gains than the board runs (did it reset?)
NO_FIELD = const(0xFF)

# Fault flags (16 bits in status and extended telemetry).  Basic telemetry carries bits 0..2 as
# they are and sets bit 3 (_FAULT_OTHER) if any of bits 3..15 is set.
FAULT_ESTOP = const(0x0001)  # emergency stop latched
FAULT_HALL = const(0x0002)  # invalid hall state or sensor timeout while driven
FAULT_BRAKE = const(0x0004)  # brake lever pulled: duty forced to 0
_FAULT_OTHER = const(0x0008)  # basic telemetry only: see status
FAULT_OVERRUN = const(0x0008)  # a control step missed its period
FAULT_COMM_TIMEOUT = const(0x0010)  # no command within the failsafe time while driving
FAULT_OVERSPEED = const(0x0020)
FAULT_WATCHDOG = const(0x0040)  # the last reset was by the watchdog
FAULT_STORE = const(0x0080)  # stored gains unreadable: defaults in use

# Stream modes and excitation targets
STREAM_OFF = const(0)  # 1 is basic telemetry: the board sends it unless the mode is STREAM_EXT
STREAM_EXT = const(2)
TARGET_DUTY = const(0)  # amplitude in duty x 2**15, open loop, around the duty at start
TARGET_SETPOINT = const(1)  # amplitude in rpm_q4, closed loop, around the setpoint
TARGET_LOAD = const(2)  # step only: duty x 2**15 added to the held loop's output (a hill)

# Commands that can start the motor or change what drives it: their last field is the board's
# connection id, drawn at boot and changed whenever the motor comes to rest (stop, e-stop, comm
# timeout, fault, a test's end) or a trial starts, which ping reports; the board refuses a stale
# one (E_STALE), so an old frame replayed after a stop cannot restart the motor, nor a trial
# frame start its trial twice (docs/safety.md, "Replayed frames").  keep carries the id its
# trial's ACK gave (the host gives it, not a fresh one): a keep is for that trial only.
CONN_COMMANDS = (T_SET_SETPOINT, T_STEP, T_PRBS, T_CHIRP, T_RELAY, T_TRIAL, T_KEEP)


def stale_field(ftype, values, conn_id):
    """The index of the connection id if this command could start the motor and carries
    another id than `conn_id` (a setpoint 0 is a stop, always allowed), else -1."""
    if ftype not in CONN_COMMANDS:
        return -1
    last = len(values) - 1
    if values[last] == conn_id or (ftype == T_SET_SETPOINT and values[0] <= 0):
        return -1
    return last


# type -> payload struct format (b"" is an empty payload).  Bytes, not str: a short str literal
# is an interned name on the board, a bytes literal is not.  The field names are host-only
# (firmware/protocol_host.py pairs them with these formats): the board needs the sizes alone.
REQUEST = {
    T_PING: b"",
    T_SET_SETPOINT: b"<hH",  # setpoint_rpm_q4, conn_id
    T_SET_GAINS: b"<iii",
    T_GET_GAINS: b"",
    T_SAVE_GAINS: b"<iii",  # the gains running, to store
    T_STREAM: b"<BH",
    T_STEP: b"<BhIH",
    T_PRBS: b"<BhBHHH",
    T_CHIRP: b"<BhHHIH",
    T_RELAY: b"<HHH",
    T_STOP: b"",
    T_ESTOP: b"",
    T_STATUS: b"",
    T_CLEAR_FAULTS: b"",
    T_REPL: b"",
    T_CONFIG: b"",
    T_COUNTERS: b"",
    T_TRIAL: b"<iiiIHHBH",  # ..., table: 1 tries the table held by T_TABLE (run 0); conn_id
    T_KEEP: b"<BH",  # keep, the trial's conn_id (its ACK's)
    T_RELAY_RESULT: b"",
    T_TABLE: b"<BBBhiii",  # run, index, count, rpm_q4, kp_q23, ki_q23, kd_q23
    T_GET_TABLE: b"<B",  # index
}
# command type -> the format of the fields its ACK carries after the command type byte
REPLY = {
    T_PING: b"<BBBBHBH",
    T_GET_GAINS: b"<iii",
    T_STATUS: b"<HBBBBHIIIIIIIIIBbBBBI",
    T_CONFIG: b"<HHHBBHBHHHHBHHHBIH",
    T_COUNTERS: b"<HHHHHHH",
    T_CLEAR_FAULTS: b"<H",
    T_RELAY_RESULT: b"<BBHHIII",
    T_GET_TABLE: b"<BBhiii",  # points (0: one gain set runs), entry in force, the point
    T_TRIAL: b"<H",  # the connection id the trial runs under: its keep carries it
}
# board -> host messages other than ACK
MESSAGE = {
    _T_NAK: b"<BBB",
    _T_TELEM: b"<HhhH",
    _T_TELEM_EXT: b"<HhhHHhhh",
    T_BOOT: b"<BBBHB",
}

_I32 = const(0x7FFFFFFF)
_CONN = (0, 0xFFFF)
# command type -> (min, max) per request field, inclusive: both sides check against this table
RANGES = {
    T_SET_SETPOINT: ((-RPM_MAX_Q4, RPM_MAX_Q4), _CONN),
    # the PID's ranges are half-open (kp < KP_MAX): the largest accepted q23 is one below
    T_SET_GAINS: ((0, (KP_MAX << GAIN_Q) - 1), (0, (KI_MAX << GAIN_Q) - 1),
                  (0, (KD_MAX << GAIN_Q) - 1)),
    T_STREAM: ((0, 2), (1, 1000)),
    T_STEP: ((0, 2), (-32767, 32767), (0, 600000), _CONN),
    T_PRBS: ((0, 1), (1, 32767), (3, 16), (1, 65535), (1, 1000), _CONN),
    T_CHIRP: ((0, 1), (1, 32767), (1, 65535), (1, 65535), (100, 600000), _CONN),
    T_RELAY: ((1, 32767), (0, 3200), _CONN),
    T_TRIAL: ((0, (KP_MAX << GAIN_Q) - 1), (0, (KI_MAX << GAIN_Q) - 1),
              (0, (KD_MAX << GAIN_Q) - 1), (500, 600000), (1, 3200), (16, 32767), (0, 1), _CONN),
    T_KEEP: ((0, 1), _CONN),
    T_GET_TABLE: ((0, 7),),
}
RANGES[T_SAVE_GAINS] = RANGES[T_SET_GAINS]
# run, index, count, rpm_q4, then the gains (the board checks the order of the points)
RANGES[T_TABLE] = ((0, 1), (0, 7), (2, 8), (0, RPM_MAX_Q4)) + RANGES[T_SET_GAINS]

# Payload sizes by type, min and max (0xFF: unknown type), built once from the tables above.
_MIN_LEN = bytearray(b"\xff" * 32)
_MAX_LEN = bytearray(b"\xff" * 32)


def _sizes():
    for t in REQUEST:
        _MIN_LEN[t] = _MAX_LEN[t] = struct.calcsize(REQUEST[t])
    for t in MESSAGE:
        _MIN_LEN[t] = _MAX_LEN[t] = struct.calcsize(MESSAGE[t])
    _MIN_LEN[_T_ACK] = 1
    n = 0
    for t in REPLY:
        n = max(n, struct.calcsize(REPLY[t]))
    _MAX_LEN[_T_ACK] = 1 + n


_sizes()


# ---- CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, not reflected, no final xor ----

def _crc_table():
    table = array("H", [0] * 256)
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table[i] = crc & 0xFFFF
    return table


_CRC_TABLE = _crc_table()


def crc16(buf, start, end):
    """CRC of buf[start:end] without slicing (no allocation)."""
    crc = 0xFFFF
    table = _CRC_TABLE
    for i in range(start, end):
        crc = ((crc << 8) & 0xFF00) ^ table[((crc >> 8) ^ buf[i]) & 0xFF]
    return crc


# ---- COBS ----

def cobs_decode_into(buf, n):
    """Decode buf[0:n] (no delimiter) in place; return the decoded length, -1 if malformed."""
    r = 0
    w = 0
    while r < n:
        code = buf[r]
        if code == 0:
            return -1
        r += 1
        end = r + code - 1
        if end > n:
            return -1
        while r < end:
            buf[w] = buf[r]
            w += 1
            r += 1
        if code != 0xFF and r < n:
            buf[w] = 0
            w += 1
    return w


# ---- Encoding ----

def _finish(buf, n_payload):
    """The raw frame is at buf[1:3+n_payload]: add the CRC, COBS it in place, add the delimiter.

    In place works because a frame is < 254 bytes: every zero is replaced by the distance to
    the next, the first code goes into buf[0], nothing moves.  Returns the wire length.
    """
    end = 3 + n_payload
    crc = crc16(buf, 1, end)
    buf[end] = crc >> 8
    buf[end + 1] = crc & 0xFF
    end += 2
    code_at = 0
    for i in range(1, end):
        if buf[i] == 0:
            buf[code_at] = i - code_at
            code_at = i
    buf[code_at] = end - code_at
    buf[end] = 0
    return end + 1


def encode(ftype, seq, payload=b""):
    """One frame as wire bytes, delimiter included (allocates: for commands and replies)."""
    n = len(payload)
    if n > _MAX_PAYLOAD:
        raise ValueError("payload too long")
    buf = bytearray(n + 6)
    buf[1] = (VERSION << 5) | ftype
    buf[2] = seq & 0xFF
    for i in range(n):
        buf[3 + i] = payload[i]
    return bytes(buf[: _finish(buf, n)])


def _put16(buf, i, v):
    buf[i] = v & 0xFF
    buf[i + 1] = (v >> 8) & 0xFF


def _sat16(v):
    if v > 32767:
        return 32767
    if v < -32767:
        return -32767
    return v


def duty_u12(duty_q27):
    """duty_q27 -> 0..4095 (4095 = full duty) without a product beyond 2**30."""
    if duty_q27 <= 0:
        return 0
    d = ((duty_q27 + 16384) >> 15) - (duty_q27 >> 27)
    if d > 4095:
        return 4095
    return d


def fault_nibble(faults):
    """The 4 fault bits basic telemetry carries: bits 0..2, and bit 3 for any higher bit."""
    if faults & 0xFFF8:
        return (faults & 7) | _FAULT_OTHER
    return faults & 7


def _put_telem(buf, ftype, seq, t_us, setpoint_q4, rpm_q4, duty_q27, faults):
    buf[1] = (VERSION << 5) | ftype
    buf[2] = seq & 0xFF
    _put16(buf, 3, t_us)
    _put16(buf, 5, _sat16(setpoint_q4))
    _put16(buf, 7, _sat16(rpm_q4))
    _put16(buf, 9, (duty_u12(duty_q27) << 4) | fault_nibble(faults))


def encode_telemetry_into(buf, seq, t_us, setpoint_q4, rpm_q4, duty_q27, faults):
    """A basic telemetry frame into buf (>= 14 bytes), allocation-free; returns 14."""
    _put_telem(buf, _T_TELEM, seq, t_us, setpoint_q4, rpm_q4, duty_q27, faults)
    return _finish(buf, 8)


def encode_telemetry_ext_into(buf, seq, t_us, setpoint_q4, rpm_q4, duty_q27, faults,
                              p_q27, i_q27, d_q27):
    """Telemetry with the full fault mask and the PID components (duty x 2**12, saturated)."""
    _put_telem(buf, _T_TELEM_EXT, seq, t_us, setpoint_q4, rpm_q4, duty_q27, faults)
    _put16(buf, 11, faults)
    _put16(buf, 13, _sat16(p_q27 >> 15))
    _put16(buf, 15, _sat16(i_q27 >> 15))
    _put16(buf, 17, _sat16(d_q27 >> 15))
    return _finish(buf, 16)


def pack_ack(command, seq, values=()):
    fmt = REPLY[command] if command in REPLY else b""
    reply = struct.pack(fmt, *values) if fmt else b""
    return encode(_T_ACK, seq, bytes((command,)) + reply)


def pack_nak(command, seq, error, field=NO_FIELD):
    return encode(_T_NAK, seq, bytes((command & 0xFF, error, field)))


# ---- Decoding ----

def unpack(fmt, payload, offset=0):
    return struct.unpack_from(fmt, payload, offset) if fmt else ()


def unpack_request(ftype, payload):
    return unpack(REQUEST[ftype], payload)


def check_fields(ftype, values):
    """Index of the first request field outside RANGES (or an invalid combination), else -1."""
    ranges = RANGES.get(ftype, ())
    for i in range(len(ranges)):
        lo, hi = ranges[i]
        if values[i] < lo or values[i] > hi:
            return i
    if ftype == T_PRBS and values[3] >= (1 << values[2]):
        return 3  # the seed must be a nonzero state of the order-bit register
    return -1


class Decoder:
    """Split a byte stream into validated frames, counting every bad one by reason.

    on_frame(ftype, seq, payload) gets each good frame (payload: a memoryview into the
    decoder's buffer, valid during the call); on_bad(error, ftype, seq) each bad one, with ftype
    and seq -1 where they cannot be trusted.  An empty frame (0x00 0x00) is idle fill, not an error.
    """

    def __init__(self, on_frame, on_bad=None, max_frame=MAX_FRAME):
        self.buf = bytearray(max_frame + 1)  # COBS adds one byte to a frame < 254 bytes
        self.view = memoryview(self.buf)
        self.on_frame = on_frame
        self.on_bad = on_bad
        self.n = 0
        self.overflow = False
        self.frames_ok = 0
        self.bad_crc = 0
        self.bad_length = 0
        self.unknown_type = 0
        self.wrong_version = 0
        self.out_of_range = 0

    def bad_frames(self):
        return self.bad_crc + self.bad_length + self.unknown_type + self.wrong_version

    def feed(self, data):
        buf = self.buf
        size = len(buf)
        for b in data:
            if b == 0:
                self._end()
            elif self.n < size:
                buf[self.n] = b
                self.n += 1
            else:
                self.overflow = True

    def check(self, ftype, values):
        """check_fields, counting a failure in out_of_range; returns the bad field index or -1."""
        bad = check_fields(ftype, values)
        if bad >= 0:
            self.out_of_range += 1
        return bad

    def _end(self):
        n = self.n
        self.n = 0
        if self.overflow:
            self.overflow = False
            self._bad(_E_BAD_LENGTH, -1, -1)
            return
        if n == 0:
            return
        n = cobs_decode_into(self.buf, n)
        if n < 4:
            self._bad(_E_BAD_LENGTH, -1, -1)
            return
        self._frame(n)

    def _frame(self, n):
        buf = self.buf
        ftype = buf[0] & 0x1F
        if crc16(buf, 0, n - 2) != (buf[n - 2] << 8) | buf[n - 1]:
            self._bad(_E_BAD_CRC, ftype, buf[1])
        elif buf[0] >> 5 != VERSION:
            self._bad(_E_WRONG_VERSION, ftype, buf[1])
        elif _MIN_LEN[ftype] == 0xFF:
            self._bad(_E_UNKNOWN_TYPE, ftype, buf[1])
        elif n - 4 < _MIN_LEN[ftype] or n - 4 > _MAX_LEN[ftype]:
            self._bad(_E_BAD_LENGTH, ftype, buf[1])
        else:
            self.frames_ok += 1
            self.on_frame(ftype, buf[1], self.view[2 : n - 2])

    def _bad(self, error, ftype, seq):
        if error == _E_BAD_CRC:
            self.bad_crc += 1
        elif error == _E_BAD_LENGTH:
            self.bad_length += 1
        elif error == _E_UNKNOWN_TYPE:
            self.unknown_type += 1
        else:
            self.wrong_version += 1
        if self.on_bad is not None:
            self.on_bad(error, ftype, seq)
