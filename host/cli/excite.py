"""``host excite PORT``: run the firmware's identification excitation and record it in one go.

The firmware excites open loop on duty (``TARGET_DUTY``), around the duty it runs at when the
excitation starts, and refuses one that would clip.  So the motor is first brought to an
operating point in closed loop: ``--setpoint-rpm``, or by default the speed at which the loop
holds ``--duty`` (from the steady states it measures: a proportional guess, then secant steps,
each held for up to 1 s).  The loop then holds it until it is steady for ``--settle-s``: the
speed inside its band, its mean near the setpoint and not drifting by more than 0.1 % of the
swing the excitation will cause (`host.board.settle`), because the board's untuned default
gains are slow and a log that starts in a creep puts the creep into the model.  Then the
excitation starts with the recording and the capture ends with it; the excitation is stopped
and the setpoint set to 0 whatever happens.  The CSV is what ``host identify`` reads; its
header holds every excitation parameter.

The defaults are for a hub motor on the bench (wheel lifted): PRBS of +-15 % duty around 40 %,
bits of 50 ms (under half the motor's mechanical time constant and a few times the actuation
and hall-estimator delay), one full period of the longest sequence that fits in
``--seconds`` (a whole period has a flat spectrum).  docs/identification.md gives what they
identify on the emulator's bench motor, the road and the paper's plant.
"""

from __future__ import annotations

import json

import click

from firmware import protocol_host as protocol
from host.board import capture, experiments, settle
from host.board import link as linkmod

DUTY_MAX = experiments.DUTY_MAX


@click.command(name="excite")
@click.argument("port")
@click.option("--prbs", "kind", flag_value="prbs", default=True, help="PRBS (default).")
@click.option("--step", "kind", flag_value="step", help="A duty step.")
@click.option("--chirp", "kind", flag_value="chirp", help="A linear sine sweep f0 -> f1.")
@click.option("--amplitude", type=click.FloatRange(0, 0.5, min_open=True), default=0.15,
              show_default=True, help="Duty amplitude (fraction of full duty).")
@click.option("--closed-loop", is_flag=True,
              help="Excite the setpoint around a held speed with the board's loop closed "
                   "(on the road), instead of the duty.")
@click.option("--amplitude-rpm", type=click.FloatRange(0, 200, min_open=True), default=20.0,
              show_default=True, help="Setpoint amplitude with --closed-loop (rpm).")
@click.option("--duty", "--offset", "duty", type=click.FloatRange(0.02, DUTY_MAX), default=0.40,
              show_default=True, help="Operating duty to excite around.")
@click.option("--setpoint-rpm", type=click.FloatRange(*experiments.RPM_LIMITS), default=None,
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
    """Excite the motor on PORT (the duty, open loop; with --closed-loop the setpoint, the
    board's loop closed) and record the run for `host identify`."""
    if closed_loop:
        return _closed_loop(port, baud, kind, amplitude_rpm, duty, setpoint_rpm, order, seed,
                            bit_ms, f0, f1, seconds, settle_s, settle_timeout_s, output, as_json)
    with linkmod.Link(port, baud) as lnk:
        info = linkmod.hello(lnk)
        ex = experiments.excitation(kind, amplitude, order, seed, bit_ms, f0, f1, seconds,
                                    info.rate_hz)
        failed = True
        try:
            summary, code, held = experiments.run_open_loop(
                lnk, info, ex, amplitude, setpoint_rpm, duty, settle_s, settle_timeout_s, output)
            failed = False
        finally:
            settle.finish(lnk, stop_test=True, failed=failed)
    _report(summary, code, ex, held, as_json)


def _closed_loop(port: str, baud: int, kind: str, amplitude_rpm: float, duty: float,
                 setpoint_rpm: float | None, order: int | None, seed: int, bit_ms: float,
                 f0: float, f1: float, seconds: float, settle_s: float, settle_timeout_s: float,
                 output: str, as_json: bool) -> None:
    from host.board import setpoint_excite

    with linkmod.Link(port, baud) as lnk:
        info = linkmod.hello(lnk)
        ex = experiments.excitation(kind, amplitude_rpm, order, seed, bit_ms, f0, f1, seconds,
                                    info.rate_hz, protocol.TARGET_SETPOINT)
        failed = True
        try:
            summary, code, held = setpoint_excite.run(lnk, info, ex, amplitude_rpm, setpoint_rpm,
                                                      duty, settle_s, settle_timeout_s, output)
            failed = False
        finally:
            settle.finish(lnk, stop_test=True, failed=failed)
    _report(summary, code, ex, held, as_json)


def _report(summary: dict, code: int, ex: experiments.Excitation, held: float,
            as_json: bool) -> None:
    summary.update(excitation=ex.kind, planned_s=round(ex.duration_s, 3),
                   offset_duty=round(held, 6))
    click.echo(json.dumps(summary) if as_json else capture.describe(summary),
               err=not as_json)
    if code:
        raise click.exceptions.Exit(code)
    capture.ended_early(summary, (capture.COMPLETED,))
    capture.check_losses(summary)
