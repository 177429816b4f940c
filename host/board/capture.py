"""The capture engine: telemetry frames in, CSV rows out, every loss counted.

`host capture` is this engine alone; `host step`, `host excite` and `host autotune` run it with
a command sent once the stream is on (``on_start``) and a ``watch`` that sees every row and may
end the capture (a step's horizon, a relay test's stationary cycles, an abort rule).
"""

from __future__ import annotations

import datetime
import queue
import sys
import time
from collections.abc import Callable, Mapping
from datetime import timezone

import click

from firmware import protocol_host as protocol
from firmware.fixedpoint_host import q23_to_gain
from host.board import link as linkmod
from host.board import table, telemetry
from host.errors import DataLost, HostError
from host.files.runlog import BASIC_COLUMNS, EXTENDED_COLUMNS, RunLogWriter

PROGRESS_PERIOD_S = 0.5
WAIT_QUIET_S = 2.0  # a wait shorter than this shows no progress line
WIDTH = 79
SILENCE_MIN_S = 1.0  # no telemetry for this long (or 50 frame periods) ends the capture
INTERRUPTED = "interrupted (Ctrl-C)"
COMPLETED = "completed"

# A watch sees each row as it is recorded; a string it returns ends the capture (stop_reason).
Watch = Callable[[telemetry.Row], "str | None"]


class Capture:
    """One capture: telemetry frames in, rows out, counting what was lost and why it stopped.

    ``log`` None records nothing (a watch alone: waiting for a motor to settle).
    """

    def __init__(self, link: linkmod.Link, log: RunLogWriter | None, period_us: float,
                 ext: bool, watch: Watch | None = None):
        self.link = link
        self.log = log
        self.ext = ext
        self.watch = watch
        self.tracker = telemetry.Tracker(period_us)
        self.silence_s = max(SILENCE_MIN_S, 50 * period_us / 1e6)
        self.stop_reason = COMPLETED
        self.data_lost: str | None = None  # set when the capture ended by losing data
        self.t0 = time.monotonic()

    def run(self, seconds: float | None, progress) -> None:
        last_progress = 0.0
        last_frame = time.monotonic()
        while seconds is None or time.monotonic() - self.t0 < seconds:
            try:
                frame = self.link.telemetry.get(timeout=0.1)
            except queue.Empty:
                frame = None
            now = time.monotonic()
            if frame is not None:
                last_frame = now
                if not self._take(frame):
                    return
            elif now - last_frame > self.silence_s:
                self._end(f"no telemetry for {now - last_frame:.1f} s (board reset or stopped?)")
                return
            if now - last_progress >= PROGRESS_PERIOD_S:
                progress(self)
                last_progress = now

    def _take(self, frame: linkmod.Frame) -> bool:
        """Write one frame's row; False once the stream has ended."""
        if frame.ftype == linkmod.T_PORT_GONE:
            self._end(frame.payload.decode())
            return False
        if frame.ftype == protocol.T_BOOT:
            if frame.at_open:  # the board started up as the port opened: nothing was lost
                return True
            self._end("the board reset (boot message received)")
            return False
        if self.ext and frame.ftype == protocol.T_TELEM:
            return True  # sent before the stream went extended (a wait streams basic frames)
        t16, sp, rpm, duty, faults, pid = telemetry.decode(frame.ftype, frame.payload)
        try:
            t_s, lost = self.tracker.update(frame.seq, t16, frame.rx_s)
        except telemetry.Discontinuity as exc:
            self._end(str(exc))
            return False
        row = telemetry.Row(t_s, frame.seq, sp, rpm, duty, *pid, faults, lost)
        if self.log is not None:
            self.log.write_row(row if self.ext else row[:5] + row[8:])
        if self.watch is not None:
            reason = self.watch(row)
            if reason is not None:
                self.stop_reason = reason
                return False
        return True

    def _end(self, reason: str) -> None:
        self.stop_reason = reason
        self.data_lost = reason

    def summary(self, path: str) -> dict:
        elapsed = time.monotonic() - self.t0
        frames = self.tracker.frames
        return {"output": path, "frames": frames, "lost": self.tracker.lost,
                "damaged": self.link.decoder.bad_frames(), "duration_s": round(elapsed, 3),
                "frame_rate_hz": round(frames / elapsed, 1) if elapsed > 0 else 0.0,
                "stop_reason": self.stop_reason}


def board_meta(lnk: linkmod.Link, info: linkmod.BoardInfo, decimation: int, ext: bool) -> dict:
    """The run log's header: the board, its gains and the stream's settings."""
    kp, ki, kd = linkmod.gains(lnk)
    gain_table = table.meta(table.read(lnk))  # under a table, the gains are its entry's now
    return {"firmware_version": info.firmware_version, "protocol_version": info.protocol_version,
            "rate_hz": info.rate_hz, "decimation": decimation,
            "frame_rate_hz": info.rate_hz / decimation,
            "telemetry": "extended" if ext else "basic",
            "kp_q23": kp, "ki_q23": ki, "kd_q23": kd,
            "kp": q23_to_gain(kp), "ki": q23_to_gain(ki), "kd": q23_to_gain(kd),
            **({} if gain_table is None else {"gain_table": gain_table}),
            "start_time": datetime.datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "port": lnk.port, "baud": lnk.baud}


