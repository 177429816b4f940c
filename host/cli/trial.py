"""``host trial PORT GAINS.json --model MODEL.json``: try gains on the moving wheel, safely.

The board runs the gains under its own supervisor (firmware/trial.py) for a window and reverts
to the gains it ran before unless the host says KEEP in time, so a dead laptop or a pulled
cable cannot leave untried gains on the wheel.  A file with a gain table by speed
(gains.json's ``schedule``) tries the table for its chosen method: the step is predicted with
the gains the table runs at the step's setpoint, and a revert restores whatever ran before,
a set or a table, whole; with MODEL.json every entry of the table's grid (each runs at its
own speed) must meet the margins on that one model, as the step's gains must.  In the window
the host steps the setpoint from the held speed R0 by ``--step-rpm``, compares the measured
step with what the tuner predicts for these gains on MODEL.json (`host.tuning.engine.evaluate`,
the board's own fixed-point loop), and keeps the gains only within `TOLERANCE`.  Exit 0: kept;
3: reverted (one line says why); 1: an error.
"""

from __future__ import annotations

import json
import math

import click

from firmware.fixedpoint import RPM_ONE
from firmware.fixedpoint_host import q23_to_gain
from host.board import link as linkmod
from host.board import motion, settle, trial
from host.board import table as tablemod
from host.errors import HostError
from host.files import gainsfile
from host.tuning.limits import margin_problems

REVERTED = 3  # exit status: the trial gains are not running


@click.command(name="trial")
@click.argument("port")
@click.argument("gains_path", metavar="GAINS.json")
@click.option("--model", "model_path", default=None, metavar="MODEL.json",
              help="The model the gains were tuned on: the prediction and the margins of the "
                   "gains tried are computed on it (required unless --force).")
@click.option("--method", default=None, help="Try this one of the file's methods.")
@click.option("--from-rpm", type=float, default=None,
              help="The speed to try the gains at (default: the one the board holds, or "
                   "200 rpm from rest).")
@click.option("--step-rpm", type=float, default=10.0, show_default=True,
              help="The small setpoint step measured in the window.")
@click.option("--seconds", type=click.FloatRange(0.5, 60), default=3.0, show_default=True,
              help="How long the step is measured.")
@click.option("--settle-timeout-s", type=click.FloatRange(0.1, 3600), default=60.0,
              show_default=True, help="Give up on a speed that does not settle within this.")
@click.option("--save", is_flag=True, help="If kept: stop the wheel and store the gains.")
@click.option("--force", is_flag=True, help="Try gains that fail the model checks (the "
              "board's supervisor still guards them).")
@click.option("-o", "--output", default="trial.csv", show_default=True,
              help="Run log of the trial's step.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON on stdout.")
@click.option("--baud", default=115200, show_default=True, help="Line rate (ignored by USB CDC).")
def command(port, gains_path, model_path, method, from_rpm, step_rpm, seconds, settle_timeout_s,
            save, force, output, as_json, baud):
    """Try GAINS.json on the board at PORT while it holds a speed: the board reverts to its
    running gains by itself unless the measured step matches the prediction on MODEL.json
    (exit 0: kept, 3: reverted)."""
    gains = gainsfile.read(gains_path)
    name, q23 = gainsfile.choose(gains, method)
    # the file's table goes with its chosen method; another method is one set
    points = gainsfile.table(gains) if name == gains.method else None
    if not (math.isfinite(step_rpm) and step_rpm != 0):
        raise HostError(f"--step-rpm {step_rpm:g} must be a non-zero speed change")
    entries = _table_checks(model_path, gains_path, gains, points, force)
    with linkmod.Link(port, baud) as lnk:
        info = linkmod.hello(lnk)
        if info.rate_hz != gains.rate_hz and not force:
            raise HostError(f"refusing {gains_path}: tuned for {gains.rate_hz} Hz, the board "
                            f"runs {info.rate_hz} Hz (--force tries them anyway)")
        config = motion.board_config(lnk)
        motion.refuse_if_blocked(lnk)
        r0 = trial.held_setpoint(lnk) if from_rpm is None else from_rpm
        r0 = 200.0 if r0 is None else round(r0 * RPM_ONE) / RPM_ONE
        r1 = r0 + step_rpm
        motion.check_setpoint(r0, config, "--from-rpm")
        motion.check_setpoint(r1, config, "the step's setpoint")
        if points is not None:  # the step runs the grid's entry for r1 (the setpoint)
            q23 = tablemod.entry_gains(points, r1)
        predicted, margins = _checks(model_path, gains, q23, r0, r1, seconds, force)
        failed = True
        try:
            band = trial.hold(lnk, info, r0, step_rpm, seconds, settle_timeout_s)
            result = trial.run(lnk, info, q23, r0, r1, seconds, band, output, predicted,
                               settle_timeout_s, points)
            failed = "exit" in result  # interrupted: put to rest as after an error
        finally:
            settle.finish(lnk, stop_test=False, failed=failed)
        if "exit" in result:
            raise click.exceptions.Exit(result["exit"])
        if result["kept"] and save:
            trial.save(lnk, info, q23 if points is None else points[0][1:])
    result.update(method=name, gains_q23=list(q23), margins=margins, saved=bool(
        result["kept"] and save), tolerance=trial.TOLERANCE,
        table=None if points is None else [list(pt) for pt in points],
        table_margins=None if entries is None else [{"rpm": rpm, **m} for rpm, m in entries])
    if as_json:
        click.echo(json.dumps(result))
    else:
        _print(port, name, q23, result)
    if not result["kept"]:
        click.echo(f"host: trial reverted: {result['why']}", err=True)
        raise click.exceptions.Exit(REVERTED)


