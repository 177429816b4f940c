"""Gains persistence: one record in `gains.bin` under the board's fs_root, a gain set or a table.

    offset  size  field
    0       4     magic b"EBTG"
    4       1     record version: 1 a gain set (below), 2 a gain table (firmware/table.py)
    5       12    kp_q23, ki_q23, kd_q23: int32 little-endian
    17      2     CRC-16/CCITT-FALSE (firmware.protocol.crc16) of bytes 0..16, big-endian

Every version has the magic, the version byte and the CRC of all bytes before it (`seal`);
`load` keeps a valid version-2 record whole in ``table`` for firmware/table.py to read.

A save writes `gains.tmp`, flushes and closes it, reads it back, then renames
it over `gains.bin` (atomic on littlefs and POSIX).  Where rename cannot
replace a file (FAT), the old file is removed first; `load` then finds only the
new `gains.tmp` and completes the rename, so a power cut at any point leaves
the old or the new record, never a mixture.  Main loop only (allocates).
"""

import os
import struct

from firmware.fixedpoint import const
from firmware.protocol import RANGES, T_SET_GAINS, crc16

FILE_NAME = "gains.bin"
TMP_NAME = "gains.tmp"
_MAGIC = b"EBTG"
_VERSION = const(1)
_V_TABLE = const(2)
_FMT = "<4sBiii"
RECORD_SIZE = const(19)
_MAX_SIZE = const(120)  # a table of 8 points

# load() results
LOADED = const(0)
MISSING = const(1)
CORRUPT = const(2)
REFUSED = const(3)  # a valid record that the Pid refuses at this rate and filter (service.py)


def _join(root, name):
    if not root:
        return name
    return root + name if root.endswith("/") else root + "/" + name


def seal(version, body):
    """A record: the magic, ``version``, ``body`` and the CRC of them."""
    data = _MAGIC + bytes((version,)) + body
    crc = crc16(data, 0, len(data))
    return data + bytes((crc >> 8, crc & 0xFF))


def pack_record(kp_q23, ki_q23, kd_q23):
    return seal(_VERSION, struct.pack(b"<iii", kp_q23, ki_q23, kd_q23))


def _sealed(data, version):
    """Whether ``data`` is a whole record of ``version`` (magic, CRC)."""
    n = len(data) if data is not None else 0
    return (n > 6 and data[4] == version and data[:4] == _MAGIC
            and crc16(data, 0, n - 2) == (data[n - 2] << 8) | data[n - 1])


def unpack_record(data):
    """The record -> (kp_q23, ki_q23, kd_q23), or None if it is not a valid record."""
    if data is None or len(data) != RECORD_SIZE or not _sealed(data, _VERSION):
        return None
    magic, version, kp, ki, kd = struct.unpack(_FMT, data[: RECORD_SIZE - 2])
    if magic != _MAGIC or version != _VERSION:
        return None
    gains = (kp, ki, kd)
    ranges = RANGES[T_SET_GAINS]
    for i in range(3):
        if not ranges[i][0] <= gains[i] <= ranges[i][1]:
            return None
    return gains


def _read(path):
    try:
        with open(path, "rb") as f:
            return f.read(_MAX_SIZE + 1)  # one byte more: a longer file is not a record
    except OSError:
        return None


def _remove(path):
    try:
        os.remove(path)
    except OSError:
        pass


def _sync(f):
    f.flush()
    if hasattr(os, "fsync") and hasattr(f, "fileno"):  # CPython; MicroPython's close commits
        os.fsync(f.fileno())


class GainStore:
    """The gain record under `root`; `load()` at boot, `save(...)` (or `write` of a table's
    record) while the motor is stopped.  After `load`, ``gains`` holds a gain set's record, or
    ``table`` a table's (whole), or neither."""

    def __init__(self, root):
        self.path = _join(root, FILE_NAME)
        self.tmp_path = _join(root, TMP_NAME)
        self.gains = None
        self.table = None
        self.saves = 0

    def load(self):
        """LOADED (self.gains or self.table), MISSING or CORRUPT (both None)."""
        data = _read(self.path)
        if self._take(data):
            _remove(self.tmp_path)  # a save cut before its rename: the old record stands
            return LOADED
        if self._take(_read(self.tmp_path)):  # a save was cut between remove and rename:
            try:  # finish it
                self._replace()
            except OSError:
                pass  # the record is good; the next save replaces the file again
            return LOADED
        return MISSING if data is None else CORRUPT

    def _take(self, rec):
        self.gains = unpack_record(rec)
        self.table = rec if _sealed(rec, _V_TABLE) else None
        return self.gains is not None or self.table is not None

    def save(self, kp_q23, ki_q23, kd_q23):
        """Write the record atomically; OSError if the file system fails or reads back wrong."""
        self.write(pack_record(kp_q23, ki_q23, kd_q23))
        self.gains = (kp_q23, ki_q23, kd_q23)

    def write(self, record):
        """Write any sealed record atomically (as `save`)."""
        with open(self.tmp_path, "wb") as f:
            f.write(record)
            _sync(f)
        if _read(self.tmp_path) != record:
            _remove(self.tmp_path)
            raise OSError(5)  # EIO: the flash did not keep what was written
        self._replace()
        self.saves += 1

    def _replace(self):
        try:
            os.rename(self.tmp_path, self.path)
        except OSError:  # FAT cannot rename over a file: remove first (load() recovers)
            os.remove(self.path)
            os.rename(self.tmp_path, self.path)
