"""``host autotune PORT``: a relay (Åström–Hägglund) test on the board, Ku and Pu, ZN gains.

In closed loop at ``--setpoint-rpm`` the firmware's relay (``T_RELAY``) switches the duty
between bias +- d on the sign of the speed error, with a hysteresis eps (by default three times
the speed's largest sample-to-sample change at the operating point, at least 0.25 rpm); the
speed then oscillates near the loop's phase crossover.  The board measures
`firmware.config.Config`'s ``relay_cycles`` cycles after its start transient and ends the relay.
The host records the test with the capture engine and measures each cycle itself, between upward
crossings of the setpoint interpolated between samples (`host.tuning.zn.relay_cycles`): a control
period is ~5 % of the bench motor's period, so whole samples would jitter the period by that
much.  Its estimate is the mean of the last ``--cycles`` cycles, refused while the oscillation
still drifts by more than 10 % between their halves; ``Ku = 4 d / (pi sqrt(a**2 - eps**2))``,
``Pu`` the mean period.  The board's own estimate (``T_RELAY_RESULT``, from whole control
periods and sampled peaks) is reported beside it, with a warning when the two differ by more
than 10 %, and warnings when the oscillation is within twice the hysteresis or within 16 steps
of the speed's resolution (1/16 rpm): then the hysteresis or the quantisation, not the loop,
sets a and Pu.

Abort rules, each ending the test at once: over-speed (``--max-rpm``), the speed leaving the
setpoint by more than ``--max-amplitude-rpm``, a stopping fault on the board, the board
aborting its relay (its state in the relay result says why), no end of the relay within
``--timeout-s``.  STOP and setpoint 0 always follow.

With ``-o``: gains.json (method "relay-zn", the classic PID rule).  Its predicted figures and
margins come from a first-order-plus-dead-time model fitted to what the test measured -- the
static gain between two steady states (at 80 % and 100 % of the setpoint) and the relay's point
of the Nyquist curve, G(j 2 pi / Pu) = -1 / Ku -- run on the firmware's fixed-point loop.
"""

from __future__ import annotations

import json
import math

import click

from firmware import protocol_host as protocol
from firmware.config import Config, duty_limits_q27
from firmware.fixedpoint import DUTY_ONE, RPM_ONE
from firmware.fixedpoint_host import gain_to_q23
from firmware.pid import period_us
from host import faults
from host.board import capture, settle
from host.board import link as linkmod
from host.errors import HostError
from host.files import gainsfile
from host.files.readfile import sha256_hex
from host.tuning import zn

DUTY_MAX = 0.95  # the firmware's output limit
STATIONARY_DRIFT = 0.10  # the kept cycles' halves agree within this (periods and amplitudes)
AGREE = 0.10  # the board's and the host's Ku and Pu: a warning beyond this
HYSTERESIS_MIN_RPM = 0.25  # 4 steps of the speed's resolution
HYSTERESIS_NOISE = 3.0  # default hysteresis: this times the speed's largest step at the setpoint
RESOLUTION_RPM = 1 / RPM_ONE
RESOLUTION_STEPS = 16  # an oscillation within this many resolution steps is warned about
STOPPING_FAULTS = protocol.FAULT_ESTOP | protocol.FAULT_HALL | protocol.FAULT_BRAKE
METHOD = "relay-zn"
BOARD_ABORTS = {
    protocol.RELAY_ABORT_OVERSPEED: "over-speed",
    protocol.RELAY_ABORT_TIMEOUT: "no oscillation of its cycles within its timeout",
    protocol.RELAY_ABORT_AMPLITUDE: "the speed left the setpoint by more than its limit",
}


def end_rows(d: float, rate_hz: int) -> int:
    """Rows of duty within d/2 of the bias that mean the relay has ended: 3 more than a switch
    spends there while the firmware's duty slew (`firmware.config.Config`) ramps it."""
    cfg = Config()
    slew = duty_limits_q27(cfg.duty_max_pct, cfg.duty_slew_pct_per_s, rate_hz)[1] / DUTY_ONE
    return 3 + math.ceil(d / slew)


