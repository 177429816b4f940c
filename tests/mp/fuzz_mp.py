"""Feed a fuzz corpus to the firmware's parser in MicroPython (or CPython): run as a script.

    micropython tests/mp/fuzz_mp.py decoder CORPUS      # firmware.protocol.Decoder alone
    micropython tests/mp/fuzz_mp.py app CORPUS FOLDER   # firmware.app.App: decode, dispatch,
                                                        # reply (FOLDER: its flash, empty)

Prints one line of `key=value` pairs: the decoder's counters, a checksum of the frames it
accepted (`accepted`), and the replies (ACK, NAK) the App wrote; tests/test_fuzz.py compares
them with tests/fuzzframes.py's oracle.
Uncaught exceptions end the run with a traceback, which the caller reports.
"""

import os
import sys

from firmware import protocol_host as p

_CHUNK = 4096
COUNTERS = ("frames_ok", "bad_crc", "bad_length", "unknown_type", "wrong_version")


class Board:
    """Serial bytes from the corpus; replies counted by a second decoder."""

    def __init__(self, path, root):
        self.src = open(path, "rb")
        self.fs_root = root
        self.acks = 0
        self.naks = 0
        self.other = 0
        self.out = p.Decoder(self._reply, None)
        self.eof = False

    def _reply(self, ftype, seq, payload):
        if ftype == p.T_ACK:
            self.acks += 1
        elif ftype == p.T_NAK:
            self.naks += 1
        else:
            self.other += 1

    def set_duty_u16(self, duty):
        pass

    def brake_pressed(self):
        return 0

    def read_serial(self, buf):
        data = self.src.read(len(buf))
        if not data:
            self.eof = True
            return 0
        buf[0:len(data)] = data
        return len(data)

    def write_serial(self, data):
        self.out.feed(data)


class Checksum:
    """What the decoder accepted, as one number (tests/fuzzframes.py computes the same)."""

    def __init__(self):
        self.value = 0

    def add(self, ftype, seq, payload):
        crc = p.crc16(payload, 0, len(payload))
        self.value = (self.value + (ftype << 24) + (seq << 16) + crc) & 0x3FFFFFFF


def run_decoder(path):
    acc = Checksum()
    dec = p.Decoder(acc.add, None)
    with open(path, "rb") as f:
        while True:
            data = f.read(_CHUNK)
            if not data:
                break
            dec.feed(data)
    return dec, None, acc.value


def run_app(path, root):
    from firmware.app import App

    board = Board(path, root)
    app = App(board)
    acc = Checksum()
    on_frame = app.decoder.on_frame

    def counted(ftype, seq, payload):
        acc.add(ftype, seq, payload)
        on_frame(ftype, seq, payload)

    app.decoder.on_frame = counted
    now_us = 0
    idle = 0
    while idle < 3:  # a few periods after the end: the last mailbox command gets its reply
        app.control_step(now_us)
        app.service(now_us)
        now_us = (now_us + app.period_us) & 0x3FFFFFFF
        idle = idle + 1 if board.eof else 0
    for name in ("gains.bin", "gains.tmp"):
        try:
            os.remove(root + "/" + name)
        except OSError:
            pass
    return app.decoder, board, acc.value


def main():
    mode, path = sys.argv[1], sys.argv[2]
    dec, board, accepted = run_decoder(path) if mode == "decoder" else run_app(path, sys.argv[3])
    fields = [f"{name}={getattr(dec, name)}" for name in COUNTERS]
    fields.append(f"accepted={accepted}")
    if board is not None:
        fields += [f"acks={board.acks}", f"naks={board.naks}"]
    print(" ".join(fields))


main()
