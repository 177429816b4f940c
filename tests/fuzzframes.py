"""Fuzz frames for the protocol decoders, and an oracle that says what each one must count as.

`corpus(rng, n)` makes a byte stream of n frames: valid-structured frames (any of the 32 types,
any payload length up to the maximum, random values, mostly version 2, a correct CRC), then
mutated -- bit flips, truncation, two frames run together, junk, lost or doubled delimiters.
`classify(stream)` re-implements the acceptance rules from docs/protocol.md independently of
firmware.protocol (its own COBS, CRC and payload-size tables, nothing imported) and counts
what a correct decoder must count: frames_ok, bad_crc, bad_length, unknown_type,
wrong_version, and the bad frames whose type and seq are readable (the App NAKs those).
"""

from __future__ import annotations

import random

VERSION = 3  # docs/protocol.md: the header's protocol version
MAX_RAW = 64  # a frame, header to CRC
DECODER_BUF = MAX_RAW + 1  # COBS adds one byte; beyond this the frame overflows
KINDS = ("valid", "flip", "truncate", "concat", "junk", "no delimiter", "double delimiter")


# Payload bytes of each type, summed by hand from the field lists of docs/protocol.md, not
# computed from firmware.protocol's struct formats: a wrong format there (the decoder's size
# table is made from them) disagrees with this table instead of passing both sides.
# tests/test_fuzz.py checks that the two agree.
U8, U16, I16, U32, I32 = 1, 2, 2, 4, 4
REQUEST_BYTES = {
    0x01: 0,  # ping
    0x02: I16 + U16,  # set_setpoint: setpoint_rpm_q4, conn_id
    0x03: 3 * I32,  # set_gains: kp_q23, ki_q23, kd_q23
    0x04: 0,  # get_gains
    0x05: 3 * I32,  # save_gains: kp_q23, ki_q23, kd_q23 (the gains running)
    0x06: U8 + U16,  # stream: mode, decimation
    0x07: U8 + I16 + U32 + U16,  # step: target, amplitude, duration_ms, conn_id
    0x08: U8 + I16 + U8 + U16 + U16 + U16,  # prbs: target, amplitude, order, seed, bit_steps,
    # conn_id
    0x09: U8 + I16 + U16 + U16 + U32 + U16,  # chirp: target, amplitude, f0_mhz, f1_mhz,
    # duration_ms, conn_id
    0x0A: U16 + U16 + U16,  # relay: amplitude_duty_q15, hysteresis_rpm_q4, conn_id
    0x0B: 0,  # stop
    0x0C: 0,  # estop
    0x0D: 0,  # status
    0x0E: 0,  # clear_faults
    0x0F: 0,  # repl
    0x15: 0,  # config
    0x16: 0,  # counters
    0x17: 3 * I32 + U32 + U16 + U16 + U8 + U16,  # trial: kp, ki, kd q23, window_ms, band,
    # limit rpm_q4, table, conn_id
    0x18: U8 + U16,  # keep: keep, trial_conn_id (the trial ACK's)
    0x19: 0,  # relay_result
    0x1A: 3 * U8 + I16 + 3 * I32,  # table: run, index, count, rpm_q4, kp, ki, kd q23
    0x1B: U8,  # get_table: index
}
I8 = 1
REPLY_BYTES = {  # the ACK's fields after the command type byte
    0x01: U8 + 3 * U8 + U16 + U8 + U16,  # ping: protocol_version, fw x3, rate_hz, max_frame,
    # conn_id
    0x04: 3 * I32,  # get_gains
    0x0D: U16 + U8 + 3 * U8 + U16 + U32 + 8 * U32 + U8 + I8 + 3 * U8 + U32,  # status: faults,
    # mode, fw x3, rate_hz, uptime_ms, then frames_rx, bad_crc, bad_length, unknown_type,
    # wrong_version, out_of_range, frames_tx, tx_dropped, then hall_state, direction, store,
    # trial, trial_reason, heap_free
    0x0E: U16,  # clear_faults: faults_still_active
    0x15: 3 * U16 + 2 * U8 + U16 + U8 + 4 * U16 + U8 + 3 * U16 + U8 + U32 + U16,  # config:
    # rate_hz, d_filter_hz, slew_rpm_per_s, pole_pairs, hall_n_avg, hall_timeout_ms,
    # duty_max_pct, duty_slew_pct_per_s, setpoint_max_rpm, overspeed_rpm,
    # overspeed_release_rpm, stall_duty_pct, stall_ms, comm_timeout_ms, comm_ramp_rpm_per_s,
    # relay_cycles, relay_timeout_ms, relay_limit_rpm
    0x16: 7 * U16,  # counters: overruns, stalls, overspeed_cuts, hall x4
    0x19: U8 + U8 + U16 + U16 + 3 * U32,  # relay_result: state, cycles, amplitude_duty_q15,
    # hysteresis_rpm_q4, high_steps, low_steps, pp_sum_rpm_q4
    0x1B: 2 * U8 + I16 + 3 * I32,  # get_table: points, entry, rpm_q4, kp, ki, kd q23
    0x17: U16,  # trial: conn_id (the one its keep carries)
}
MESSAGE_BYTES = {  # board -> host, other than ACK
    0x11: 3 * U8,  # nak: command, error, field
    0x12: U16 + I16 + I16 + U16,  # telemetry: 14 bytes on the wire
    0x13: U16 + I16 + I16 + U16 + U16 + 3 * I16,  # telemetry_ext: 22 bytes on the wire
    0x14: 3 * U8 + U16 + U8,  # boot: fw x3, rate_hz, reset_cause
}
T_ACK = 0x10
SIZES = {t: (n, n) for t, n in (REQUEST_BYTES | MESSAGE_BYTES).items()}
SIZES[T_ACK] = (1, 1 + max(REPLY_BYTES.values()))  # the command type, then its reply fields


