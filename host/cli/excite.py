"""``host excite PORT``: run the firmware's identification excitation and record it in one go.

The firmware excites open loop on duty (``TARGET_DUTY``), around the duty it runs at when the
excitation starts, and refuses one that would clip.  So the motor is first brought to an
operating point in closed loop: ``--setpoint-rpm``, or by default the speed at which the loop
holds ``--duty`` (found from the measured steady states: a proportional guess, then secant
steps, each held for up to 1 s).  The loop then holds it until it is steady for ``--settle-s``:
the speed inside its band, its mean near the setpoint and not drifting by more than 0.1 % of
the swing the excitation will cause (`host.board.settle`).  The board's untuned default gains are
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

import click

from host.board import capture, experiments, settle
from host.board import link as linkmod
from host.errors import HostError

DUTY_MAX = 0.95  # the firmware's output limit (firmware.config Config.duty_max_pct)


def _check_room(ex: experiments.Excitation, duty: float, amplitude: float) -> None:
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
def command(port: str, kind: str, amplitude: float, duty: float, setpoint_rpm: float | None,
            order: int | None, seed: int, bit_ms: float, f0: float, f1: float, seconds: float,
            settle_s: float, settle_timeout_s: float, output: str, as_json: bool,
            baud: int) -> None:
    """Excite the motor on PORT open loop (duty) and record the run for `host identify`."""
    with linkmod.Link(port, baud) as lnk:
        info = linkmod.hello(lnk)
        ex = experiments.excitation(kind, amplitude, order, seed, bit_ms, f0, f1, seconds,
                                    info.rate_hz)
        failed = True
        try:
            point = experiments.Operating(lnk, info, settle_s, settle_timeout_s)
            found = point.hold(setpoint_rpm) if setpoint_rpm else point.find(duty)
            _check_room(ex, found[2], amplitude)
            sp, rpm, held = point.steady(found, amplitude)
            _check_room(ex, held, amplitude)
            meta = {"test": "excite", "excitation": ex.kind, "target": "duty",
                    "amplitude_duty": amplitude, "offset_duty": round(held, 6),
                    "operating_setpoint_rpm": sp, "operating_rpm": round(rpm, 4),
                    "duration_s": ex.duration_s, **ex.meta}
            until = experiments.Until(lnk, ex, 1 / info.rate_hz)
            summary, code = capture.record(lnk, info, output, None, extra_meta=meta,
                                           on_start=until.start, watch=until,
                                           expected_s=ex.duration_s)
            failed = False
        finally:
            settle.finish(lnk, stop_test=True, failed=failed)
    summary.update(excitation=ex.kind, planned_s=round(ex.duration_s, 3),
                   offset_duty=round(held, 6))
    click.echo(json.dumps(summary) if as_json else capture.describe(summary),
               err=not as_json)
    if code:
        raise click.exceptions.Exit(code)
    capture.ended_early(summary, (capture.COMPLETED,))
    capture.check_losses(summary)
