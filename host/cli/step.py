"""``host step PORT --rpm 250 [--from-rpm 200]``: a closed-loop step on the board, measured;
``host step PORT --from-rpm 200 --hill -0.05``: a hill (a load step) the board holds R0 against.

From standstill (setpoint 0, then the motor still for ``--settle-s``), or with ``--from-rpm R0``
from the loop holding R0 (setpoint R0, then the speed steady for ``--settle-s``: inside its band,
its mean within ``--steady-rpm`` of R0 and not drifting, `host.board.settle`), the setpoint steps to
``--rpm``; the capture engine of `host capture` records a little before the step and
``--seconds`` of board time after it; the setpoint goes back to 0 whatever happens.  The figures
are `host.tuning.closedloop`'s, the same the tuner predicts with (``host tune --from-rpm``),
computed on the measured speed from the step on, relative to R0.

With ``--hill DUTY`` the setpoint stays at R0: once steady, the board adds DUTY to its loop's
output before the power stage (the step kind `protocol.TARGET_LOAD`, run and bounded by the
firmware), and the figures are the hill's (`host.tuning.engine.hill_metrics`, the tuner's own):
IAE of the speed's deviation from R0, its peak, and the recovery time into 10 % of the
uncontrolled drop K |DUTY| (K: the model's DC gain, or R0 over the duty that held it).  The
load's first control period is where the logged duty leaves the loop's own output (P + I + D of
the extended telemetry) by half the load.  ``--model`` adds the tuner's prediction for the
board's gains and loop beside each figure (both kinds of step).

From R0 (both kinds) also the duty noise: the duty's standard deviation about its straight
line over the steady window at R0 (``--settle-s``, 1 s at least by default: at 200 Hz some 200
samples whose correlation lasts a few control periods, so the std is known to ~10 %; the line
takes out the loop's last slow creep), beside, with ``--model``, the tuner's figure for the
board's gains (`host.tuning.plant.predict_step`): the hall estimator's speed noise at R0 (the
options `host tune` takes: ``--pole-pairs`` and ``--hall-avg``, by default the board's own,
``--edge-jitter-us``, or ``--noise-rpm``) times the H2 gain of C/(1 + L).
"""

from __future__ import annotations

import json
import math

import click

from firmware import protocol_host as protocol
from firmware.fixedpoint import RPM_MAX_Q4, RPM_ONE
from host import faults, plots
from host.board import capture, experiments, motion, settle, table
from host.board import link as linkmod
from host.errors import HostError
from host.files.runlog import read_run

RPM_MAX = RPM_MAX_Q4 / RPM_ONE
NOISE_FIGURE = ("duty_noise", "duty noise (std at R0 over {:g} s)", "1")


def _print_table(port: str, figures: dict) -> None:
    r0 = figures["from_rpm"]
    if "hill_duty" in figures:
        click.echo(f"hill on {port}: a load of {figures['hill_duty']:g} duty at {r0:g} rpm held, "
                   f"measured over {figures['horizon_s']:.2f} s after it (recovery band "
                   f"{figures['recovery_band_rpm']:.3g} rpm)")
        rows = experiments.HILL_FIGURES
    else:
        r1 = figures["setpoint_rpm"]
        start = "from rest" if r0 == 0 else "from steady state"
        click.echo(f"step on {port}: {r0:g} -> {r1:g} rpm {start}, measured over "
                   f"{figures['horizon_s']:.2f} s after the step (e = setpoint - rpm, "
                   f"r = the step {r1 - r0:g} rpm)")
        rows = experiments.FIGURES
    predicted = figures.get("predicted")
    if predicted:
        click.echo(f"  {'':40s} {'measured':>12s} {'predicted':>12s}")
    for key, (label, unit) in rows.items():
        texts = [_text(figures[key])]
        if predicted:
            texts.append(_text(predicted[key]) if key in predicted else "")
        click.echo(f"  {label:40s} " + " ".join(f"{t:>12s}" for t in texts) + f" {unit}")
    key, label, unit = NOISE_FIGURE
    if key in figures:
        texts = [_text(figures[key])] + ([_text(predicted[key]) if key in predicted else ""]
                                         if predicted else [])
        click.echo(f"  {label.format(figures['duty_noise_window_s']):40s} "
                   + " ".join(f"{t:>12s}" for t in texts) + f" {unit}")
    if figures["lost_frames"]:
        click.echo(f"  ({figures['lost_frames']} lost frames interpolated)")


