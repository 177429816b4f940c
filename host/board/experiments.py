"""The board-side experiments the commands run: the identification excitations (PRBS, step,
chirp) and the closed-loop operating point they start from, the closed-loop setpoint step and
the hill (a load step the board runs at a held speed) with their figures.

Each drives a `host.board.link.Link`; watches (`Until`, `StepWatch`, `HillWatch`) end a
`host.board.capture.record` when the experiment is done.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware import protocol_host as protocol
from firmware.fixedpoint import DUTY_ONE, RPM_ONE
from host.board import capture, settle
from host.board import link as linkmod
from host.errors import HostError
from host.files.runlog import RunLog

DUTY_Q15 = 1 << 15
DUTY_MAX = 0.95  # the firmware's output limit (firmware.config Config.duty_max_pct)
OPERATING_TOLERANCE_DUTY = 0.02
OPERATING_ITERATIONS = 4
SEARCH_WINDOW_S = 1.0  # each trial point of the search holds still this long (at most)
BAND_RPM = 1.0  # the speed's range over the window: at least; 1 % of the setpoint above 100 rpm
NEAR_RPM = 2.0  # the start: its mean this near the setpoint, at least (1 % above 200 rpm)
DRIFT_OF_SWING = 1e-3  # the start may drift this fraction of the excitation's rpm swing
DRIFT_MIN_RPM = 1 / 32  # half the board's 1/16 rpm
FIRST_GUESS_RPM = 100.0
RPM_LIMITS = (10.0, 440.0)  # operating setpoints tried: above standstill, below the firmware's cap
STANDSTILL_BAND_RPM = 1.0
STANDSTILL_TIMEOUT_S = 30.0  # a hub coasting down from speed with a rider takes a while
STEADY_BAND_RPM = 2.0  # at least; 1 % of R0 above 200 rpm (host excite's band)
# The tuner starts the step in steady state, and an ITAE over T seconds counts a residual offset
# c (a fraction of the step) as about c T^2 / 2: 0.3 % of a 10 rpm step is 0.006 over 2 s, a
# fifth of a good tuning's ITAE there.  So the mean must hold R0 to 0.1 % of the step (an
# integral loop's mean reading converges to the setpoint exactly; noise widens it,
# host.board.settle).
STEADY_OF_STEP = 1e-3
STEADY_WINDOW_MAX_S = 5.0  # at R0: the window is as long as the step is measured, up to this
STANDSTILL_WINDOW_S = 1.0
STEADY_TIMEOUT_S = 60.0  # a slow loop (the paper's plant) needs ~10-30 s of board time
PRE_STEP_S = 0.1  # standstill or R0 recorded before the step: the log shows where it starts


@dataclass(frozen=True)
class Excitation:
    """One excitation: the command to send, how long it runs, and its parameters for the log."""

    kind: str
    ftype: int
    values: tuple
    duration_s: float
    meta: dict


def prbs(amplitude: float, order: int | None, seed: int, bit_ms: float, seconds: float,
         rate_hz: int, target: int = protocol.TARGET_DUTY) -> Excitation:
    bit_steps = round(bit_ms * rate_hz / 1000)
    if not 1 <= bit_steps <= 1000:
        raise HostError(f"--bit-ms {bit_ms:g} is {bit_steps} control steps at {rate_hz} Hz "
                        "(the firmware takes 1..1000)")
    bit_s = bit_steps / rate_hz
    if order is None:  # the longest sequence whose full period fits
        fits = [n for n in range(3, 17) if ((1 << n) - 1) * bit_s <= seconds]
        if not fits:
            raise HostError(f"--seconds {seconds:g} is shorter than the shortest PRBS "
                            f"(7 bits of {bit_s:g} s)")
        order = fits[-1]
    if not 1 <= seed < (1 << order):
        raise HostError(f"--seed {seed} must be 1..{(1 << order) - 1} for order {order}")
    period_s = ((1 << order) - 1) * bit_s
    values = (target, _wire(amplitude, target), order, seed, bit_steps)
    return Excitation("prbs", protocol.T_PRBS, values, min(seconds, period_s),
                      {"prbs_order": order, "prbs_seed": seed, "prbs_bit_steps": bit_steps,
                       "prbs_bit_s": bit_s, "prbs_period_s": period_s})


def step(amplitude: float, seconds: float, target: int = protocol.TARGET_DUTY) -> Excitation:
    ms = round(seconds * 1000)
    return Excitation("step", protocol.T_STEP, (target, _wire(amplitude, target), ms),
                      ms / 1000, {})


def chirp(amplitude: float, f0_hz: float, f1_hz: float, seconds: float,
          rate_hz: int, target: int = protocol.TARGET_DUTY) -> Excitation:
    for name, f in (("--f0", f0_hz), ("--f1", f1_hz)):
        if not 0.001 <= f < rate_hz / 2:
            raise HostError(f"{name} {f:g} Hz must be 0.001 Hz .. below half the "
                            f"{rate_hz} Hz control rate")
    ms = round(seconds * 1000)
    values = (target, _wire(amplitude, target), round(f0_hz * 1000), round(f1_hz * 1000), ms)
    return Excitation("chirp", protocol.T_CHIRP, values, ms / 1000,
                      {"chirp_f0_hz": f0_hz, "chirp_f1_hz": f1_hz})


def _wire(amplitude: float, target: int) -> int:
    """The amplitude in the command's units: rpm_q4 on the setpoint, else duty x 2**15."""
    return round(amplitude * (RPM_ONE if target == protocol.TARGET_SETPOINT else DUTY_Q15))


