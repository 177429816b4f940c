"""``host dashboard PORT``: live plots and controls in the browser (host/dashboard*.py)."""

from __future__ import annotations

import contextlib
import os
import signal
import webbrowser

import click


@click.command(name="dashboard")
@click.argument("port")
@click.option("--baud", default=115200, show_default=True, help="Line rate (ignored by USB CDC).")
@click.option("--listen", "listen_port", type=click.IntRange(0, 65535), default=0,
              show_default=True, help="HTTP port on 127.0.0.1 (0: any free one).")
@click.option("--extended", is_flag=True, help="Stream and plot the P, I, D components too.")
@click.option("--window-s", type=click.FloatRange(1, 600), default=10.0, show_default=True,
              help="Seconds of telemetry the plots show.")
@click.option("--out-dir", default=".", show_default=True,
              help="Folder for recordings and backups.")
@click.option("--model", "model_path", default=None,
              help="model.json: a step draws the tuner's prediction (with --gains).")
@click.option("--gains", "gains_path", default=None, help="gains.json the board runs.")
@click.option("--no-browser", is_flag=True, help="Do not open a browser; print the URL only.")
def command(port: str, baud: int, listen_port: int, extended: bool, window_s: float,
            out_dir: str, model_path: str | None, gains_path: str | None,
            no_browser: bool) -> None:
    """Show the board at PORT live in the browser: setpoint, speed and duty plots, faults,
    hall state and link counters, and controls (hold, step, stop, clear faults, backup,
    record a run log as `host capture` does); with --model and --gains a step is drawn with
    the tuner's prediction over it, and "trial gains" runs `host trial` of the gains.

    PORT may be a `host serve` URL (socket://127.0.0.1:N); any other PORT is served here
    too, and its socket:// URL printed on the second line, so that `host capture`, `host step`
    and the others can use the board at the same time.  The first line is the page's URL.
    """
    from host.board import dashboard, dashboard_page, serve
    from host.errors import HostError
    from host.files import gainsfile, modelfile

    if (model_path is None) != (gains_path is None):
        raise HostError("--model and --gains go together: the prediction needs both")
    model = modelfile.read_model(model_path) if model_path else None
    gains = gainsfile.read(gains_path) if gains_path else None
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    with contextlib.ExitStack() as stack:
        url = port
        shared = None
        if not port.startswith("socket://"):
            shared = stack.enter_context(serve.Server(port, baud))
            url = shared.url
        session = dashboard.Session(url, extended, model, gains)
        stack.callback(session.close)
        server = dashboard_page.start(session, listen_port, window_s, os.path.abspath(out_dir))
        page = f"http://127.0.0.1:{server.port}/"
        click.echo(page)
        if shared is not None:
            click.echo(shared.url)
        click.echo(f"dashboard of {port} at {page} (Ctrl-C ends)", err=True)
        server.start()
        if not no_browser:
            webbrowser.open(page)
        try:
            server.io_loop.start()
        except KeyboardInterrupt:
            pass
        finally:
            server.stop()
