"""``host trial PORT GAINS.json --model MODEL.json``: try gains on the moving wheel, safely.

The board runs the gains under its own supervisor (firmware/trial.py) for a window and reverts
to the gains it ran before unless the host says KEEP in time, so a dead laptop or a pulled
cable cannot leave untried gains on the wheel.  In the window the host steps the setpoint from
the held speed R0 by ``--step-rpm``, compares the measured step with what the tuner predicts for
these gains on MODEL.json (`host.tuning.engine.evaluate`, the board's own fixed-point loop), and
keeps the gains only within `TOLERANCE`.  Exit 0: kept; 3: reverted (one line says why); 1: an
error.
"""

from __future__ import annotations

import json
import math

import click
import numpy as np

from firmware import protocol_host as p
from firmware.fixedpoint import RPM_ONE, q23_to_gain
from firmware.trial import (
    R_CHATTER,
    R_EXCURSION,
    R_FAULT,
    R_GROWING,
    R_HOST,
    R_OSCILLATION,
    R_SILENCE,
    R_STOPPED,
    R_TIMEOUT,
    TRIAL_KEPT,
    TRIAL_REVERTED,
    TRIAL_RUNNING,
)
from host import faults
from host.board import capture, experiments, motion, settle
from host.board import link as linkmod
from host.cli.push import choose
from host.errors import HostError
from host.files import gainsfile
from host.files.runlog import read_run

REVERTED = 3  # exit status: the trial gains are not running
REASONS = {
    R_TIMEOUT: "the window ended without a keep", R_OSCILLATION: "a limit cycle",
    R_GROWING: "a growing oscillation", R_CHATTER: "the duty chattering between its limits",
    R_EXCURSION: "the speed error beyond the trial's limit", R_FAULT: "a fault",
    R_SILENCE: "the host went silent", R_STOPPED: "the run stopped",
    R_HOST: "the host's verdict",
}
# Kept when the measured step is within this of the prediction: ITAE at most RATIO times the
# predicted plus FLOOR (the hall estimate's quantisation alone adds ~1e-3 s^2 on a 10 rpm step),
# overshoot at most OVERSHOOT_POINTS above, and the step settled inside the horizon.
TOLERANCE = {"itae_ratio": 2.0, "itae_floor_s2": 0.003, "overshoot_points": 10.0}
WINDOW_SPARE_S = 20.0  # the window outlasts the step by this: room for the host's verdict
BAND_MIN_RPM = 1.0
BAND_NOISE = 4.0  # the supervisor's noise band: this many standard deviations of the speed


def predict(model_path: str, gains: gainsfile.Gains, q23: tuple[int, int, int],
            from_rpm: float, to_rpm: float, horizon_s: float) -> tuple[dict, dict]:
    """(margins, step figures) of these q23 gains on the model, on the board's loop."""
    from host.cli.tune import load_model
    from host.tuning import discrete, engine, loopconfig

    model = load_model(model_path)
    config = loopconfig.LoopConfig(
        rate_hz=gains.rate_hz, d_filter_hz=gains.d_filter_hz,
        duty_max_pct=gains.duty_max_pct or loopconfig.LoopConfig.duty_max_pct,
        duty_slew_pct_per_s=gains.duty_slew_pct_per_s
        or loopconfig.LoopConfig.duty_slew_pct_per_s)
    try:
        plant = discrete.discretise(model.num, model.den, gains.rate_hz)
        problem = engine.Problem(plant, config, to_rpm, horizon_s, from_rpm=from_rpm)
        ev = engine.evaluate(problem, np.array([q23], float) / (1 << 23))
    except ValueError as exc:
        raise HostError(f"cannot predict the trial on {model_path}: {exc}") from exc
    margins = {"gain_margin_db": float(ev.margins.gain_margin_db[0]),
               "phase_margin_deg": float(ev.margins.phase_margin_deg[0])}
    return margins, ev.metrics.row(0)


