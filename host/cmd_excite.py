"""``host excite PORT``: run the firmware's identification excitation and record it in one go.

The firmware excites open loop on duty (``TARGET_DUTY``), around the duty it runs at when the
excitation starts, and refuses one that would clip.  So the motor is first brought to an
operating point in closed loop: ``--setpoint-rpm``, or by default the speed at which the loop
holds ``--duty`` (found from the measured steady states: a proportional guess, then secant
steps, each held for up to 1 s).  The loop then holds it until it is steady for ``--settle-s``:
the speed inside its band, its mean near the setpoint and not drifting by more than 0.1 % of
the swing the excitation will cause (`host.settle`).  The board's untuned default gains are
slow (an integral time of ~1.7 s on the bench, tens of seconds on the paper's plant and the
road), and a log that starts in a creep puts the creep into the model: with a 1 s settle the
bench's log started 3.8 rpm below its setpoint, the paper plant's 0.7 rpm, the road's 14 rpm
mid-oscillation.  Then the
excitation starts with the recording; the capture ends with it; the
excitation is stopped and the setpoint set to 0 whatever happens.  The CSV is what
``host identify`` reads; its header holds every excitation parameter.

Defaults for a hub motor on the bench (wheel lifted): PRBS of +-15 % duty around 40 %, bits of
50 ms (under half the mechanical time constant, 0.13 s on the emulator's motor, and a few times
the ~12 ms of actuation and hall-estimator delay), one full period of the longest sequence that
fits in ``--seconds`` (60 s: order 10, 1023 bits, 51.2 s) -- a whole period has a flat spectrum.
Measured on the emulator: DC gain within 0.1 % of the motor's, validation fit 97.7 %
(docs/identification.md).  The same defaults identify the road (rider and bike, time constant
~6 s: DC gain within 0.2 %, pole -0.161 s^-1) and the paper's plant (with ``host identify
--auto``: DC gain within 0.3 %, the slow pole and zero within 5 %) once the start is steady.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import click

from firmware import protocol_host as protocol
from firmware.fixedpoint import RPM_ONE
from host import capture, settle
from host import link as linkmod
from host.errors import HostError

DUTY_Q15 = 1 << 15
DUTY_MAX = 0.95  # the firmware's output limit (firmware.app Config.duty_max_pct)
OPERATING_TOLERANCE_DUTY = 0.02
OPERATING_ITERATIONS = 4
SEARCH_WINDOW_S = 1.0  # each trial point of the search holds still this long (at most)
BAND_RPM = 1.0  # the speed's range over the window: at least; 1 % of the setpoint above 100 rpm
NEAR_RPM = 2.0  # the start: its mean this near the setpoint, at least (1 % above 200 rpm)
DRIFT_OF_SWING = 1e-3  # the start may drift this fraction of the excitation's rpm swing
DRIFT_MIN_RPM = 1 / 32  # half the board's 1/16 rpm
FIRST_GUESS_RPM = 100.0
RPM_LIMITS = (10.0, 440.0)  # operating setpoints tried: above standstill, below the firmware's cap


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
    """The amplitude in the command's units: duty x 2**15, or rpm_q4 on the setpoint."""
    return round(amplitude * (DUTY_Q15 if target == protocol.TARGET_DUTY else RPM_ONE))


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


def _excitation(kind: str, amplitude: float, order: int | None, seed: int, bit_ms: float,
                f0: float, f1: float, seconds: float, rate_hz: int,
                target: int = protocol.TARGET_DUTY) -> Excitation:
    if kind == "prbs":
        return prbs(amplitude, order, seed, bit_ms, seconds, rate_hz, target)
    if kind == "step":
        return step(amplitude, seconds, target)
    return chirp(amplitude, f0, f1, seconds, rate_hz, target)


def _check_room(ex: Excitation, duty: float, amplitude: float) -> None:
    low = duty if ex.kind == "step" else duty - amplitude
    if low < 0 or duty + amplitude > DUTY_MAX:
        raise HostError(f"{ex.kind} of +-{amplitude:g} duty around {duty:.3f} would leave "
                        f"0..{DUTY_MAX:g}: lower --amplitude or move the operating point")


@click.command(name="excite")
@click.argument("port")
@click.option("--prbs", "kind", flag_value="prbs", default=True, help="PRBS (default).")
@click.option("--step", "kind", flag_value="step", help="A duty step.")
@click.option("--chirp", "kind", flag_value="chirp", help="A linear sine sweep f0 -> f1.")
@click.option("--amplitude", type=click.FloatRange(0, 0.5, min_open=True), default=0.15,
              show_default=True, help="Duty amplitude (fraction of full duty).")
@click.option("--closed-loop", is_flag=True,
              help="Excite the setpoint around a held speed, the board's loop closed "
                   "(for the road), instead of the duty.")
@click.option("--amplitude-rpm", type=click.FloatRange(0, 200, min_open=True), default=20.0,
              show_default=True, help="Setpoint amplitude with --closed-loop (rpm).")
@click.option("--duty", "--offset", "duty", type=click.FloatRange(0.02, DUTY_MAX), default=0.40,
              show_default=True, help="Operating duty to excite around.")
@click.option("--setpoint-rpm", type=click.FloatRange(*RPM_LIMITS), default=None,
              help="Operating point as a speed instead of --duty.")
