"""``host serve PORT``: share one board with every other ``host`` command (host/board/serve.py)."""

from __future__ import annotations

import signal

import click

from host.board import serve
from host.errors import HostError


@click.command(name="serve")
@click.argument("port")
@click.option("--baud", default=115200, show_default=True, help="Line rate (ignored by USB CDC).")
@click.option("--listen", "listen_port", type=click.IntRange(0, 65535), default=0,
              show_default=True, help="TCP port on 127.0.0.1 (0: any free one).")
def command(port: str, baud: int, listen_port: int) -> None:
    """Own the board on PORT and share it on 127.0.0.1: the first line printed is a URL
    (socket://127.0.0.1:N) that every host command takes as its PORT, many at once.

    Telemetry goes to every client; commands are relayed one at a time.  When the program that
    set the motor going disconnects or falls silent, or the last client leaves, the motor is
    stopped; at Ctrl-C the motor is stopped and the stream turned off before exiting.
    """
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # `kill` ends it cleanly too
    with serve.Server(port, baud, listen_port) as server:
        click.echo(server.url)
        click.echo(f"serving {port} on {server.url} (Ctrl-C ends)", err=True)
        try:
            server.wait()
        except KeyboardInterrupt:
            return
        raise HostError(f"port {port}: {server.gone}")