def _q15(duty: float) -> int:
    return _wire(duty, protocol.TARGET_DUTY)


class Operating:
    """The closed-loop operating point: setpoint, and the steady speed and duty it gives."""

    def __init__(self, lnk: linkmod.Link, info: linkmod.BoardInfo, window_s: float,
                 timeout_s: float):
        self.lnk, self.info, self.window_s, self.timeout_s = lnk, info, window_s, timeout_s
        self.setpoint_rpm: float | None = None  # the last one sent

    def hold(self, setpoint_rpm: float, drift_rpm: float | None = None
             ) -> tuple[float, float, float]:
        """(setpoint, steady rpm, steady duty) after setting ``setpoint_rpm``.

        Without ``drift_rpm`` (a point of the search, which needs the duty to 0.02): the speed
        inside its band for the search's window (at most 1 s).  With it (the start of the
        excitation): for the whole ``--settle-s``, its mean also near the setpoint and not
        drifting more than ``drift_rpm``.
        """
        sp = round(setpoint_rpm * RPM_ONE) / RPM_ONE
        if sp != self.setpoint_rpm:
            settle.set_setpoint(self.lnk, sp)
            self.setpoint_rpm = sp
        what = f"the speed did not settle at {setpoint_rpm:.1f} rpm"
        band = max(BAND_RPM, 0.01 * sp)
        if drift_rpm is None:
            s = settle.wait_steady(self.lnk, self.info, what, min(self.window_s, SEARCH_WINDOW_S),
                                   band, self.timeout_s)
        else:
            s = settle.wait_steady(self.lnk, self.info, what, self.window_s, band,
                                   self.timeout_s, near_rpm=sp,
                                   near_tol_rpm=max(NEAR_RPM, 0.01 * sp), drift_rpm=drift_rpm)
        return sp, s.rpm, s.duty

    def steady(self, point: tuple[float, float, float], amplitude: float
               ) -> tuple[float, float, float]:
        """Hold ``point``'s setpoint until steady, drifting less than ``DRIFT_OF_SWING`` of the
        swing ``amplitude`` causes there (its rpm/duty as the gain)."""
        sp, rpm, duty = point
        swing_rpm = amplitude * abs(rpm) / duty if duty > 0 else 0.0
        return self.hold(sp, max(DRIFT_MIN_RPM, DRIFT_OF_SWING * swing_rpm))

    def find(self, duty: float) -> tuple[float, float, float]:
        """The setpoint at which the loop holds ``duty``: proportional guess, then secant."""
        points = [self.hold(FIRST_GUESS_RPM)]
        for _ in range(OPERATING_ITERATIONS):
            sp, _, d = points[-1]
            if abs(d - duty) <= OPERATING_TOLERANCE_DUTY:
                break
            if len(points) == 1 or abs(d - points[-2][2]) < 1e-3:
                if d <= 1e-3:
                    raise HostError(f"the loop holds {sp:g} rpm at duty {d:.3f}: cannot tell "
                                    "which speed needs more (give --setpoint-rpm)")
                nxt = sp * duty / d
            else:
                sp0, _, d0 = points[-2]
                nxt = sp + (duty - d) * (sp - sp0) / (d - d0)
            points.append(self.hold(min(max(nxt, RPM_LIMITS[0]), RPM_LIMITS[1])))
        return min(points, key=lambda pt: abs(pt[2] - duty))