def verdict(measured: dict, predicted: dict) -> str | None:
    """None if the measured step is within `TOLERANCE` of the prediction, else why not."""
    t = TOLERANCE
    limit = t["itae_ratio"] * predicted["itae"] + t["itae_floor_s2"]
    if not math.isfinite(measured["settling_time_s"]):
        return "the step did not settle inside the horizon"
    if measured["itae"] > limit:
        return (f"measured ITAE {measured['itae']:.4g} s^2 against {predicted['itae']:.4g} "
                f"predicted (at most {limit:.4g})")
    over = predicted["overshoot_percent"] + t["overshoot_points"]
    if measured["overshoot_percent"] > over:
        return (f"measured overshoot {measured['overshoot_percent']:.3g} % against "
                f"{predicted['overshoot_percent']:.3g} % predicted (at most {over:.3g})")
    return None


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
    name, q23 = choose(gains, method)
    if not (math.isfinite(step_rpm) and step_rpm != 0):
        raise HostError(f"--step-rpm {step_rpm:g} must be a non-zero speed change")
    with linkmod.Link(port, baud) as lnk:
        info = linkmod.hello(lnk)
        if info.rate_hz != gains.rate_hz and not force:
            raise HostError(f"refusing {gains_path}: tuned for {gains.rate_hz} Hz, the board "
                            f"runs {info.rate_hz} Hz (--force tries them anyway)")
        config = motion.board_config(lnk)
        motion.refuse_if_blocked(lnk)
        r0 = _held_setpoint(lnk) if from_rpm is None else from_rpm
        r0 = 200.0 if r0 is None else round(r0 * RPM_ONE) / RPM_ONE
        r1 = r0 + step_rpm
        motion.check_setpoint(r0, config, "--from-rpm")
        motion.check_setpoint(r1, config, "the step's setpoint")
        predicted, margins = _checks(model_path, gains, q23, r0, r1, seconds, force)
        failed = True
        try:
            band = _hold(lnk, info, r0, step_rpm, seconds, settle_timeout_s)
            result = _run(lnk, info, q23, r0, r1, seconds, band, output, predicted,
                          settle_timeout_s)
            failed = False
        finally:
            settle.finish(lnk, stop_test=False, failed=failed)
        if result["kept"] and save:
            _save(lnk, info, q23)
    result.update(method=name, gains_q23=list(q23), margins=margins, saved=bool(
        result["kept"] and save), tolerance=TOLERANCE)
    if as_json:
        click.echo(json.dumps(result))
    else:
        _print(port, name, q23, result)
    if not result["kept"]:
        click.echo(f"host: trial reverted: {result['why']}", err=True)
        raise click.exceptions.Exit(REVERTED)


def _held_setpoint(lnk: linkmod.Link) -> float | None:
    if linkmod.status(lnk)["mode"] != motion.MODE_SPEED:
        return None
    motion.stream(lnk, 10)
    live = motion.latest(lnk, 1.0)
    return live.setpoint_rpm if live is not None and live.setpoint_rpm > 0 else None


def _checks(model_path, gains, q23, r0, r1, seconds, force):
    if model_path is None:
        if not force:
            raise HostError("name the model the gains were tuned on (--model MODEL.json): the "
                            "trial compares the wheel with its prediction (--force tries them "
                            "unchecked)")
        return None, None
    margins, predicted = predict(model_path, gains, q23, r0, r1, seconds)
    from host.cli.push import margin_problems

    problems = margin_problems(margins)
    if problems and not force:
        raise HostError(f"refusing to try {_gains_text(gains)}: " + "; ".join(problems)
                        + f" on {model_path} (--force tries them under the board's supervisor)")
    return predicted, margins


def _gains_text(gains: gainsfile.Gains) -> str:
    return f"kp {gains.kp:.6g} ki {gains.ki:.6g} kd {gains.kd:.6g}"


def _hold(lnk, info, r0, step_rpm, seconds, timeout_s) -> float:
    """Hold r0 until steady as `host step --from-rpm` waits (the step is measured from a
    steady state, as predicted); the supervisor's noise band (rpm) from that window's spread."""
    settle.set_setpoint(lnk, r0)
    tol = experiments.STEADY_OF_STEP * abs(step_rpm)
    window_s = min(max(seconds, experiments.STANDSTILL_WINDOW_S), experiments.STEADY_WINDOW_MAX_S)
    band_rpm = max(experiments.STEADY_BAND_RPM, 0.01 * r0)
    steady = settle.wait_steady(lnk, info, f"the speed did not settle at {r0:g} rpm", window_s,
                                band_rpm, timeout_s, near_rpm=r0, near_tol_rpm=tol, drift_rpm=tol)
    rpms = np.array([row[1] for row in steady.rows])
    return max(BAND_MIN_RPM, BAND_NOISE * float(rpms.std()))


