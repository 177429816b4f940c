"""``host status PORT``: the board's firmware version, gains, faults and link counters."""

from __future__ import annotations

import json

import click

from firmware import protocol_host as protocol
from firmware.fixedpoint import q23_to_gain
from host import faults
from host.board import link as linkmod
from host.board import motion

# the board's gain store (firmware/store.py's load results)
STORE_NAMES = {0: "saved gains", 1: "defaults (nothing saved yet)",
               2: "defaults (the saved record is unreadable)",
               3: "defaults (the saved gains do not fit this rate and filter)"}
DIRECTIONS = {1: "forward", -1: "backward", 0: "none yet"}
COUNTERS = ("frames_rx", "bad_crc", "bad_length", "unknown_type", "wrong_version",
            "out_of_range", "frames_tx", "tx_dropped")


def read_status(lnk: linkmod.Link) -> dict:
    info = linkmod.hello(lnk)
    kp, ki, kd = linkmod.gains(lnk)
    st = linkmod.status(lnk)
    config = motion.board_config(lnk)
    counted = dict(zip(protocol.FAILSAFE_COUNTERS, lnk.request(protocol.T_COUNTERS), strict=True))
    return {"port": lnk.port, "firmware_version": info.firmware_version,
            "protocol_version": info.protocol_version, "rate_hz": st["rate_hz"],
            "uptime_s": st["uptime_ms"] / 1000, "mode": st["mode"],
            "gains": {"kp": q23_to_gain(kp), "ki": q23_to_gain(ki), "kd": q23_to_gain(kd),
                      "kp_q23": kp, "ki_q23": ki, "kd_q23": kd},
            "gains_from": STORE_NAMES.get(st["store"], f"store state {st['store']}"),
            "mode_name": motion.MODE_NAMES.get(st["mode"], str(st["mode"])),
            "hall": {"state": None if st["hall_state"] == 0xFF else st["hall_state"],
                     "direction": st["direction"]},
            "faults": faults.names(st["faults"]), "faults_mask": st["faults"],
            "faults_explained": faults.explain(st["faults"], lnk.port),
            "config": config,
            "counters": {**{name: st[name] for name in COUNTERS}, **counted}}


def hall_text(hall: dict) -> str:
    state = "---" if hall["state"] is None else f"{hall['state']:03b}"
    return f"{state} {DIRECTIONS.get(hall['direction'], hall['direction'])}"


def format_status(s: dict) -> str:
    g, c = s["gains"], s["config"]
    counters = "  ".join(f"{k} {v}" for k, v in s["counters"].items())
    return "\n".join([
        f"port      {s['port']}",
        f"firmware  {s['firmware_version']} (protocol {s['protocol_version']}), "
        f"control rate {s['rate_hz']} Hz, up {s['uptime_s']:.1f} s",
        f"mode      {s['mode_name']}",
        f"gains     kp {g['kp']:.6g}  ki {g['ki']:.6g}  kd {g['kd']:.6g}  ({s['gains_from']})",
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
