"""``host monitor PORT``: live numbers from the board's telemetry in the terminal.

One line under 80 columns, redrawn in place: setpoint, speed, duty, the hall state and
direction (polled from status, for the wiring checklist's hall-order check), faults by the
names every command uses (`host.faults`), the frame rate and the frames lost or damaged.
"""

from __future__ import annotations

import time

import click

from firmware import protocol_host as protocol
from host import faults
from host.board import link as linkmod
from host.board import motion, telemetry
from host.board.state import hall_text
from host.errors import HostError

REFRESH_S = 0.2
HALL_EVERY_S = 0.5  # status polls for the hall state
WIDTH = 79


def format_line(row: tuple, basic: bool, hall: str, lost: int, damaged: int, rate_hz: float) -> str:
    _, sp, rpm, duty, mask, _ = row
    names = ",".join(faults.names(mask, basic)) or "-"
    text = (f"sp {sp:6.1f} rpm {rpm:6.1f} duty {duty * 100:5.1f}% hall {hall:<12} "
            f"{rate_hz:4.0f}/s lost {lost} bad {damaged} {names}")
    return text[:WIDTH].ljust(WIDTH)


@click.command(name="monitor")
@click.argument("port")
@click.option("--baud", default=115200, show_default=True, help="Line rate (ignored by USB CDC).")
@click.option("--decimation", type=click.IntRange(1, 1000), default=10, show_default=True,
              help="Send every Nth control step.")
@click.option("--seconds", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Stop after this long (default: at Ctrl-C).")
def command(port: str, baud: int, decimation: int, seconds: float | None) -> None:
    """Show setpoint, rpm, duty and faults live until Ctrl-C; nothing is recorded."""
    with linkmod.Link(port, baud) as lnk:
        info = linkmod.hello(lnk)
        tracker = telemetry.Tracker(decimation * 1e6 / info.rate_hz)
        lnk.keep_telemetry = True
        lnk.request(protocol.T_STREAM, (protocol.STREAM_BASIC, decimation))
        try:
            _show(lnk, tracker, seconds)
        except KeyboardInterrupt:
            pass
        finally:
            click.echo("", err=True)
            if not lnk.gone:
                lnk.request(protocol.T_STREAM, (protocol.STREAM_OFF, 1))


def _show(lnk: linkmod.Link, tracker: telemetry.Tracker, seconds: float | None) -> None:
    t0 = last_draw = time.monotonic()
    last_hall = t0 - HALL_EVERY_S
    hall = ""
    row = None
    while seconds is None or time.monotonic() - t0 < seconds:
        frame = motion.next_frame(lnk, REFRESH_S)
        if frame is None:
            continue
        row = telemetry.decode(frame.ftype, frame.payload)
        try:
            tracker.update(frame.seq, row[0], frame.rx_s)
        except telemetry.Discontinuity as exc:
            raise HostError(f"board on {lnk.port}: {exc}") from exc
        now = time.monotonic()
        if now - last_hall >= HALL_EVERY_S:
            st = linkmod.status(lnk)
            hall = hall_text({"state": None if st["hall_state"] == 0xFF else st["hall_state"],
                              "direction": st["direction"]})
            last_hall = now
        if now - last_draw >= REFRESH_S:
            rate = tracker.frames / (now - t0)
            text = format_line(row, frame.ftype == protocol.T_TELEM, hall, tracker.lost,
                               lnk.decoder.bad_frames(), rate)
            click.echo("\r" + text, err=True, nl=False)
            last_draw = now
