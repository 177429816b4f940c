"""``host setpoint PORT RPM``: hold a speed, with live numbers, until Ctrl-C or --seconds."""

from __future__ import annotations

import sys
import time

import click

from host import faults
from host.board import link as linkmod
from host.board import motion
from host.errors import HostError

REFRESH_S = 0.2


@click.command(name="setpoint")
@click.argument("port")
@click.argument("rpm", type=float)
@click.option("--seconds", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Hold this long, then stop (default: until Ctrl-C).")
@click.option("--ramp-rpm-per-s", type=click.FloatRange(min=0, min_open=True), default=100.0,
              show_default=True, help="How fast the setpoint ramps down to 0 at the end.")
@click.option("--baud", default=115200, show_default=True, help="Line rate (ignored by USB CDC).")
def command(port: str, rpm: float, seconds: float | None, ramp_rpm_per_s: float,
            baud: int) -> None:
    """Hold RPM on the board at PORT in closed loop, showing setpoint, speed, duty and faults,
    until Ctrl-C or --seconds; then ramp to 0 and stop.

    While this runs the host's link keeps the board's comm-timeout failsafe fed: if the laptop
    or the cable goes, the board ramps the speed to 0 by itself.
    """
    with linkmod.Link(port, baud) as lnk:
        motion.check_setpoint(rpm, motion.board_config(lnk))
        motion.refuse_if_blocked(lnk)
        motion.stream(lnk, 10)
        interrupted = False
        try:
            motion.set_setpoint(lnk, rpm)
            _hold(lnk, seconds)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            if sys.stderr.isatty():
                click.echo("", err=True)
            if not lnk.gone:
                motion.stop(lnk, False, ramp_rpm_per_s)
    click.echo(f"held {rpm:g} rpm, then stopped" + (" (Ctrl-C)" if interrupted else ""))


def _hold(lnk: linkmod.Link, seconds: float | None) -> None:
    """Redraw one line in place on a terminal; elsewhere (a log, a pipe) a line a second."""
    tty = sys.stderr.isatty()
    t0 = last = time.monotonic()
    while seconds is None or time.monotonic() - t0 < seconds:
        live = motion.latest(lnk, REFRESH_S)
        if live is None:
            continue
        blocked = faults.blocking(live.faults)  # bits 0..2 are the same in a basic frame
        if blocked:
            raise HostError(f"board on {lnk.port} cut the duty: "
                            f"{faults.explain(blocked, lnk.port)}")
        names = ",".join(faults.names(live.faults, live.basic)) or "-"
        text = (f"setpoint {live.setpoint_rpm:6.1f} rpm  speed {live.rpm:6.1f} rpm  duty "
                f"{live.duty * 100:5.1f} %  faults {names:<14}")
        now = time.monotonic()
        if tty:
            click.echo("\r" + text, err=True, nl=False)
        elif now - last >= 1.0:
            click.echo(f"{now - t0:6.1f} s  {text.rstrip()}", err=True)
            last = now
        time.sleep(REFRESH_S)