def check_room(ex: Excitation, duty: float, amplitude: float) -> None:
    """HostError unless a duty excitation of ``amplitude`` around ``duty`` stays in 0..DUTY_MAX
    (the board refuses one that would clip)."""
    low = duty if ex.kind == "step" else duty - amplitude
    if low < 0 or duty + amplitude > DUTY_MAX:
        raise HostError(f"{ex.kind} of +-{amplitude:g} duty around {duty:.3f} would leave "
                        f"0..{DUTY_MAX:g}: lower --amplitude or move the operating point")


def run_open_loop(lnk: linkmod.Link, info: linkmod.BoardInfo, ex: Excitation, amplitude: float,
                  setpoint_rpm: float | None, duty: float, settle_s: float,
                  settle_timeout_s: float, output: str) -> tuple[dict, int, float]:
    """Find and hold the operating point, steady, then record ``ex`` on the duty into
    ``output``: (capture summary, interruption exit status, the duty held).  The caller puts
    the motor back to rest (`host.board.settle.finish`) whatever happens."""
    point = Operating(lnk, info, settle_s, settle_timeout_s)
    found = point.hold(setpoint_rpm) if setpoint_rpm else point.find(duty)
    check_room(ex, found[2], amplitude)
    sp, rpm, held = point.steady(found, amplitude)
    check_room(ex, held, amplitude)
    meta = {"test": "excite", "excitation": ex.kind, "target": "duty",
            "amplitude_duty": amplitude, "offset_duty": round(held, 6),
            "operating_setpoint_rpm": sp, "operating_rpm": round(rpm, 4),
            "duration_s": ex.duration_s, **ex.meta}
    until = Until(lnk, ex, 1 / info.rate_hz)
    summary, code = capture.record(lnk, info, output, None, extra_meta=meta,
                                   on_start=until.start, watch=until, expected_s=ex.duration_s)
    return summary, code, held


class Until:
    """Watch: the capture ends ``seconds`` of board time after the excitation's ACK.

    Rows still queued from before the board took the command count as after it, so the
    capture ends up to the ACK's latency early -- never in the closed loop that follows.
    """

    def __init__(self, lnk: linkmod.Link, ex: Excitation, frame_s: float):
        self.lnk, self.ex, self.frame_s = lnk, ex, frame_s
        self.acked = False
        self.t_start_s: float | None = None

    def start(self) -> None:
        self.lnk.request(self.ex.ftype, self.ex.values)
        self.acked = True

    def __call__(self, row) -> str | None:
        if self.acked and self.t_start_s is None:
            self.t_start_s = row.t_s
        # the last row is the one whose successor would fall at or after the end
        if (self.t_start_s is not None
                and row.t_s - self.t_start_s + 1.5 * self.frame_s > self.ex.duration_s):
            return capture.COMPLETED
        return None


def excitation(kind: str, amplitude: float, order: int | None, seed: int, bit_ms: float,
               f0: float, f1: float, seconds: float, rate_hz: int,
               target: int = protocol.TARGET_DUTY) -> Excitation:
    if kind == "prbs":
        return prbs(amplitude, order, seed, bit_ms, seconds, rate_hz, target)
    if kind == "step":
        return step(amplitude, seconds, target)
    return chirp(amplitude, f0, f1, seconds, rate_hz, target)


# figure -> (label, unit) in the order printed
FIGURES = {
    "rise_time_s": ("rise time 10-90 %", "s"),
    "settling_time_s": ("settling time (2 % band)", "s"),
    "overshoot_percent": ("overshoot", "%"),
    "steady_state_error": ("steady-state error (r - rpm_end) / r", "1"),
    "steady_state_error_rpm": ("steady-state error", "rpm"),
    "itae": ("ITAE = integral t |e| / r dt", "s^2"),
    "iae": ("IAE = integral |e| / r dt", "s"),
    "peak_duty": ("peak duty", "1"),
    "accel_max_rpm_per_s": ("peak acceleration (over 0.1 s)", "rpm/s"),
}
ACCEL_WINDOW_S = 0.1  # the slope of the speed over this: quantisation and noise averaged
# hill figure -> (label, unit) in the order printed
HILL_FIGURES = {
    "hill_iae_rpm_s": ("IAE = integral |rpm - R0| dt", "rpm s"),
    "hill_max_dev_rpm": ("max deviation", "rpm"),
    "hill_recovery_s": ("recovery (stays inside the band)", "s"),
}
HILL_STEADY_RPM = 0.02  # the mean at R0 before a hill: 0.1 % of a 20 rpm uncontrolled drop
HILL_OUTLASTS_S = 1.0  # the board's load runs this much longer than the capture: the host's
# stop, not the load's end, closes the test (and the host's silence ends it at once)
HILL_MAX_DUTY = 0.5


