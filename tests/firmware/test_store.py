"""firmware.store in CPython and MicroPython, on a temp folder: atomic, checked, recoverable."""

import os

from fakeboard import read_file, rmdir_all, tmpdir, write_file
from firmware.protocol import crc16
from firmware.store import (
    CORRUPT,
    FILE_NAME,
    LOADED,
    MISSING,
    RECORD_SIZE,
    TMP_NAME,
    GainStore,
    pack_record,
    unpack_record,
)

_GAINS = (16777, 83886, 1677)


def test_record_layout_is_fixed():
    rec = pack_record(1, -2, 3)
    assert len(rec) == RECORD_SIZE == 19
    assert rec[:5] == b"EBTG\x01"
    assert rec[5:17] == b"\x01\x00\x00\x00\xfe\xff\xff\xff\x03\x00\x00\x00"
    crc = crc16(rec, 0, 17)
    assert rec[17] == crc >> 8 and rec[18] == crc & 0xFF


def test_save_then_load_round_trip():
    root = tmpdir("st")
    try:
        s = GainStore(root)
        assert s.load() == MISSING and s.gains is None
        s.save(*_GAINS)
        assert os.listdir(root) == [FILE_NAME]
        s2 = GainStore(root)
        assert s2.load() == LOADED and s2.gains == _GAINS
        s2.save(1, 2, 3)  # replaces the old record
        assert GainStore(root).load() == LOADED
        assert read_file(root + "/" + FILE_NAME) == pack_record(1, 2, 3)
    finally:
        rmdir_all(root)


def test_every_damaged_record_is_refused():
    rec = pack_record(*_GAINS)
    for i in range(RECORD_SIZE):
        for bit in (0x01, 0x80):
            bad = bytearray(rec)
            bad[i] ^= bit
            assert unpack_record(bytes(bad)) is None, (i, bit)
    for n in range(RECORD_SIZE):
        assert unpack_record(rec[:n]) is None
    assert unpack_record(rec + b"\x00") is None
    assert unpack_record(None) is None


def test_out_of_range_gains_with_a_good_crc_are_refused():
    assert unpack_record(pack_record(-1, 0, 0)) is None
    assert unpack_record(pack_record(0, (32 << 23) + 1, 0)) is None
    assert unpack_record(pack_record(*_GAINS)) == _GAINS


def test_corrupt_or_foreign_file_loads_as_corrupt():
    root = tmpdir("stc")
    try:
        path = root + "/" + FILE_NAME
        for data in (b"", b"{\"kp\": 1}", pack_record(*_GAINS)[:-1], bytes(RECORD_SIZE),
                     pack_record(*_GAINS) + b"junk"):
            write_file(path, data)
            s = GainStore(root)
            assert s.load() == CORRUPT and s.gains is None, data
    finally:
        rmdir_all(root)


def test_power_cut_before_rename_keeps_the_old_record():
    root = tmpdir("stp")
    try:
        GainStore(root).save(*_GAINS)
        new = pack_record(9, 9, 9)
        for n in range(RECORD_SIZE + 1):  # a temporary cut anywhere, complete one included
            write_file(root + "/" + TMP_NAME, new[:n])
            s = GainStore(root)
            assert s.load() == LOADED and s.gains == _GAINS
            assert os.listdir(root) == [FILE_NAME]  # the stale temporary is removed
    finally:
        rmdir_all(root)


def test_power_cut_between_remove_and_rename_finds_the_new_record():
    root = tmpdir("str")
    try:  # FAT: rename cannot replace, so the old file went first; only the new one is left
        write_file(root + "/" + TMP_NAME, pack_record(*_GAINS))
        s = GainStore(root)
        assert s.load() == LOADED and s.gains == _GAINS
        assert os.listdir(root) == [FILE_NAME]
        assert read_file(root + "/" + FILE_NAME) == pack_record(*_GAINS)
    finally:
        rmdir_all(root)


def test_a_save_that_cannot_write_raises_and_leaves_the_old_record():
    root = tmpdir("stf")
    try:
        GainStore(root).save(*_GAINS)
        s = GainStore(root + "/missing-folder")
        try:
            s.save(1, 2, 3)
        except OSError:
            pass
        else:
            raise AssertionError("saved into a folder that does not exist")
        assert GainStore(root).load() == LOADED
    finally:
        rmdir_all(root)


def test_root_forms():
    assert GainStore("/").path == "/" + FILE_NAME
    assert GainStore("").path == FILE_NAME
    assert GainStore("/a/b").tmp_path == "/a/b/" + TMP_NAME


def test_a_table_record_loads_whole_recovers_and_is_refused_when_damaged():
    from firmware.table import pack, unpack

    table = ((1600, 1, 2, 3), (3200, 4, 5, -6))
    rec = pack(table)
    assert len(rec) == 8 + 14 * 2 and rec[:6] == b"EBTG\x02\x02"
    assert unpack(rec) == table
    root = tmpdir("stt")
    try:
        s = GainStore(root)
        s.save(*_GAINS)
        s.write(rec)  # a table over a gain set
        s = GainStore(root)
        assert s.load() == LOADED and s.table == rec and s.gains is None
        os.remove(root + "/" + FILE_NAME)  # FAT: cut between remove and rename
        write_file(root + "/" + TMP_NAME, rec)
        s = GainStore(root)
        assert s.load() == LOADED and s.table == rec and os.listdir(root) == [FILE_NAME]
        for i in range(len(rec)):  # any flipped bit: not a record
            bad = bytearray(rec)
            bad[i] ^= 0x10
            write_file(root + "/" + FILE_NAME, bad)
            s = GainStore(root)
            assert s.load() == CORRUPT and s.table is None and s.gains is None, i
    finally:
        rmdir_all(root)
