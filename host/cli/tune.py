"""``host tune model.json``: gains for the ride, judged on the board's loop, beside the rules.

The default objective, ``ride``, scores a small step and a hill at the operating point and the
duty's noise from the hall estimator, under hard limits (Ms, margins, settling); the paper's
objectives (``itae``, ``iae``, ``ise``, ``itse``) score one step.  Every method -- Ziegler–
Nichols from the discrete loop (and from a relay test with ``--relay``), SIMC and AMIGO from
the model, the firefly -- is scored the same way, and only a set that meets every hard limit
is chosen.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import click

from firmware.config import Config as FirmwareConfig
from firmware.fixedpoint import DUTY_ONE
from host.cli.tune_methods import FireflyRuns, load_model
from host.cli.tune_methods import check_gate as _check_gate
from host.cli.tune_methods import gains_doc as _gains_doc
from host.cli.tune_methods import limits_text as _limits_text
from host.cli.tune_methods import run_methods as _run_methods
from host.errors import HostError
from host.files import gainsfile
from host.tuning import choice, engine, firefly, limits, loopconfig, objectives, plant, zn


def predict(model_path: str, gains: gainsfile.Gains, q23: tuple[int, int, int],
            from_rpm: float, to_rpm: float, horizon_s: float) -> tuple[dict, dict]:
    """`host.board.trial.predict` on the model in ``model_path`` (push --model, trial --model)."""
    from host.board import trial

    try:
        return trial.predict(load_model(model_path), gains, q23, from_rpm, to_rpm, horizon_s)
    except ValueError as exc:
        raise HostError(f"cannot predict the trial on {model_path}: {exc}") from exc


def _parse_bounds(text: str | None) -> firefly.Bounds | None:
    """``kp_lo:kp_hi,ki_lo:ki_hi,kd_lo:kd_hi`` (physical units) -> Bounds."""
    if text is None:
        return None
    try:
        pairs = [tuple(float(v) for v in part.split(":")) for part in text.split(",")]
        if len(pairs) != 3 or any(len(p) != 2 for p in pairs):
            raise ValueError
        return firefly.Bounds.from_ranges([p[0] for p in pairs], [p[1] for p in pairs])
    except ValueError as exc:
        raise HostError(f"--bounds {text!r}: want kp_lo:kp_hi,ki_lo:ki_hi,kd_lo:kd_hi with "
                        f"0 <= lo < hi, finite{': ' + str(exc) if str(exc) else ''}") from exc


def _parse_relay(text: str | None) -> zn.Ultimate | None:
    """``KU,PU`` (duty/rpm, s) or a relay JSON file holding ``ku`` and ``pu_s``."""
    if text is None:
        return None
    try:
        if Path(text).is_file():
            doc = json.loads(Path(text).read_text(encoding="utf-8"))
            ku, pu = doc["ku"], doc["pu_s"]
        else:
            ku, pu = text.split(",")
        ku, pu = float(ku), float(pu)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise HostError(f"--relay {text!r}: want KU,PU (duty/rpm, s) or a relay JSON file "
                        "with ku and pu_s") from exc
    if not (math.isfinite(ku) and math.isfinite(pu) and ku > 0 and pu > 0):
        raise HostError(f"--relay {text!r}: Ku and Pu must be finite and > 0")
    return zn.Ultimate(ku, pu, 2 * math.pi / pu, "relay test")


@click.command(name="tune")
@click.argument("model_path", metavar="MODEL.json", required=False)
@click.option("--schedule", "survey_path", default=None,
              help="A survey.json of `host survey` instead of MODEL.json: tune each speed, "
                   "write a gain table by speed when it pays (docs/tuning.md).")
@click.option("--method", type=click.Choice(("zn", "rules", "firefly", "all")), default="all",
              show_default=True, help="zn: Ziegler–Nichols; rules: SIMC and AMIGO.")
@click.option("--objective", type=click.Choice(tuple(objectives.OBJECTIVES)), default="ride",
              show_default=True, help="ride: step, hill and duty noise at the operating "
                                      "point (docs/tuning.md); the others: one step.")
@click.option("--setpoint", "setpoint_rpm", type=float, default=None,
              help="Setpoint after the step in rpm (default: ride 5 % above --from-rpm, "
                   "else half the speed at full duty).")
@click.option("--from-rpm", "from_rpm", type=float, default=None,
              help="Speed the step starts from, the loop steady there (0: from rest; default: "
                   "ride the model's operating point, else 0).")
@click.option("--horizon", "horizon_s", type=float, default=10.0, show_default=True,
              help="Step (and hill) length in s.")
@click.option("--max-ms", type=float, default=limits.MAX_MS, show_default=True,
              help="Hard limit on the peak sensitivity max |1/(1+L)|.")
@click.option("--max-duty-noise", type=float, default=limits.MAX_DUTY_NOISE,
              show_default=True,
              help="Hard limit on the duty's std from the speed measurement's noise "
                   "(fraction of full duty: the table's duty noise; docs/tuning.md).")
@click.option("--hill", "hill_duty", type=float, default=-0.05, show_default=True,
              help="The hill: a duty step at the plant's input (negative: uphill).")
@click.option("--noise-rpm", type=float, default=None,
              help="Std of the speed measurement's noise in rpm (default: the hall "
                   "estimator's at the operating point, from --pole-pairs, --hall-avg and "
                   "--edge-jitter-us).")
@click.option("--pole-pairs", type=int, default=FirmwareConfig.pole_pairs, show_default=True)
@click.option("--hall-avg", type=int, default=FirmwareConfig.hall_n_avg, show_default=True,
              help="Edges the hall estimator averages.")
@click.option("--edge-jitter-us", type=float, default=plant.EDGE_JITTER_US, show_default=True,
              help="Std of a hall edge's time stamp error (IRQ latency), us.")
@click.option("--relay", "relay_text", default=None,
              help="A relay test's KU,PU (or its JSON): adds its Ziegler–Nichols set.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--runs", type=click.IntRange(1, 100), default=1, show_default=True,
              help="Firefly runs from seeds SEED, SEED+1, ...; the lowest cost is kept. The "
                   "paper's study is one run; a few make an unlucky seed's basin unlikely.")
@click.option("--rate-hz", type=int, default=FirmwareConfig.rate_hz, show_default=True)
@click.option("--d-filter-hz", type=int, default=FirmwareConfig.d_filter_hz, show_default=True)
@click.option("--duty-max-pct", type=int, default=FirmwareConfig.duty_max_pct,
              show_default=True, help="The board's duty limit (firmware Config.duty_max_pct).")
@click.option("--duty-slew-pct-per-s", type=int, default=FirmwareConfig.duty_slew_pct_per_s,
              show_default=True, help="The board's duty slew (Config.duty_slew_pct_per_s).")
@click.option("--accel-limit-rpm-per-s", "accel_limit", type=float, default=None,
              help="The power stage's current limit, as the motor's acceleration at it (rpm/s, "
                   "the slope of a current-limited start in a log: `host step` prints it); the "
                   "loop scored limits the plant's input accordingly (docs/tuning.md).")
@click.option("--delay", "delay_samples", type=int, default=1, show_default=True,
              help="The loop's own delay in control periods (measurement + computation); "
                   "the plant's dead time (model.json dead_time_s) is added to it.")
@click.option("--bounds", "bounds_text", default=None,
              help="Firefly bounds kp_lo:kp_hi,ki_lo:ki_hi,kd_lo:kd_hi (duty/rpm units).")
@click.option("--max-overshoot", type=float, default=10.0, show_default=True,
              help="Overshoot limit in percent (penalty).")
@click.option("-o", "--output", "out_path", default=None, help="Write gains.json here.")
@click.option("--plot", "plot_path", default=None, help="Write the step responses (PNG).")
@click.option("--json", "as_json", is_flag=True, help="Print gains.json to stdout.")
@click.option("--force", is_flag=True, help="Tune a model that failed identify's fit gate.")
def command(model_path, survey_path, method, objective, setpoint_rpm, from_rpm, horizon_s, max_ms,
            max_duty_noise, hill_duty, noise_rpm, pole_pairs, hall_avg, edge_jitter_us,
            relay_text, seed, runs, rate_hz, d_filter_hz, duty_max_pct, duty_slew_pct_per_s,
            accel_limit, delay_samples, bounds_text, max_overshoot, out_path, plot_path, as_json,
            force):
    """Tune the speed PID for MODEL.json (or each speed of --schedule SURVEY.json) on the
    firmware's fixed-point loop."""
    bounds = _parse_bounds(bounds_text)
    relay = _parse_relay(relay_text)
    plant.check_limits(max_ms, max_duty_noise)
    if delay_samples < 0:
        raise HostError("--delay must be >= 0 (delay_samples)")
    config = loopconfig.LoopConfig(rate_hz=rate_hz, d_filter_hz=d_filter_hz,
                                   delay_samples=delay_samples,
                                   duty_max_pct=duty_max_pct,
                                   duty_slew_pct_per_s=duty_slew_pct_per_s)
    if survey_path is not None or model_path is None:
        given = {"MODEL.json": model_path, "--objective": objective != "ride" or None,
                 "--method": method != "all" or None, "--setpoint": setpoint_rpm,
                 "--from-rpm": from_rpm, "--relay": relay, "--plot": plot_path,
                 "--accel-limit-rpm-per-s": accel_limit}
        if survey_path is None:
            raise HostError("tune: give MODEL.json, or --schedule SURVEY.json")
        clash = [k for k, v in given.items() if v is not None]
        if clash:
            raise HostError(f"--schedule tunes the ride at each surveyed speed: it takes no "
                            f"{', '.join(clash)}")
        from host.cli import tune_schedule

        opts = tune_schedule.Options(horizon_s, max_ms, max_duty_noise, hill_duty, noise_rpm,
                                     pole_pairs, hall_avg, edge_jitter_us, seed, runs, config,
                                     bounds, max_overshoot, force, as_json)
        gains, report = tune_schedule.run(survey_path, opts)
        if out_path:
            gainsfile.write(out_path, gains)
        click.echo(json.dumps(gains.to_json(), indent=2) if as_json else "\n".join(report))
        return
    model = load_model(model_path)
    _check_gate(model, force)
    plant_delay = int(round(model.dead_time_s * rate_hz))
    ride = plant.ride(model, hill_duty, noise_rpm, pole_pairs, hall_avg, edge_jitter_us, from_rpm)
    problem = plant.problem(model, objective, setpoint_rpm, horizon_s, config, max_overshoot,
                            from_rpm, max_ms, ride, plant_delay, max_duty_noise)
    if accel_limit is not None:
        problem = dataclasses.replace(problem, accel_limit_rpm_per_s=accel_limit)
        try:
            problem.headroom_duty()
        except ValueError as exc:
            raise HostError(f"--accel-limit-rpm-per-s {accel_limit:g}: {exc}") from exc
    problem, results, ff_runs, widened = _run_methods(problem, model, method, bounds, seed,
                                                      runs, relay, quiet=as_json)
    best = choice.choose(problem, results)
    if best is not None:
        gains = _gains_doc(problem, results, best, model.sha256, ff_runs, widened, plant_delay)
        if out_path:
            gainsfile.write(out_path, gains)
        if as_json:
            click.echo(json.dumps(gains.to_json(), indent=2))
    if plot_path:
        from host import plots

        plots.tune_responses(plot_path, problem, results)
    if not as_json:
        _print_report(problem, results, best, model, ff_runs, widened, plant_delay)
    if best is None:
        raise HostError(f"no gain set meets the hard limits ({_limits_text(problem)}): "
                        "nothing chosen, no gains written")


