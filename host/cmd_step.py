"""``host step PORT --rpm 250 [--from-rpm 200]``: a closed-loop step on the board, measured;
``host step PORT --from-rpm 200 --hill -0.05``: a hill (a load step) the board holds R0 against.

From standstill (setpoint 0, then the motor still for ``--settle-s``), or with ``--from-rpm R0``
from the loop holding R0 (setpoint R0, then the speed steady for ``--settle-s``: inside its band,
its mean within ``--steady-rpm`` of R0 and not drifting, `host.settle`), the setpoint steps to
``--rpm``; the capture engine of `host capture` records a little before the step and
``--seconds`` of board time after it; the setpoint goes back to 0 whatever happens.  The figures
are `host.closedloop`'s, the same the tuner predicts with (``host tune --from-rpm``), computed on
the measured speed from the step on, relative to R0.

With ``--hill DUTY`` the setpoint stays at R0: once steady, the board adds DUTY to its loop's
output before the power stage (the step kind `protocol.TARGET_LOAD`, run and bounded by the
firmware), and the figures are the hill's (`host.tuning.hill_metrics`, the tuner's own): IAE of
the speed's deviation from R0, its peak, and the recovery time into 10 % of the uncontrolled drop
K |DUTY| (K: the model's DC gain, or R0 over the duty that held it).  The load's first control
period is where the logged duty leaves the loop's own output (P + I + D of the extended
telemetry) by half the load.  ``--model`` adds the tuner's prediction for the board's gains and
loop beside each figure (both kinds of step).
"""

from __future__ import annotations

import json
import math

import click
import numpy as np

from firmware import protocol_host as p
from firmware.fixedpoint import DUTY_ONE, RPM_MAX_Q4, RPM_ONE
from host import capture, faults, motion, settle
from host import link as linkmod
from host.atomic import atomic_open
from host.errors import HostError
from host.runlog import RunLog, read_run

STANDSTILL_BAND_RPM = 1.0
STANDSTILL_TIMEOUT_S = 30.0  # a hub coasting down from speed with a rider takes a while
STEADY_BAND_RPM = 2.0  # at least; 1 % of R0 above 200 rpm (host excite's band)
# The tuner starts the step in steady state, and an ITAE over T seconds counts a residual offset
# c (a fraction of the step) as about c T^2 / 2: 0.3 % of a 10 rpm step is 0.006 over 2 s, a
# fifth of a good tuning's ITAE there.  So the mean must hold R0 to 0.1 % of the step (an
# integral loop's mean reading converges to the setpoint exactly; noise widens it, host.settle).
STEADY_OF_STEP = 1e-3
STEADY_WINDOW_MAX_S = 5.0  # at R0: the window is as long as the step is measured, up to this
STANDSTILL_WINDOW_S = 1.0
STEADY_TIMEOUT_S = 60.0  # a slow loop (the paper's plant) needs ~10-30 s of board time
RPM_MAX = RPM_MAX_Q4 / RPM_ONE
PRE_STEP_S = 0.1  # standstill or R0 recorded before the step: the log shows where it starts
HILL_STEADY_RPM = 0.02  # the mean at R0 before a hill: 0.1 % of a 20 rpm uncontrolled drop
HILL_OUTLASTS_S = 1.0  # the board's load runs this much longer than the capture: the host's
# stop, not the load's end, closes the test (and the host's silence ends it at once)
HILL_MAX_DUTY = 0.5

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


# hill figure -> (label, unit) in the order printed
HILL_FIGURES = {
    "hill_iae_rpm_s": ("IAE = integral |rpm - R0| dt", "rpm s"),
    "hill_max_dev_rpm": ("max deviation", "rpm"),
    "hill_recovery_s": ("recovery (stays inside the band)", "s"),
}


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
            self.lnk.request(p.T_STEP, (p.TARGET_LOAD, duty_q15(self.hill_duty), ms))
            self.sent = True
            return None
        if self.sent and self.t_step_s is None and load_started(
                row.duty, row.p_duty + row.i_duty + row.d_duty, self.hill_duty):
            self.t_step_s = row.t_s
        if self.t_step_s is not None and row.t_s - self.t_step_s >= self.seconds:
            return capture.COMPLETED
        return None


def duty_q15(duty: float) -> int:
    """A duty amplitude as the wire's duty x 2**15 (the load step's amplitude)."""
    return int(round(duty * (1 << 15)))


def load_started(duty, pid_duty, hill_duty: float):
    """Where the applied duty has left the loop's own output by half the load (arrays too)."""
    return (duty - pid_duty) * math.copysign(1.0, hill_duty) > 0.5 * abs(hill_duty)