def _text(value: float) -> str:
    return "not reached" if math.isinf(value) else f"{value:.4g}"


@click.command(name="step")
@click.argument("port")
@click.option("--rpm", type=click.FloatRange(0, RPM_MAX, min_open=True), default=None,
              help="Setpoint of the step (rpm).")
@click.option("--from-rpm", "from_rpm", type=click.FloatRange(0, RPM_MAX), default=0.0,
              show_default=True, help="Hold this speed until steady, then step (0: from rest).")
@click.option("--hill", "hill_duty", type=float, default=None, metavar="DUTY",
              help="Instead of --rpm: at --from-rpm held, the board adds this duty (e.g. -0.05, "
                   "a hill) to its loop's output; prints IAE, max deviation and recovery.")
@click.option("--model", "model_path", default=None, metavar="MODEL.json",
              help="Print the tuner's prediction for the board's gains on this model beside "
                   "each measured figure.")
@click.option("--accel-limit-rpm-per-s", "accel_limit", type=float, default=None,
              help="With --model: the power stage's current limit as the motor's acceleration "
                   "at it (host tune's option of the same name).")
@click.option("--noise-rpm", type=float, default=None,
              help="With --model: the speed measurement's noise std (rpm) the duty noise is "
                   "predicted from (default: the hall estimator's at --from-rpm, from "
                   "--pole-pairs, --hall-avg and --edge-jitter-us).")
@click.option("--pole-pairs", type=int, default=None,
              help="With --model: the motor's pole pairs (default: the board's).")
@click.option("--hall-avg", type=int, default=None,
              help="With --model: edges the hall estimator averages (default: the board's).")
@click.option("--edge-jitter-us", type=float, default=None,
              help="With --model: a hall edge's time-stamp jitter, its std in us (default: "
                   "host tune's, 20).")
@click.option("--seconds", type=click.FloatRange(0, 600, min_open=True), default=8.0,
              show_default=True, help="Board time recorded after the step.")
@click.option("--settle-s", type=click.FloatRange(0.05, 60), default=None,
              help="How long the motor must stand still (default "
                   f"{experiments.STANDSTILL_WINDOW_S:g} s), or "
                   "hold --from-rpm without drifting (default: --seconds, 1 to "
                   f"{experiments.STEADY_WINDOW_MAX_S:g} s), before the step.")
@click.option("--steady-rpm", type=float, default=None,
              help="With --from-rpm: how close the mean speed must hold it, and how little it "
                   "may drift, before the step (default "
                   f"{experiments.STEADY_OF_STEP:.1%} of the step; "
                   "widened to the speed's own noise).")
@click.option("--settle-timeout-s", type=float, default=None,
              help="Give up waiting after this long (default "
                   f"{experiments.STANDSTILL_TIMEOUT_S:g} s for "
                   f"standstill, {experiments.STEADY_TIMEOUT_S:g} s at --from-rpm).")