class StepWatch:
    """Steps the setpoint after ``PRE_STEP_S`` of recorded standstill, finds the step in the
    stream (the first row at the new setpoint) and ends the capture ``seconds`` later."""

    def __init__(self, lnk: linkmod.Link, rpm: float, seconds: float):
        self.lnk, self.rpm, self.seconds = lnk, rpm, seconds
        self.sent = False
        self.t_step_s: float | None = None

    def __call__(self, row) -> str | None:
        if not self.sent and row.t_s >= PRE_STEP_S:
            settle.set_setpoint(self.lnk, self.rpm)
            self.sent = True
        if self.t_step_s is None and abs(row.setpoint_rpm - self.rpm) < 0.5 / RPM_ONE:
            self.t_step_s = row.t_s
        if self.t_step_s is not None and row.t_s - self.t_step_s >= self.seconds:
            return capture.COMPLETED
        return None


class HillWatch:
    """Starts the load after ``PRE_STEP_S`` of the speed held, finds its first control period in
    the stream (`load_started`) and ends the capture ``seconds`` later."""

    def __init__(self, lnk: linkmod.Link, hill_duty: float, seconds: float):
        self.lnk, self.hill_duty, self.seconds = lnk, hill_duty, seconds
        self.sent = False
        self.t_step_s: float | None = None

    def __call__(self, row) -> str | None:
        if not self.sent and row.t_s >= PRE_STEP_S:
            ms = round((self.seconds + HILL_OUTLASTS_S) * 1000)
            self.lnk.request(protocol.T_STEP, (protocol.TARGET_LOAD, _q15(self.hill_duty), ms))
            self.sent = True
            return None
        if self.sent and self.t_step_s is None and load_started(
                row.duty, row.p_duty + row.i_duty + row.d_duty, self.hill_duty):
            self.t_step_s = row.t_s
        if self.t_step_s is not None and row.t_s - self.t_step_s >= self.seconds:
            return capture.COMPLETED
        return None


def check_hill(hill_duty: float, from_rpm: float) -> None:
    """HostError unless ``hill_duty`` is a load the board takes at a held ``from_rpm``."""
    if not (math.isfinite(hill_duty) and 0 < abs(hill_duty) <= HILL_MAX_DUTY
            and _q15(hill_duty) != 0):
        raise HostError(f"--hill {hill_duty:g}: want a duty step, -{HILL_MAX_DUTY:g}.."
                        f"{HILL_MAX_DUTY:g} and not 0")
    if from_rpm <= 0:
        raise HostError("--hill needs a speed to hold against it: give --from-rpm")


def load_started(duty, pid_duty, hill_duty: float):
    """Where the applied duty has left the loop's own output by half the load (arrays too)."""
    return (duty - pid_duty) * math.copysign(1.0, hill_duty) > 0.5 * abs(hill_duty)


def hill_figures(run: RunLog, from_rpm: float, hill_duty: float, rate_hz: int,
                 dc_gain: float | None = None) -> dict:
    """The hill's figures from a run log of ``host step --hill`` (`host.tuning.engine.
    hill_metrics`, the tuner's own): from the load's first control period on, resampled on the
    control period; ``dc_gain`` (rpm/duty) sets the recovery band, else R0 over the mean duty
    before the load."""
    import numpy as np

    from host.tuning import engine  # only once there is something to measure

    cols = run.columns
    if "p_duty" not in cols:
        raise HostError("the log has no P, I, D columns: the load's start cannot be found")
    pid = cols["p_duty"] + cols["i_duty"] + cols["d_duty"]
    at = np.nonzero(load_started(run.duty, pid, hill_duty))[0]
    if at.size == 0:
        raise HostError(f"the log never shows the load of {hill_duty:g} duty: no hill to "
                        "measure")
    k0 = int(at[0])
    if dc_gain is None:
        before = run.duty[:k0]
        if before.size == 0 or not before.mean() > 0:
            raise HostError("the log shows no duty holding the speed before the load")
        dc_gain = from_rpm / float(before.mean())
    t = run.t_s[k0:] - run.t_s[k0]
    dt = 1.0 / rate_hz
    grid = np.arange(0.0, t[-1] + dt / 2, dt)
    if grid.size < 2:
        raise HostError("the log ends at the load: nothing to measure")
    speed = np.interp(grid, t, run.rpm[k0:])
    band = engine.hill_band_rpm(dc_gain, hill_duty)
    m = engine.hill_metrics(speed, from_rpm, band, dt)
    return {"hill_duty": hill_duty, "from_rpm": from_rpm, "horizon_s": round(float(grid[-1]), 6),
            "samples": int(grid.size), "recovery_band_rpm": band,
            "lost_frames": int(run.lost_before[k0:].sum()) if "lost_before" in cols else 0,
            "hill_iae_rpm_s": float(m.iae_rpm_s[0]), "hill_max_dev_rpm": float(m.max_dev_rpm[0]),
            "hill_recovery_s": float(m.recovery_s[0])}