def hill_figures(run: RunLog, from_rpm: float, hill_duty: float, rate_hz: int,
                 dc_gain: float | None = None) -> dict:
    """The hill's figures from a run log of ``host step --hill`` (`host.tuning.hill_metrics`):
    from the load's first control period on, resampled on the control period; ``dc_gain``
    (rpm/duty) sets the recovery band, else R0 over the mean duty before the load."""
    from host import tuning  # numpy and the tuner: only once there is something to measure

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
    band = tuning.hill_band_rpm(dc_gain, hill_duty)
    m = tuning.hill_metrics(speed, from_rpm, band, dt)
    return {"hill_duty": hill_duty, "from_rpm": from_rpm, "horizon_s": round(float(grid[-1]), 6),
            "samples": int(grid.size), "recovery_band_rpm": band,
            "lost_frames": int(run.lost_before[k0:].sum()) if "lost_before" in cols else 0,
            "hill_iae_rpm_s": float(m.iae_rpm_s[0]), "hill_max_dev_rpm": float(m.max_dev_rpm[0]),
            "hill_recovery_s": float(m.recovery_s[0])}


def predict(model_path: str, config: dict, q23: tuple[int, int, int], from_rpm: float,
            horizon_s: float, rpm: float | None = None, hill_duty: float | None = None,
            accel_limit: float | None = None) -> tuple[dict, float]:
    """(figures, the model's DC gain) that the tuner predicts for the board's gains ``q23`` on
    its loop (``config``: the board's `host.motion.board_config`) and the model: the setpoint
    step to ``rpm``, or the hill ``hill_duty`` at ``from_rpm``, over ``horizon_s``; with the
    power stage's current limit ``accel_limit`` (rpm/s) when given."""
    from host import closedloop, discrete, tuning
    from host.cmd_tune import load_model

    model = load_model(model_path)
    rate = config["rate_hz"]
    loop = closedloop.LoopConfig(rate_hz=rate, d_filter_hz=config["d_filter_hz"],
                                 duty_max_pct=config["duty_max_pct"],
                                 duty_slew_pct_per_s=config["duty_slew_pct_per_s"],
                                 slew_rpm_per_s=config["slew_rpm_per_s"])
    gains = np.array([q23], float) / (1 << 23)
    try:
        plant = discrete.with_input_delay(discrete.discretise(model.num, model.den, rate),
                                          int(round(model.dead_time_s * rate)))
        if hill_duty is None:
            problem = tuning.Problem(plant, loop, rpm, horizon_s, from_rpm=from_rpm,
                                     accel_limit_rpm_per_s=accel_limit)
            row = tuning.evaluate(problem, gains).metrics.row(0)
            row["steady_state_error_rpm"] = row["steady_state_error"] * (rpm - from_rpm)
            return row, closedloop.dc_gain(plant)
        problem = tuning.Problem(plant, loop, from_rpm, horizon_s, from_rpm=from_rpm,
                                 ride=tuning.Ride(hill_duty=hill_duty),
                                 accel_limit_rpm_per_s=accel_limit)
        m, _ = tuning.hill(problem, gains)
    except ValueError as exc:
        raise HostError(f"cannot predict the step on {model_path}: {exc}") from exc
    return ({"hill_iae_rpm_s": float(m.iae_rpm_s[0]), "hill_max_dev_rpm": float(m.max_dev_rpm[0]),
             "hill_recovery_s": float(m.recovery_s[0])}, closedloop.dc_gain(plant))


def step_figures(run: RunLog, rpm: float, rate_hz: int, from_rpm: float = 0.0) -> dict:
    """The step's figures from a run log: `host.closedloop.step_metrics` on the measured speed,
    of the change ``from_rpm`` -> ``rpm``.

    The log is cut at the first row at the new setpoint (t = 0) and resampled on the board's
    control period (lost frames interpolated; the count is reported).
    """
    from host import closedloop  # scipy: only once there is something to measure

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
    loop = closedloop.LoopRun(t_s=grid, rpm=speed[:, None],
                              rpm_q4=np.rint(speed * RPM_ONE).astype(np.int64)[:, None],
                              duty_q27=np.rint(duty * DUTY_ONE).astype(np.int64)[:, None],
                              config=closedloop.LoopConfig(rate_hz=rate_hz))
    figures = closedloop.step_metrics(loop, rpm, from_rpm).row(0)
    figures["steady_state_error_rpm"] = figures["steady_state_error"] * (rpm - from_rpm)
    n = max(1, round(ACCEL_WINDOW_S * rate_hz))  # a current-limited start shows its limit here
    figures["accel_max_rpm_per_s"] = (float(np.max(np.abs(speed[n:] - speed[:-n]))) * rate_hz
                                      / n if speed.size > n else 0.0)
    return {"setpoint_rpm": rpm, "from_rpm": from_rpm, "horizon_s": round(float(grid[-1]), 6),
            "start_rpm": float(run.rpm[at[0]]), "samples": int(grid.size),
            "lost_frames": int(run.lost_before[at[0]:].sum()) if "lost_before" in run.columns
            else 0, **{k: figures[k] for k in FIGURES}}