class RelayWatch:
    """Applies the abort rules row by row, follows the relay's switches from the duty, keeps
    the rows from the relay's second switch to its end, and says 'completed' at its end (the
    duty back near the bias for ``end_rows`` rows once the relay has driven it)."""

    def __init__(self, bias_duty: float, d: float, setpoint_rpm: float, timeout_s: float,
                 max_rpm: float, max_amplitude_rpm: float, end_rows: int):
        self.bias, self.d, self.sp = bias_duty, d, setpoint_rpm
        self.end_rows = end_rows
        self.timeout_s = timeout_s
        self.max_rpm, self.max_amp = max_rpm, max_amplitude_rpm
        self.high: bool | None = None
        self.off_rows = 0
        self.switches = 0
        self.t_s: list[float] = []
        self.rpm: list[float] = []
        self.ended = False

    def __call__(self, row) -> str | None:
        abort = self._abort(row)
        if abort:
            return "aborted: " + abort
        if self.switches >= 2:
            self.t_s.append(row.t_s)
            self.rpm.append(row.rpm)
        offset = row.duty - self.bias
        if abs(offset) < self.d / 2:
            self.off_rows += 1
            if self.high is not None and self.off_rows >= self.end_rows:  # the board ended it
                del self.t_s[max(0, len(self.t_s) - self.off_rows):]
                del self.rpm[len(self.t_s):]
                self.ended = True
                return capture.COMPLETED
            return None
        self.off_rows = 0
        high = offset > 0
        if self.high is not None and high != self.high:
            self.switches += 1
        self.high = high
        return None

    def _abort(self, row) -> str | None:
        if row.rpm > self.max_rpm:
            return f"over-speed {row.rpm:.1f} rpm > {self.max_rpm:g} rpm"
        if abs(row.rpm - self.sp) > self.max_amp:
            return (f"the speed left the setpoint by {abs(row.rpm - self.sp):.1f} rpm "
                    f"> {self.max_amp:g} rpm: lower --amplitude")
        if row.faults & STOPPING_FAULTS:
            return f"the board reports faults {', '.join(faults.names(row.faults))}"
        if row.t_s > self.timeout_s:
            return (f"the relay did not end within {self.timeout_s:g} s "
                    f"({self.switches} switches)")
        return None


def auto_hysteresis(op: settle.Steady) -> float:
    """The default hysteresis: HYSTERESIS_NOISE times the largest sample-to-sample change of the
    speed in the operating point's steady window (its noise: a slow approach changes little per
    sample), at least HYSTERESIS_MIN_RPM, in whole rpm_q4 steps."""
    rpms = [r[1] for r in op.rows]
    jump = max((abs(b - a) for a, b in zip(rpms, rpms[1:], strict=False)), default=0.0)
    eps = max(HYSTERESIS_MIN_RPM, HYSTERESIS_NOISE * jump)
    return math.ceil(eps * RPM_ONE) / RPM_ONE


def board_estimate(lnk: linkmod.Link, rate_hz: int) -> dict:
    """The board's own relay result (``T_RELAY_RESULT``): its state, cycles, a, Ku and Pu."""
    names = protocol.REPLY[protocol.T_RELAY_RESULT][1]
    raw = lnk.request(protocol.T_RELAY_RESULT)
    res = dict(zip(names, raw, strict=True))
    out = {"state": res["state"], "cycles": res["cycles"],
           "amplitude_rpm": res["pp_sum_rpm_q4"] / (2 * RPM_ONE * res["cycles"])
           if res["cycles"] else None, "ku": None, "pu_s": None}
    ult = protocol.relay_ultimate(raw, period_us(rate_hz))
    if ult is not None:
        out["ku"], out["pu_s"] = ult
    return out


def hysteresis_phase_deg(a_rpm: float, eps: float) -> float:
    """The phase the hysteresis leaves the oscillation above -180 deg: asin(eps / a)."""
    return math.degrees(math.asin(min(1.0, eps / a_rpm)))


def warnings(a_rpm: float, eps: float, ult: zn.Ultimate, board: dict) -> list[str]:
    """What makes this Ku and Pu doubtful (module doc), one sentence each."""
    out = []
    if a_rpm < 2 * eps:
        out.append(f"the oscillation a = {a_rpm:.3g} rpm is within twice the hysteresis "
                   f"({eps:g} rpm): the hysteresis, not the loop, sets a and Pu "
                   "(lower --hysteresis-rpm or raise --amplitude)")
    if a_rpm < RESOLUTION_STEPS * RESOLUTION_RPM:
        out.append(f"the oscillation a = {a_rpm:.3g} rpm is within {RESOLUTION_STEPS} steps of "
                   f"the speed's {RESOLUTION_RPM:g} rpm resolution: raise --amplitude")
    if board["ku"] is None:
        out.append("the board gives no Ku of its own (its oscillation is not above the "
                   "hysteresis)")
    else:
        for name, mine, theirs in (("Ku", ult.ku, board["ku"]), ("Pu", ult.pu_s, board["pu_s"])):
            if abs(theirs - mine) > AGREE * mine:
                out.append(f"the board's {name} {theirs:.4g} and the host's {mine:.4g} differ "
                           f"by more than {AGREE:.0%}")
    return out