def step_figures(run: RunLog, rpm: float, rate_hz: int, from_rpm: float = 0.0) -> dict:
    """The step's figures from a run log: `host.tuning.metrics.step_metrics` on the measured
    speed, of the change ``from_rpm`` -> ``rpm``.

    The log is cut at the first row at the new setpoint (t = 0) and resampled on the board's
    control period (lost frames interpolated; the count is reported).
    """
    import numpy as np

    from host.tuning import loopconfig, metrics  # only once there is something to measure

    at = np.nonzero(np.abs(run.setpoint_rpm - rpm) < 0.5 / RPM_ONE)[0]
    if at.size == 0:
        raise HostError(f"the log never shows the setpoint at {rpm:g} rpm: no step to measure")
    t0 = run.t_s[at[0]]
    t = run.t_s[at[0]:] - t0
    dt = 1.0 / rate_hz
    grid = np.arange(0.0, t[-1] + dt / 2, dt)
    if grid.size < 2:
        raise HostError("the log ends at the step: nothing to measure")
    speed = np.interp(grid, t, run.rpm[at[0]:])
    duty = np.interp(grid, t, run.duty[at[0]:])
    loop = metrics.LoopRun(t_s=grid, rpm=speed[:, None],
                              rpm_q4=np.rint(speed * RPM_ONE).astype(np.int64)[:, None],
                              duty_q27=np.rint(duty * DUTY_ONE).astype(np.int64)[:, None],
                              config=loopconfig.LoopConfig(rate_hz=rate_hz))
    figures = metrics.step_metrics(loop, rpm, from_rpm).row(0)
    figures["steady_state_error_rpm"] = figures["steady_state_error"] * (rpm - from_rpm)
    n = max(1, round(ACCEL_WINDOW_S * rate_hz))  # a current-limited start shows its limit here
    figures["accel_max_rpm_per_s"] = (float(np.max(np.abs(speed[n:] - speed[:-n]))) * rate_hz
                                      / n if speed.size > n else 0.0)
    return {"setpoint_rpm": rpm, "from_rpm": from_rpm, "horizon_s": round(float(grid[-1]), 6),
            "start_rpm": float(run.rpm[at[0]]), "samples": int(grid.size),
            "lost_frames": int(run.lost_before[at[0]:].sum()) if "lost_before" in run.columns
            else 0, **{k: figures[k] for k in FIGURES}}


def start_step(lnk: linkmod.Link, info: linkmod.BoardInfo, from_rpm: float, settle_s: float,
           steady_rpm: float, timeout_s: float | None) -> settle.Steady:
    """Standstill, or the loop steady at ``from_rpm``: inside the band, the mean within
    ``steady_rpm`` of it and not drifting; the window that said so (its means, duty noise)."""
    settle.set_setpoint(lnk, from_rpm)
    if from_rpm == 0:
        return settle.wait_steady(lnk, info, "the motor did not come to a standstill",
                                  settle_s, STANDSTILL_BAND_RPM,
                                  timeout_s or STANDSTILL_TIMEOUT_S, near_rpm=0)
    band = max(STEADY_BAND_RPM, 0.01 * from_rpm)
    return settle.wait_steady(lnk, info, f"the speed did not settle at {from_rpm:g} rpm",
                              settle_s, band, timeout_s or STEADY_TIMEOUT_S, near_rpm=from_rpm,
                              near_tol_rpm=steady_rpm, drift_rpm=steady_rpm)