def plot(path: str, run: RunLog, title: str) -> None:
    """rpm and setpoint against time, and duty below; written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, (ax_rpm, ax_duty) = plt.subplots(2, 1, sharex=True, figsize=(8, 5.5),
                                          gridspec_kw={"height_ratios": [2, 1]})
    ax_rpm.plot(run.t_s, run.setpoint_rpm, label="setpoint", color="0.4", drawstyle="steps-post")
    ax_rpm.plot(run.t_s, run.rpm, label="rpm")
    ax_rpm.set_ylabel("speed (rpm)")
    ax_rpm.set_title(title)
    ax_rpm.legend(loc="lower right")
    ax_rpm.grid(True, alpha=0.3)
    ax_duty.plot(run.t_s, run.duty * 100, color="tab:red")
    ax_duty.set_ylabel("duty (%)")
    ax_duty.set_xlabel("time (s)")
    ax_duty.grid(True, alpha=0.3)
    fig.tight_layout()
    fmt = path.rsplit(".", 1)[-1].lower() if "." in path else "png"
    try:
        with atomic_open(path, "wb") as f:
            fig.savefig(f, format=fmt)
    except (OSError, ValueError) as exc:
        raise HostError(f"cannot write plot {path}: {exc}") from exc
    finally:
        plt.close(fig)


def _print_table(port: str, figures: dict) -> None:
    r0 = figures["from_rpm"]
    if "hill_duty" in figures:
        click.echo(f"hill on {port}: a load of {figures['hill_duty']:g} duty at {r0:g} rpm held, "
                   f"measured over {figures['horizon_s']:.2f} s after it (recovery band "
                   f"{figures['recovery_band_rpm']:.3g} rpm)")
        rows = HILL_FIGURES
    else:
        r1 = figures["setpoint_rpm"]
        start = "from rest" if r0 == 0 else "from steady state"
        click.echo(f"step on {port}: {r0:g} -> {r1:g} rpm {start}, measured over "
                   f"{figures['horizon_s']:.2f} s after the step (e = setpoint - rpm, "
                   f"r = the step {r1 - r0:g} rpm)")
        rows = FIGURES
    predicted = figures.get("predicted")
    if predicted:
        click.echo(f"  {'':40s} {'measured':>12s} {'predicted':>12s}")
    for key, (label, unit) in rows.items():
        texts = [_text(figures[key])]
        if predicted:
            texts.append(_text(predicted[key]) if key in predicted else "")
        click.echo(f"  {label:40s} " + " ".join(f"{t:>12s}" for t in texts) + f" {unit}")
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
@click.option("--seconds", type=click.FloatRange(0, 600, min_open=True), default=8.0,
              show_default=True, help="Board time recorded after the step.")
@click.option("--settle-s", type=click.FloatRange(0.05, 60), default=None,
              help=f"How long the motor must stand still (default {STANDSTILL_WINDOW_S:g} s), or "
                   "hold --from-rpm without drifting (default: --seconds, 1 to "
                   f"{STEADY_WINDOW_MAX_S:g} s), before the step.")
@click.option("--steady-rpm", type=float, default=None,
              help="With --from-rpm: how close the mean speed must hold it, and how little it "
                   f"may drift, before the step (default {STEADY_OF_STEP:.1%} of the step; "
                   "widened to the speed's own noise).")
@click.option("--settle-timeout-s", type=float, default=None,
              help=f"Give up waiting after this long (default {STANDSTILL_TIMEOUT_S:g} s for "
                   f"standstill, {STEADY_TIMEOUT_S:g} s at --from-rpm).")
@click.option("-o", "--output", default="step.csv", show_default=True, help="Run log to write.")
@click.option("--plot", "plot_path", default=None, help="Also draw the response (png, svg, pdf).")
@click.option("--json", "as_json", is_flag=True, help="Print the figures as JSON on stdout.")
@click.option("--baud", default=115200, show_default=True, help="Line rate (ignored by USB CDC).")
def command(port: str, rpm: float | None, from_rpm: float, hill_duty: float | None,
            model_path: str | None, accel_limit: float | None, seconds: float,
            settle_s: float | None,
            steady_rpm: float | None, settle_timeout_s: float | None, output: str,
            plot_path: str | None, as_json: bool, baud: int) -> None:
    """Step the speed setpoint from standstill (or --from-rpm) to --rpm on the board at PORT
    and measure it; or, with --hill, load the loop held at --from-rpm with a duty step.

    Prints rise time, settling time, overshoot, steady-state error, ITAE and IAE (normalised by
    the step, over the recorded horizon), or the hill's IAE, max deviation and recovery; the
    setpoint is 0 again afterwards.
    """
    from_rpm = round(from_rpm * RPM_ONE) / RPM_ONE  # the setpoint the board holds
    _check_kind(rpm, from_rpm, hill_duty)
    if steady_rpm is None:
        steady_rpm = (HILL_STEADY_RPM if rpm is None
                      else STEADY_OF_STEP * abs(rpm - from_rpm))
    elif not (math.isfinite(steady_rpm) and steady_rpm > 0):
        raise HostError(f"--steady-rpm {steady_rpm:g} must be a positive speed (rpm)")
    if settle_s is None:
        settle_s = (STANDSTILL_WINDOW_S if from_rpm == 0
                    else min(max(seconds, STANDSTILL_WINDOW_S), STEADY_WINDOW_MAX_S))
    if settle_timeout_s is not None and not (math.isfinite(settle_timeout_s)
                                             and 0.1 <= settle_timeout_s <= 3600):
        raise HostError(f"--settle-timeout-s {settle_timeout_s:g} must be 0.1 .. 3600 s")
    with linkmod.Link(port, baud) as lnk:
        info = linkmod.hello(lnk)
        config = motion.board_config(lnk)  # in rpm against the board's own limit
        if rpm is not None:
            motion.check_setpoint(rpm, config)
        motion.check_setpoint(from_rpm, config, "--from-rpm")
        q23 = tuple(lnk.request(p.T_GET_GAINS))  # the gains the prediction is of
        if hill_duty is None:
            meta = {"test": "step", "step_rpm": rpm}
            watch: StepWatch | HillWatch = StepWatch(lnk, rpm, seconds)
        else:
            meta = {"test": "hill", "hill_duty": hill_duty}
            watch = HillWatch(lnk, hill_duty, seconds)
        failed: BaseException | None = None
        try:
            _start(lnk, info, from_rpm, settle_s, steady_rpm, settle_timeout_s)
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
    run = read_run(output)
    cut = faults.blocking(int(np.bitwise_or.reduce(run.columns["faults"].astype(np.int64))))
    if cut:  # the board cut the duty during the step: the figures would measure the cut
        raise HostError(f"board on {port} latched a fault during the step: "
                        f"{faults.explain(cut, port)} ({output} holds the run)")
    predicted, dc_gain = None, None
    if model_path is not None:
        horizon_s = round(seconds * info.rate_hz) / info.rate_hz
        predicted, dc_gain = predict(model_path, config, q23, from_rpm, horizon_s, rpm,
                                     hill_duty, accel_limit)
    if hill_duty is None:
        figures = step_figures(run, rpm, info.rate_hz, from_rpm)
        title = f"step {from_rpm:g} -> {rpm:g} rpm ({port})"
    else:
        figures = hill_figures(run, from_rpm, hill_duty, info.rate_hz, dc_gain)
        title = f"hill {hill_duty:g} duty at {from_rpm:g} rpm ({port})"
    if predicted is not None:
        figures["predicted"] = {k: predicted[k] for k in (FIGURES if hill_duty is None
                                                          else HILL_FIGURES) if k in predicted}
    if plot_path:
        plot(plot_path, run, title)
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
        if not (math.isfinite(hill_duty) and 0 < abs(hill_duty) <= HILL_MAX_DUTY
                and duty_q15(hill_duty) != 0):
            raise HostError(f"--hill {hill_duty:g}: want a duty step, -{HILL_MAX_DUTY:g}.."
                            f"{HILL_MAX_DUTY:g} and not 0")
        if from_rpm <= 0:
            raise HostError("--hill needs a speed to hold against it: give --from-rpm")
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


def _start(lnk: linkmod.Link, info: linkmod.BoardInfo, from_rpm: float, settle_s: float,
           steady_rpm: float, timeout_s: float | None) -> None:
    """Standstill, or the loop steady at ``from_rpm``: inside the band, the mean within
    ``steady_rpm`` of it and not drifting."""
    settle.set_setpoint(lnk, from_rpm)
    if from_rpm == 0:
        settle.wait_steady(lnk, info, "the motor did not come to a standstill", settle_s,
                           STANDSTILL_BAND_RPM, timeout_s or STANDSTILL_TIMEOUT_S, near_rpm=0)
        return
    band = max(STEADY_BAND_RPM, 0.01 * from_rpm)
    settle.wait_steady(lnk, info, f"the speed did not settle at {from_rpm:g} rpm", settle_s,
                       band, timeout_s or STEADY_TIMEOUT_S, near_rpm=from_rpm,
                       near_tol_rpm=steady_rpm, drift_rpm=steady_rpm)
