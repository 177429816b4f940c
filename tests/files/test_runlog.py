"""The run log: the reader reads back what the writer wrote; a malformation is one HostError."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from host.errors import HostError
from host.files import runlog
from host.files.runlog import EXTENDED_COLUMNS, RunLogWriter, read_run

META = {"firmware_version": "0.1.0", "rate_hz": 200, "port": "/dev/ttyACM0", "baud": 115200}


def _write(path, rows=3, columns=EXTENDED_COLUMNS):
    with RunLogWriter(path, META, columns) as log:
        for i in range(rows):
            values = {"t_s": i * 0.005, "seq": i, "setpoint_rpm": 100.0, "rpm": 99.5 + i,
                      "duty": 0.25, "p_duty": 0.1, "i_duty": 0.15, "d_duty": -0.001,
                      "faults": 0, "lost_before": 2 if i == 1 else 0}
            log.write_row([values[c] for c in columns])
        log.note("stop_reason", "completed")
    return path


def test_round_trip(tmp_path):
    run = read_run(_write(tmp_path / "run.csv"))
    assert len(run) == 3
    assert run.meta["rate_hz"] == "200" and run.meta["stop_reason"] == "completed"
    np.testing.assert_allclose(run.t_s, [0.0, 0.005, 0.010])
    np.testing.assert_allclose(run["rpm"], [99.5, 100.5, 101.5])
    assert run.lost_before.dtype == np.int64 and run.lost_frames == 2


def test_a_plain_csv_reader_skipping_comments_reads_it(tmp_path):
    lines = _write(tmp_path / "run.csv").read_text().splitlines()
    rows = list(csv.DictReader(line for line in lines if not line.startswith("#")))
    assert [int(r["seq"]) for r in rows] == [0, 1, 2]


def test_missing_final_newline_is_tolerated(tmp_path):
    path = tmp_path / "run.csv"
    text = _write(path).read_text().replace("# stop_reason: completed\n", "")
    path.write_text(text.rstrip("\n"))
    assert len(read_run(path)) == 3


def _corrupt(tmp_path, edit):
    path = _write(tmp_path / "run.csv")
    text = path.read_text().replace("# stop_reason: completed\n", "")
    path.write_bytes(edit(text).encode("latin-1") if isinstance(edit(text), str) else edit(text))
    return path


@pytest.mark.parametrize("edit, reason", [
    (lambda t: "", "empty file"),
    (lambda t: t[: t.rindex(",")], "truncated last line"),
    (lambda t: t.replace("format_version: 1", "format_version: 2"), "format_version 2"),
    (lambda t: t.replace("99.5000", "abc"), "rpm is not a number"),
    (lambda t: t.replace("99.5000", "nan"), "rpm is nan"),
    (lambda t: t.replace("100.5000", "inf"), "not a finite number"),
    (lambda t: t.replace("0.250000", "0.25\0\0", 1), "binary data"),
    (lambda t: t.replace("0.250000", "0.25\xff", 1), "non-ASCII"),
    (lambda t: t.split("\n", 1)[1], "not an ebike-tune run log"),
    (lambda t: t[: t.index("t_s,")], "no column header"),
    (lambda t: t[: t.index("\n0.000000")] + "\n", "no data rows"),
    (lambda t: t.replace("t_s,seq", "t_s,sequence"), "unknown column 'sequence'"),
    (lambda t: t.replace(",rpm,", ",p_duty,"), "column appears twice"),
    (lambda t: t.replace("0.010000", "0.001000"), "t_s does not increase"),
    (lambda t: t.replace("\n0.005000,1,", "\n0.005000,1,7,"), "wrong number of fields"),
])
def test_malformed_files_raise_one_line(tmp_path, edit, reason):
    path = _corrupt(tmp_path, edit)
    with pytest.raises(HostError) as info:
        read_run(path)
    assert reason in str(info.value) and "\n" not in str(info.value)


def test_missing_file_is_a_host_error(tmp_path):
    with pytest.raises(HostError, match="cannot read run log"):
        read_run(tmp_path / "nope.csv")


def test_each_row_is_flushed_whole(tmp_path):
    path = tmp_path / "run.csv"
    log = RunLogWriter(path, META)
    log.write_row([0.0, 1, 0.0, 0.0, 0.0, 0, 0])
    assert read_run(path).seq.tolist() == [1]  # visible before close
    log.close()


def test_writer_refuses_bad_metadata_and_columns(tmp_path):
    with pytest.raises(ValueError):
        RunLogWriter(tmp_path / "a.csv", {"bad key": 1})
    with pytest.raises(ValueError):
        RunLogWriter(tmp_path / "b.csv", META, ("t_s", "rpm"))


def _row_edit(column: str, text: str, row: int = 1):
    """Put ``text`` in ``column`` of data row ``row`` (0-based)."""
    def edit(t: str) -> str:
        lines = t.split("\n")
        header = next(i for i, ln in enumerate(lines) if ln.startswith("t_s,"))
        fields = lines[header + 1 + row].split(",")
        fields[EXTENDED_COLUMNS.index(column)] = text
        lines[header + 1 + row] = ",".join(fields)
        return "\n".join(lines)
    return edit


@pytest.mark.parametrize("column, text, row", [
    ("rpm", "1e308", 1),  # made `host identify` spin in LAPACK for minutes
    ("rpm", "2048.1", 2),  # beyond the wire's int16 rpm_q4
    ("setpoint_rpm", "-1e6", 0),
    ("duty", "7", 1),
    ("duty", "-0.5", 0),
    ("p_duty", "1e10", 1),  # beyond the wire's int16 p_duty_q12
    ("d_duty", "-9", 2),
    ("t_s", "1e300", 2),
    ("t_s", "-1.0", 0),
    ("seq", "-1", 1),
    ("faults", "65536", 1),
    ("faults", "-1", 1),
    ("lost_before", "-1", 1),
    ("lost_before", "9" * 30, 1),  # beyond int64: numpy raised OverflowError
])
def test_absurd_values_name_file_line_and_column(tmp_path, column, text, row):
    path = _corrupt(tmp_path, _row_edit(column, text, row))
    with pytest.raises(HostError) as info:
        read_run(path)
    message = str(info.value)
    header = path.read_text().split("\n").index(",".join(EXTENDED_COLUMNS)) + 1
    assert message.startswith(f"{path}: line {header + 1 + row}: {column} {text[:20]} is "
                              "outside ")
    assert "\n" not in message


def test_the_wires_extremes_are_accepted(tmp_path):
    edits = [_row_edit("rpm", "-2048.0000", 0), _row_edit("setpoint_rpm", "2047.9375", 1),
             _row_edit("duty", "1.000000", 2), _row_edit("p_duty", "-8.000000", 0),
             _row_edit("seq", "2147483647", 2), _row_edit("faults", "65535", 1)]

    def edit(t: str) -> str:
        for e in edits:
            t = e(t)
        return t
    run = read_run(_corrupt(tmp_path, edit))
    assert run.rpm[0] == -2048.0 and run.duty[2] == 1.0 and run.faults[1] == 0xFFFF


@pytest.mark.parametrize("rate", ["0", "-200", "1e308", "abc", "200.5", "20000"])
def test_absurd_rate_hz_is_refused(tmp_path, rate):
    path = _corrupt(tmp_path, lambda t: t.replace("# rate_hz: 200", f"# rate_hz: {rate}"))
    with pytest.raises(HostError, match=rf"{path}: rate_hz {rate} is not an integer in 50\.\.1000"):
        read_run(path)


# -- special files: regular files only, and at most MAX_BYTES -------------------------------


def _special(tmp_path, kind: str):
    import os

    path = tmp_path / "run.csv"
    if kind == "symlink to /dev/zero":  # read without bound: MemoryError
        path.symlink_to("/dev/zero")
    elif kind == "FIFO":  # no writer: open() blocked for ever
        os.mkfifo(path)
    elif kind == "folder":
        path.mkdir()
    elif kind == "too large":  # sparse: no disk used
        _write(path)
        with open(path, "r+b") as f:
            f.truncate(runlog.MAX_BYTES + 1)
    return path


@pytest.mark.parametrize("kind, reason", [
    ("symlink to /dev/zero", "is a character device, not a regular file"),
    ("FIFO", "is a FIFO (named pipe), not a regular file"),
    ("folder", "is a folder, not a regular file"),
    ("too large", "larger than 128 MiB"),
])
def test_special_files_are_refused_at_once(tmp_path, kind, reason):
    path = _special(tmp_path, kind)
    with pytest.raises(HostError) as info:
        read_run(path)
    assert str(info.value).startswith(f"cannot read run log {path}: {reason}")