def _checks(model_path, gains, q23, r0, r1, seconds, force):
    if model_path is None:
        if not force:
            raise HostError("name the model the gains were tuned on (--model MODEL.json): the "
                            "trial compares the wheel with its prediction (--force tries them "
                            "unchecked)")
        return None, None
    from host.cli.tune import predict  # numpy, numba: only with a model to predict on

    margins, predicted = predict(model_path, gains, q23, r0, r1, seconds)
    problems = margin_problems(margins)
    if problems and not force:
        raise HostError(f"refusing to try {_gains_text(gains)}: " + "; ".join(problems)
                        + f" on {model_path} (--force tries them under the board's supervisor)")
    return predicted, margins


def _table_checks(model_path, gains_path, gains, points, force):
    """Every entry of the table (each runs at its own speed) on the model: refused, or with
    --force a warning, if one misses a margin; the entries' margins (None: no table or no
    model)."""
    if points is None or model_path is None:
        return None
    entries = table_margins(model_path, gains, points)
    problems = trial.table_problems(entries, model_path)
    if problems and not force:
        raise HostError(f"refusing to try the table of {gains_path}: " + "; ".join(problems)
                        + " (--force tries it under the board's supervisor)")
    if problems:
        click.echo("host: warning: trying the table despite: " + "; ".join(problems), err=True)
    return entries


def table_margins(model_path: str, gains: gainsfile.Gains, points) -> list[tuple[float, dict]]:
    """`host.board.trial.entry_margins` on the model in ``model_path`` (push --model, trial
    --model): every entry of the table, checked on that one model."""
    from host.cli.tune_methods import load_model  # numpy: only with a model

    try:
        return trial.entry_margins(load_model(model_path), gains, points)
    except ValueError as exc:
        raise HostError(f"cannot check the table's margins on {model_path}: {exc}") from exc


def _gains_text(gains: gainsfile.Gains) -> str:
    return f"kp {gains.kp:.6g} ki {gains.ki:.6g} kd {gains.kd:.6g}"


def _print(port: str, name: str, q23, r: dict) -> None:
    gains = "  ".join(f"{k} {q23_to_gain(v):.6g}" for k, v in zip(("kp", "ki", "kd"), q23,
                                                                  strict=True))
    if r.get("table"):
        gains = f"a table of {len(r['table'])} points; at the step's setpoint {gains}"
    click.echo(f"{port}: trial of method {name} ({gains}) at {r['from_rpm']:g} -> "
               f"{r['to_rpm']:g} rpm: " + ("kept" + (", saved" if r["saved"] else "")
                                            if r["kept"] else "reverted"))
    if r.get("table_margins"):
        click.echo("  every table entry on the model: " + trial.least_margins(
            [(e["rpm"], e) for e in r["table_margins"]]))
    if "measured" in r:
        for key in ("overshoot_percent", "itae", "settling_time_s"):
            pred = "" if r["predicted"] is None else f" / predicted {r['predicted'][key]:.4g}"
            click.echo(f"  {key:<18} measured {r['measured'][key]:.4g}{pred}")