def crc16(data: bytes) -> int:
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def cobs(raw: bytes) -> bytes:
    out, block = bytearray(), bytearray()
    for b in raw:
        if b:
            block.append(b)
        if not b or len(block) == 254:
            out += bytes((len(block) + 1,)) + block
            block = bytearray()
    return bytes(out + bytes((len(block) + 1,)) + block)


def uncobs(data: bytes) -> bytes | None:
    out, i = bytearray(), 0
    while i < len(data):
        code = data[i]
        if code == 0 or i + code > len(data):
            return None
        out += data[i + 1:i + code]
        i += code
        if code < 0xFF and i < len(data):
            out.append(0)
    return bytes(out)


def raw_frame(rng: random.Random) -> bytes:
    """A raw frame with a correct CRC: a known type at its size (mostly), or anything."""
    ftype = rng.randrange(32)
    if ftype in SIZES and rng.random() < 0.8:
        n = rng.randint(*SIZES[ftype])
    else:
        n = rng.randint(0, MAX_RAW - 4)
    version = VERSION if rng.random() < 0.9 else rng.randrange(8)
    body = bytes((version << 5 | ftype, rng.randrange(256))) + rng.randbytes(n)
    return body + crc16(body).to_bytes(2, "big")


def mutate(rng: random.Random, kind: str) -> bytes:
    """One wire chunk of the given kind, delimiter(s) included."""
    wire = cobs(raw_frame(rng)) + b"\x00"
    if kind == "flip":
        buf = bytearray(wire)
        for _ in range(rng.randint(1, 3)):
            buf[rng.randrange(len(buf))] ^= 1 << rng.randrange(8)
        return bytes(buf) + b"\x00"  # a flipped delimiter must not swallow the next frame
    if kind == "truncate":
        return wire[:rng.randrange(1, len(wire))] + b"\x00"
    if kind == "concat":
        return wire[:-1] + cobs(raw_frame(rng)) + b"\x00"
    if kind == "junk":
        return rng.randbytes(rng.randint(1, 100)) + b"\x00"
    if kind == "no delimiter":
        return wire[:-1] + cobs(raw_frame(rng))[:3] + b"\x00"
    if kind == "double delimiter":
        return wire + b"\x00"
    return wire


def corpus(rng: random.Random, n_frames: int, valid_share: float = 0.4) -> bytes:
    out = bytearray()
    for _ in range(n_frames):
        kind = "valid" if rng.random() < valid_share else rng.choice(KINDS[1:])
        out += mutate(rng, kind)
    return bytes(out)


COUNTERS = ("frames_ok", "bad_crc", "bad_length", "unknown_type", "wrong_version")


def classify_chunk(chunk: bytes) -> tuple[str | None, bool]:
    """(the counter one delimited chunk must bump, or None for idle fill; whether its type
    and seq are readable)."""
    if not chunk:
        return None, False
    raw = uncobs(chunk) if len(chunk) <= DECODER_BUF else None
    if raw is None or len(raw) < 4:
        return "bad_length", False
    ftype, version = raw[0] & 0x1F, raw[0] >> 5
    if crc16(raw[:-2]) != int.from_bytes(raw[-2:], "big"):
        return "bad_crc", True
    if version != VERSION:
        return "wrong_version", True
    if ftype not in SIZES:
        return "unknown_type", True
    lo, hi = SIZES[ftype]
    return ("frames_ok" if lo <= len(raw) - 4 <= hi else "bad_length"), True


def classify(stream: bytes) -> dict[str, int]:
    """The counts a correct decoder ends with after `stream` (which ends with a delimiter)."""
    counts = dict.fromkeys(COUNTERS + ("nakable", "accepted"), 0)
    for chunk in stream.split(b"\x00")[:-1]:
        counter, readable = classify_chunk(chunk)
        if counter is not None:
            counts[counter] += 1
            counts["nakable"] += counter != "frames_ok" and readable
        if counter == "frames_ok":
            raw = uncobs(chunk)
            counts["accepted"] = (counts["accepted"] + ((raw[0] & 0x1F) << 24) + (raw[1] << 16)
                                  + crc16(raw[2:-2])) & 0x3FFFFFFF
    return counts


def accepted_frames(stream: bytes) -> list[tuple[int, int, bytes]]:
    """(type, seq, payload) of every frame a correct decoder accepts, in order."""
    out = []
    for chunk in stream.split(b"\x00")[:-1]:
        if classify_chunk(chunk)[0] == "frames_ok":
            raw = uncobs(chunk)
            out.append((raw[0] & 0x1F, raw[1], raw[2:-2]))
    return out
