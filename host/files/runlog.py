"""The CSV run log: the one definition of its format, a row-at-a-time writer and a strict reader.

::

    # ebike-tune run log
    # format_version: 1
    # firmware_version: 0.1.0
    # rate_hz: 200
    t_s,seq,setpoint_rpm,rpm,duty,faults,lost_before
    0.000000,17,0.0000,0.0000,0.000000,0,0
    # stop_reason: completed          (trailing `# key: value` lines are metadata too)

Every line is written whole by one ``write`` and flushed, so a crash or a pulled cable leaves the
rows so far intact.  An earlier log of the same name is kept aside (``.NAME.XXXX.old``) until
the capture ends, and put back if the command fails (a board that refuses the test).  A CSV
reader skips the metadata with ``comment='#'``.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from firmware.fixedpoint import RATE_MAX_HZ, RATE_MIN_HZ, RPM_ONE
from host.errors import HostError
from host.files.atomic import refuse_special, write_error
from host.files.readfile import MiB, read_bytes

MAGIC = "# ebike-tune run log"
FORMAT_VERSION = 1

# column -> (format, numpy dtype); the order is the file's column order
COLUMN_FORMATS = {
    "t_s": ("{:.6f}", np.float64),
    "seq": ("{:d}", np.int64),
    "setpoint_rpm": ("{:.4f}", np.float64),
    "rpm": ("{:.4f}", np.float64),
    "duty": ("{:.6f}", np.float64),
    "p_duty": ("{:.6f}", np.float64),
    "i_duty": ("{:.6f}", np.float64),
    "d_duty": ("{:.6f}", np.float64),
    "faults": ("{:d}", np.int64),
    "lost_before": ("{:d}", np.int64),
}
# column -> (lowest, highest) value a reader accepts: what the wire can carry (the int16
# rpm_q4 and p/i/d_duty_q12 fields of firmware.protocol's telemetry, its 16 fault bits), a
# duty fraction, t_s since the first frame within T_S_MAX, counters that fit an int32 (a log
# from elsewhere may number its rows itself).  A finite but absurd number (an rpm of 1e308)
# would otherwise reach the fit's linear algebra.
T_S_MAX = 1e6  # s, 11.6 days
_RPM = 0x8000 / RPM_ONE
_PID_DUTY = 0x8000 / (1 << 12)
_COUNT_MAX = (1 << 31) - 1
LIMITS = {
    "t_s": (0.0, T_S_MAX),
    "seq": (0, _COUNT_MAX),
    "setpoint_rpm": (-_RPM, _RPM),
    "rpm": (-_RPM, _RPM),
    "duty": (0.0, 1.0),
    "p_duty": (-_PID_DUTY, _PID_DUTY),
    "i_duty": (-_PID_DUTY, _PID_DUTY),
    "d_duty": (-_PID_DUTY, _PID_DUTY),
    "faults": (0, 0xFFFF),
    "lost_before": (0, _COUNT_MAX),
}
MAX_BYTES = 128 * MiB  # hours of extended telemetry at 200 Hz
REQUIRED = ("t_s", "setpoint_rpm", "rpm", "duty")
BASIC_COLUMNS = ("t_s", "seq", "setpoint_rpm", "rpm", "duty", "faults", "lost_before")
EXTENDED_COLUMNS = tuple(COLUMN_FORMATS)


@dataclass
class RunLog:
    """A parsed run log: one numpy array per column, metadata values as strings."""

    meta: dict[str, str]
    columns: dict[str, np.ndarray] = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __getattr__(self, name: str) -> np.ndarray:
        columns = self.__dict__.get("columns", {})
        if name in columns:
            return columns[name]
        raise AttributeError(name)

    def __len__(self) -> int:
        return len(self.columns["t_s"])

    @property
    def lost_frames(self) -> int:
        lost = self.columns.get("lost_before")
        return int(lost.sum()) if lost is not None else 0


class RunLogWriter:
    """Write a run log row by row; each row is one flushed ``write`` of a complete line."""

    def __init__(self, path: str | os.PathLike[str], meta: Mapping[str, object],
                 columns: Sequence[str] = BASIC_COLUMNS):
        unknown = [c for c in columns if c not in COLUMN_FORMATS]
        missing = [c for c in REQUIRED if c not in columns]
        if unknown or missing:
            raise ValueError(f"run log columns: unknown {unknown}, missing {missing}")
        self.columns = tuple(columns)
        self._template = ",".join(COLUMN_FORMATS[c][0] for c in self.columns) + "\n"
        self.rows = 0
        self.path = os.fspath(path)
        self._backup = None
        refuse_special(self.path)
        try:
            if os.path.exists(self.path):  # kept aside until this log is complete (close)
                fd, self._backup = tempfile.mkstemp(
                    dir=os.path.dirname(self.path) or ".", suffix=".old",
                    prefix=f".{os.path.basename(self.path)}.")
                os.close(fd)
                os.replace(self.path, self._backup)
            self._file = open(self.path, "w", encoding="ascii", newline="")
        except OSError as exc:
            self._restore()
            raise HostError(f"cannot write run log {path}: {exc.strerror}") from exc
        lines = [MAGIC, f"# format_version: {FORMAT_VERSION}"]
        try:
            lines += [_meta_line(k, v) for k, v in meta.items()]
            self._write("\n".join(lines) + "\n" + ",".join(self.columns) + "\n")
        except BaseException:
            self.close(keep=False)
            raise

    def write_row(self, values: Sequence[float | int]) -> None:
        """One row, values in column order."""
        self._write(self._template.format(*values))
        self.rows += 1

    def note(self, key: str, value: object) -> None:
        """A trailing metadata line (e.g. why the capture stopped)."""
        self._write(_meta_line(key, value) + "\n")

    def close(self, keep: bool = True) -> None:
        """Keep the log (drop what `path` held before), or drop it and put that back."""
        if self._file.closed:
            return
        try:
            self._file.close()
        except OSError as exc:  # what a failed write left buffered
            if keep:
                raise write_error(self.path, exc, "run log") from exc
        if keep:
            if self._backup is not None:
                os.unlink(self._backup)
        else:
            os.unlink(self.path)
            self._restore()

    def _restore(self) -> None:
        if self._backup is not None:
            os.replace(self._backup, self.path)
            self._backup = None

    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(self, exc_type, *exc: object) -> None:
        # A capture that ended (completed, port lost, board reset, Ctrl-C) is kept, partial or
        # not; one that raised (the board refused the test) leaves what was there before.
        self.close(keep=exc_type is None)

    def _write(self, text: str) -> None:
        try:
            self._file.write(text)
            self._file.flush()
        except OSError as exc:  # a full disk: __exit__ drops the partial log
            raise write_error(self.path, exc, "run log") from exc


def _meta_line(key: str, value: object) -> str:
    text = str(value)
    if not key.isidentifier() or "\n" in text or "\r" in text:
        raise ValueError(f"run log metadata {key!r}: key must be an identifier, value one line")
    return f"# {key}: {text}"


def read_run(path: str | os.PathLike[str]) -> RunLog:
    """Parse a run log; any malformation raises HostError with a one-line reason."""
    text = _read_text(path)
    lines = text.split("\n")
    if lines[-1] == "":
        lines.pop()  # the final newline; its absence is tolerated
    if not lines or lines[0].rstrip("\r") != MAGIC:
        raise HostError(f"{path}: not an ebike-tune run log (first line is not '{MAGIC}')")
    meta: dict[str, str] = {}
    header: list[str] | None = None
    rows: list[list[str]] = []
    row_lines: list[int] = []
    for number, raw in enumerate(lines, start=1):
        line = raw.rstrip("\r")
        if line.startswith("#"):
            _parse_meta(path, number, line, meta)
        elif header is None:
            header = _parse_header(path, number, line, meta)
        else:
            rows.append(_split_row(path, number, line, len(header), number == len(lines)))
            row_lines.append(number)
    if header is None:
        raise HostError(f"{path}: no column header line")
    if not rows:
        raise HostError(f"{path}: no data rows")
    _check_rate(path, meta)
    return RunLog(meta=meta, columns=_to_arrays(path, header, rows, row_lines))


def _read_text(path: str | os.PathLike[str]) -> str:
    data = read_bytes(path, "run log", MAX_BYTES)
    if not data:
        raise HostError(f"{path}: empty file")
    if b"\0" in data:
        raise HostError(f"{path}: binary data, not a CSV run log")
    try:
        return data.decode("ascii")
    except UnicodeDecodeError as exc:
        raise HostError(f"{path}: non-ASCII byte at offset {exc.start}, not a run log") from exc


def _parse_meta(path: object, number: int, line: str, meta: dict[str, str]) -> None:
    if number == 1:
        return
    key, sep, value = line[1:].strip().partition(":")
    if not sep:
        return  # a free comment
    meta[key.strip()] = value.strip()


def _parse_header(path: object, number: int, line: str, meta: dict[str, str]) -> list[str]:
    version = meta.get("format_version")
    if version is None:
        raise HostError(f"{path}: no format_version before the header (line {number})")
    if version != str(FORMAT_VERSION):
        raise HostError(f"{path}: run log format_version {version}, this host reads "
                        f"{FORMAT_VERSION}")
    header = line.split(",")
    unknown = [c for c in header if c not in COLUMN_FORMATS]
    if unknown:
        raise HostError(f"{path}: line {number}: unknown column {unknown[0]!r}")
    if len(set(header)) != len(header):
        raise HostError(f"{path}: line {number}: a column appears twice")
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise HostError(f"{path}: line {number}: missing column {missing[0]!r}")
    return header


def _split_row(path: object, number: int, line: str, n_columns: int, last: bool) -> list[str]:
    fields = line.split(",")
    if len(fields) != n_columns:
        where = "truncated last line" if last else "wrong number of fields"
        raise HostError(f"{path}: line {number}: {where} ({len(fields)} of {n_columns})")
    return fields


def _to_arrays(path: object, header: list[str], rows: list[list[str]],
               row_lines: list[int]) -> dict[str, np.ndarray]:
    columns = {}
    for index, name in enumerate(header):
        dtype = COLUMN_FORMATS[name][1]
        convert = int if dtype is np.int64 else float
        values = []
        for number, row in zip(row_lines, rows, strict=True):
            values.append(_number(path, name, row[index], number, convert))
        columns[name] = np.array(values, dtype=dtype)
    t_s = columns["t_s"]
    if len(t_s) > 1 and np.any(np.diff(t_s) <= 0):
        bad = int(np.argmax(np.diff(t_s) <= 0)) + 1
        raise HostError(f"{path}: line {row_lines[bad]}: t_s does not increase")
    return columns


def _number(path: object, name: str, text: str, number: int, convert: type) -> float | int:
    try:
        value = convert(text)
    except ValueError:
        raise HostError(f"{path}: line {number}: {name} is not a number: {text[:20]!r}") from None
    if convert is float and not math.isfinite(value):
        raise HostError(f"{path}: line {number}: {name} is {text.strip()}, not a finite number")
    low, high = LIMITS[name]
    if not low <= value <= high:
        raise HostError(f"{path}: line {number}: {name} {text.strip()[:20]} is outside "
                        f"{low:g}..{high:g}")
    return value


def _check_rate(path: object, meta: dict[str, str]) -> None:
    """rate_hz, where recorded, is a control rate the firmware runs."""
    text = meta.get("rate_hz")
    if text is None:
        return
    try:
        rate = int(text)
    except ValueError:
        rate = None
    if rate is None or not RATE_MIN_HZ <= rate <= RATE_MAX_HZ:
        raise HostError(f"{path}: rate_hz {text[:20]} is not an integer in "
                        f"{RATE_MIN_HZ}..{RATE_MAX_HZ}")
