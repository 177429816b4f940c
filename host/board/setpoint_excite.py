"""Closed-loop excitation: a step, PRBS or chirp on the setpoint around a held speed.

The board runs its own speed loop with its running gains while the generator moves the
setpoint by +-A around the speed R0 it held when the test started (``TARGET_SETPOINT``), so
the speed never leaves the rider's hands: no open-loop duty jumps.  The board bounds the test
itself -- the setpoint inside 0..``setpoint_max_rpm``, the speed inside R0 +- 2A (beyond it
the test ends and the loop holds R0 again), its length inside ``test_max_s``, a silent host
ends it at once in idle (the comm timeout) -- and the host checks the same limits first, so a
refusal is in rpm.  Everything the loop runs with goes into the log's header (the gains, the
rate, the derivative filter, the slews and the duty limit: capture's header and `loop_meta`),
which is what `host identify` needs to re-simulate the loop bit for bit (the indirect method,
`host.identify.closed_loop`).
"""

from __future__ import annotations

import math

from host.board import capture, motion
from host.board import experiments as ex_mod
from host.board import link as linkmod
from host.errors import HostError

ENVELOPE_OF_AMPLITUDE = 2  # firmware.app: a setpoint test ends once |rpm - R0| > 2 |A|
RPM_MIN = ex_mod.RPM_LIMITS[0]  # the lowest setpoint the test may reach (hall resolution)
LOOP_FIELDS = ("d_filter_hz", "slew_rpm_per_s", "duty_max_pct", "duty_slew_pct_per_s",
               "setpoint_max_rpm")
DRIFT_OF_AMPLITUDE = 1e-3  # the start may drift this fraction of the amplitude


def loop_meta(config: dict[str, int]) -> dict[str, int]:
    """The loop's settings besides its gains and rate (capture's header has those)."""
    return {k: config[k] for k in LOOP_FIELDS}


def check_room(kind: str, setpoint_rpm: float, amplitude_rpm: float,
               config: dict[str, int]) -> None:
    """HostError in rpm unless the setpoint test stays inside the board's limits."""
    top = config["setpoint_max_rpm"]
    low = setpoint_rpm if kind == "step" else setpoint_rpm - amplitude_rpm
    if low < RPM_MIN or setpoint_rpm + amplitude_rpm > top:
        raise HostError(f"{kind} of +-{amplitude_rpm:g} rpm around {setpoint_rpm:g} rpm would "
                        f"leave {RPM_MIN:g}..{top} rpm: lower --amplitude-rpm or move "
                        "--setpoint-rpm")


class SetpointUntil(ex_mod.Until):
    """`Until`, which also ends the capture when the board ended the test before its time.

    During a PRBS or a step the setpoint is never R0; a chirp's crosses R0, staying there at
    most ``quiet_rows`` rows.  The rows before the first that differs from R0 were queued
    before the board took the command.  After it, a longer run at R0 means the test ended:
    the speed left the envelope, a brake or over-speed cut voided it.
    """

    def __init__(self, lnk: linkmod.Link, ex: ex_mod.Excitation, frame_s: float,
                 center_rpm: float, amplitude_rpm: float, quiet_rows: int):
        super().__init__(lnk, ex, frame_s)
        self.center_rpm, self.amplitude_rpm = center_rpm, amplitude_rpm
        self.quiet_rows = quiet_rows
        self.started = False
        self.run = 0

    def __call__(self, row) -> str | None:
        done = super().__call__(row)
        if self.t_start_s is None or done is not None:
            return done
        off = row.setpoint_rpm - self.center_rpm
        if abs(off) > self.amplitude_rpm + 1 / 32:  # idle (setpoint 0): a comm timeout, a cut
            return (f"the board left the {self.ex.kind} at {row.t_s:.2f} s (setpoint "
                    f"{row.setpoint_rpm:g} rpm, faults 0x{row.faults:x})")
        if off:
            self.started, self.run = True, 0
            return None
        self.run += 1
        if self.started and self.run > self.quiet_rows:
            return (f"the board ended the {self.ex.kind} at {row.t_s:.2f} s, before its "
                    f"{self.ex.duration_s:g} s: the speed left its envelope (+-"
                    f"{ENVELOPE_OF_AMPLITUDE} x the amplitude around the start), or a brake "
                    "or over-speed cut voided it")
        return None


def quiet_rows(ex: ex_mod.Excitation, amplitude_rpm: float, rate_hz: int) -> int:
    """The most rows in a row the setpoint of ``ex`` sits at R0 while it runs."""
    if ex.kind != "chirp":
        return 0
    # near a zero crossing at the lowest frequency the offset A sin(2 pi f0 t) stays within
    # half an rpm_q4 of 0 for 1/(2 pi f0 A_q4) s (and twice that with rounding)
    slope_q4_per_s = 2 * math.pi * ex.meta["chirp_f0_hz"] * amplitude_rpm * 16
    return 2 + math.ceil(2 * rate_hz / slope_q4_per_s)


def run(lnk: linkmod.Link, info: linkmod.BoardInfo, ex: ex_mod.Excitation,
        amplitude_rpm: float, setpoint_rpm: float | None, duty: float, settle_s: float,
        settle_timeout_s: float, output: str) -> tuple[dict, int, float]:
    """Hold the operating point, steady, then record ``ex`` on the setpoint into ``output``.

    Returns (capture summary, interruption exit status, the duty held at the start).  The
    caller puts the motor back to rest (`host.settle.finish`) whatever happens.
    """
    config = motion.board_config(lnk)
    point = ex_mod.Operating(lnk, info, settle_s, settle_timeout_s)
    if setpoint_rpm is not None:
        motion.check_setpoint(setpoint_rpm, config)
        check_room(ex.kind, setpoint_rpm, amplitude_rpm, config)
        found = point.hold(setpoint_rpm)
    else:
        found = point.find(duty)
    check_room(ex.kind, found[0], amplitude_rpm, config)
    drift = max(ex_mod.DRIFT_MIN_RPM, DRIFT_OF_AMPLITUDE * amplitude_rpm)
    sp, rpm, held = point.hold(found[0], drift)
    meta = {"test": "excite", "excitation": ex.kind, "target": "setpoint",
            "amplitude_rpm": amplitude_rpm,
            "envelope_rpm": ENVELOPE_OF_AMPLITUDE * amplitude_rpm,
            "offset_duty": round(held, 6), "operating_setpoint_rpm": sp,
            "operating_rpm": round(rpm, 4), "duration_s": ex.duration_s,
            **loop_meta(config), **ex.meta}
    until = SetpointUntil(lnk, ex, 1 / info.rate_hz, sp, amplitude_rpm,
                          quiet_rows(ex, amplitude_rpm, info.rate_hz))
    summary, code = capture.record(lnk, info, output, None, extra_meta=meta,
                                   on_start=until.start, watch=until,
                                   expected_s=ex.duration_s)
    return summary, code, held

