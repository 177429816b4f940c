"""The wire format as the host uses it: all of `firmware.protocol`, and what only the host needs.

The names of message types, errors and of the codes the board keeps private (modes, trial and
relay states), the command packer, the reply unpacker, the relay's Ku and Pu from its reply and
the reference COBS coder run on the host (and in the tests, under MicroPython too), never on the
board: `host flash` does not copy this file (host/board/flash.py HOST_ONLY) and
firmware/manifest.py
does not freeze it, so they cost the board's heap nothing (docs/firmware.md, "RAM"). Host code
imports this module in place of `firmware.protocol`:

    from firmware import protocol_host as protocol
"""

import struct

from firmware.fixedpoint import RPM_ONE
from firmware.protocol import *  # noqa: F403  (re-exported: one import for the host)
from firmware.protocol import (
    E_BUSY,
    E_FAULT_ACTIVE,
    E_GAINS_DIFFER,
    E_NO_TRIAL,
    E_NOT_RESPONSE,
    E_OUT_OF_RANGE,
    E_RUNNING,
    E_STALE,
    E_STORE_FAILED,
    MAX_FRAME,
    RANGES,
    T_BOOT,
    T_CHIRP,
    T_CLEAR_FAULTS,
    T_CONFIG,
    T_COUNTERS,
    T_ESTOP,
    T_GET_GAINS,
    T_GET_TABLE,
    T_KEEP,
    T_PING,
    T_PRBS,
    T_RELAY,
    T_RELAY_RESULT,
    T_REPL,
    T_SAVE_GAINS,
    T_SET_GAINS,
    T_SET_SETPOINT,
    T_STATUS,
    T_STEP,
    T_STOP,
    T_STREAM,
    T_TABLE,
    T_TRIAL,
    check_fields,
    cobs_decode_into,
    encode,
    unpack,
)
from firmware.protocol import MESSAGE as _BOARD_MESSAGE
from firmware.protocol import REPLY as _BOARD_REPLY
from firmware.protocol import REQUEST as _BOARD_REQUEST

# Wire values the board keeps as private constants (`_T_ACK = const(0x10)` in firmware/protocol.py:
# inlined by its compiler, no name in its heap), and the values only the host uses, named here.
# The shared vectors (tests/vectors/protocol.json), which both sides pass, and
# tests/test_board_codes.py hold each equal to the board's.
T_ACK = 0x10
T_NAK = 0x11
T_TELEM = 0x12
T_TELEM_EXT = 0x13
E_BAD_CRC = 1
E_BAD_LENGTH = 2  # COBS broken, too short, too long, or wrong payload size for the type
E_UNKNOWN_TYPE = 3
E_WRONG_VERSION = 4
FAULT_OTHER = 0x0008  # basic telemetry only: any of the fault bits 3..15 (see status)
STREAM_BASIC = 1
MAX_PAYLOAD = MAX_FRAME - 4  # header, seq, CRC
MAX_WIRE = MAX_FRAME + 2  # the COBS byte and the delimiter
TELEM_WIRE = 14  # wire bytes of one basic telemetry frame


def cobs_encode(data):
    """COBS of any length; a 0xFF block holds 254 bytes and no zero, and none is left empty."""
    out = bytearray(1)
    code_at = 0
    code = 1
    for b in data:
        if code == 0xFF:  # the block is full: open the next only now that a byte follows
            out[code_at] = 0xFF
            code_at = len(out)
            out.append(0)
            code = 1
        if b == 0:
            out[code_at] = code
            code_at = len(out)
            out.append(0)
            code = 1
        else:
            out.append(b)
            code += 1
    out[code_at] = code
    return bytes(out)


def cobs_decode(data):
    buf = bytearray(data)
    n = cobs_decode_into(buf, len(buf))
    if n < 0:
        raise ValueError("malformed COBS")
    return bytes(buf[:n])


def pack_command(ftype, seq, values):
    """A command frame from its field values; ValueError if a value is out of range."""
    bad = check_fields(ftype, values)
    if bad >= 0:
        name = _REQUEST_FIELDS[ftype][bad]
        raise ValueError(f"{name} = {values[bad]} is out of range {RANGES[ftype][bad]}")
    fmt = _BOARD_REQUEST[ftype]
    return encode(ftype, seq, struct.pack(fmt, *values) if fmt else b"")


def unpack_reply(command, payload):
    """An ACK's payload -> the reply fields of `command` (ValueError if it is not its ACK)."""
    if payload[0] != command:
        raise ValueError("ACK for another command")
    fmt = _BOARD_REPLY[command] if command in _BOARD_REPLY else b""
    if len(payload) != 1 + (struct.calcsize(fmt) if fmt else 0):
        raise ValueError("ACK of wrong length")
    return unpack(fmt, payload, 1)