def _missed(problem, ev) -> str:
    """The hard limits a set misses, or "ok"."""
    if not ev.margins.stable[0]:
        return "unstable"
    return ",".join(engine.missed_limits(problem, ev)) or "ok"


def _print_report(problem, results, best, model, ff_runs: FireflyRuns | None, widened,
                  plant_delay) -> None:
    cont = zn.continuous_ultimate(model.num, model.den)
    ult = zn.discrete_ultimate(problem.plant, problem.config.delay_samples)
    c = problem.config
    if plant_delay:
        ult = dataclasses.replace(ult, source=ult.source + f" and {plant_delay} of the plant")
    click.echo(f"loop: {c.rate_hz} Hz, {c.delay_samples} sample delay"
               + (f", the plant's dead time {plant_delay} samples ({model.dead_time_s:g} s)"
                  if plant_delay else "")
               + f", D filter {c.d_filter_hz} Hz, duty 0..{c.out_max_q27 / DUTY_ONE:.4g} "
               f"slewed {c.duty_slew_q27 / DUTY_ONE:.4g}/step ({c.duty_slew_pct_per_s} %/s), "
               "fixed point as firmware.pid + failsafe.output"
               + (f"; current limit: {problem.accel_limit_rpm_per_s:g} rpm/s, the plant's "
                  f"input at most rpm/K + {problem.headroom_duty():.3g}"
                  if problem.accel_limit_rpm_per_s is not None else ""))
    if cont.finite:
        click.echo(f"continuous model: Ku {cont.ku:.4g}, Pu {cont.pu_s:.4g} s")
    else:
        click.echo("continuous model: infinite gain margin, no Ziegler–Nichols ultimate gain")
    click.echo(f"{ult.source}: Ku {ult.ku:.4g} duty/rpm, Pu {ult.pu_s:.4g} s")
    click.echo(f"objective: {problem.objective} = {objectives.OBJECTIVES[problem.objective]},"
               f" step {_step_text(problem)}, 0..{problem.horizon_s:g} s")
    ride = problem.ride
    click.echo(f"hill: duty {ride.hill_duty:+g} at the plant input from steady "
               f"{problem.from_rpm or problem.setpoint_rpm:g} rpm; measurement noise "
               f"{ride.noise_rpm:.3g} rpm std; hard limits: {_limits_text(problem)}")
    head = ("method", "kp", "ki", "kd", "settle s", "overshoot %", "step ITAE",
            "hill IAE", "hill max", "recover s", "Ms", "GM dB", "PM deg", "duty noise",
            "cost", "limits")
    click.echo(f"{head[0]:>18}  " + "  ".join(f"{h:>10}" for h in head[1:]))
    for name, ev in results.items():
        r = ev.row(0)
        cells = (r["kp"], r["ki"], r["kd"], r["settling_time_s"], r["overshoot_percent"],
                 r["itae"], r["hill_iae_rpm_s"], r["hill_max_dev_rpm"], r["hill_recovery_s"],
                 r["ms"], r["gain_margin_db"], r["phase_margin_deg"], r["duty_noise"],
                 r["cost"])
        mark = "*" if name == best else " "
        click.echo(f"{name + mark:>18}  " + "  ".join(f"{v:>10.4g}" for v in cells)
                   + f"  {_missed(problem, ev):>10}")
    click.echo("units: step ITAE s^2 (of e/r), hill IAE rpm s, hill max rpm, duty noise std "
               "(fraction)")
    if best is not None:
        click.echo(f"* chosen: {best} (lowest cost = {problem.objective} x constraint "
                   "penalties, among the sets that meet every hard limit)")
    if ride.reference is not None and problem.objective == "ride":
        click.echo(f"reference: the best qualifying SIMC/AMIGO step ITAE {ride.reference[0]:.4g}"
                   f" and hill IAE {ride.reference[1]:.4g} rpm s; the search must match both")
        if best is not None:
            behind = choice.beats_rules(results, best)
            click.echo(f"{best} is at least as good as every qualifying SIMC/AMIGO set on both "
                       "the step and the hill" if not behind else
                       f"{best} is not at least as good as {', '.join(behind)} on both the step "
                       "and the hill (no set found is: they trade one for the other), and no "
                       "qualifying set beats it on both")
    if widened:
        click.echo("firefly: the optimum landed on a bound, widened x10 and searched again: "
                   + ", ".join(widened))
    if ff_runs and len(ff_runs.costs) > 1:
        costs = ff_runs.costs
        click.echo(f"firefly: {len(costs)} runs, seeds {min(costs)}..{max(costs)}, costs "
                   + " ".join(f"{c:.4g}" for c in costs.values())
                   + f"; kept seed {ff_runs.kept_seed}")


def _step_text(problem) -> str:
    """The step as the report states it: from rest, or from a steady operating point."""
    r0, r1 = problem.from_rpm, problem.setpoint_rpm
    if r0 == 0:
        return f"0 -> {r1:g} rpm from rest"
    duty = problem.start().duty_q27 / DUTY_ONE
    return (f"{r0:g} -> {r1:g} rpm from steady state (duty {duty:.3f}), "
            f"figures of the change, r = {r1 - r0:g} rpm")


