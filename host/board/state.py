"""What the board reports about itself, gathered into one dict: version, rate, mode, gains and
where they came from, hall, faults, every setting and the link's counters."""

from __future__ import annotations

import time

from firmware import protocol_host as protocol
from firmware.fixedpoint_host import q23_to_gain
from host import faults
from host.board import link as linkmod
from host.board import motion
from host.board import table as tablemod

# the board's gain store (firmware/store.py's load results)
STORE_NAMES = {0: "saved gains", 1: "defaults (nothing saved yet)",
               2: "defaults (the saved record is unreadable)",
               3: "defaults (the saved gains do not fit this rate and filter)"}
DIRECTIONS = {1: "forward", -1: "backward", 0: "none yet"}
COUNTERS = ("frames_rx", "bad_crc", "bad_length", "unknown_type", "wrong_version",
            "out_of_range", "frames_tx", "tx_dropped")


def read_status(lnk: linkmod.Link) -> dict:
    """Everything the board says of itself, as `host status --json` prints it."""
    info = linkmod.hello(lnk)
    kp, ki, kd = linkmod.gains(lnk)
    st = linkmod.status(lnk)
    config = motion.board_config(lnk)
    counted = dict(zip(protocol.FAILSAFE_COUNTERS, lnk.request(protocol.T_COUNTERS), strict=True))
    running = tablemod.read(lnk)
    return {"port": lnk.port, "firmware_version": info.firmware_version,
            "protocol_version": info.protocol_version, "rate_hz": st["rate_hz"],
            "uptime_s": st["uptime_ms"] / 1000, "mode": st["mode"],
            "gains": {"kp": q23_to_gain(kp), "ki": q23_to_gain(ki), "kd": q23_to_gain(kd),
                      "kp_q23": kp, "ki_q23": ki, "kd_q23": kd},
            "gains_from": STORE_NAMES.get(st["store"], f"store state {st['store']}"),
            "schedule": None if running is None else {
                "by": "setpoint", "entry": running.entry,
                "points": [dict(zip(("rpm", "kp_q23", "ki_q23", "kd_q23"),
                                    (pt[0] / 16, *pt[1:]), strict=True))
                           for pt in running.points]},
            "schedule_text": tablemod.describe(running),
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


def backup_doc(lnk: linkmod.Link) -> dict:
    """What `host backup` saves (`host.files.backupfile`): firmware, rate, gains and their
    store, the gain table if one runs, every setting, and when it was taken."""
    s = read_status(lnk)
    doc = {key: s[key] for key in ("firmware_version", "protocol_version", "rate_hz",
                                   "gains_from", "config", "port")}
    doc["gains"] = {k: s["gains"][k] for k in ("kp_q23", "ki_q23", "kd_q23")}
    if s["schedule"] is not None:
        doc["schedule"] = {k: s["schedule"][k] for k in ("by", "points")}
    doc["taken"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    return doc