def write_gains(path: str, row: dict, rate_hz: int, setpoint_rpm: float, csv_path: str) -> None:
    from host.tuning import relay  # numpy, numba: only to write the gains

    q23 = [gain_to_q23(row[k]) for k in ("kp", "ki", "kd")]
    digest = sha256_hex(csv_path)
    objective = {"name": "none: Ziegler-Nichols PID rule from a relay test",
                 "horizon_s": relay.PREDICTION_HORIZON_S, "setpoint_rpm": setpoint_rpm,
                 "units": "predicted on a first-order-plus-dead-time fit of the test"}
    method_row = {k: v for k, v in row.items() if k in gainsfile.METHOD_FIELDS}
    gainsfile.write(path, gainsfile.Gains(*q23, METHOD, rate_hz, Config.d_filter_hz, objective,
                                          digest, {METHOD: method_row}))


def _steady(lnk, info, rpm: float, settle_s: float, timeout_s: float) -> settle.Steady:
    """The loop steady at ``rpm``: inside a band of 1 % (at least 1 rpm), its mean within the
    band of ``rpm`` and not creeping (a tenth of the band between the window's halves), so a
    slow mode does not drift under the relay's oscillation (`host.board.settle`)."""
    settle.set_setpoint(lnk, rpm)
    band = max(1.0, 0.01 * rpm)
    return settle.wait_steady(lnk, info, f"the speed did not settle at {rpm:g} rpm", settle_s,
                              band, timeout_s, near_rpm=rpm, drift_rpm=band / 10)


def _print(ult: zn.Ultimate, a_rpm: float, d: float, eps: float, cycles: int,
           board: dict) -> None:
    click.echo(f"relay d = {d:g} duty, hysteresis {eps:g} rpm: the loop's point at "
               f"{-180 + hysteresis_phase_deg(a_rpm, eps):.1f} deg, not -180")
    click.echo(f"host : a = {a_rpm:.4g} rpm, Ku = 4 d / (pi sqrt(a^2 - eps^2)) = {ult.ku:.6g} "
               f"duty/rpm, Pu = {ult.pu_s:.4f} s (last {cycles} cycles, interpolated)")
    if board["ku"] is not None:
        click.echo(f"board: a = {board['amplitude_rpm']:.4g} rpm, Ku = {board['ku']:.6g} "
                   f"duty/rpm, Pu = {board['pu_s']:.4f} s ({board['cycles']} cycles, whole "
                   "control periods)")
    click.echo(f"{'rule':20s} {'kp':>12s} {'ki':>12s} {'kd':>12s}   (duty/rpm, /s, s)")
    for row in zn.table(ult):
        click.echo(f"{row.rule:20s} {row.kp:12.6g} {row.ki:12.6g} {row.kd:12.6g}")


@click.command(name="autotune")
@click.argument("port")
@click.option("--amplitude", type=click.FloatRange(0, 0.5, min_open=True), default=0.1,
              show_default=True, help="Relay amplitude d (duty fraction).")
@click.option("--hysteresis-rpm", type=click.FloatRange(0, 199), default=None,
              help="Relay hysteresis (default: three times the speed's largest sample-to-"
                   "sample change at the setpoint, at least 0.25 rpm).")
@click.option("--setpoint-rpm", type=click.FloatRange(10, 440), default=200.0,
              show_default=True, help="Operating point of the test.")
@click.option("--cycles", type=click.IntRange(2, 50), default=6, show_default=True,
              help="Last cycles the host averages (the firmware's relay runs 4 as its start "
                   "transient, then measures 10).")
@click.option("--timeout-s", type=click.FloatRange(0.1), default=70.0, show_default=True,
              help="Abort when the relay has not ended by then (board time; the board's own "
                   "timeout is 60 s).")
@click.option("--max-rpm", type=click.FloatRange(0), default=450.0, show_default=True,
              help="Over-speed abort.")
@click.option("--max-amplitude-rpm", type=click.FloatRange(0, min_open=True), default=50.0,
              show_default=True, help="Abort when the speed leaves the setpoint by more.")
@click.option("--settle-s", type=click.FloatRange(0.05, 60), default=1.0, show_default=True)
@click.option("--settle-timeout-s", type=click.FloatRange(0.1), default=60.0, show_default=True)
@click.option("--csv", "csv_path", default="relay.csv", show_default=True,
              help="Run log of the test.")