def record(lnk: linkmod.Link, info: linkmod.BoardInfo, output: str, seconds: float | None,
           decimation: int = 1, extended: bool = False,
           extra_meta: Mapping[str, object] | None = None,
           on_start: Callable[[], None] | None = None,
           watch: Watch | None = None,
           expected_s: float | None = None) -> tuple[dict, int]:
    """Capture into ``output``: (summary, exit status of an interruption, 0 if none).

    The stream is turned on, ``on_start`` called, rows recorded until ``seconds`` (wall clock)
    pass, ``watch`` ends it, data is lost or Ctrl-C; then the stream is turned off.  The
    summary is also written as trailing metadata.  On a terminal a progress line shows the
    time recorded, of ``expected_s`` (or ``seconds``) with the time left when one is known.
    """
    meta = board_meta(lnk, info, decimation, extended)
    meta.update(extra_meta or {})
    columns = EXTENDED_COLUMNS if extended else BASIC_COLUMNS
    with RunLogWriter(output, meta, columns) as log:
        cap = Capture(lnk, log, decimation * 1e6 / info.rate_hz, extended, watch)
        # Ctrl-C ends an open-ended capture normally, any other one early
        code = _record(lnk, cap, seconds, decimation, extended, on_start,
                       130 if seconds is not None or watch is not None else 0,
                       expected_s if expected_s is not None else seconds)
        summary = cap.summary(output)
        for key in ("stop_reason", "frames", "lost", "damaged"):
            log.note(key, summary[key])
    return summary, code


def follow(lnk: linkmod.Link, info: linkmod.BoardInfo, watch: Watch, timeout_s: float,
           what: str, waiting_for: str = "",
           status: Callable[[], str] | None = None) -> telemetry.Row:
    """Stream (not recorded) until ``watch`` returns a reason; the last row.

    For waiting until the motor settles.  HostError if the stream breaks or ``timeout_s``
    (wall clock) passes first; the stream is left on.  On a terminal a line says what it
    waits for (``waiting_for``), for how long of the most ``timeout_s``, and ``status()``.
    """
    last: list[telemetry.Row] = []

    def keep(row: telemetry.Row) -> str | None:
        last[:] = [row]
        return watch(row)

    lnk.keep_telemetry = True
    lnk.request(protocol.T_STREAM, (protocol.STREAM_BASIC, 1))
    cap = Capture(lnk, None, 1e6 / info.rate_hz, False, keep)
    cap.stop_reason = ""

    def show(cap: Capture) -> None:
        waited = time.monotonic() - cap.t0
        if waited >= WAIT_QUIET_S:
            text = (f"waiting {waited:4.0f} s (at most {timeout_s:g} s) for "
                    f"{waiting_for or 'the motor'}" + (f": {status()}" if status else ""))
            click.echo("\r" + text[:WIDTH].ljust(WIDTH), err=True, nl=False)

    tty = sys.stderr.isatty()
    cap.run(timeout_s, show if tty else (lambda cap: None))
    if tty and time.monotonic() - cap.t0 >= WAIT_QUIET_S:
        click.echo("", err=True)
    if cap.data_lost is not None:
        raise HostError(f"{what}: {cap.data_lost}")
    if not cap.stop_reason or not last:
        raise HostError(f"{what}: not within {timeout_s:g} s")
    return last[0]


def _record(lnk: linkmod.Link, cap: Capture, seconds: float | None, decimation: int,
            extended: bool, on_start: Callable[[], None] | None, interrupt_code: int,
            expected_s: float | None) -> int:
    """Stream, record, stop the stream; the exit status for an interruption (0 if none)."""
    mode = protocol.STREAM_EXT if extended else protocol.STREAM_BASIC
    lnk.keep_telemetry = True
    lnk.request(protocol.T_STREAM, (mode, decimation))

    def progress(cap: Capture) -> None:
        _progress(cap, expected_s)

    progress = progress if sys.stderr.isatty() else (lambda cap: None)
    code = 0
    try:
        if on_start is not None:
            on_start()
        cap.run(seconds, progress)
    except KeyboardInterrupt:
        cap.stop_reason = INTERRUPTED
        code = interrupt_code
    if sys.stderr.isatty():
        click.echo("", err=True)
    if cap.data_lost is None:
        try:
            lnk.request(protocol.T_STREAM, (protocol.STREAM_OFF, 1))
        except HostError as exc:
            cap.stop_reason = f"stream did not stop: {exc}"
    lnk.keep_telemetry = False
    return code


def _progress(cap: Capture, expected_s: float | None) -> None:
    s = cap.summary("")
    done = f"{s['duration_s']:6.1f} s"
    if expected_s:
        left = max(0.0, expected_s - s["duration_s"])
        done += f" of {expected_s:.1f} s ({left:.0f} s left)"
    text = (f"recording {done}  {s['frames']} frames  {s['frame_rate_hz']:.0f}/s  "
            f"lost {s['lost']}  damaged {s['damaged']}")
    click.echo("\r" + text[:WIDTH].ljust(WIDTH), err=True, nl=False)


def describe(summary: dict) -> str:
    return (f"{summary['output']}: {summary['frames']} frames in {summary['duration_s']} s "
            f"({summary['frame_rate_hz']}/s), lost {summary['lost']}, "
            f"damaged {summary['damaged']}; {summary['stop_reason']}")


def ended_early(summary: dict, expected: tuple[str, ...] = (COMPLETED, INTERRUPTED)) -> None:
    """HostError (DataLost) if the capture stopped for another reason than ``expected``."""
    reason = summary["stop_reason"]
    if reason not in expected:
        raise DataLost(f"capture ended early: {reason}; {summary['output']} holds the "
                       f"{summary['frames']} frames before it")


def check_losses(summary: dict) -> None:
    """DataLost if frames were lost or damaged (the file marks where)."""
    if summary["lost"] or summary["damaged"]:
        raise DataLost(f"{summary['lost']} frames lost and {summary['damaged']} damaged; "
                       f"gaps are marked in {summary['output']} (column lost_before)")