@click.option("-o", "--output", default="step.csv", show_default=True, help="Run log to write.")
@click.option("--plot", "plot_path", default=None, help="Also draw the response (png, svg, pdf).")
@click.option("--json", "as_json", is_flag=True, help="Print the figures as JSON on stdout.")
@click.option("--baud", default=115200, show_default=True, help="Line rate (ignored by USB CDC).")
def command(port: str, rpm: float | None, from_rpm: float, hill_duty: float | None,
            model_path: str | None, accel_limit: float | None, noise_rpm: float | None,
            pole_pairs: int | None, hall_avg: int | None, edge_jitter_us: float | None,
            seconds: float, settle_s: float | None, steady_rpm: float | None,
            settle_timeout_s: float | None, output: str, plot_path: str | None, as_json: bool,
            baud: int) -> None:
    """Step the speed setpoint from standstill (or --from-rpm) to --rpm on the board at PORT
    and measure it; or, with --hill, load the loop held at --from-rpm with a duty step.

    Prints rise time, settling time, overshoot, steady-state error, ITAE and IAE (normalised by
    the step, over the recorded horizon), or the hill's IAE, max deviation and recovery; from
    --from-rpm also the duty noise held there; the setpoint is 0 again afterwards.
    """
    from_rpm = round(from_rpm * RPM_ONE) / RPM_ONE  # the setpoint the board holds
    _check_kind(rpm, from_rpm, hill_duty)
    hall = {"--noise-rpm": noise_rpm, "--pole-pairs": pole_pairs, "--hall-avg": hall_avg,
            "--edge-jitter-us": edge_jitter_us}
    given = [k for k, v in hall.items() if v is not None]
    if given and model_path is None:
        raise HostError(f"{', '.join(given)} set the duty noise's prediction: give --model")
    if given and from_rpm == 0:
        raise HostError(f"{', '.join(given)}: the duty noise is measured at a held speed: "
                        "give --from-rpm")
    if noise_rpm is not None and len(given) > 1:
        raise HostError(f"--noise-rpm gives the noise: it takes no {', '.join(given[1:])}")
    model = None
    if model_path is not None:
        from host.cli.tune import load_model

        model = load_model(model_path)
    if steady_rpm is None:
        steady_rpm = (experiments.HILL_STEADY_RPM if rpm is None
                      else experiments.STEADY_OF_STEP * abs(rpm - from_rpm))
    elif not (math.isfinite(steady_rpm) and steady_rpm > 0):
        raise HostError(f"--steady-rpm {steady_rpm:g} must be a positive speed (rpm)")
    if settle_s is None:
        settle_s = (experiments.STANDSTILL_WINDOW_S if from_rpm == 0
                    else min(max(seconds, experiments.STANDSTILL_WINDOW_S),
                             experiments.STEADY_WINDOW_MAX_S))
    if settle_timeout_s is not None and not (math.isfinite(settle_timeout_s)
                                             and 0.1 <= settle_timeout_s <= 3600):
        raise HostError(f"--settle-timeout-s {settle_timeout_s:g} must be 0.1 .. 3600 s")
    with linkmod.Link(port, baud) as lnk:
        info = linkmod.hello(lnk)
        config = motion.board_config(lnk)  # in rpm against the board's own limit
        if rpm is not None:
            motion.check_setpoint(rpm, config)
        motion.check_setpoint(from_rpm, config, "--from-rpm")
        sigma_rpm = None  # the speed measurement's noise the duty noise is predicted from
        if model is not None and from_rpm > 0:
            from host.tuning import plant

            sigma_rpm = plant.measurement_noise_rpm(
                model, noise_rpm, config["pole_pairs"] if pole_pairs is None else pole_pairs,
                config["hall_n_avg"] if hall_avg is None else hall_avg,
                plant.EDGE_JITTER_US if edge_jitter_us is None else edge_jitter_us, from_rpm)
        q23 = tuple(lnk.request(protocol.T_GET_GAINS))  # the gains the prediction is of
        running = table.read(lnk)  # under a gain table: those of its entry for the step's
        if running is not None:  # setpoint (the hill's: the speed held)
            q23 = table.entry_gains(running.points, from_rpm if rpm is None else rpm)
        if hill_duty is None:
            meta: dict = {"test": "step", "step_rpm": rpm}
            watch: experiments.StepWatch | experiments.HillWatch = experiments.StepWatch(
                lnk, rpm, seconds)
        else:
            meta = {"test": "hill", "hill_duty": hill_duty}
            watch = experiments.HillWatch(lnk, hill_duty, seconds)
        failed: BaseException | None = None
        try:
            held = experiments.start_step(lnk, info, from_rpm, settle_s, steady_rpm,
                                          settle_timeout_s)
            summary, code = capture.record(
                lnk, info, output, None, extended=hill_duty is not None,
                extra_meta={**meta, "step_from_rpm": from_rpm, "step_seconds": seconds},
                watch=watch)
        except BaseException as exc:
            failed = exc
            raise
        finally:
            _to_rest(lnk, failed)
    click.echo(capture.describe(summary), err=True)
    if code:
        raise click.exceptions.Exit(code)
    capture.ended_early(summary, (capture.COMPLETED,))
    import numpy as np  # only once there is a log to read

    run = read_run(output)
    cut = faults.blocking(int(np.bitwise_or.reduce(run.columns["faults"].astype(np.int64))))
    if cut:  # the board cut the duty during the step: the figures would measure the cut
        raise HostError(f"board on {port} latched a fault during the step: "
                        f"{faults.explain(cut, port)} ({output} holds the run)")
    predicted, dc_gain = None, None
    if model is not None:
        from host.tuning import plant

        horizon_s = round(seconds * info.rate_hz) / info.rate_hz
        try:
            predicted, dc_gain = plant.predict_step(model, config, q23, from_rpm, horizon_s,
                                                    rpm, hill_duty, accel_limit, sigma_rpm)
        except ValueError as exc:
            raise HostError(f"cannot predict the step on {model_path}: {exc}") from exc
    if hill_duty is None:
        figures = experiments.step_figures(run, rpm, info.rate_hz, from_rpm)
        title = f"step {from_rpm:g} -> {rpm:g} rpm ({port})"
        names = experiments.FIGURES
    else:
        figures = experiments.hill_figures(run, from_rpm, hill_duty, info.rate_hz, dc_gain)
        title = f"hill {hill_duty:g} duty at {from_rpm:g} rpm ({port})"
        names = experiments.HILL_FIGURES
    if from_rpm > 0:  # the loop held R0 steady: its duty's noise there
        figures["duty_noise"] = held.duty_noise
        figures["duty_noise_window_s"] = settle_s
    if predicted is not None:
        figures["predicted"] = {k: predicted[k] for k in (*names, "duty_noise")
                                if k in predicted}
        if sigma_rpm is not None:
            figures["predicted"]["noise_rpm"] = sigma_rpm
    if plot_path:
        plots.step_run(plot_path, run, title)
    if as_json:
        click.echo(json.dumps(_finite(figures)))
    else:
        _print_table(port, figures)
    capture.check_losses(summary)


