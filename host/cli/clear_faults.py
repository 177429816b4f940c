"""``host clear-faults PORT``: clear the board's fault flags whose cause is gone."""

from __future__ import annotations

import click

from firmware import protocol_host as p
from host import faults
from host.board import link as linkmod
from host.errors import HostError


@click.command(name="clear-faults")
@click.argument("port")
@click.option("--baud", default=115200, show_default=True, help="Line rate (ignored by USB CDC).")
def command(port: str, baud: int) -> None:
    """Clear the fault flags on the board at PORT and name what was cleared.

    A flag whose cause persists (the brake held, the wheel still over speed) stays set: the
    command then fails, naming it and what clears it.
    """
    with linkmod.Link(port, baud) as lnk:
        before = linkmod.status(lnk)["faults"]
        (still,) = lnk.request(p.T_CLEAR_FAULTS)
    cleared = before & ~still
    click.echo(f"cleared: {', '.join(faults.names(cleared)) or 'nothing (no fault was set)'}")
    if still:
        raise HostError(f"board on {port} still has {faults.explain(still, port)}")
