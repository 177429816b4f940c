"""``host stop PORT [--now]``: end any test and bring the wheel to rest."""

from __future__ import annotations

import click

from host import faults
from host.board import link as linkmod
from host.board import motion


@click.command(name="stop")
@click.argument("port")
@click.option("--now", is_flag=True, help="Cut the duty at once (the wheel coasts) instead of "
              "ramping the setpoint down.")
@click.option("--ramp-rpm-per-s", type=click.FloatRange(min=0, min_open=True), default=100.0,
              show_default=True, help="How fast the setpoint ramps down to 0.")
@click.option("--baud", default=115200, show_default=True, help="Line rate (ignored by USB CDC).")
def command(port: str, now: bool, ramp_rpm_per_s: float, baud: int) -> None:
    """Stop the motor on the board at PORT: any test ends, the setpoint ramps to 0 (or, with
    --now, goes to 0 at once); the duty is then 0 and the wheel coasts.

    A stop is never refused, not even with a fault latched.
    """
    with linkmod.Link(port, baud) as lnk:
        def show(sp: float) -> None:
            click.echo(f"\rramping: setpoint {sp:6.1f} rpm ", err=True, nl=False)

        motion.stop(lnk, now, ramp_rpm_per_s, show)
        st = linkmod.status(lnk)
    click.echo("", err=True)
    line = f"stopped: {motion.MODE_NAMES.get(st['mode'], st['mode'])}, duty 0"
    if st["faults"]:
        line += f"; faults: {faults.explain(st['faults'], port)}"
    click.echo(line)
