"""``host capture PORT``: record the board's telemetry into a CSV run log."""

from __future__ import annotations

import json

import click

from host.board import capture
from host.board import link as linkmod


@click.command(name="capture")
@click.argument("port")
@click.option("--baud", default=115200, show_default=True, help="Line rate (ignored by USB CDC).")
@click.option("--seconds", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Stop after this long (default: at Ctrl-C).")
@click.option("-o", "--output", default="run.csv", show_default=True, help="CSV run log to write.")
@click.option("--decimation", type=click.IntRange(1, 1000), default=1, show_default=True,
              help="Send every Nth control step.")
@click.option("--extended", is_flag=True, help="Also record the P, I, D components (slower).")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON on stdout.")
def command(port: str, baud: int, seconds: float | None, output: str, decimation: int,
            extended: bool, as_json: bool) -> None:
    """Record the board's telemetry from PORT (a device or a pyserial URL) into a run log.

    Lost frames are counted from sequence gaps and marked in the lost_before column.  The exit
    status is 1 if the capture ended by losing data (port vanished, board reset, frames lost);
    Ctrl-C ends a capture without --seconds normally, one with --seconds early (status 130).
    """
    with linkmod.Link(port, baud) as lnk:
        info = linkmod.hello(lnk)
        summary, code = capture.record(lnk, info, output, seconds, decimation, extended)
    _report(summary, as_json, code)


def _report(summary: dict, as_json: bool, code: int) -> None:
    if as_json:
        click.echo(json.dumps(summary))
    else:
        click.echo(capture.describe(summary), err=True)
    capture.ended_early(summary)
    capture.check_losses(summary)
    if code:
        raise click.exceptions.Exit(code)