# The status reply's `mode` byte (firmware/app.py keeps them private)
MODE_IDLE = 0  # duty 0, waiting for a setpoint or a test
MODE_SPEED = 1  # closed-loop speed control at the setpoint
MODE_EXCITE = 2  # a step, PRBS or chirp (open loop on duty, or closed loop on setpoint)
MODE_RELAY = 3  # the relay test around the setpoint
MODE_ESTOP = 4  # emergency stop latched: duty 0 until clear_faults
# The status reply's `trial` byte and `trial_reason` (firmware/trial.py has what each means)
TRIAL_NONE = 0
TRIAL_RUNNING = 1
TRIAL_KEPT = 2
TRIAL_REVERTED = 3
R_NONE = 0
R_TIMEOUT = 1
R_OSCILLATION = 2
R_GROWING = 3
R_CHATTER = 4
R_EXCURSION = 5
R_FAULT = 6
R_SILENCE = 7
R_STOPPED = 8
R_HOST = 9
# get_table's `entry` before a step has picked one (a table staged, not yet running)
ENTRY_NONE = 0xFF
# The relay_result reply's `state` byte (firmware/excite.py's Relay)
RELAY_IDLE = 0
RELAY_RUNNING = 1
RELAY_DONE = 2
RELAY_ABORT_OVERSPEED = 3
RELAY_ABORT_TIMEOUT = 4
RELAY_ABORT_AMPLITUDE = 5


def describing_ku(d, a, eps):
    """Ku from the describing function of a relay of amplitude d with hysteresis eps, for an
    oscillation of amplitude a: 4 d / (pi sqrt(a**2 - eps**2)) (4 d / (pi a) when eps is 0);
    None when a <= eps (no estimate: the hysteresis, not the loop, set the amplitude)."""
    if a <= eps:
        return None
    return 4 * d / (3.141592653589793 * (a * a - eps * eps) ** 0.5)


def relay_ultimate(result, period_us):
    """(Ku in duty/rpm, Pu in s) from a relay_result reply (`Relay.result()` on the board), for
    a control period of `period_us`; None without a cycle or an amplitude above the hysteresis."""
    cycles = result[1]
    if not cycles or not result[6]:
        return None
    a_rpm = result[6] / (2 * RPM_ONE * cycles)  # half the mean peak-to-peak
    ku = describing_ku(result[2] / 32768, a_rpm, result[3] / RPM_ONE)  # duty x 2**15
    if ku is None:
        return None
    return ku, (result[4] + result[5]) * period_us / (1e6 * cycles)


def telemetry_duty(duty_faults):
    """duty_faults word -> (duty fraction 0..1, fault nibble)."""
    return (duty_faults >> 4) / 4095, duty_faults & 0xF


FW_FIELDS = ("fw_major", "fw_minor", "fw_patch")
# what the control side counts (T_COUNTERS, u16 saturated): control steps late by > 1.5
# periods, stall cuts, over-speed cuts, hall glitches, invalid states, skipped states, edge-ring
# overflows
FAILSAFE_COUNTERS = ("overruns", "stalls", "overspeed_cuts", "hall_glitches", "hall_invalid",
                     "hall_skipped", "hall_overruns")
# T_CONFIG's reply: firmware/app.py's Config, in its units (hall_timeout and the relay's in ms)
CONFIG_FIELDS = ("rate_hz", "d_filter_hz", "slew_rpm_per_s", "pole_pairs", "hall_n_avg",
                 "hall_timeout_ms", "duty_max_pct", "duty_slew_pct_per_s", "setpoint_max_rpm",
                 "overspeed_rpm", "overspeed_release_rpm", "stall_duty_pct", "stall_ms",
                 "comm_timeout_ms", "comm_ramp_rpm_per_s", "relay_cycles", "relay_timeout_ms",
                 "relay_limit_rpm")
