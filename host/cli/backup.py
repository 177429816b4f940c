"""``host backup PORT -o board.json``: the board's firmware, rate, gains and every setting."""

from __future__ import annotations

import click

from host.board import link as linkmod
from host.board import state
from host.files import backupfile


@click.command(name="backup")
@click.argument("port")
@click.option("-o", "--output", "out_path", required=True, help="Write the backup here (JSON).")
@click.option("--baud", default=115200, show_default=True, help="Line rate (ignored by USB CDC).")
def command(port: str, out_path: str, baud: int) -> None:
    """Save what the board at PORT runs: firmware version, control rate, gains (or gain table
    by speed), and every limit and failsafe setting; `host restore PORT board.json` puts the
    gains (or the table) back."""
    with linkmod.Link(port, baud) as lnk:
        doc = state.backup_doc(lnk)
    backupfile.write(out_path, doc)
    g = doc["gains"]
    table = backupfile.table(doc)
    ran = (f"kp_q23 {g['kp_q23']} ki_q23 {g['ki_q23']} kd_q23 {g['kd_q23']}" if table is None
           else f"a gain table of {len(table)} points")
    click.echo(f"{out_path}: firmware {doc['firmware_version']}, {doc['rate_hz']} Hz, "
               f"{ran} ({doc['gains_from']}), {len(doc['config'])} settings")
