"""``host status PORT``: the board's firmware version, gains (and the gain table by speed, if
one runs: the gains shown are then its entry in force), faults and link counters."""

from __future__ import annotations

import json

import click

from host.board import link as linkmod
from host.board.state import hall_text, read_status


def format_status(s: dict) -> str:
    g, c = s["gains"], s["config"]
    counters = "  ".join(f"{k} {v}" for k, v in s["counters"].items())
    return "\n".join([
        f"port      {s['port']}",
        f"firmware  {s['firmware_version']} (protocol {s['protocol_version']}), "
        f"control rate {s['rate_hz']} Hz, up {s['uptime_s']:.1f} s",
        f"mode      {s['mode_name']}",
        f"gains     kp {g['kp']:.6g}  ki {g['ki']:.6g}  kd {g['kd']:.6g}  ({s['gains_from']})",
        f"schedule  {s['schedule_text']}",
        f"hall      last state {hall_text(s['hall'])}",
        f"limits    setpoint <= {c['setpoint_max_rpm']} rpm, over-speed cut "
        f"{c['overspeed_rpm']} rpm, duty <= {c['duty_max_pct']} %, host silence "
        f"{c['comm_timeout_ms']} ms",
        f"faults    {s['faults_explained'] or 'none'}",
        f"counters  {counters}",
    ])


@click.command(name="status")
@click.argument("port")
@click.option("--baud", default=115200, show_default=True, help="Line rate (ignored by USB CDC).")
@click.option("--json", "as_json", is_flag=True, help="Print as JSON.")
def command(port: str, baud: int, as_json: bool) -> None:
    """Show the board's version, gains, fault flags and link counters."""
    with linkmod.Link(port, baud) as lnk:
        s = read_status(lnk)
    click.echo(json.dumps(s) if as_json else format_status(s))
