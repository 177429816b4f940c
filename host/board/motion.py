"""Moving the wheel from the host: the board's limits, a held speed, a stop by ramp or at once.

The board is the last word on every limit (``T_CONFIG`` says them); these functions check a
request against them first, so a user reads "setpoint 1000 rpm is above the board's limit of
450 rpm" instead of a field name.  A stop is a setpoint of 0, which the board never refuses
(not for a latched fault nor a running test): it ends any test and cuts the duty; the wheel
then coasts.  A ramp sends falling setpoints first, so the wheel slows under control.
"""

from __future__ import annotations

import math
import queue
import time
from collections.abc import Callable
from typing import NamedTuple

from firmware import protocol_host as p
from firmware.fixedpoint import RPM_ONE
from firmware.fixedpoint_host import rpm_to_q4
from firmware.protocol_host import MODE_ESTOP, MODE_EXCITE, MODE_IDLE, MODE_RELAY, MODE_SPEED
from host import faults
from host.board import link as linkmod
from host.board import telemetry
from host.errors import HostError

RAMP_TICK_S = 0.05  # a new setpoint this often while ramping
MODE_NAMES = {MODE_IDLE: "idle", MODE_SPEED: "holding a speed", MODE_EXCITE: "running a test",
              MODE_RELAY: "running a relay test", MODE_ESTOP: "in e-stop"}


class Live(NamedTuple):
    """The last telemetry frame: setpoint, measured speed, duty, fault mask (basic frame)."""

    setpoint_rpm: float
    rpm: float
    duty: float
    faults: int
    basic: bool


def board_config(lnk: linkmod.Link) -> dict[str, int]:
    """The board's limits and failsafe settings (``firmware/config.py``'s Config)."""
    return dict(zip(p.CONFIG_FIELDS, lnk.request(p.T_CONFIG), strict=True))


def check_setpoint(rpm: float, config: dict[str, int], what: str = "setpoint") -> None:
    """HostError in rpm unless 0 <= rpm <= the board's setpoint limit."""
    limit = config["setpoint_max_rpm"]
    if not math.isfinite(rpm) or rpm < 0:
        raise HostError(f"{what} {rpm:g} rpm: the drive runs forward only (0 .. {limit} rpm)")
    if rpm > limit:
        raise HostError(f"{what} {rpm:g} rpm is above the board's limit of {limit} rpm")


def refuse_if_blocked(lnk: linkmod.Link) -> None:
    """HostError naming each latched fault and what clears it, if the board would refuse."""
    mask = linkmod.status(lnk)["faults"]
    if faults.blocking(mask):
        raise HostError(f"board on {lnk.port} will not drive: "
                        f"{faults.explain(faults.blocking(mask), lnk.port)}")


def set_setpoint(lnk: linkmod.Link, rpm: float) -> None:
    lnk.request(p.T_SET_SETPOINT, (rpm_to_q4(rpm),))


def stream(lnk: linkmod.Link, decimation: int) -> None:
    lnk.keep_telemetry = True
    lnk.request(p.T_STREAM, (p.STREAM_BASIC, decimation))


def next_frame(lnk: linkmod.Link, timeout_s: float) -> linkmod.Frame | None:
    """The next telemetry frame (waiting up to ``timeout_s``), None if none came; HostError if
    the port went or the board reset (a reset board is at rest)."""
    try:
        frame = lnk.telemetry.get(timeout=timeout_s)
    except queue.Empty:
        return None
    if frame.ftype == linkmod.T_PORT_GONE:
        raise HostError(f"port {lnk.port}: {frame.payload.decode()}")
    if frame.ftype == p.T_BOOT:
        if frame.at_open:  # the board started up as the port opened: nothing was lost
            return next_frame(lnk, timeout_s)
        raise HostError(f"board on {lnk.port} reset: it is at rest after a reset")
    return frame


def latest(lnk: linkmod.Link, wait_s: float) -> Live | None:
    """The newest frame in the link's queue (waiting up to ``wait_s`` for one), or None."""
    deadline = time.monotonic() + wait_s
    frame = next_frame(lnk, max(0.0, deadline - time.monotonic()))
    while frame is not None:
        newer = next_frame(lnk, 0)
        if newer is None:
            break
        frame = newer
    if frame is None:
        return None
    _, sp, rpm, duty, mask, _ = telemetry.decode(frame.ftype, frame.payload)
    return Live(sp, rpm, duty, mask, frame.ftype == p.T_TELEM)


def ramp_to_zero(lnk: linkmod.Link, from_rpm: float, rpm_per_s: float,
                 show: Callable[[float], None] | None = None) -> None:
    """Falling setpoints from ``from_rpm`` at ``rpm_per_s``, then 0 (the board idles)."""
    if rpm_per_s <= 0 or not math.isfinite(rpm_per_s):
        raise HostError(f"ramp {rpm_per_s:g} rpm/s must be a positive rate")
    t0 = time.monotonic()
    sp = from_rpm
    while sp > 0:
        sp = max(0.0, from_rpm - rpm_per_s * (time.monotonic() - t0))
        set_setpoint(lnk, round(sp * RPM_ONE) / RPM_ONE)
        if show is not None:
            show(sp)
        time.sleep(RAMP_TICK_S)
    set_setpoint(lnk, 0.0)


def stop(lnk: linkmod.Link, now: bool, rpm_per_s: float,
         show: Callable[[float], None] | None = None) -> None:
    """End any test and bring the setpoint to 0, by a ramp from the held setpoint or at once."""
    mode = linkmod.status(lnk)["mode"]
    if mode in (MODE_EXCITE, MODE_RELAY):  # back to the speed the test started from, or idle
        lnk.request(p.T_STOP)
    try:
        if not now and mode in (MODE_SPEED, MODE_EXCITE, MODE_RELAY):
            stream(lnk, 10)
            live = latest(lnk, 1.0)
            if live is not None and live.setpoint_rpm > 0:
                ramp_to_zero(lnk, live.setpoint_rpm, rpm_per_s, show)
    finally:
        set_setpoint(lnk, 0.0)  # whatever happened above (Ctrl-C too): the duty is cut
        lnk.request(p.T_STREAM, (p.STREAM_OFF, 1))