@click.option("-o", "--output", default=None, help="Write gains.json (method relay-zn).")
@click.option("--json", "as_json", is_flag=True, help="Print Ku, Pu and the table as JSON.")
@click.option("--baud", default=115200, show_default=True, help="Line rate (ignored by USB CDC).")
def command(port: str, amplitude: float, hysteresis_rpm: float | None, setpoint_rpm: float,
            cycles: int, timeout_s: float, max_rpm: float, max_amplitude_rpm: float,
            settle_s: float, settle_timeout_s: float, csv_path: str, output: str | None,
            as_json: bool, baud: int) -> None:
    """Relay-test the speed loop on PORT: Ku, Pu and the Ziegler–Nichols gains."""
    low = None
    with linkmod.Link(port, baud) as lnk:
        info = linkmod.hello(lnk)
        failed = True
        try:
            if output:  # the static gain for the gains file's model: a steady state below
                low = _steady(lnk, info, 0.8 * setpoint_rpm, settle_s, settle_timeout_s)
            op = _steady(lnk, info, setpoint_rpm, settle_s, settle_timeout_s)
            eps = auto_hysteresis(op) if hysteresis_rpm is None else hysteresis_rpm
            if op.duty - amplitude < 0 or op.duty + amplitude > DUTY_MAX:
                raise HostError(f"relay of +-{amplitude:g} around duty {op.duty:.3f} would "
                                f"leave 0..{DUTY_MAX:g}: lower --amplitude")
            watch = RelayWatch(op.duty, amplitude, setpoint_rpm, timeout_s, max_rpm,
                               max_amplitude_rpm, end_rows(amplitude, info.rate_hz))
            values = (round(amplitude * (1 << 15)), round(eps * RPM_ONE))
            summary, code = capture.record(
                lnk, info, csv_path, None, watch=watch,
                extra_meta={"test": "relay", "relay_amplitude_duty": amplitude,
                            "relay_hysteresis_rpm": eps, "setpoint_rpm": setpoint_rpm,
                            "bias_duty": round(op.duty, 6)},
                on_start=lambda: lnk.request(protocol.T_RELAY, values))
            board = board_estimate(lnk, info.rate_hz) if watch.ended else None
            failed = False
        finally:
            settle.finish(lnk, stop_test=True, failed=failed)
    if code:
        raise click.exceptions.Exit(code)
    where = f"relay test on {port}"
    if board is None:
        raise HostError(f"{where}: {summary['stop_reason']} (log in {csv_path})")
    if board["state"] != protocol.RELAY_DONE:
        why = BOARD_ABORTS.get(board["state"], f"state {board['state']}")
        raise HostError(f"{where}: the board aborted its relay after {board['cycles']} cycles: "
                        f"{why} (log in {csv_path})")
    capture.check_losses(summary)
    measured = zn.relay_cycles(watch.t_s, watch.rpm, setpoint_rpm, max(eps, RESOLUTION_RPM))
    try:
        a_rpm, pu_s = zn.relay_fit(measured, cycles, STATIONARY_DRIFT)
        ult = zn.relay_ultimate(amplitude, a_rpm, pu_s, eps)
    except ValueError as exc:
        raise HostError(f"{where}: {exc} (log in {csv_path})") from None
    notes = warnings(a_rpm, eps, ult, board)
    if as_json:
        click.echo(json.dumps({"ku": ult.ku, "pu_s": ult.pu_s, "amplitude_rpm": a_rpm,
                               "relay_amplitude_duty": amplitude, "hysteresis_rpm": eps,
                               "hysteresis_phase_deg": hysteresis_phase_deg(a_rpm, eps),
                               "cycles": cycles, "board": board, "warnings": notes,
                               "table": [r.__dict__ for r in zn.table(ult)]}))
    else:
        _print(ult, a_rpm, amplitude, eps, cycles, board)
    for note in notes:
        click.echo(f"host: warning: {note}", err=True)
    if output:
        assert low is not None
        dd = op.duty - low.duty
        if abs(dd) < 1e-3:
            raise HostError("the duty hardly differs between 80 % and 100 % of the setpoint: "
                            f"no static gain to model the loop with; {output} not written")
        from host.tuning import relay

        row = relay.predict((op.rpm - low.rpm) / dd, ult, zn.tune(ult, "pid"), info.rate_hz,
                            setpoint_rpm)
        write_gains(output, row, info.rate_hz, setpoint_rpm, csv_path)
        click.echo(f"{output}: method {METHOD}; predicted on K e^-Ls/(tau s + 1), "
                   f"K {row['model']['static_gain']:.4g} rpm/duty, "
                   f"tau {row['model']['tau_s']:.4g} s, L {row['model']['dead_time_s']:.4g} s: "
                   f"overshoot {row['overshoot_percent']:.1f} %, "
                   f"gain margin {row['gain_margin_db']:.1f} dB, "
                   f"phase margin {row['phase_margin_deg']:.1f} deg", err=True)