def _run(lnk, info, q23, r0, r1, seconds, band_rpm, output, predicted, settle_s) -> dict:
    """The trial: its gains settle at r0 (the step is measured from their own steady state,
    as predicted), the step, the verdict; what happened."""
    window_ms = min(600_000, round((settle_s + seconds + capture_margin_s() + WINDOW_SPARE_S)
                                   * 1000))
    limit_rpm = max(30.0, 5.0 * abs(r1 - r0))
    lnk.request(p.T_TRIAL, (*q23, window_ms, round(band_rpm * RPM_ONE),
                            min(32767, round(limit_rpm * RPM_ONE))))
    result = {"from_rpm": r0, "to_rpm": r1, "band_rpm": round(band_rpm, 3),
              "limit_rpm": limit_rpm, "window_ms": window_ms, "run_log": output}
    try:
        _hold(lnk, info, r0, r1 - r0, seconds, settle_s)
    except HostError:
        reverted = _reverted(lnk, result)
        if reverted is None:
            raise
        return reverted
    summary, code = capture.record(lnk, info, output, None,
                                   extra_meta={"test": "trial", "step_rpm": r1,
                                               "step_from_rpm": r0, "step_seconds": seconds,
                                               "trial_gains_q23": " ".join(map(str, q23))},
                                   watch=experiments.StepWatch(lnk, r1, seconds),
                                   expected_s=seconds)
    if code:
        raise click.exceptions.Exit(code)  # Ctrl-C: the board reverts when its window ends
    capture.ended_early(summary, (capture.COMPLETED,))
    reverted = _reverted(lnk, result)
    if reverted is not None:
        return reverted
    measured = experiments.step_figures(read_run(output), r1, info.rate_hz, r0)
    result.update(measured={k: measured[k] for k in ("rise_time_s", "settling_time_s",
                                                     "overshoot_percent", "itae", "iae")},
                  predicted=None if predicted is None else
                  {k: predicted[k] for k in ("rise_time_s", "settling_time_s",
                                             "overshoot_percent", "itae", "iae")})
    why = verdict(measured, predicted) if predicted is not None else None
    lnk.request(p.T_KEEP, (0 if why else 1,))
    state = linkmod.status(lnk)["trial"]
    if why:
        return {**result, "kept": False, "by": "host", "why": why}
    if state != TRIAL_KEPT:
        raise HostError(f"board on {lnk.port} did not keep the gains (trial state {state})")
    return {**result, "kept": True, "by": "host", "why": None}


def _reverted(lnk, result: dict) -> dict | None:
    """The result if the board ended the trial by itself, None while it runs."""
    st = linkmod.status(lnk)
    if st["trial"] == TRIAL_REVERTED:
        return {**result, "kept": False, "by": "board",
                "why": f"the board reverted the gains: {REASONS.get(st['trial_reason'])}"
                       + _fault_text(st, lnk.port)}
    if st["trial"] != TRIAL_RUNNING:
        raise HostError(f"board on {lnk.port} reports no trial running (state {st['trial']})")
    return None


def capture_margin_s() -> float:
    """The capture records this long before the step (`experiments.PRE_STEP_S`) and the link's
    round trips take a little: the window counts from the trial's start."""
    return experiments.PRE_STEP_S + 1.0


def _fault_text(st: dict, port: str) -> str:
    return f" ({faults.explain(st['faults'], port)})" if st["faults"] else ""


def _save(lnk, info, q23) -> None:
    settle.wait_steady(lnk, info, "the motor did not come to a standstill", 1.0, 1.0, 30.0,
                       near_rpm=0)
    lnk.request(p.T_SAVE_GAINS, q23)  # stored only if they are the ones running


def _print(port: str, name: str, q23, r: dict) -> None:
    gains = "  ".join(f"{k} {q23_to_gain(v):.6g}" for k, v in zip(("kp", "ki", "kd"), q23,
                                                                  strict=True))
    click.echo(f"{port}: trial of method {name} ({gains}) at {r['from_rpm']:g} -> "
               f"{r['to_rpm']:g} rpm: " + ("kept" + (", saved" if r["saved"] else "")
                                            if r["kept"] else "reverted"))
    if "measured" in r:
        for key in ("overshoot_percent", "itae", "settling_time_s"):
            pred = "" if r["predicted"] is None else f" / predicted {r['predicted'][key]:.4g}"
            click.echo(f"  {key:<18} measured {r['measured'][key]:.4g}{pred}")
