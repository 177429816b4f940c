"""``host ports``: the serial ports here, with USB ids and product, likely boards marked."""

from __future__ import annotations

import json

import click

from host.board import ports as portsmod


@click.command(name="ports")
@click.option("--json", "as_json", is_flag=True, help="Print as JSON.")
def command(as_json: bool) -> None:
    """List serial ports: device, USB VID:PID, product; a * marks a likely board (a Pico's
    2E8A, the usual ESP32 USB bridges). Any command takes PORT `auto` when exactly one likely
    board is attached."""
    found = portsmod.ports()
    if as_json:
        click.echo(json.dumps([p._asdict() for p in found]))
        return
    if not found:
        click.echo("no serial ports found (is the board plugged in, with a data cable?)")
        return
    for p in found:
        mark = "*" if p.board else " "
        click.echo(f"{mark} {p.device:<22} {p.vid_pid or '-':<10} {p.product}"
                   + (f"  [{p.board}]" if p.board else ""))