def _finite(figures: dict) -> dict:
    """JSON has no infinity: a figure not reached is null."""
    return {k: _finite(v) if isinstance(v, dict) else
            (None if isinstance(v, float) and math.isinf(v) else v) for k, v in figures.items()}


def _check_kind(rpm: float | None, from_rpm: float, hill_duty: float | None) -> None:
    """A setpoint step (--rpm) or a hill (--hill at --from-rpm), each well formed."""
    if (rpm is None) == (hill_duty is None):
        raise HostError("give --rpm (a setpoint step) or --hill (a load at --from-rpm), "
                        "not both or neither")
    if hill_duty is not None:
        experiments.check_hill(hill_duty, from_rpm)
    elif abs(rpm - from_rpm) < 0.5 / RPM_ONE:
        raise HostError(f"--rpm {rpm:g} and --from-rpm {from_rpm:g} are the same: no step")


def _to_rest(lnk: linkmod.Link, failed: BaseException | None) -> None:
    """Setpoint 0 and stream off whatever happened; a failure to do so is reported, beside
    the failure of the step if there was one (the user must know the motor may still run)."""
    failures = settle.to_rest(lnk, stop_test=False)
    if not failures:
        return
    rest = ("could not put the motor back to rest (" + "; ".join(failures)
            + "): set the setpoint to 0 by hand or cut the power")
    if failed is None:
        raise HostError(rest)
    first = str(failed) if isinstance(failed, HostError) else type(failed).__name__
    raise HostError(f"{first}; and then {rest}") from failed