_GAINS = ("kp_q23", "ki_q23", "kd_q23")
_REQUEST_FIELDS = {
    T_PING: (), T_SET_SETPOINT: ("setpoint_rpm_q4", "conn_id"), T_SET_GAINS: _GAINS,
    T_GET_GAINS: (), T_SAVE_GAINS: _GAINS, T_STREAM: ("mode", "decimation"),
    T_STEP: ("target", "amplitude", "duration_ms", "conn_id"),
    T_PRBS: ("target", "amplitude", "order", "seed", "bit_steps", "conn_id"),
    T_CHIRP: ("target", "amplitude", "f0_mhz", "f1_mhz", "duration_ms", "conn_id"),
    T_RELAY: ("amplitude_duty_q15", "hysteresis_rpm_q4", "conn_id"),
    T_STOP: (), T_ESTOP: (), T_STATUS: (), T_CLEAR_FAULTS: (), T_REPL: (), T_CONFIG: (),
    T_COUNTERS: (),
    T_TRIAL: _GAINS + ("window_ms", "band_rpm_q4", "limit_rpm_q4", "table", "conn_id"),
    T_KEEP: ("keep", "trial_conn_id"), T_RELAY_RESULT: (),
    T_TABLE: ("run", "index", "count", "rpm_q4") + _GAINS,
    T_GET_TABLE: ("index",),
}
_REPLY_FIELDS = {
    T_PING: ("protocol_version",) + FW_FIELDS + ("rate_hz", "max_frame", "conn_id"),
    T_GET_GAINS: _GAINS,
    T_STATUS: ("faults", "mode") + FW_FIELDS + (
        "rate_hz", "uptime_ms", "frames_rx", "bad_crc", "bad_length", "unknown_type",
        "wrong_version", "out_of_range", "frames_tx", "tx_dropped", "hall_state",
        "direction", "store", "trial", "trial_reason", "heap_free"),
    T_CONFIG: CONFIG_FIELDS,
    T_COUNTERS: FAILSAFE_COUNTERS,
    T_CLEAR_FAULTS: ("faults_still_active",),
    T_RELAY_RESULT: ("state", "cycles", "amplitude_duty_q15", "hysteresis_rpm_q4", "high_steps",
                     "low_steps", "pp_sum_rpm_q4"),
    T_GET_TABLE: ("points", "entry", "rpm_q4") + _GAINS,
    T_TRIAL: ("conn_id",),
}
_MESSAGE_FIELDS = {
    T_NAK: ("command", "error", "field"),
    T_TELEM: ("t_us16", "setpoint_rpm_q4", "rpm_q4", "duty_faults"),
    T_TELEM_EXT: ("t_us16", "setpoint_rpm_q4", "rpm_q4", "duty_faults", "faults",
                  "p_duty_q12", "i_duty_q12", "d_duty_q12"),
    T_BOOT: FW_FIELDS + ("rate_hz", "reset_cause"),
}
# type -> (payload struct format, field names), as the host reads them: the board's formats
# (firmware.protocol, bytes there) as str with their names, in place of the star-imported
# formats-only tables
REQUEST = {t: (fmt.decode(), _REQUEST_FIELDS[t])  # type: ignore[misc]
           for t, fmt in _BOARD_REQUEST.items()}
REPLY = {t: (fmt.decode(), _REPLY_FIELDS[t]) for t, fmt in _BOARD_REPLY.items()}  # type: ignore[misc]
MESSAGE = {t: (fmt.decode(), _MESSAGE_FIELDS[t])  # type: ignore[misc]
           for t, fmt in _BOARD_MESSAGE.items()}

TYPE_NAMES = {
    T_PING: "ping", T_SET_SETPOINT: "set_setpoint", T_SET_GAINS: "set_gains",
    T_GET_GAINS: "get_gains", T_SAVE_GAINS: "save_gains", T_STREAM: "stream", T_STEP: "step",
    T_PRBS: "prbs", T_CHIRP: "chirp", T_RELAY: "relay", T_STOP: "stop", T_ESTOP: "estop",
    T_STATUS: "status", T_CLEAR_FAULTS: "clear_faults", T_REPL: "repl", T_CONFIG: "config",
    T_COUNTERS: "counters", T_TRIAL: "trial", T_KEEP: "keep", T_RELAY_RESULT: "relay_result",
    T_TABLE: "table", T_GET_TABLE: "get_table",
    T_ACK: "ack",
    T_NAK: "nak", T_TELEM: "telemetry", T_TELEM_EXT: "telemetry_ext", T_BOOT: "boot",
}
ERROR_NAMES = {
    E_BAD_CRC: "bad CRC", E_BAD_LENGTH: "bad length", E_UNKNOWN_TYPE: "unknown type",
    E_WRONG_VERSION: "wrong protocol version", E_OUT_OF_RANGE: "value out of range",
    E_BUSY: "busy (a test is running)", E_FAULT_ACTIVE: "a fault is latched",
    E_STORE_FAILED: "flash write failed", E_NOT_RESPONSE: "not a command",
    E_RUNNING: "the motor is running: stop it first",
    E_STALE: "stale connection id (the board stopped, or a trial started, since this command "
             "was made)",
    E_NO_TRIAL: "no trial is running (it ended: see host status)",
    E_GAINS_DIFFER: "the board runs other gains than these",
}