@click.option("--order", type=click.IntRange(3, 16), default=None,
              help="PRBS register length (default: the longest whose period fits --seconds).")
@click.option("--seed", type=click.IntRange(1, 65535), default=1, show_default=True)
@click.option("--bit-ms", type=click.FloatRange(0, min_open=True), default=50.0,
              show_default=True, help="PRBS bit time.")
@click.option("--f0", type=float, default=0.05, show_default=True, help="Chirp start (Hz).")
@click.option("--f1", type=float, default=5.0, show_default=True, help="Chirp end (Hz).")
@click.option("--seconds", type=click.FloatRange(0.1, 600), default=60.0, show_default=True,
              help="Length of the excitation (a PRBS: its full period, at most this).")
@click.option("--settle-s", type=click.FloatRange(0.05, 60), default=2.0, show_default=True,
              help="How long the speed must hold still, without drifting, at the operating "
                   "point before the excitation.")
@click.option("--settle-timeout-s", type=click.FloatRange(0.1), default=60.0, show_default=True,
              help="Give up on an operating point that does not settle within this long.")
@click.option("-o", "--output", default="run.csv", show_default=True, help="Run log to write.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON on stdout.")
@click.option("--baud", default=115200, show_default=True, help="Line rate (ignored by USB CDC).")
def command(port: str, kind: str, amplitude: float, closed_loop: bool, amplitude_rpm: float,
            duty: float, setpoint_rpm: float | None, order: int | None, seed: int, bit_ms: float,
            f0: float, f1: float, seconds: float, settle_s: float, settle_timeout_s: float,
            output: str, as_json: bool, baud: int) -> None:
    """Excite the motor on PORT (the duty, open loop; or the setpoint with --closed-loop) and
    record the run for `host identify`."""
    if closed_loop:
        return _closed_loop(port, baud, kind, amplitude_rpm, duty, setpoint_rpm, order, seed,
                            bit_ms, f0, f1, seconds, settle_s, settle_timeout_s, output, as_json)
    with linkmod.Link(port, baud) as lnk:
        info = linkmod.hello(lnk)
        ex = _excitation(kind, amplitude, order, seed, bit_ms, f0, f1, seconds, info.rate_hz)
        failed = True
        try:
            summary, code, held = run_open_loop(lnk, info, ex, amplitude, setpoint_rpm, duty,
                                                settle_s, settle_timeout_s, output)
            failed = False
        finally:
            settle.finish(lnk, stop_test=True, failed=failed)
    _report(summary, code, ex, held, as_json)


def run_open_loop(lnk: linkmod.Link, info: linkmod.BoardInfo, ex: Excitation, amplitude: float,
                  setpoint_rpm: float | None, duty: float, settle_s: float,
                  settle_timeout_s: float, output: str) -> tuple[dict, int, float]:
    """Find and hold the operating point, steady, then record ``ex`` on the duty: (capture
    summary, interruption exit status, the duty held).  The caller puts the motor to rest."""
    point = Operating(lnk, info, settle_s, settle_timeout_s)
    found = point.hold(setpoint_rpm) if setpoint_rpm else point.find(duty)
    _check_room(ex, found[2], amplitude)
    sp, rpm, held = point.steady(found, amplitude)
    _check_room(ex, held, amplitude)
    meta = {"test": "excite", "excitation": ex.kind, "target": "duty",
            "amplitude_duty": amplitude, "offset_duty": round(held, 6),
            "operating_setpoint_rpm": sp, "operating_rpm": round(rpm, 4),
            "duration_s": ex.duration_s, **ex.meta}
    until = Until(lnk, ex, 1 / info.rate_hz)
    summary, code = capture.record(lnk, info, output, None, extra_meta=meta,
                                   on_start=until.start, watch=until, expected_s=ex.duration_s)
    return summary, code, held


def _closed_loop(port: str, baud: int, kind: str, amplitude_rpm: float, duty: float,
                 setpoint_rpm: float | None, order: int | None, seed: int, bit_ms: float,
                 f0: float, f1: float, seconds: float, settle_s: float, settle_timeout_s: float,
                 output: str, as_json: bool) -> None:
    from host import setpoint_excite

    with linkmod.Link(port, baud) as lnk:
        info = linkmod.hello(lnk)
        ex = _excitation(kind, amplitude_rpm, order, seed, bit_ms, f0, f1, seconds,
                         info.rate_hz, protocol.TARGET_SETPOINT)
        failed = True
        try:
            summary, code, held = setpoint_excite.run(lnk, info, ex, amplitude_rpm, setpoint_rpm,
                                                      duty, settle_s, settle_timeout_s, output)
            failed = False
        finally:
            settle.finish(lnk, stop_test=True, failed=failed)
    _report(summary, code, ex, held, as_json)


def _report(summary: dict, code: int, ex: Excitation, held: float, as_json: bool) -> None:
    summary.update(excitation=ex.kind, planned_s=round(ex.duration_s, 3),
                   offset_duty=round(held, 6))
    click.echo(json.dumps(summary) if as_json else capture.describe(summary),
               err=not as_json)
    if code:
        raise click.exceptions.Exit(code)
    capture.ended_early(summary, (capture.COMPLETED,))
    capture.check_losses(summary)
